"""The one imaging-field detector: synthetic sector fans with screen overlays, and a real PLUS file."""
from pathlib import Path

import numpy as np
import pytest
from scipy import ndimage

from dc2core.compounding import CompoundConfig, compound, grid_for_sweep
from dc2core.errors import SweepError
from dc2core.field import detect_field
from dc2core.preprocess import PreprocessConfig, fit_preprocess
from dc2core.sweep import Sweep

H, W = 120, 160
PLUS = Path("/work/shared/data/plus/NwirePhantomFreehand.igs.mha")
EIGHT = np.ones((3, 3), bool)


def sector(h=H, w=W):
    """A curved-array fan: apex above the frame, +-35 degrees, radii 45..140 px (the inner arc
    dips into the frame, so the fan's top edge is concave)."""
    i, j = np.mgrid[0:h, 0:w].astype(float)
    di, dj = i + 30.0, j - (w - 1) / 2
    r, ang = np.hypot(di, dj), np.degrees(np.arctan2(dj, di))
    return (np.abs(ang) < 35) & (r > 45) & (r < 140)


def speckle(fan, t=12, seed=0, dtype=np.uint8):
    """Rayleigh speckle inside the fan, new every frame; black outside."""
    rng = np.random.default_rng(seed)
    frames = np.where(fan, np.clip(rng.rayleigh(50.0, (t,) + fan.shape), 0, 255), 0)
    return frames.round().astype(dtype)


def iou(a, b):
    return (a & b).sum() / (a | b).sum()


def assert_matches(got, want):
    """Tight: IoU > 0.99 and every border within one pixel of the wanted field's border."""
    assert iou(got, want) > 0.99
    assert not (ndimage.binary_erosion(want, EIGHT) & ~got).any(), "field eroded by more than a pixel"
    assert not (got & ~ndimage.binary_dilation(want, EIGHT)).any(), "field grown by more than a pixel"


DTYPES = [np.uint8, np.float32]


@pytest.mark.parametrize("dtype", DTYPES)
def test_plain_fan_comes_back_exactly(dtype):
    fan = sector()
    got = detect_field(speckle(fan, dtype=dtype))
    assert got.dtype == bool and got.shape == fan.shape
    assert np.array_equal(got, fan)


def test_linear_probe_field_filling_the_frame_edges():
    field = np.zeros((H, W), bool)
    field[10:, :] = True  # a linear array's rectangle, cropped to the frame at the sides and bottom
    got = detect_field(speckle(field))
    assert np.array_equal(got, field)


def _text_and_scale_bar(frames, fan):
    """White text-like glyphs in the top corners and a depth scale bar with ticks beside the fan's
    right edge (touching it in some rows), all static; returns their mask."""
    ov = np.zeros(fan.shape, bool)
    for k in range(6):  # two lines of 'glyphs', 5x3 px with a one-pixel stroke gap
        for row in (2, 10):
            ov[row:row + 5, 3 + 5 * k:6 + 5 * k] = True
            ov[row + 2, 4 + 5 * k] = False
        ov[2:7, W - 30 + 4 * k:W - 27 + 4 * k] = True
    rows = np.arange(20, 110)
    edge = np.array([np.flatnonzero(fan[r]).max() for r in rows])  # last fan column per row
    ov[rows, np.minimum(edge + 1 + (rows % 3 == 0), W - 1)] = True  # 1-2 px beside the fan
    for r in rows[::10]:
        ov[r, edge[r - 20] + 1:min(edge[r - 20] + 5, W)] = True  # ticks
    frames[:, ov] = 255
    return ov


@pytest.mark.parametrize("dtype", DTYPES)
def test_text_and_scale_bar_beside_the_fan_are_excluded(dtype):
    fan = sector()
    frames = speckle(fan, dtype=dtype)
    ov = _text_and_scale_bar(frames, fan)
    got = detect_field(frames)
    assert not (got & ov).any()
    assert_matches(got, fan & ~ndimage.binary_dilation(ov, EIGHT))
    assert_matches(got, fan)  # the bar costs at most the one fan pixel beside it


