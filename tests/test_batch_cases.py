from pathlib import Path

import numpy as np
import pytest

from dc2core import geometry as g
from dc2core.batch import list_cases
from dc2core.errors import DC2Error
from dc2core.report import sweep_length_mm, write_trajectory_csv


def test_list_cases_folder_skips_masks_and_raw(tmp_path):
    for name in ["b.igs.mha", "a.igs.mha", "a_mask.igs.mha", "c.raw", "notes.txt", "d.seq.nrrd",
                 "d_transforms.seq.mha", "e.mov", "f.hdf5", "g.MP4"]:
        (tmp_path / name).write_bytes(b"x")
    cases = list_cases(tmp_path)
    assert [c["case"] for c in cases] == ["a", "b", "d", "e", "f", "g"]  # every format read_sweep reads
    assert all(c["masks"] == "auto" and c["pixel_spacing"] is None for c in cases)


def test_list_cases_manifest_relative_paths(tmp_path):
    (tmp_path / "m.csv").write_text("case,path,mask_path,pixel_spacing\nx,sub/x.igs.mha,sub/x_mask.igs.mha,\n"
                                    "y,/abs/y.h5,,\nz,z.mp4,,0.2 0.25\n")
    cases = list_cases(tmp_path / "m.csv")
    assert cases[0]["input"] == str(tmp_path / "sub/x.igs.mha")
    assert cases[0]["masks"] == str(tmp_path / "sub/x_mask.igs.mha")
    assert cases[1]["masks"] == "auto" and cases[1]["pixel_spacing"] is None
    assert cases[2]["pixel_spacing"] == (0.2, 0.25)


