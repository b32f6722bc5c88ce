"""Frames, the Euler convention, quaternions and angle helpers: written once, used by all.

Conventions (the whole package follows these):

* World frame ``odom``: x along the testbed, y to the left, z up. SI units, angles in radians.
* Body frame ``base_link``: x forward, y left, z up, origin at the chassis centre at
  wheel-axle height.
* Pose ``[x, y, z, roll, pitch, yaw]``: position of ``base_link`` in the world frame and
  its orientation as intrinsic Z-Y-X Euler angles (the ROS / tf2 "RPY" convention):
  ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``, mapping body-frame vectors to the world frame.
  Ranges: roll and yaw in (-pi, pi], pitch in [-pi/2, pi/2].
* Quaternions are ``[w, x, y, z]`` (MuJoCo's order), unit norm. ROS messages store
  ``x, y, z, w``; :mod:`taljax.bag` converts at the message boundary only.
* Positive roll is a right-handed rotation about body +x: it raises the left (+y) side.
  Positive pitch is a right-handed rotation about body +y: it lowers the nose (+x), so
  driving up a slope gives negative pitch.

All functions take arrays with arbitrary leading batch dimensions.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "wrap_angle",
    "quat_from_euler",
    "euler_from_quat",
    "matrix_from_euler",
    "matrix_from_quat",
    "quat_xyzw_from_wxyz",
    "quat_wxyz_from_xyzw",
    "heading_delta",
    "apply_heading_delta",
    "slerp",
]


def wrap_angle(a):
    """Wrap angles (radians) into (-pi, pi]."""
    a = np.asarray(a, dtype=np.float64)
    w = np.mod(a + np.pi, 2.0 * np.pi) - np.pi
    return np.where(w == -np.pi, np.pi, w)


def quat_from_euler(roll, pitch, yaw):
    """Z-Y-X Euler angles (radians) -> unit quaternion ``[..., 4]`` in ``[w, x, y, z]``."""
    cr, sr = np.cos(np.asarray(roll) / 2), np.sin(np.asarray(roll) / 2)
    cp, sp = np.cos(np.asarray(pitch) / 2), np.sin(np.asarray(pitch) / 2)
    cy, sy = np.cos(np.asarray(yaw) / 2), np.sin(np.asarray(yaw) / 2)
    w = cr * cp * cy + sr * sp * sy
    x = sr * cp * cy - cr * sp * sy
    y = cr * sp * cy + sr * cp * sy
    z = cr * cp * sy - sr * sp * cy
    return np.stack([w, x, y, z], axis=-1)


def euler_from_quat(q):
    """Quaternion ``[..., 4]`` (``[w, x, y, z]``, any norm) -> ``[..., 3]`` roll, pitch, yaw.

    At pitch = +-pi/2 (gimbal lock) roll and yaw are not unique; the result still
    reproduces the rotation.
    """
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.stack([roll, pitch, yaw], axis=-1)


def matrix_from_euler(roll, pitch, yaw):
    """Z-Y-X Euler angles -> rotation matrices ``[..., 3, 3]`` (body to world)."""
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    r = np.stack(
        [
            np.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], -1),
            np.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], -1),
            np.stack([-sp, cp * sr, cp * cr], -1),
        ],
        -2,
    )
    return r


def matrix_from_quat(q):
    """Quaternion ``[..., 4]`` (``[w, x, y, z]``) -> rotation matrices ``[..., 3, 3]``."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def quat_xyzw_from_wxyz(q):
    """``[w, x, y, z]`` -> ``[x, y, z, w]`` (ROS message order)."""
    q = np.asarray(q)
    return np.concatenate([q[..., 1:4], q[..., :1]], axis=-1)


def quat_wxyz_from_xyzw(q):
    """``[x, y, z, w]`` (ROS message order) -> ``[w, x, y, z]``."""
    q = np.asarray(q)
    return np.concatenate([q[..., 3:4], q[..., :3]], axis=-1)


def _xp(*arrays):
    """``jax.numpy`` if any argument is a JAX array (or tracer), else ``numpy``."""
    import sys

    jax = sys.modules.get("jax")
    if jax is not None and any(isinstance(a, jax.Array) for a in arrays):
        return jax.numpy
    return np


def _wrap(a, xp):
    return xp.arctan2(xp.sin(a), xp.cos(a))


def heading_delta(pose_a, pose_b):
    """Increment from ``pose_a`` to ``pose_b`` ``[..., 6]`` in the form the models predict.

    ``[dx, dy, dz, roll_b, pitch_b, dyaw]``: the x-y displacement rotated into ``pose_a``'s
    heading frame (an SE(2) increment), the z change, the *absolute* roll and pitch of
    ``pose_b``, and the wrapped yaw change. Inverse of :func:`apply_heading_delta`.
    NumPy (float64) or JAX arrays (traceable), by the inputs' type.
    """
    xp = _xp(pose_a, pose_b)
    a, b = (xp.asarray(pose_a), xp.asarray(pose_b)) if xp is not np else (
        np.asarray(pose_a, np.float64), np.asarray(pose_b, np.float64))
    c, s = xp.cos(a[..., 5]), xp.sin(a[..., 5])
    dx, dy = b[..., 0] - a[..., 0], b[..., 1] - a[..., 1]
    return xp.stack([c * dx + s * dy, -s * dx + c * dy, b[..., 2] - a[..., 2], b[..., 3], b[..., 4],
                     _wrap(b[..., 5] - a[..., 5], xp)], axis=-1)


def apply_heading_delta(pose, delta):
    """``pose`` ``[..., 6]`` advanced by a :func:`heading_delta` ``[..., 6]`` (NumPy or JAX)."""
    xp = _xp(pose, delta)
    p, d = (xp.asarray(pose), xp.asarray(delta)) if xp is not np else (
        np.asarray(pose, np.float64), np.asarray(delta, np.float64))
    c, s = xp.cos(p[..., 5]), xp.sin(p[..., 5])
    return xp.stack([p[..., 0] + c * d[..., 0] - s * d[..., 1], p[..., 1] + s * d[..., 0] + c * d[..., 1],
                     p[..., 2] + d[..., 2], d[..., 3], d[..., 4], _wrap(p[..., 5] + d[..., 5], xp)], axis=-1)


def slerp(q0, q1, t):
    """Spherical interpolation of unit quaternions ``[..., 4]`` at fractions ``t`` ``[...]``.

    Takes the short way round (q and -q are one rotation).
    """
    q0 = np.asarray(q0, np.float64)
    q1 = np.asarray(q1, np.float64)
    t = np.asarray(t, np.float64)[..., None]
    dot = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin_t = np.sin(theta)
    small = sin_t < 1e-9
    w0 = np.where(small, 1 - t, np.sin((1 - t) * theta) / np.where(small, 1.0, sin_t))
    w1 = np.where(small, t, np.sin(t * theta) / np.where(small, 1.0, sin_t))
    q = w0 * q0 + w1 * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)
