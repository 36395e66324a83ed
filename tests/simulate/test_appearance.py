"""Appearance families: opt-in (no family and ``classic`` keep the default simulator bit for bit),
deterministic per family (pinned digests), and each value does what it says on the rendered frames."""
import json

import numpy as np
import pytest
from scipy import ndimage
from sim_pins import DIGESTS, matches

from dc2core.cli import main
from dc2core.errors import DC2Error
from dc2core.simulate import simulate_sweep
from dc2core.simulate.appearance import (APPEARANCE_FAMILIES, Appearance, add_calcifications, appearance_for_case,
                                         family_for_case, parse_mix)
from dc2core.simulate.dataset import plan_dataset
from dc2core.simulate.phantom import sample_phantom


def test_every_family_has_a_pinned_digest():
    assert set(DIGESTS) - {"default"} == set(APPEARANCE_FAMILIES) and DIGESTS["classic"] == DIGESTS["default"]


@pytest.mark.parametrize("name", sorted(set(DIGESTS) - {"default"}))
def test_family_is_deterministic(name):
    s = simulate_sweep(5, n_frames=6, height=48, width=64, appearance=name)
    assert matches(s, name)
    assert s.meta["appearance"]["family"] == name


def test_default_look_untouched():
    plain = simulate_sweep(5, n_frames=6, height=48, width=64)
    assert "appearance" not in plain.meta
    assert appearance_for_case("classic", 5) is None and appearance_for_case(None, 5) is None
    specs = plan_dataset(3, 2, 11, frames=(5, 9), height=40, width=48)
    mixed = plan_dataset(3, 2, 11, frames=(5, 9), height=40, width=48, appearance_mix=tuple(APPEARANCE_FAMILIES))
    assert [(s.seed, s.patient_seed, s.n_frames) for s in mixed] == [(s.seed, s.patient_seed, s.n_frames) for s in specs]
    assert all(s.appearance is None for s in specs)


def test_draws_lie_in_the_family_ranges():
    for name, fam in APPEARANCE_FAMILIES.items():
        looks = [appearance_for_case(name, seed) for seed in range(12)]
        if not fam.ranges:
            assert looks == [None] * 12
            continue
        for key, v in fam.ranges.items():
            got = [getattr(a, key) for a in looks]
            if key == "calc_radius_mm":
                assert all(g == tuple(v) for g in got)
            elif isinstance(v, tuple):
                assert all(v[0] <= g <= v[1] for g in got), (name, key)
                assert len(set(got)) > 1, (name, key)  # drawn per case
            else:
                assert all(g == v for g in got)
    assert appearance_for_case("hypo", 3) == appearance_for_case("hypo", 3)


def test_mix_parsing_and_case_draws():
    assert parse_mix("all") == tuple(APPEARANCE_FAMILIES)
    held = parse_mix("all-but:hyper")
    assert "hyper" not in held and len(held) == len(APPEARANCE_FAMILIES) - 1
    assert parse_mix("hypo, classic,hypo") == ("hypo", "classic")
    for bad in ("nope", "all-but:nope", " , ", "all-but:" + ",".join(APPEARANCE_FAMILIES)):
        with pytest.raises(DC2Error):
            parse_mix(bad)
    drawn = [family_for_case(held, seed) for seed in range(200)]
    assert set(drawn) == set(held)
    assert drawn == [family_for_case(held, seed) for seed in range(200)]


def _gland_and_ring(s, inner, outer):
    g, r = [], []
    for f, m in zip(s.frames, s.masks.astype(bool)):
        if m.sum() < 50:
            continue
        near = ndimage.binary_dilation(m, iterations=inner) if inner else m  # iterations=0 dilates to the end
        ring = ndimage.binary_dilation(m, iterations=outer) & ~near & s.field
        ring[:int(np.nonzero(m)[0].mean())] = False  # deep and lateral only: the rectal wall lies above the gland
        g.append(f[m].astype(float))
        r.append(f[ring].astype(float))
    per_db = s.meta["probe"]["dynamic_range_db"] / 255
    return np.concatenate(g).mean() * per_db, np.concatenate(r).mean() * per_db


@pytest.mark.parametrize("gland_db", [-4.0, 0.0, 5.0])
def test_gland_contrast_is_what_was_asked(gland_db):
    """Hypo-, iso-, hyperechoic: the gland's mean log brightness minus its surroundings' (dB)."""
    s = simulate_sweep(4, n_frames=6, height=96, width=128,
                       appearance=Appearance("test", gland_db=gland_db, tz_db=0.0, capsule=0.0))
    g, r = _gland_and_ring(s, 3, 8)
    assert abs((g - r) - gland_db) < 1.5


def test_capsule_line_from_bright_to_absent():
    kw = dict(n_frames=6, height=96, width=128)
    bright = simulate_sweep(4, appearance=Appearance("test", gland_db=0.0, capsule=1.0), **kw)
    none = simulate_sweep(4, appearance=Appearance("test", gland_db=0.0, capsule=0.0), **kw)
    _, shell_bright = _gland_and_ring(bright, 0, 3)
    _, shell_none = _gland_and_ring(none, 0, 3)
    assert shell_bright - shell_none > 2.0  # dB