def test_batch_reconstructs_videos_with_their_pixel_spacing(tmp_path):
    """Videos carry no pixel size: the manifest's pixel_spacing column (or --pixel-spacing) gives it."""
    import cv2

    from dc2core.batch import run_batch
    from dc2core.estimators import LinearMotion
    from dc2core.options import Options

    rng = np.random.default_rng(0)
    for name in ("v1", "v2"):
        w = cv2.VideoWriter(str(tmp_path / f"{name}.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 10, (48, 40), False)
        for _ in range(6):
            w.write(rng.integers(1, 255, (40, 48), dtype=np.uint8))
        w.release()
    (tmp_path / "m.csv").write_text("path,pixel_spacing\nv1.avi,0.2 0.3\nv2.avi,\n")
    model = LinearMotion(np.array([0, 0, 0.5, 0, 0, 0.0])).save(tmp_path / "lin.json")
    opts = Options(model=str(model), segmentation="none")
    s = run_batch(tmp_path / "m.csv", tmp_path / "out", progress_format="none", options=opts)
    assert (s["ok"], s["failed"]) == (1, 1)  # v2 has no spacing at all: it fails, and says so
    man = (tmp_path / "out" / "manifest.csv").read_text()
    assert ",failed," in man.splitlines()[2] and "spacing" in man.splitlines()[2]
    import json

    rep = json.loads((tmp_path / "out" / "v1" / "report.json").read_text())
    assert rep["pixel_spacing_mm"] == [0.2, 0.3] and rep["frames"] == 6
    s = run_batch(tmp_path / "m.csv", tmp_path / "out2", progress_format="none",
                  options=opts.with_(pixel_spacing=(0.25, 0.25)))
    assert (s["ok"], s["failed"]) == (2, 0)  # --pixel-spacing for the rest, the column wins where given
    assert json.loads((tmp_path / "out2" / "v1" / "report.json").read_text())["pixel_spacing_mm"] == [0.2, 0.3]
    assert json.loads((tmp_path / "out2" / "v2" / "report.json").read_text())["pixel_spacing_mm"] == [0.25, 0.25]


def test_list_cases_bad_pixel_spacing(tmp_path):
    (tmp_path / "m.csv").write_text("path,pixel_spacing\nz.mp4,0.2\n")
    with pytest.raises(DC2Error, match="pixel_spacing must be two numbers"):
        list_cases(tmp_path / "m.csv")


@pytest.mark.parametrize("content, msg", [
    ("case,file\nx,a.mha\n", "'path' column"),
    ("case,path\nx,a.mha\nx,b.mha\n", "not unique"),
])
def test_list_cases_bad_manifest(tmp_path, content, msg):
    (tmp_path / "m.csv").write_text(content)
    with pytest.raises(DC2Error, match=msg):
        list_cases(tmp_path / "m.csv")


def test_list_cases_empty_or_missing(tmp_path):
    with pytest.raises(DC2Error, match="no sweep files"):
        list_cases(tmp_path)
    with pytest.raises(DC2Error, match="no such"):
        list_cases(tmp_path / "nope")


def test_trajectory_csv_round_trip(tmp_path):
    poses = g.integrate(np.random.default_rng(0).normal(scale=0.5, size=(9, 6)))
    write_trajectory_csv(poses, tmp_path / "t.csv")
    data = np.loadtxt(tmp_path / "t.csv", delimiter=",", skiprows=1)
    assert data.shape == (10, 17)
    np.testing.assert_array_equal(data[:, 0], np.arange(10))
    np.testing.assert_allclose(data[:, 1:].reshape(10, 4, 4), poses, atol=1e-7)


def test_sweep_length_known_answer():
    poses = g.integrate(np.tile([0, 0, 0.5, 0, 0, 0], (20, 1)))
    assert sweep_length_mm(poses, [3.0, 4.0, 0.0]) == pytest.approx(10.0)


def test_sweep_angle_of_a_tilt():
    """report.json's sweep_angle_deg: the rotation from the first to the last frame (a tilt of
    30 degrees about x in 20 steps, whatever the translation; 0 for a translation)."""
    from dc2core.geometry import integrate
    from dc2core.report import sweep_angle_deg

    p = np.zeros((20, 6))
    p[:, 3], p[:, 2] = 1.5, 0.4
    assert sweep_angle_deg(integrate(p)) == pytest.approx(30.0, abs=1e-6)
    p[:, 3] = 0.0
    assert sweep_angle_deg(integrate(p)) == pytest.approx(0.0, abs=1e-6)


def test_list_cases_folder_skips_header_only_transform_sequences(tmp_path):
    """Slicer saves a recording as Image_Reference-Sequence.seq.nrrd + ImageToReference-Sequence.seq.mha
    (DimSize 0 0 N: transforms only): the folder has one case, not two; a PLUS recording with images stays."""
    (tmp_path / "Image_Reference-Sequence.seq.nrrd").write_bytes(b"x")
    (tmp_path / "ImageToReference-Sequence.seq.mha").write_text(
        "ObjectType = Image\nNDims = 3\nAnatomicalOrientation = RAI\nBinaryData = True\nCompressedData = False\n"
        "DimSize = 0 0 3\nElementSpacing = 1 1 1\nElementType = MET_UCHAR\nKinds = domain domain list\n"
        + "".join(f"Seq_Frame{k:04d}_ImageToReferenceTransform = 1 0 0 0 1 0 0 0 1 0 0 {k}\n" for k in range(3))
        + "ElementDataFile = LOCAL\n")
    (tmp_path / "plus.seq.mha").write_bytes(b"ObjectType = Image\nNDims = 3\nDimSize = 2 2 1\nElementType = MET_UCHAR\n"
                                            b"ElementDataFile = LOCAL\n" + bytes(4))
    assert [c["case"] for c in list_cases(tmp_path)] == ["Image_Reference-Sequence", "plus"]


@pytest.mark.parametrize("case", ["../precious", ".", "..", "a/b", ".hidden", "a\\b"])
def test_manifest_case_names_that_would_leave_or_hide_in_out_are_refused(tmp_path, case):
    """A manifest's case names its folder under --out: '../precious' replaced the user's folder
    beside OUT, '.' the whole of OUT (a red-team finding)."""
    (tmp_path / "m.csv").write_text(f"path,case\nx.igs.mha,{case}\n")
    with pytest.raises(DC2Error, match="not a plain name"):
        list_cases(tmp_path / "m.csv")


def test_manifests_as_spreadsheets_save_them(tmp_path):
    """Excel's "CSV UTF-8" starts with a byte-order mark; some locales separate cells by ';'."""
    (tmp_path / "bom.csv").write_bytes("\ufeffcase,path,pixel_spacing\n p 1 , x.mp4 , 0.2 0.25 \n".encode())
    (tmp_path / "semi.csv").write_text("case;path\na;x.mp4\n")
    c = list_cases(tmp_path / "bom.csv")[0]
    assert c["case"] == "p 1" and c["input"] == str(tmp_path / "x.mp4") and c["pixel_spacing"] == (0.2, 0.25)
    assert [c["case"] for c in list_cases(tmp_path / "semi.csv")] == ["a"]


def test_batch_refuses_to_replace_a_manifest_it_did_not_write(tmp_path):
    """`dc2 batch data/manifest.csv --out data` replaced the dataset's own manifest (case, patient,
    split, path) with its own: refused before any work, the file untouched."""
    from dc2core.batch import run_batch

    data = tmp_path / "data"
    data.mkdir()
    text = "case,patient,split,path\na,P0,train,a.igs.mha\n"
    (data / "manifest.csv").write_text(text)
    with pytest.raises(DC2Error, match="not a dc2 batch manifest"):
        run_batch(data / "manifest.csv", data)
    assert (data / "manifest.csv").read_text() == text and sorted(p.name for p in data.iterdir()) == ["manifest.csv"]


def test_list_cases_folder_skips_hidden_files(tmp_path):
    for name in ["a.igs.mha", "._a.igs.mha", ".b.igs.mha"]:  # macOS resource forks, hidden files
        (tmp_path / name).write_bytes(b"x")
    assert [c["case"] for c in list_cases(tmp_path)] == ["a"]


def test_list_cases_recursive_walks_a_study_tree(tmp_path):
    """--recursive: every folder below, each case named by its path (parts joined by '__'); a saved
    scene's Data/, DC2's own outputs, hidden folders, a link back up and the batch's OUT are not
    searched; top-level cases keep the names they have without --recursive."""
    def touch(rel):
        p = tmp_path / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(b"x")

    for rel in ["top.igs.mha", "P01/sweep1.igs.mha", "P01/sweep1_mask.igs.mha", "P01/visit 2/sweep2.seq.nrrd",
                "P02/a.h5", "scenes/rec.mrml", "scenes/rec2.mrml", "scenes/Data/Image.seq.nrrd", "Saved/Saved.mrml",
                "Saved/Data/Image.seq.nrrd", "old/case1/report.json", "old/case1/volume.nii.gz",
                ".git/objects/x.mha", "out/x/volume.nii.gz", "tusrec/frames/000/LH_rotation.h5",
                "tusrec/frames/001/LH_rotation.h5", "tusrec/transfs/000/LH_rotation.h5"]:
        touch(rel)
    (tmp_path / "old" / "manifest.csv").write_text("case,input,status,out_dir\ncase1,x,ok,old/case1\n")
    (tmp_path / "old" / "case1" / "report.json").write_text('{"command": "reconstruct", "files": {"volume": "v"}}')
    (tmp_path / "P01" / "loop").symlink_to(tmp_path, target_is_directory=True)
    names = [c["case"] for c in list_cases(tmp_path, recursive=True, exclude=[tmp_path / "out"])]
    assert names == ["P01__sweep1", "P01__visit_2__sweep2", "P02__a", "Saved", "scenes__rec", "scenes__rec2", "top",
                     "tusrec__frames__000__LH_rotation", "tusrec__frames__001__LH_rotation"], names
    assert [c["case"] for c in list_cases(tmp_path)] == ["Saved", "top"]  # one level, as before
    (tmp_path / "P02" / "top.igs.mha").write_bytes(b"x")
    assert "P02__top" in [c["case"] for c in list_cases(tmp_path, recursive=True, exclude=[tmp_path / "out"])]
    with pytest.raises(DC2Error, match="holds no sweep files in it or in any folder below it"):
        list_cases(tmp_path / "old", recursive=True)


def test_list_cases_recursive_names_must_stay_unique(tmp_path):
    for rel in ["a__b.igs.mha", "a/b.igs.mha"]:
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_bytes(b"x")
    with pytest.raises(DC2Error, match=r"case names are not unique \(upper and lower case alike\): 'a__b' "
                                        r"\(a/b.igs.mha, a__b.igs.mha\)\. Rename one, or list them in a manifest CSV "
                                        "with a case column"):
        list_cases(tmp_path, recursive=True)
    (tmp_path / "a__b.igs.mha").unlink()
    (tmp_path / "A__B.igs.mha").write_bytes(b"x")  # one folder on a case-insensitive disk
    with pytest.raises(DC2Error, match=r"'A__B / a__b' \(A__B.igs.mha, a/b.igs.mha\)"):
        list_cases(tmp_path, recursive=True)
    (tmp_path / "long.csv").write_text("case,path\n" + "x" * 250 + ",a/b.igs.mha\n")
    with pytest.raises(DC2Error, match="line 2: case name 'x+'... is 250 bytes; at most 200"):
        list_cases(tmp_path / "long.csv")


def test_list_cases_recursive_another_tools_report_links_and_file_names_in_any_script(tmp_path):
    """A patient's folder holding another tool's report.json is walked (only DC2's own report marks
    its output); a link to a folder of the source is walked under the folder's own name; file names
    keep their letters as folder names do (two scans named in Chinese are two cases)."""
    for rel in ["P01/sweep.igs.mha", "P01/visit2/sweep.igs.mha", "B_real/s.igs.mha", "张三/扫描一.igs.mha",
                "张三/扫描二.igs.mha", "done/volume.nii.gz"]:
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_bytes(b"x")
    (tmp_path / "P01" / "report.json").write_text('{"patient": "P01", "findings": "none"}')
    (tmp_path / "done" / "report.json").write_text('{"command": "compound", "files": {"volume": "volume.nii.gz"}}')
    (tmp_path / "A_link").symlink_to(tmp_path / "B_real", target_is_directory=True)
    names = [c["case"] for c in list_cases(tmp_path, recursive=True)]
    assert names == ["B_real__s", "P01__sweep", "P01__visit2__sweep", "张三__扫描一", "张三__扫描二"], names


def test_list_cases_recursive_keeps_letters_of_any_script_and_skips_system_folders(tmp_path):
    """Patients' folders named in another script are not all reduced to '__' (then refused as
    duplicates); a drive's lost+found, System Volume Information and recycle bins (deleted sweeps)
    are not searched."""
    for rel in ["张三/sweep.igs.mha", "李四/sweep.igs.mha", "Müller/visit 1/a.igs.mha",
                "$RECYCLE.BIN/S-1-5-21/$R1.igs.mha", "lost+found/#1234.mha", "System Volume Information/x.mha"]:
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_bytes(b"x")
    names = [c["case"] for c in list_cases(tmp_path, recursive=True)]
    assert names == ["Müller__visit_1__a", "张三__sweep", "李四__sweep"], names


def test_list_cases_recursive_shortens_names_from_deep_uid_paths(tmp_path):
    """A PACS export's folders named by UID: the joined name would pass the 255-byte limit of a
    folder name under OUT; it is shortened around a hash of the whole, the same on every run."""
    from dc2core.batch import MAX_CASE_NAME

    uid = "1.2.840.113619.2.55.3.2831164357.781.1412345678.{}"
    rel = Path(uid.format(1)) / uid.format(2) / uid.format(3) / (uid.format(4) + ".igs.mha")
    other = Path(uid.format(1)) / uid.format(2) / uid.format(5) / (uid.format(4) + ".igs.mha")
    for r in (rel, other):
        (tmp_path / r).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / r).write_bytes(b"x")
    names = [c["case"] for c in list_cases(tmp_path, recursive=True)]
    assert len(set(names)) == 2 and all(len(n.encode()) <= MAX_CASE_NAME for n in names), names
    assert all(n.startswith("1.2.840.113619") and n.endswith(".4") for n in names)
    assert names == [c["case"] for c in list_cases(tmp_path, recursive=True)]  # the same on a rerun