@pytest.mark.parametrize("dtype", DTYPES)
def test_static_logo_and_marker_inside_the_fan_are_excluded(dtype):
    fan = sector()
    frames = speckle(fan, dtype=dtype)
    logo = np.zeros(fan.shape, bool)
    logo[60:66, 70:84] = True  # a logo
    logo[62, 72:82] = False  # with a dark stroke inside (static too, but black)
    logo[40:47, 50] = logo[43, 47:54] = True  # a '+' probe marker
    frames[:, logo] = 230
    frames[:, 62, 72:82] = 0
    got = detect_field(frames)
    assert not (got & logo).any()
    assert not got[62, 72:82].any()  # the hole in the logo is part of the overlay's dilated edge
    assert_matches(got, fan & ~ndimage.binary_dilation(logo, EIGHT))


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("dark", ["speckle", "black"])
def test_dark_region_inside_the_fan_is_kept(dtype, dark):
    fan = sector()
    frames = speckle(fan, dtype=dtype)
    i, j = np.mgrid[0:H, 0:W]
    cyst = (i - 70) ** 2 + (j - 80) ** 2 < 15 ** 2
    band = (np.abs(i - 95) < 2) & ndimage.binary_erosion(fan, EIGHT, iterations=3)  # a dark vessel
    region = cyst | band
    rng = np.random.default_rng(3)
    frames[:, region] = rng.integers(0, 3, (frames.shape[0], region.sum())) if dark == "speckle" else 0
    assert np.array_equal(detect_field(frames), fan)


def test_dark_pixels_on_the_fan_border_cost_at_most_themselves():
    fan = sector()
    frames = speckle(fan)
    border = np.argwhere(fan & ~ndimage.binary_erosion(fan, EIGHT))[::5]
    frames[:, border[:, 0], border[:, 1]] = 0  # black in every frame: no signal shows them
    got = detect_field(frames)
    assert_matches(got, fan)
    # the 3x3 closing puts back those in straight and concave runs of the border; a pixel that
    # sticks out of the border's staircase stays lost
    assert (fan & ~got).sum() < 0.4 * len(border)


def test_black_band_reaching_the_fan_side_is_lost_only_where_it_ends_a_column():
    """The documented limit: where a black band is the end of a column of the fan (near the
    fan's corners), nothing shows that the fan goes on there."""
    fan = sector()
    frames = speckle(fan)
    band = (np.abs(np.mgrid[0:H, 0:W][0] - 95) < 2) & fan
    frames[:, band] = 0
    got = detect_field(frames)
    assert not (got & ~fan).any()
    lost = np.argwhere(fan & ~got)
    seen = fan & ~band
    assert lost.size and all(band[r, c] and not (seen[:r, c].any() and seen[r:, c].any()) for r, c in lost)


@pytest.mark.parametrize("dtype", DTYPES)
def test_identical_frames_and_one_frame_still_get_the_fan(dtype):
    fan = sector()
    one = speckle(fan, t=1, dtype=dtype)  # with one frame, a border pixel that is dark is not seen
    assert_matches(detect_field(one), fan)
    assert np.array_equal(detect_field(np.concatenate([one, one])), detect_field(one))


