"""Hand-written optimisation: Adam, global-norm clipping, warm-up + cosine schedule.

Pure functions on pytrees with explicit state, in the style of optax (which taljax does
not use): ``state = adam_init(params)``; ``params, state = adam_update(grads, state,
params, lr, config)``. Nothing here jits itself; call it inside the jitted train step.

Adam (Kingma & Ba, 2015), as implemented here::

    t      = count + 1                     (1-based step number)
    m      = b1 m + (1 - b1) g
    v      = b2 v + (1 - b2) g^2
    m_hat  = m / (1 - b1^t),  v_hat = v / (1 - b2^t)
    p     <- p - lr (m_hat / (sqrt(v_hat) + eps) + weight_decay p)

eps is added *outside* the square root; weight decay (off by default) is decoupled
(AdamW). Moments are kept in float32 whatever the parameter dtype.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

PyTree = Any


class AdamState(NamedTuple):
    """``count``: updates applied so far (int32 scalar); ``mu``, ``nu``: first and second moments."""

    count: jnp.ndarray
    mu: PyTree
    nu: PyTree


@dataclasses.dataclass(frozen=True)
class AdamConfig:
    b1: float = 0.9
    b2: float = 0.999
    eps: float = 1e-8
    weight_decay: float = 0.0


def adam_init(params: PyTree) -> AdamState:
    zeros = jax.tree_util.tree_map(lambda p: jnp.zeros(jnp.shape(p), jnp.float32), params)
    return AdamState(count=jnp.zeros((), jnp.int32), mu=zeros, nu=jax.tree_util.tree_map(jnp.copy, zeros))


def adam_update(grads: PyTree, state: AdamState, params: PyTree, lr, config: AdamConfig = AdamConfig()):
    """One Adam step. ``lr`` may be a traced scalar (a schedule's value). Returns (params, state)."""
    c = config
    t = state.count + 1
    mu = jax.tree_util.tree_map(lambda m, g: c.b1 * m + (1 - c.b1) * g.astype(jnp.float32), state.mu, grads)
    nu = jax.tree_util.tree_map(lambda v, g: c.b2 * v + (1 - c.b2) * jnp.square(g.astype(jnp.float32)),
                                state.nu, grads)
    tf = t.astype(jnp.float32)
    # 1 - b^t as -expm1(t log b), log in double precision: float32 "1 - 0.999**t" cancels
    # catastrophically at small t (relative error ~1e-5 at t = 1).
    bc1 = -jnp.expm1(tf * math.log(c.b1))
    bc2 = -jnp.expm1(tf * math.log(c.b2))

    def step(p, m, v):
        upd = (m / bc1) / (jnp.sqrt(v / bc2) + c.eps)
        if c.weight_decay:
            upd = upd + c.weight_decay * p.astype(jnp.float32)
        return (p - lr * upd).astype(p.dtype)

    new_params = jax.tree_util.tree_map(step, params, mu, nu)
    return new_params, AdamState(count=t, mu=mu, nu=nu)


def global_norm(tree: PyTree) -> jnp.ndarray:
    """sqrt of the sum of squares of every leaf (float32)."""
    leaves = jax.tree_util.tree_leaves(tree)
    return jnp.sqrt(sum(jnp.sum(jnp.square(x.astype(jnp.float32))) for x in leaves))


def clip_by_global_norm(grads: PyTree, max_norm: float):
    """Scale ``grads`` so that their global norm is at most ``max_norm``. Returns (grads, norm before).

    A non-finite norm passes through unchanged (so the caller can see it and stop) rather
    than being silently turned into zeros.
    """
    norm = global_norm(grads)
    scale = jnp.where(norm > max_norm, max_norm / jnp.maximum(norm, 1e-30), 1.0)
    return jax.tree_util.tree_map(lambda g: (g * scale).astype(g.dtype), grads), norm


def warmup_cosine(step, base_lr: float, warmup_steps: int, total_steps: int, final_fraction: float = 0.0):
    """Learning rate at ``step`` (0-based, may be traced): linear warm-up from 0 over
    ``warmup_steps``, then cosine decay to ``final_fraction * base_lr`` at ``total_steps``,
    constant after."""
    if total_steps <= warmup_steps:
        raise ValueError(f"total steps ({total_steps}) must exceed warm-up steps ({warmup_steps})")
    s = jnp.asarray(step, jnp.float32)
    warm = base_lr * (s + 1) / max(warmup_steps, 1)
    frac = jnp.clip((s - warmup_steps) / (total_steps - warmup_steps), 0.0, 1.0)
    cos = base_lr * (final_fraction + (1 - final_fraction) * 0.5 * (1 + jnp.cos(jnp.pi * frac)))
    return jnp.where(s < warmup_steps, warm, cos)
