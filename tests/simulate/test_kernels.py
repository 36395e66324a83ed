"""The renderer's numba trilinear sampler gives exactly what ``F.grid_sample`` gives."""
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from dc2core.simulate.kernels import sample_trilinear


@pytest.mark.parametrize("padding", ["zeros", "border"])
def test_sampler_is_bit_identical_to_grid_sample(padding):
    rng = np.random.default_rng(3)
    vol = rng.standard_normal((2, 17, 23, 29)).astype(np.float32)
    # inside, on the faces, outside on every side, and exact grid nodes
    pts = rng.uniform(-1.3, 1.3, (20000, 3)).astype(np.float32)
    pts[:50] = np.float32(-1.0)
    pts[50:100] = np.float32(1.0)
    sizes = np.array([29, 23, 17], np.float32) - 1            # x, y, z steps of the grid nodes
    pts[100:200] = (np.round((pts[100:200] + 1) / 2 * sizes) / sizes * 2 - 1).astype(np.float32)
    ref = F.grid_sample(torch.from_numpy(vol)[None], torch.from_numpy(pts).view(1, 1, 1, -1, 3), mode="bilinear",
                        padding_mode=padding, align_corners=True)[0, :, 0, 0].numpy()
    out = sample_trilinear(vol, pts, border=padding == "border")
    np.testing.assert_array_equal(out, ref)


def test_simulated_frames_do_not_depend_on_the_sampler(monkeypatch):
    from dc2core.simulate import simulate_sweep

    fast = simulate_sweep(11, n_frames=3, height=48, width=64)
    monkeypatch.setenv("DC2_SIM_TORCH_SAMPLER", "1")
    ref = simulate_sweep(11, n_frames=3, height=48, width=64)
    np.testing.assert_array_equal(fast.frames, ref.frames)
