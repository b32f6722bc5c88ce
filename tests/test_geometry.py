"""The Euler convention, checked against MuJoCo's own quaternion algebra and physically."""

import math

import mujoco
import numpy as np
import pytest

from taljax import geometry

# Double-precision round trips lose only a few ulps per operation.
ROUND_TRIP_TOL = 1e-12


def _mujoco_zyx(roll, pitch, yaw):
    """Intrinsic Z-Y-X composed with MuJoCo's elementary rotations: q = qz(yaw) qy(pitch) qx(roll)."""
    out = np.zeros(4)
    qs = []
    for axis, ang in (([0, 0, 1], yaw), ([0, 1, 0], pitch), ([1, 0, 0], roll)):
        q = np.zeros(4)
        mujoco.mju_axisAngle2Quat(q, np.array(axis, float), ang)
        qs.append(q)
    tmp = np.zeros(4)
    mujoco.mju_mulQuat(tmp, qs[0], qs[1])
    mujoco.mju_mulQuat(out, tmp, qs[2])
    return out


def _random_angles(rng, n):
    return (rng.uniform(-math.pi, math.pi, n), rng.uniform(-math.pi / 2 + 1e-3, math.pi / 2 - 1e-3, n),
            rng.uniform(-math.pi, math.pi, n))


def test_quaternion_matches_mujoco_composition():
    rng = np.random.default_rng(0)
    for r, p, y in zip(*_random_angles(rng, 50)):
        ours = geometry.quat_from_euler(r, p, y)
        ref = _mujoco_zyx(r, p, y)
        assert np.allclose(ours * np.sign(ours[0]), ref * np.sign(ref[0]), atol=ROUND_TRIP_TOL)


def test_matrix_matches_mujoco_and_elementary_product():
    rng = np.random.default_rng(1)
    for r, p, y in zip(*_random_angles(rng, 20)):
        m = np.zeros(9)
        mujoco.mju_quat2Mat(m, _mujoco_zyx(r, p, y))
        rz = np.array([[math.cos(y), -math.sin(y), 0], [math.sin(y), math.cos(y), 0], [0, 0, 1]])
        ry = np.array([[math.cos(p), 0, math.sin(p)], [0, 1, 0], [-math.sin(p), 0, math.cos(p)]])
        rx = np.array([[1, 0, 0], [0, math.cos(r), -math.sin(r)], [0, math.sin(r), math.cos(r)]])
        assert np.allclose(geometry.matrix_from_euler(r, p, y), rz @ ry @ rx, atol=ROUND_TRIP_TOL)
        assert np.allclose(geometry.matrix_from_euler(r, p, y), m.reshape(3, 3), atol=ROUND_TRIP_TOL)
        assert np.allclose(geometry.matrix_from_quat(geometry.quat_from_euler(r, p, y)), rz @ ry @ rx,
                           atol=ROUND_TRIP_TOL)


def test_euler_round_trip_batched():
    rng = np.random.default_rng(2)
    r, p, y = _random_angles(rng, 1000)
    e = geometry.euler_from_quat(geometry.quat_from_euler(r, p, y))
    assert e.shape == (1000, 3)
    assert np.allclose(e, np.stack([r, p, y], -1), atol=1e-9)


def test_sign_meaning():
    # Positive pitch lowers the nose; positive roll raises the left side.
    nose = geometry.matrix_from_euler(0.0, 0.3, 0.0) @ np.array([1.0, 0, 0])
    left = geometry.matrix_from_euler(0.3, 0.0, 0.0) @ np.array([0, 1.0, 0])
    assert nose[2] < 0 and left[2] > 0


def test_ros_quaternion_order_round_trip():
    q = geometry.quat_from_euler(0.1, -0.2, 2.5)
    xyzw = geometry.quat_xyzw_from_wxyz(q)
    assert xyzw[3] == q[0]
    assert np.array_equal(geometry.quat_wxyz_from_xyzw(xyzw), q)


@pytest.mark.parametrize("a,expected", [(math.pi, math.pi), (-math.pi, math.pi), (3 * math.pi, math.pi),
                                        (0.5, 0.5), (-7.0, -7.0 + 2 * math.pi)])
def test_wrap_angle(a, expected):
    assert geometry.wrap_angle(a) == pytest.approx(expected, abs=1e-12)