def test_calcifications_on_the_tz_border_shadow():
    ph = sample_phantom(4)
    look = Appearance("test", extra_calcs=8, calc_radius_mm=(1.5, 2.0), calc_attenuation=60.0, calc_echo=12.0)
    more = add_calcifications(ph, look, 4)
    new = more.calcs[len(ph.calcs):]
    assert len(new) == 8 and np.all((new[:, 3] >= 1.5) & (new[:, 3] <= 2.0))
    assert more.prostate_inside(new[:, :3]).all()
    assert np.array_equal(add_calcifications(ph, look, 4).calcs, more.calcs)  # the patient's own stream
    kw = dict(n_frames=8, height=96, width=128)
    plain = simulate_sweep(4, appearance=Appearance("test"), **kw)
    shadowed = simulate_sweep(4, appearance=look, **kw)
    assert np.array_equal(plain.masks, shadowed.masks)  # the gland's shape is the mask
    dark = lambda s: (s.frames[:, s.field] < 10).mean()  # noqa: E731
    assert dark(shadowed) > dark(plain) + 0.01
    assert shadowed.frames[:, shadowed.field].max() >= plain.frames[:, plain.field].max()


def test_gain_and_tgc():
    kw = dict(n_frames=4, height=96, width=128)
    base = simulate_sweep(4, appearance=Appearance("test"), **kw)
    up = simulate_sweep(4, appearance=Appearance("test", gain_db=6.0), **kw)
    low_tgc = simulate_sweep(4, appearance=Appearance("test", tgc_error=-0.3), **kw)
    per_db = base.meta["probe"]["dynamic_range_db"] / 255
    mean = lambda s, rows: s.frames[:, rows][:, s.field[rows]].astype(float).mean() * per_db  # noqa: E731
    top, deep = slice(10, 40), slice(70, 96)
    assert 4.0 < mean(up, top) - mean(base, top) < 7.0
    # the TGC under-compensates: the deep rows lose more than the shallow ones
    assert (mean(base, deep) - mean(low_tgc, deep)) - (mean(base, top) - mean(low_tgc, top)) > 2.0


def _lateral_corr(s, lag):
    f = s.frames[:, 40:70].astype(float)
    m = s.field[40:70]
    a, b = f[:, :, :-lag], f[:, :, lag:]
    ok = np.broadcast_to(m[:, :-lag] & m[:, lag:], a.shape)
    a, b = a[ok] - a[ok].mean(), b[ok] - b[ok].mean()
    return float((a * b).mean() / (a.std() * b.std()))


def test_coarse_speckle_is_larger():
    """A wider PSF: neighbouring pixels correlate more (frames fine enough that the probe's own PSF,
    not the half-pixel floor, sets the speckle: at 144 x 192, 0.17 -> 0.34)."""
    kw = dict(n_frames=2, height=144, width=192, homogeneous=True)
    fine = simulate_sweep(4, appearance=Appearance("test"), **kw)
    coarse = simulate_sweep(4, appearance=Appearance("test", psf_lateral=2.2, psf_axial=1.7), **kw)
    assert _lateral_corr(coarse, 1) > _lateral_corr(fine, 1) + 0.1


def test_cli_appearance(tmp_path, capsys):
    small = ["--frames", "3", "--height", "32", "--width", "40", "--progress-format", "none"]
    out = tmp_path / "a.igs.mha"
    assert main(["simulate", "--out", str(out), "--appearance", "shadowed", *small]) == 0
    side = json.loads((tmp_path / "a.json").read_text())
    assert side["appearance"]["family"] == "shadowed" and side["appearance"]["extra_calcs"] >= 4
    assert main(["simulate", "--out", str(tmp_path / "b.igs.mha"), "--appearance", "hypo",
                 "--appearance-mix", "all", *small]) == 2
    assert "give one" in capsys.readouterr().err
    assert main(["simulate", "--out", str(tmp_path / "c.igs.mha"), "--appearance-mix", "all-but:nope", *small]) == 2
    assert "unknown appearance family" in capsys.readouterr().err
    assert not any(p.name.startswith(("b", "c")) for p in tmp_path.iterdir())
    ds = tmp_path / "ds"
    assert main(["simulate-dataset", "--out", str(ds), "--patients", "3", "--frames", "3", "--height", "32",
                 "--width", "40", "--appearance-mix", "all-but:classic", "--progress-format", "none"]) == 0
    params = json.loads((ds / "dataset.json").read_text())
    assert params["appearance_mix"] == [n for n in APPEARANCE_FAMILIES if n != "classic"]
    rows = (ds / "manifest.csv").read_text().splitlines()
    assert rows[0].endswith(",appearance") and len(rows) == 4
    for line in rows[1:]:
        case, fam = line.split(",")[0], line.split(",")[-1]
        assert fam != "classic" and json.loads((ds / f"{case}.json").read_text())["appearance"]["family"] == fam
    plain = tmp_path / "plain"
    assert main(["simulate-dataset", "--out", str(plain), "--patients", "1", "--frames", "3", "--height", "32",
                 "--width", "40", "--progress-format", "none"]) == 0
    assert "appearance" not in (plain / "manifest.csv").read_text()
    assert not {"appearance", "appearance_mix"} & set(json.loads((plain / "dataset.json").read_text()))
