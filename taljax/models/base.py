"""The constant-velocity floor, the open-loop rollout and the state helpers.

Every taljax kinodynamic model (the protocol: :class:`taljax.interfaces.Model`; the state's
index constants live there too) is a frozen, hashable object (a ``jit`` static argument)
with

* ``name``: ``"tal"``, ``"wmvct"``, ``"explicit"``, ``"kinematic"`` or ``"cv"``;
* ``init(key) -> variables``: a pytree of arrays (what a checkpoint stores);
* ``embed_map(variables, heights, center) -> ctx``: once per plan, for one elevation map
  ``heights [n, n]`` (metres, first index along +x, :mod:`taljax.terrain`) centred at the
  world point ``center [2]``; ``ctx`` is a pytree of arrays, always with ``"center"``;
* ``step(variables, ctx, x, u) -> x_next``: one 0.1 s step of one sample, unbatched:
  state ``x [12]`` = pose ``[x, y, z, roll, pitch, yaw]`` (world frame, metres, radians)
  followed by the last increment (:func:`taljax.geometry.heading_delta` form), control
  ``u [2]`` = (throttle, steering) in [-1, 1]. Callers ``vmap`` over samples and
  ``lax.scan`` over steps; models never ``jit`` themselves.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from taljax import geometry
from taljax.interfaces import ATTITUDE, POSE, PREV, XYZ, YAW

DT = 0.1  # s: every model steps at the data set's 10 Hz tick


def initial_state(pose, prev_delta=None):
    """Model state ``[12]`` from a pose ``[6]`` and the last increment (default: standing still)."""
    pose = jnp.asarray(pose, jnp.float32)
    if prev_delta is None:
        prev_delta = jnp.concatenate([jnp.zeros(3), pose[ATTITUDE], jnp.zeros(1)])
    return jnp.concatenate([pose, jnp.asarray(prev_delta, jnp.float32)])


def advance(pose, delta):
    """The next state ``[12]``: ``pose [6]`` moved by ``delta [6]`` (heading-delta form)."""
    return jnp.concatenate([geometry.apply_heading_delta(pose, delta), delta])


@dataclasses.dataclass(frozen=True)
class ConstantVelocity:
    """Repeat the last increment; keep roll and pitch. The floor every learned model must beat."""

    name = "cv"

    def init(self, key=None):
        return {}

    def embed_map(self, variables, heights, center):
        return {"center": jnp.asarray(center, jnp.float32)}

    def step(self, variables, ctx, x, u):
        pose, prev = x[POSE], x[PREV]
        return advance(pose, jnp.concatenate([prev[XYZ], pose[ATTITUDE], prev[YAW:]]))


def rollout(model, variables, ctx, x0, controls):
    """Open loop: states ``[H, 12]`` after each of the controls ``[H, 2]`` from ``x0 [12]``."""
    def f(x, u):
        xn = model.step(variables, ctx, x, u)
        return xn, xn

    return jax.lax.scan(f, x0, controls)[1]
