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
faster than ``vmap`` of ``step`` does (TAL ``fast``: the samples as the last axis, its
control branch for every step at once, its heads' layers fused); :func:`rollout_inputs`
and :func:`step_batch` use that or fall back to ``vmap(step)``, each in its layout
(:func:`samples_axis`).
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


def generic_step(model, aux, x, u, axis: int = 0):
    """:func:`step_batch` of a model without its own: ``vmap`` of its ``step`` over the
    samples of ``x`` (``axis`` 0: ``[K, 12]``; 1: ``[12, K]``) and ``u [K, 2]``."""
    variables, ctx = aux
    return jax.vmap(model.step, in_axes=(None, None, axis, 0), out_axes=axis)(variables, ctx, x, u)


def samples_axis(model) -> int:
    """The samples' axis of the state batches :func:`step_batch` takes and returns: 1
    (``[12, K]``) for a :class:`taljax.interfaces.BatchedRollout` model, whose layers run
    with the samples as the long, contiguous dimension; 0 (``[K, 12]``) for ``vmap`` of
    ``step`` (the ``[12, K]`` layout made those models' plans up to 5% slower)."""
    return 1 if isinstance(model, BatchedRollout) else 0


def rollout_inputs(model, variables, ctx, controls):
    """Once per plan, for control sequences ``[K, H, 2]``: ``(aux, inputs)``, ``inputs``
    leading with ``[H]`` (:class:`taljax.interfaces.BatchedRollout`)."""
    if isinstance(model, BatchedRollout):
        return model.rollout_inputs(variables, ctx, controls)
    return generic_inputs(variables, ctx, controls)


def step_batch(model, aux, x, inputs_t):
    """One step of all samples: states ``x`` (``[K, 12]``, or ``[12, K]`` where
    :func:`samples_axis` is 1) and this step's ``inputs`` -> the next states, same layout."""
    if isinstance(model, BatchedRollout):
        return model.step_batch(aux, x, inputs_t)
    return generic_step(model, aux, x, inputs_t)


def batch_states(model, x0, k: int):
    """``x0 [12]`` as a batch of ``k`` samples in the layout of :func:`samples_axis`."""
    if samples_axis(model):
        return jnp.broadcast_to(x0[:, None], x0.shape + (k,))
    return jnp.broadcast_to(x0, (k,) + x0.shape)


def samples_first(model, stacked):
    """Per-step batches as ``lax.scan`` stacks them, ``[H, K, D]`` (or ``[H, D, K]`` where
    :func:`samples_axis` is 1), as ``[K, H, D]``."""
    return jnp.transpose(stacked, (2, 0, 1)) if samples_axis(model) else jnp.swapaxes(stacked, 0, 1)


def batched_rollout(model, variables, ctx, x0, controls):
    """States ``[K, H, 12]`` after each control of ``controls [K, H, 2]``, every sample from
    ``x0 [12]``: :func:`rollout` of each sequence, through :func:`step_batch`."""
    aux, inputs = rollout_inputs(model, variables, ctx, controls)

    def f(x, inp):
        xn = step_batch(model, aux, x, inp)
        return xn, xn

    return samples_first(model, jax.lax.scan(f, batch_states(model, x0, controls.shape[0]), inputs)[1])