@pytest.mark.parametrize("dtype", DTYPES)
def test_all_black_or_uniform_sweep_is_an_error_naming_the_file(dtype):
    with pytest.raises(SweepError, match=r"scan\.mha.*every frame is black"):
        detect_field(np.zeros((4, H, W), dtype), path="scan.mha")
    with pytest.raises(SweepError, match=r"every pixel of every frame is 90"):
        detect_field(np.full((3, H, W), 90, dtype))
    with pytest.raises(SweepError, match=r"\(T, H, W\)"):
        detect_field(np.ones((H, W), dtype))
    # through the network's preprocessing and the compounder: the sweep's file is named
    poses = np.repeat(np.eye(4)[None], 4, 0)
    poses[:, 2, 3] = np.arange(4) * 0.5
    black = Sweep(frames=np.zeros((4, H, W), dtype), spacing=(0.3, 0.3), poses=poses,
                  meta={"source": "/data/black_sweep.igs.mha"})
    for call in (lambda: fit_preprocess(black, PreprocessConfig(size=16)), lambda: compound(black),
                 lambda: grid_for_sweep(black)):
        with pytest.raises(SweepError, match=r"black_sweep\.igs\.mha.*black"):
            call()


def test_non_finite_frames_are_an_error():
    frames = speckle(sector(), dtype=np.float32)
    frames[1, 50, 50] = np.nan
    with pytest.raises(SweepError, match="NaN or infinite"):
        detect_field(frames, path="x.mha")


def test_network_and_compounder_see_the_same_fan():
    fan = sector()
    frames = speckle(fan, t=6)
    ov = _text_and_scale_bar(frames, fan)
    frames[:, 60:66, 70:84] = 230
    poses = np.repeat(np.eye(4)[None], 6, 0)
    poses[:, 2, 3] = np.arange(6) * 0.5
    sweep = Sweep(frames=frames, spacing=(0.3, 0.3), poses=poses)
    field = detect_field(frames)
    assert not (field & ov).any() and not field[60:66, 70:84].any()
    geom = fit_preprocess(sweep, PreprocessConfig(size=16))
    rows, cols = np.nonzero(field)
    assert geom.field_fraction == pytest.approx(field.mean())
    assert geom.field_bbox == (cols.min(), rows.min(), cols.max(), rows.max())
    x0, y0, side = geom.box[:3]
    assert field[y0:y0 + side, x0:x0 + side].all()  # the network's square lies in this field
    vol = compound(sweep, config=CompoundConfig(spacing_mm=0.5, fill_holes_mm=0))
    assert vol.coverage.sum() == field.sum() * 6  # exactly this field's pixels are pasted
    given = compound(sweep.with_(field=field), config=CompoundConfig(spacing_mm=0.5, fill_holes_mm=0))
    assert np.array_equal(vol.image, given.image) and vol.grid.to_dict() == given.grid.to_dict()


def _plus_frames():
    """The frames of the real PLUS recording. ``read_sweep`` refuses the file without an
    image_to_probe calibration (its spacing is the 1 1 1 placeholder), and the field needs only
    the pixels, so they are read with SimpleITK."""
    import SimpleITK as sitk

    return sitk.GetArrayFromImage(sitk.ReadImage(str(PLUS)))


@pytest.mark.skipif(not PLUS.exists(), reason="the PLUS test recording is not on this machine")
def test_real_plus_recording_field_is_one_stable_region():
    frames = _plus_frames()  # (97, 616, 820) uint8, N-wire phantom in water
    field = detect_field(frames, path=PLUS)
    _, n = ndimage.label(field, EIGHT)
    assert n == 1
    # the black border around the image is excluded: the field lies inside the columns and rows
    # that ever carry signal (164..654, 193..598), and spans nearly all of those columns
    seen = frames.max(axis=0) > 0
    r, c = np.nonzero(seen)
    fr, fc = np.nonzero(field)
    assert fc.min() >= c.min() and fc.max() <= c.max() and fr.min() >= r.min() and fr.max() <= r.max()
    assert np.unique(fc).size >= 0.97 * (c.max() - c.min() + 1)
    # from the membrane echo (top) to the bottom of the image: about 36 % of the frame, the water
    # between the wires included (looked at as a PNG overlay)
    assert 0.33 < field.mean() < 0.39
    assert field[400, 200:600].all()  # a row through the water between the wires
    # stable: the even and the odd frames give the same field
    assert iou(detect_field(frames[::2]), field) > 0.97 and iou(detect_field(frames[1::2]), field) > 0.97
