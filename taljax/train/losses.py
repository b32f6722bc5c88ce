"""Losses and the jitted training steps (the jit boundaries of training).

* Stage 1 (``tal``): MSE of the reconstructed footprint patch (heights relative to the
  map's centre cell, in units of ``norm["map_scale"]``).
* Stage 2 (``kd``): Huber (or MSE) of the normalised increment residual; with
  ``rollout_steps`` K > 1, Huber of the pose errors after every step of K-step open-loop
  rollouts, scaled by :data:`ROLLOUT_SCALE`.
* Baselines: the attitude MSE (WMVCT), the command MSE (behaviour cloning) or the residual
  Huber (explicit patch), passed to :func:`baseline_step` by the baseline's registry entry.

Every step has one signature, ``step(state, frozen, batch, aux, model, cfg, total_steps)
-> (state, metrics)``, so :func:`taljax.train.loop.fit` drives all of them.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from taljax import optim
from taljax.interfaces import ANGLES, POSE, PREV, X, XYZ, Y, YAW
from taljax.models import base, bc, tal
from taljax.train.batches import PatchBatch, TransitionBatch

# Multi-step stage 2: pose errors (metres for x, y, z; radians for roll, pitch, yaw) are
# divided by these before the Huber loss. One unit is about one map cell (4.5 cm) or 3
# degrees: within it the loss is quadratic, beyond it linear, so a rollover's error of a
# metre or a radian does not outweigh the many ordinary rollouts.
ROLLOUT_SCALE = (0.05, 0.05, 0.05, 0.05, 0.05, 0.05)


class TrainState(NamedTuple):
    """What changes during training: trained params, optimiser state, BatchNorm statistics."""

    params: dict
    opt: optim.AdamState
    batch_stats: dict


def huber(e, delta: float = 1.0):
    """Elementwise Huber loss: ``e^2 / 2`` within ``delta``, linear beyond (continuous slope)."""
    a = jnp.abs(e)
    return jnp.where(a <= delta, 0.5 * jnp.square(e), delta * (a - 0.5 * delta))


def _variables(model_vars, train_params, batch_stats):
    return {"params": {**model_vars["params"], **train_params}, "batch_stats": batch_stats,
            "norm": model_vars["norm"]}


def stage1_loss(model: tal.TAL, frozen, train_params, batch_stats, batch: PatchBatch):
    """MSE (normalised heights) of reconstructed patches. batch: heights [Bm, n, n],
    poses [Bm, J, 3], target [Bm, J, n_l, n_w] (metres relative to the centre cell)."""
    v = _variables(frozen, train_params, batch_stats)
    bm, j = batch.poses.shape[:2]
    z_m, new_stats = model.map_embedding(v, batch.heights, train=True)
    z = jnp.repeat(z_m, j, axis=0)
    m_t = model.terrain(v, z, batch.poses.reshape(bm * j, 3))
    pred = model._apply(v, "d_tp", m_t).reshape(batch.target.shape)
    err = pred - batch.target / v["norm"]["map_scale"]
    return jnp.mean(jnp.square(err)), new_stats


def stage2_loss(model: tal.TAL, frozen, train_params, z_all, batch: TransitionBatch, kind: str = "huber"):
    """Loss on the normalised residual (Huber with delta 1, or MSE); ``z_all [M, 6, 6, 160]``
    the frozen map embeddings, gathered by ``batch.map_index``."""
    v = _variables(frozen, train_params, frozen["batch_stats"])
    pred = model.predict_normalised(v, z_all[batch.map_index], batch.pose_map, batch.prev, batch.control)
    e = pred - batch.target
    return jnp.mean(jnp.square(e)) if kind == "mse" else jnp.mean(huber(e))


def rollout_states(model: tal.TAL, variables, z_m, center, x0, controls):
    """Open-loop states ``[B, K, 12]`` from ``x0 [B, 12]`` under ``controls [B, K, 2]``, each
    sample on its own map (embedding ``z_m [B, 6, 6, 160]``, world centre ``center [B, 2]``),
    fixed for the whole rollout. The same arithmetic as :meth:`TAL.step` (unfolded, so it
    can be differentiated with respect to the map branch that the fold absorbs)."""
    def f(x, u):
        pose, prev = x[:, POSE], x[:, PREV]
        pm = jnp.stack([pose[:, X] - center[:, 0], pose[:, Y] - center[:, 1], pose[:, YAW]], axis=-1)
        d_n = model.predict_normalised(variables, z_m, pm, prev, u)
        xn = jax.vmap(base.advance)(pose, tal.to_increment(variables, d_n, pose, prev))
        return xn, xn

    return jnp.swapaxes(jax.lax.scan(f, x0, jnp.swapaxes(controls, 0, 1))[1], 0, 1)


def rollout_errors(states, poses):
    """Pose errors ``[B, K, 6]`` of rollout states ``[B, K, 12]`` against true poses
    ``[B, K, 6]``; angles wrapped smoothly (``atan2``), so the loss has gradients everywhere."""
    e = states[..., POSE] - poses
    a = e[..., ANGLES]
    return jnp.concatenate([e[..., XYZ], jnp.arctan2(jnp.sin(a), jnp.cos(a))], axis=-1)


def rollout_loss(model: tal.TAL, frozen, train_params, z_all, batch):
    """Huber of scaled pose errors over K-step rollouts. batch: map_index [B], center [B, 2],
    x0 [B, 12], controls [B, K, 2], poses [B, K, 6] (the true poses after each step)."""
    v = _variables(frozen, train_params, frozen["batch_stats"])
    xs = rollout_states(model, v, z_all[batch["map_index"]], batch["center"], batch["x0"], batch["controls"])
    return jnp.mean(huber(rollout_errors(xs, batch["poses"]) / jnp.asarray(ROLLOUT_SCALE)))


def _descend(grads, opt: optim.AdamState, params, cfg, total_steps: int):
    """Clip, schedule, Adam: the update every training step shares. Returns
    ``(params, opt, grad_norm, lr)``."""
    grads, gnorm = optim.clip_by_global_norm(grads, cfg.clip_norm)
    lr = optim.warmup_cosine(opt.count, cfg.lr, cfg.warmup_steps, total_steps, cfg.final_lr_fraction)
    params, opt = optim.adam_update(grads, opt, params, lr, optim.AdamConfig(weight_decay=cfg.weight_decay))
    return params, opt, gnorm, lr


@functools.partial(jax.jit, static_argnames=("model", "cfg", "total_steps"))
def train_step(state: TrainState, frozen, batch, z_all, model: tal.TAL, cfg, total_steps: int):
    """One optimisation step of a TAL stage. Returns (state, metrics).

    ``total_steps`` is the schedule's length (static: it shapes the learning-rate curve).
    """
    if cfg.stage == "tal":
        (loss, new_stats), grads = jax.value_and_grad(
            lambda p: stage1_loss(model, frozen, p, state.batch_stats, batch), has_aux=True)(state.params)
        batch_stats = {"e_m": new_stats}
    elif cfg.rollout_steps > 1:
        loss, grads = jax.value_and_grad(lambda p: rollout_loss(model, frozen, p, z_all, batch))(state.params)
        batch_stats = state.batch_stats
    else:
        loss, grads = jax.value_and_grad(lambda p: stage2_loss(model, frozen, p, z_all, batch, cfg.kd_loss))(
            state.params)
        batch_stats = state.batch_stats
    params, opt, gnorm, lr = _descend(grads, state.opt, state.params, cfg, total_steps)
    return TrainState(params, opt, batch_stats), {"loss": loss, "grad_norm": gnorm, "lr": lr}


def wmvct_loss(model, params, fixed, batch: dict):
    """WMVCT's attitude MLP: MSE of roll and pitch (rad) from the patch at the next pose."""
    roll, pitch = model.attitude({**fixed, "params": params}, batch["patch"])
    return jnp.mean(jnp.square(roll - batch["target"][:, 0]) + jnp.square(pitch - batch["target"][:, 1]))


