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

Optionally (:class:`taljax.interfaces.BatchedRollout`) a model steps all samples at once
faster than ``vmap`` of ``step`` does (TAL ``fast``: its control branch for every step at
once, its heads' layers fused); :func:`rollout_inputs` and :func:`step_batch` use that or
fall back to ``vmap(step)``.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from taljax import geometry
from taljax.interfaces import ATTITUDE, POSE, PREV, XYZ, YAW, BatchedRollout

DT = 0.1  # s: every model steps at the data set's 10 Hz tick


def initial_state(pose, prev_delta=None):
    """Model state ``[12]`` from a pose ``[6]`` and the last increment (default: standing still)."""
    pose = jnp.asarray(pose, jnp.float32)
    if prev_delta is None:
        prev_delta = jnp.concatenate([jnp.zeros(3), pose[ATTITUDE], jnp.zeros(1)])
    return jnp.concatenate([pose, jnp.asarray(prev_delta, jnp.float32)])


def advance(pose, delta):
    """The next state ``[..., 12]``: ``pose [..., 6]`` moved by ``delta [..., 6]`` (heading-delta form)."""
    return jnp.concatenate([geometry.apply_heading_delta(pose, delta), delta], axis=-1)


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


def generic_inputs(variables, ctx, controls):
    """:func:`rollout_inputs` of a model without its own: ``((variables, ctx), controls [H, K, 2])``."""
    return (variables, ctx), jnp.swapaxes(controls, 0, 1)


def generic_step(model, aux, x, u):
    """:func:`step_batch` of a model without its own: ``vmap`` of its ``step``."""
    variables, ctx = aux
    return jax.vmap(model.step, in_axes=(None, None, 0, 0))(variables, ctx, x, u)


def rollout_inputs(model, variables, ctx, controls):
    """Once per plan, for control sequences ``[K, H, 2]``: ``(aux, inputs)``, ``inputs``
    leading with ``[H, K]`` (:class:`taljax.interfaces.BatchedRollout`)."""
    if isinstance(model, BatchedRollout):
        return model.rollout_inputs(variables, ctx, controls)
    return generic_inputs(variables, ctx, controls)


def step_batch(model, aux, x, inputs_t):
    """One step of all samples: ``x [K, 12]`` and this step's ``inputs`` -> ``[K, 12]``."""
    if isinstance(model, BatchedRollout):
        return model.step_batch(aux, x, inputs_t)
    return generic_step(model, aux, x, inputs_t)


def batched_rollout(model, variables, ctx, x0, controls):
    """States ``[K, H, 12]`` after each control of ``controls [K, H, 2]``, every sample from
    ``x0 [12]``: :func:`rollout` of each sequence, through :func:`step_batch`."""
    aux, inputs = rollout_inputs(model, variables, ctx, controls)
    x = jnp.broadcast_to(x0, (controls.shape[0],) + x0.shape)

    def f(x, inp):
        xn = step_batch(model, aux, x, inp)
        return xn, xn

    return jnp.swapaxes(jax.lax.scan(f, x, inputs)[1], 0, 1)
