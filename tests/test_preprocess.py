"""Fan detection, largest square ROI, resize/normalise, and the network-pixel geometry."""
import numpy as np
import pytest

from dc2core.errors import SweepError
from dc2core.field import detect_field
from dc2core.preprocess import PreprocessConfig, apply_preprocess, fit_preprocess, largest_square, preprocess_sweep
from dc2core.sweep import Sweep
from dc2core.training.synthetic import fan_mask


def fan_sweep(t=8, h=80, w=100, spacing=(0.4, 0.5), seed=0, overlay=True, field=None):
    rng = np.random.default_rng(seed)
    fan = fan_mask(h, w)
    frames = np.where(fan, rng.integers(20, 255, (t, h, w)), 0).astype(np.uint8)
    if overlay:  # static burnt-in annotation outside the fan: bright but constant
        frames[:, 2:8, 2:20] = 200
    return Sweep(frames=frames, spacing=spacing, field=field), fan


def test_detect_field_recovers_fan_and_drops_static_overlay():
    sw, fan = fan_sweep()
    got = detect_field(sw.frames)
    assert np.array_equal(got, fan)  # exactly: no opening erodes the fan's corners any more
    assert not got[2:8, 2:20].any()


@pytest.mark.parametrize("h,w", [(30, 50), (64, 20), (33, 33)])
def test_largest_square_of_rectangle(h, w):
    m = np.zeros((100, 100), bool)
    m[10:10 + h, 5:5 + w] = True
    x0, y0, side = largest_square(m)
    assert side == min(h, w)
    assert m[y0:y0 + side, x0:x0 + side].all()


def test_largest_square_of_disk_is_inscribed():
    i, j = np.mgrid[0:201, 0:201]
    m = (i - 100) ** 2 + (j - 100) ** 2 <= 80 ** 2
    x0, y0, side = largest_square(m)
    assert abs(side - 80 * np.sqrt(2)) <= 2
    assert abs(x0 + side / 2 - 100.5) <= 1 and abs(y0 + side / 2 - 100.5) <= 1


def test_empty_field_raises():
    with pytest.raises(SweepError, match="empty"):
        largest_square(np.zeros((10, 10), bool))
    with pytest.raises(SweepError):
        fit_preprocess(Sweep(frames=np.zeros((3, 20, 20), np.uint8), spacing=(1, 1)), PreprocessConfig(size=16))


def test_given_field_is_used():
    sw, fan = fan_sweep(overlay=False)
    sq = np.zeros_like(fan)
    sq[30:60, 40:70] = True
    geom = fit_preprocess(sw.with_(field=sq), PreprocessConfig(size=16))
    assert geom.box == (40, 30, 30, 30) and geom.roi_pixels == (30, 40, 60, 70)


def test_apply_shape_dtype_and_fixed_normalisation():
    cfg = PreprocessConfig(size=32, intensity_mean=0.2, intensity_std=0.2)
    sw, _ = fan_sweep()
    out, geom = preprocess_sweep(sw, cfg)
    assert out.shape == (8, 32, 32) and out.dtype == np.float32
    const = np.full((2,) + sw.shape, 0.2 * 255, np.float32)
    np.testing.assert_allclose(apply_preprocess(const, geom, cfg), 0.0, atol=1e-5)
    with pytest.raises(SweepError):
        apply_preprocess(const[:, :10], geom, cfg)


def test_network_pixel_geometry_locates_a_dot():
    """A bright dot at a known mm position comes back at that position through the matrix."""
    cfg = PreprocessConfig(size=20)
    h, w, sp = 120, 160, (0.3, 0.4)
    field = np.zeros((h, w), bool)
    field[20:100, 30:150] = True  # largest square 80 x 80 at rows 20.., cols >= 30
    frames = np.zeros((1, h, w), np.float32)
    frames[0, 58:62, 88:92] = 255  # centre at row 59.5, col 89.5
    sw = Sweep(frames=frames, spacing=sp, field=field)
    geom = fit_preprocess(sw, cfg)
    net = apply_preprocess(frames, geom, cfg)[0]
    r, c = np.unravel_index(np.argmax(net), net.shape)
    ii, jj = np.mgrid[0:20, 0:20]
    wgt = np.clip(net - net.min(), 0, None)
    rc = np.array([(jj * wgt).sum() / wgt.sum(), (ii * wgt).sum() / wgt.sum(), 1.0])
    mm = geom.network_pixel_to_image_mm @ rc
    np.testing.assert_allclose(mm[:2], [89.5 * sp[0], 59.5 * sp[1]], atol=0.05)
    assert geom.network_pixel_mm == pytest.approx((80 * sp[0] / 20, 80 * sp[1] / 20))
    assert geom.roi_corners_mm().shape == (4, 2)


@pytest.mark.parametrize("spacing", [(0.2, 0.2), (0.5, 0.4)])
def test_mm_mode_fixes_the_physical_pixel(spacing):
    cfg = PreprocessConfig(size=16, mode="mm", mm_per_pixel=0.6)
    sw, _ = fan_sweep(spacing=spacing)
    geom = fit_preprocess(sw, cfg)
    px, py = geom.network_pixel_mm
    assert px == pytest.approx(0.6, rel=0.05) and py == pytest.approx(0.6, rel=0.05)
    assert apply_preprocess(sw.frames, geom, cfg).shape == (8, 16, 16)


@pytest.mark.parametrize("kw", [{"size": 4}, {"mode": "cm"}, {"mm_per_pixel": 0}, {"intensity_std": 0}, {"size": 3.5}])
def test_bad_config_raises(kw):
    with pytest.raises(ValueError):
        PreprocessConfig(**kw)


def test_config_dict_round_trip_and_unknown_key():
    cfg = PreprocessConfig(size=48, mode="mm")
    assert PreprocessConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="unknown"):
        PreprocessConfig.from_dict({"sise": 3})
