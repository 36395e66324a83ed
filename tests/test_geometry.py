import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from dc2core import geometry as g
from dc2core.errors import GeometryError


def rot_x(deg):
    return g.params_to_matrix([0, 0, 0, deg, 0, 0])


@pytest.mark.parametrize("angle", [0.0, 1e-8, 1e-3, 45.0, 89.999, 90.0, -90.0, 179.999, 180.0, -180.0])
@pytest.mark.parametrize("axis", [3, 4, 5])
def test_matrix_round_trip_at_edge_angles(angle, axis):
    p = np.zeros(6)
    p[:3] = [1.5, -2.0, 0.25]
    p[axis] = angle
    m = g.params_to_matrix(p)
    back = g.params_to_matrix(g.matrix_to_params(m))
    np.testing.assert_allclose(back, m, atol=1e-9)


def test_convention_known_answers():
    # az = 90: x axis goes to y axis.
    m = g.params_to_matrix([0, 0, 0, 0, 0, 90])
    np.testing.assert_allclose(m[:3, :3] @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    # ax = 90: y axis goes to z axis.
    np.testing.assert_allclose(rot_x(90)[:3, :3] @ [0, 1, 0], [0, 0, 1], atol=1e-12)
    # order: R = Rz @ Ry @ Rx
    p = [0, 0, 0, 10, 20, 30]
    rz = g.params_to_matrix([0, 0, 0, 0, 0, 30])
    ry = g.params_to_matrix([0, 0, 0, 0, 20, 0])
    rx = g.params_to_matrix([0, 0, 0, 10, 0, 0])
    np.testing.assert_allclose(g.params_to_matrix(p), rz @ ry @ rx, atol=1e-12)
    np.testing.assert_allclose(g.matrix_to_params(rz @ ry @ rx), p, atol=1e-9)


def test_gimbal_lock_decomposition():
    m = g.params_to_matrix([0, 0, 0, 30, 90, 10])
    p = g.matrix_to_params(m)
    assert p[4] == pytest.approx(90)
    assert p[5] == 0.0
    np.testing.assert_allclose(g.params_to_matrix(p), m, atol=1e-9)


# torch.set_flush_denormal(True) (dc2core.runtime) turns on flush-to-zero for the whole
# process, and hypothesis cannot draw subnormal floats then: ask for none.
angles = st.floats(-179.0, 179.0, allow_subnormal=False)
small = st.floats(-50.0, 50.0, allow_subnormal=False)


@settings(max_examples=200, deadline=None)
@given(st.tuples(small, small, small, angles, st.floats(-89.0, 89.0, allow_subnormal=False), angles))
def test_params_round_trip_property(p):
    back = g.matrix_to_params(g.params_to_matrix(p))
    np.testing.assert_allclose(back, p, atol=1e-7)


def test_relative_motion_and_integrate_are_inverse():
    rng = np.random.default_rng(0)
    params = rng.normal(scale=[0.3, 0.3, 0.5, 0.5, 0.3, 0.5], size=(50, 6))
    anchor = g.params_to_matrix([10, -5, 3, 20, -30, 60])
    poses = g.integrate(params, anchor=anchor)
    assert poses.shape == (51, 4, 4)
    np.testing.assert_allclose(poses[0], anchor)
    np.testing.assert_allclose(g.poses_to_params(poses), params, atol=1e-8)


def test_motion_is_independent_of_the_world_frame():
    rng = np.random.default_rng(1)
    poses = g.integrate(rng.normal(scale=0.4, size=(20, 6)))
    world_change = g.params_to_matrix([100, 20, -40, 33, -12, 170])
    np.testing.assert_allclose(g.relative_motion(world_change @ poses), g.relative_motion(poses), atol=1e-9)


def test_segment_mean_known_answer():
    p = np.arange(5 * 6, dtype=float).reshape(5, 6)
    out = g.segment_mean(p, 3)  # windows over gaps (0,1), (1,2), (2,3), (3,4)
    assert out.shape == (4, 6)
    np.testing.assert_allclose(out[0], (p[0] + p[1]) / 2)
    np.testing.assert_allclose(out[3], (p[3] + p[4]) / 2)
    with pytest.raises(GeometryError):
        g.segment_mean(p, 1)
    with pytest.raises(GeometryError):
        g.segment_mean(p[:1], 4)


def test_average_rigid_identical_and_symmetric():
    m = g.params_to_matrix([1, 2, 3, 10, 20, 30])
    np.testing.assert_allclose(g.average_rigid(np.stack([m, m, m])), m, atol=1e-12)
    a = g.params_to_matrix([0, 0, 0, 0, 0, 10])
    b = g.params_to_matrix([2, 0, 0, 0, 0, 30])
    avg = g.average_rigid(np.stack([a, b]))
    np.testing.assert_allclose(g.matrix_to_params(avg), [1, 0, 0, 0, 0, 20], atol=1e-9)
    # Weighted, and near 180 deg where raw matrix averaging collapses.
    c = g.params_to_matrix([0, 0, 0, 0, 0, 179])
    d = g.params_to_matrix([0, 0, 0, 0, 0, -179])
    avg = g.average_rigid(np.stack([c, d]))
    assert abs(abs(g.matrix_to_params(avg)[5]) - 180) < 1e-6
    w = g.average_rigid(np.stack([a, b]), weights=[3, 1])
    # Weighted: the chordal (quaternion) L2 mean, within 0.05 deg of the geodesic 15 deg here.
    assert abs(g.matrix_to_params(w)[5] - 15) < 0.05
    np.testing.assert_allclose(g.matrix_to_params(w)[0], 0.5, atol=1e-9)


def test_orthonormalize_and_inverse():
    rng = np.random.default_rng(2)
    m = g.params_to_matrix(rng.normal(scale=40, size=(10, 6)))
    noisy = m[:, :3, :3] + rng.normal(scale=1e-4, size=(10, 3, 3))
    r = g.orthonormalize(noisy)
    np.testing.assert_allclose(np.einsum("nji,njk->nik", r, r), np.broadcast_to(np.eye(3), (10, 3, 3)), atol=1e-12)
    np.testing.assert_allclose(g.invert_rigid(m) @ m, np.broadcast_to(np.eye(4), (10, 4, 4)), atol=1e-12)


def test_bad_shapes_raise():
    with pytest.raises(GeometryError):
        g.params_to_matrix(np.zeros(5))
    with pytest.raises(GeometryError):
        g.matrix_to_params(np.zeros((3, 3)))
    with pytest.raises(GeometryError):
        g.relative_motion(np.eye(4)[None])


def test_total_angle_is_the_same_in_any_frame_the_rotations_are_expressed_in():
    """An orientation sensor's frame differs from the image's by a fixed rotation C; the sweep's
    whole angle does not depend on it (angle(C^-1 R C) = angle(R))."""
    from dc2core.geometry import total_angle_deg

    rng = np.random.default_rng(4)
    p = np.zeros((40, 6))
    p[:, 3] = 0.5 + rng.normal(0, 0.1, 40)
    p[:, 4] = rng.normal(0, 0.05, 40)
    c = g.params_to_matrix([0, 0, 0, 30.0, -50.0, 75.0])
    m = g.params_to_matrix(p)
    conj = g.matrix_to_params(g.invert_rigid(c)[None] @ m @ c[None])
    assert total_angle_deg(conj) == pytest.approx(total_angle_deg(p), abs=1e-6)
    assert total_angle_deg(p) == pytest.approx(abs(p[:, 3].sum()), rel=0.01)  # a tilt's angle is its sum


def test_scale_tilt_to_angle_known_answer_and_refusals():
    from dc2core.errors import GeometryError
    from dc2core.geometry import scale_tilt_to_angle, total_angle_deg

    p = np.zeros((50, 6))
    p[:, 2], p[:, 3] = 0.3, 0.4  # a pure tilt: 20 degrees in all
    q, k = scale_tilt_to_angle(p, 30.0)
    assert k == pytest.approx(1.5, abs=1e-5) and total_angle_deg(q) == pytest.approx(30.0, abs=1e-3)
    np.testing.assert_array_equal(np.delete(q, 3, 1), np.delete(p, 3, 1))  # every other DOF as it was
    p[:, 5] = 0.2  # 10 degrees of in-plane rotation besides: the tilt alone cannot bring it under 10
    q, k = scale_tilt_to_angle(p, 25.0)
    assert total_angle_deg(q) == pytest.approx(25.0, abs=1e-3)
    with pytest.raises(GeometryError, match="other rotations alone turn the sweep by 10.0"):
        scale_tilt_to_angle(p, 5.0)
    with pytest.raises(GeometryError, match="no tilt to scale"):
        scale_tilt_to_angle(p * [1, 1, 1, 0, 1, 1], 5.0)
    with pytest.raises(GeometryError, match=r"in \[0, 180\)"):
        scale_tilt_to_angle(p, 180.0)
    with pytest.raises(GeometryError, match="params must be"):
        scale_tilt_to_angle(np.zeros((0, 6)), 5.0)
