"""The planar Ackermann models: ``kinematic`` (no learning) and ``wmvct`` (the paper's baseline).

Both move x, y and yaw on an arc of a planar Ackermann model (bicycle model, no slip):

* distance per step ``ds = v * throttle * dt`` with ``v = v_fwd`` for throttle >= 0 and
  ``v_rev`` below (m/s per unit throttle);
* yaw change ``dyaw = kappa * ds`` with curvature ``kappa = k_left * steering`` for
  steering >= 0 (left turns) and ``k_right * steering`` below (1/m per unit steering);
* the chord of that arc in the heading frame: ``dx = ds sin(dyaw)/dyaw``,
  ``dy = ds (1 - cos dyaw)/dyaw``.

z is the elevation map at the new (x, y) plus a ride height. Roll and pitch:

* ``kinematic``: the least-squares plane through the footprint patch at the new pose
  (:func:`plane_attitude`); gains from the vehicle's nominal values (:func:`nominal_gains`).
* ``wmvct``: a small MLP over the yaw-aligned footprint patch (heights relative to the
  patch mean, flattened -> 64 -> 32 -> 8 -> 2, as the original), gains and ride height
  fitted on the training split by least squares (:func:`fit_ackermann`).

The gains are variables (``variables["gains"]``), not config: a fitted model is a checkpoint.
"""

from __future__ import annotations

import dataclasses
import math

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from taljax import geometry, patches
from taljax.interfaces import POSE, XY, YAW, Z
from taljax.models.base import DT, advance
from taljax.robot import VehicleParams

GAIN_NAMES = ("v_fwd", "v_rev", "k_left", "k_right", "ride")


@dataclasses.dataclass(frozen=True)
class WMVCTConfig:
    """Static configuration of the planar models (hashable)."""

    map_cells: int = 64
    map_length: float = 2.88
    patch_shape: tuple[int, int] = (13, 9)
    hidden: tuple[int, ...] = (64, 32, 8)
    attitude: str = "mlp"          # "mlp" (wmvct) or "plane" (kinematic)

    def validate(self) -> None:
        if self.attitude not in ("mlp", "plane"):
            raise ValueError(f"attitude must be 'mlp' or 'plane', got {self.attitude!r}")
        if self.map_cells < 2 or self.map_length <= 0:
            raise ValueError("the map needs at least 2 cells and a positive length")

    @property
    def resolution(self) -> float:
        return self.map_length / self.map_cells

    @property
    def patch_geometry(self) -> patches.PatchGeometry:
        return patches.PatchGeometry.of_shape(self.resolution, self.patch_shape)


def nominal_gains(params=None) -> dict[str, jnp.ndarray]:
    """Gains of the ideal vehicle (:class:`taljax.robot.VehicleParams` defaults)."""

    p = params or VehicleParams()
    return {"v_fwd": jnp.float32(p.max_speed_forward), "v_rev": jnp.float32(p.max_speed_reverse),
            "k_left": jnp.float32(math.tan(p.steer_left_max) / p.wheelbase),
            "k_right": jnp.float32(math.tan(p.steer_right_max) / p.wheelbase),
            "ride": jnp.float32(p.wheel_radius)}


def arc_increment(gains, u, dt: float = DT, xp=jnp):
    """Planar increment ``(dx, dy, dyaw)`` (heading frame, metres, radians) for controls ``u [..., 2]``."""
    th, st = u[..., 0], u[..., 1]
    ds = xp.where(th >= 0, gains["v_fwd"], gains["v_rev"]) * th * dt
    dyaw = curvature(gains, st, xp) * ds
    dx, dy = chord(ds, dyaw, xp)
    return dx, dy, dyaw


def curvature(gains, steering, xp=jnp):
    """Path curvature (1/m, positive left) for steering commands in [-1, 1]."""
    return xp.where(steering >= 0, gains["k_left"], gains["k_right"]) * steering


def chord(ds, dyaw, xp=jnp):
    """Heading-frame end point ``(dx, dy)`` of an arc of length ``ds`` turning ``dyaw``."""
    # sin(a)/a and (1 - cos a)/a = sin(a/2) * sin(a/2)/(a/2), both smooth through 0.
    half = dyaw / 2
    return ds * xp.sinc(dyaw / math.pi), ds * xp.sin(half) * xp.sinc(half / math.pi)