def explicit_loss(model, params, fixed, batch: dict):
    """The explicit-patch model: Huber of the normalised residual, as TAL's stage 2."""
    pred = model.predict_normalised({**fixed, "params": params}, batch["patch"], batch["prev"], batch["control"])
    return jnp.mean(huber(pred - batch["target"]))


def bc_loss(model, params, fixed, batch: dict):
    """Behaviour cloning of the demonstrated command ``batch["control"] [B, 2]`` from
    ``batch["features"] [B, F]``: MSE (head ``"mean"``) or the cross-entropy of the two-hot
    targets (head ``"bins"``, :func:`taljax.models.bc.two_hot`), summed over the two commands."""
    y = model.outputs({**fixed, "params": params}, batch["features"])
    if model.config.head == "mean":
        return jnp.mean(jnp.square(jnp.tanh(y) - batch["control"]))
    target = bc.two_hot(batch["control"], model.config.bins)
    return -jnp.mean(jnp.sum(target * jax.nn.log_softmax(y, axis=-1), axis=(-2, -1)))


@functools.partial(jax.jit, static_argnames=("model", "cfg", "total_steps", "loss"))
def baseline_step(state: TrainState, frozen, batch, aux, model, cfg, total_steps: int, loss=explicit_loss):
    """One optimisation step of a baseline: ``loss(model, params, frozen, batch)`` (one of
    the above) on ``state.params``, all its params (``aux`` unused)."""
    value, grads = jax.value_and_grad(lambda p: loss(model, p, frozen, batch))(state.params)
    params, opt, gnorm, lr = _descend(grads, state.opt, state.params, cfg, total_steps)
    return TrainState(params, opt, state.batch_stats), {"loss": value, "grad_norm": gnorm, "lr": lr}


@functools.partial(jax.jit, static_argnames=("model",))
def embed_maps(model: tal.TAL, variables, heights):
    """Frozen ``e_m`` on ``[B, n, n]`` maps -> ``[B, 6, 6, 160]``."""
    return model.map_embedding(variables, heights)[0]