def fit_ackermann(pose, pose_next, control, dt: float = DT, min_step: float = 0.005) -> dict[str, float]:
    """Least-squares gains from transitions (NumPy): poses ``[N, 6]`` -> next ``[N, 6]``, controls ``[N, 2]``.

    The measured arc length of each step is ``ds = sign(dx) |chord| (dyaw/2) / sin(dyaw/2)``
    (exact for an arc; the chord itself is shorter).

    * ``v_fwd`` / ``v_rev``: ``ds`` against ``throttle * dt`` on each side of zero
      (one-parameter least squares, ``sum(a b) / sum(a a)``).
    * ``k_left`` / ``k_right``: yaw change against ``steering * ds``, on transitions that
      move at least ``min_step`` metres.
    * ``ride`` (z above the map) is fitted separately: it needs the maps.
    """
    d = geometry.heading_delta(pose, pose_next)
    half = d[:, 5] / 2
    ds = np.sign(d[:, 0]) * np.hypot(d[:, 0], d[:, 1]) / np.sinc(half / np.pi)
    th, st = control[:, 0], control[:, 1]
    out = {}
    for name, sel in (("v_fwd", th > 0), ("v_rev", th < 0)):
        a = th[sel] * dt
        out[name] = float(np.sum(a * ds[sel]) / np.sum(a * a)) if np.any(sel) else float("nan")
    moving = np.abs(ds) >= min_step
    for name, sel in (("k_left", (st > 0) & moving), ("k_right", (st < 0) & moving)):
        a = st[sel] * ds[sel]
        out[name] = float(np.sum(a * d[sel, 5]) / np.sum(a * a)) if np.any(sel) else float("nan")
    bad = [k for k, v in out.items() if not math.isfinite(v)]
    if bad:
        raise ValueError(f"cannot fit {', '.join(bad)}: no transitions with that sign of the control")
    return out


def plane_attitude(patch, res: float):
    """Roll and pitch (rad) of the least-squares plane through a patch ``[..., n_l, n_w]`` (metres).

    The patch's first index runs forward, the second to the left (:mod:`taljax.patches`).
    For ``z = a u + b v + c`` the body z-axis lies along the normal ``(-a, -b, 1)``, so
    (Z-Y-X, :mod:`taljax.geometry`) ``pitch = -atan(a)`` and ``roll = asin(b / |n|)``.
    """
    n_l, n_w = patch.shape[-2:]
    u = (jnp.arange(n_l) - (n_l - 1) / 2) * res
    v = (jnp.arange(n_w) - (n_w - 1) / 2) * res
    # On a centred grid the slopes decouple: a = sum(u z) / sum(u^2), likewise b.
    a = jnp.einsum("...ij,i->...", patch, u) / (n_w * jnp.sum(u * u))
    b = jnp.einsum("...ij,j->...", patch, v) / (n_l * jnp.sum(v * v))
    norm = jnp.sqrt(1 + a * a + b * b)
    return jnp.arcsin(b / norm), -jnp.arctan(a)


class AttitudeMLP(nn.Module):
    """Flattened relative patch ``[B, n_l * n_w]`` -> (roll, pitch) ``[B, 2]`` in radians."""

    hidden: tuple[int, ...]

    @nn.compact
    def __call__(self, x):
        for i, f in enumerate(self.hidden):
            x = nn.relu(nn.Dense(f, name=f"dense{i + 1}")(x))
        return nn.Dense(2, name="out")(x)


@dataclasses.dataclass(frozen=True)
class WMVCT:
    """The WMVCT model (``attitude="mlp"``) or the kinematic model (``attitude="plane"``).

    Variables: ``{"gains": {v_fwd, v_rev, k_left, k_right, ride}, "params": MLP params,
    "norm": {"patch_scale"}}`` (``params`` empty for the kinematic model).
    """

    config: WMVCTConfig = WMVCTConfig()

    def __post_init__(self):
        self.config.validate()

    @property
    def name(self) -> str:
        return "wmvct" if self.config.attitude == "mlp" else "kinematic"

    @property
    def mlp(self) -> AttitudeMLP:
        return AttitudeMLP(tuple(self.config.hidden))

    def init(self, key=None):
        v = {"gains": nominal_gains(), "norm": {"patch_scale": jnp.float32(0.05)}, "params": {}}
        if self.config.attitude == "mlp":
            n = int(np.prod(self.config.patch_shape))
            v["params"] = self.mlp.init(key if key is not None else jax.random.PRNGKey(0), jnp.zeros((1, n)))["params"]
        return v

    def attitude(self, variables, patch):
        """(roll, pitch) from footprint patches ``[..., n_l, n_w]`` (metres)."""
        if self.config.attitude == "plane":
            return plane_attitude(patch, self.config.resolution)
        rel = patch - jnp.mean(patch, axis=(-2, -1), keepdims=True)
        x = rel.reshape(rel.shape[:-2] + (-1,)) / variables["norm"]["patch_scale"]
        out = self.mlp.apply({"params": variables["params"]}, x)
        return out[..., 0], out[..., 1]

    def embed_map(self, variables, heights, center):
        return {"center": jnp.asarray(center, jnp.float32), "heights": jnp.asarray(heights, jnp.float32)}

    def step(self, variables, ctx, x, u):
        pose = x[POSE]
        g = variables["gains"]
        dx, dy, dyaw = arc_increment(g, jnp.clip(u, -1.0, 1.0))
        c, s = jnp.cos(pose[YAW]), jnp.sin(pose[YAW])
        xy = pose[XY] + jnp.stack([c * dx - s * dy, s * dx + c * dy]) - ctx["center"]
        yaw = pose[YAW] + dyaw
        z = patches.map_height(ctx["heights"], self.config.resolution, xy) + g["ride"]
        patch = patches.extract_patch(ctx["heights"], self.config.patch_geometry, jnp.stack([xy[0], xy[1], yaw]))
        roll, pitch = self.attitude(variables, patch)
        delta = jnp.stack([dx, dy, z - pose[Z], roll, pitch, dyaw])
        return advance(pose, delta)
