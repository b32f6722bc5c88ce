"""Prediction error of any model (:mod:`taljax.models.base` protocol) on a data set.

* :func:`one_step`: each transition from its true state, with the map in force at its tick.
* :func:`open_loop`: from each start, the recorded controls for ``horizon`` steps, the map
  fixed at the start (what a planner sees), the model fed its own predictions.
* :func:`pose_errors`, :func:`error_stats`, :func:`reduction`: absolute errors per DoF
  (x, y, z in metres; roll, pitch, yaw in radians, wrapped), their mean and standard
  deviation, and the paper's per-DoF reduction averaged over the six DoFs.
* :func:`one_step_mae`, :func:`open_loop_mae`: the test metrics training reports (mean
  absolute errors per DoF), and :func:`patch_reconstruction`: TAL stage 1's patch RMSE.

The jit boundaries are :func:`step_batch` (and TAL's :func:`step_batch_embedded`),
:func:`rollout_batch` and :func:`reconstruct_batch`; batches are padded to a fixed size on
the host, so an evaluation compiles once per model.
"""

from __future__ import annotations

import functools
import math
from typing import Iterable

import jax
import jax.numpy as jnp
import numpy as np

from taljax import geometry
from taljax.dataset import DatasetView, pad_rows
from taljax.interfaces import ANGLES, POSE
from taljax.models import base, tal

DOFS = ("x", "y", "z", "roll", "pitch", "yaw")


def _contexts(model, variables, heights, centers):
    return jax.vmap(model.embed_map, in_axes=(None, 0, 0))(variables, heights, centers)


@functools.partial(jax.jit, static_argnames=("model",))
def step_batch(model, variables, heights, centers, x, u):
    """One step for ``B`` samples, each with its own map: ``heights [B, n, n]``, ``centers
    [B, 2]``, states ``x [B, 12]``, controls ``u [B, 2]`` -> ``[B, 12]``."""
    ctx = _contexts(model, variables, heights, centers)
    return jax.vmap(model.step, in_axes=(None, 0, 0, 0))(variables, ctx, x, u)


@functools.partial(jax.jit, static_argnames=("model",))
def rollout_batch(model, variables, heights, centers, x0, controls):
    """Open-loop rollouts: ``x0 [B, 12]``, ``controls [B, H, 2]`` -> states ``[B, H, 12]``."""
    ctx = _contexts(model, variables, heights, centers)
    return jax.vmap(base.rollout, in_axes=(None, None, 0, 0, 0))(model, variables, ctx, x0, controls)


@functools.partial(jax.jit, static_argnames=("model",))
def step_batch_embedded(model: tal.TAL, variables, embeddings, map_index, centers, x, u):
    """:func:`step_batch` for TAL from precomputed map embeddings: ``embeddings [M, 6, 6,
    160]`` (:meth:`TAL.map_embedding` of every map of a data set), ``map_index [B]`` into
    them; each step unfolded (:meth:`TAL.context`)."""
    ctx = jax.vmap(model.context)(embeddings[map_index], centers)
    return jax.vmap(model.step, in_axes=(None, 0, 0, 0))(variables, ctx, x, u)


def _start_state(pose_prev: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Model states ``[B, 12]``: pose and the increment that led to it."""
    return np.concatenate([pose, geometry.heading_delta(pose_prev, pose)], axis=-1).astype(np.float32)


def one_step(model, variables, view: DatasetView, batch: int = 512,
             embeddings=None) -> tuple[np.ndarray, np.ndarray]:
    """Predicted and true next poses ``[N, 6]`` for every transition of ``view``.

    ``embeddings`` (TAL only): the frozen map embeddings of every map of ``view``'s data set
    (``[M, 6, 6, 160]``, stage 2's, :func:`step_batch_embedded`): no map encoder and no fold
    per transition. Stage 2 evaluates every epoch so: about 0.4 s for 7 600 test transitions
    against 15 s through ``embed_map``, whose fold (42 M multiply-adds a map, for TAL fast)
    pays off only over a plan's thousands of steps. The same predictions to float32
    round-off (the fold is exact algebra, ``tests/test_models.py``)."""
    preds, trues = [], []
    for t, heights, centers in view.transition_chunks(batch):
        n = len(heights)
        x = jnp.asarray(pad_rows(_start_state(t["pose_prev"], t["pose"]), batch))
        u = jnp.asarray(pad_rows(t["control"].astype(np.float32), batch))
        if embeddings is None:
            out = step_batch(model, variables, jnp.asarray(pad_rows(heights, batch)),
                             jnp.asarray(pad_rows(centers, batch)), x, u)
        else:
            out = step_batch_embedded(model, variables, embeddings, jnp.asarray(pad_rows(t["map_index"], batch)),
                                      jnp.asarray(pad_rows(centers, batch)), x, u)
        preds.append(np.asarray(out)[:n, POSE])
        trues.append(t["pose_next"])
    return np.concatenate(preds).astype(np.float64), np.concatenate(trues).astype(np.float64)


def open_loop(model, variables, view: DatasetView, starts: np.ndarray, horizon: int,
              batch: int = 128) -> tuple[np.ndarray, np.ndarray]:
    """Predicted and true poses ``[S, H, 6]`` from tick indices ``starts`` (see
    :meth:`taljax.dataset.DatasetView.sequence_starts`), the map fixed at the start."""
    a = view.ds.arrays
    preds, trues = [], []
    for k in range(0, len(starts), batch):
        q = view.ds.sequence_arrays(starts[k:k + batch], horizon)
        n, mi, poses = len(q["map_index"]), q["map_index"], q["poses"]
        out = rollout_batch(model, variables, jnp.asarray(pad_rows(view.ds.maps_at(mi), batch)),
                            jnp.asarray(pad_rows(np.asarray(a["map_center"][mi], np.float32), batch)),
                            jnp.asarray(pad_rows(_start_state(q["pose_prev"], poses[:, 0]), batch)),
                            jnp.asarray(pad_rows(q["controls"].astype(np.float32), batch)))
        preds.append(np.asarray(out)[:n, :, POSE])
        trues.append(poses[:, 1:])
    return np.concatenate(preds).astype(np.float64), np.concatenate(trues).astype(np.float64)


def pose_errors(pred: np.ndarray, true: np.ndarray) -> np.ndarray:
    """Absolute errors ``[..., 6]``: metres for x, y, z, wrapped radians for roll, pitch, yaw."""
    e = np.asarray(pred, np.float64) - np.asarray(true, np.float64)
    e[..., ANGLES] = geometry.wrap_angle(e[..., ANGLES])
    return np.abs(e)


def error_stats(err: np.ndarray) -> dict[str, dict[str, float]]:
    """``{dof: {"mean", "std"}}`` of absolute errors ``[N, 6]`` (population std)."""
    return {d: {"mean": float(err[:, i].mean()), "std": float(err[:, i].std())} for i, d in enumerate(DOFS)}


def reduction(stats: dict, baseline: dict) -> dict[str, float]:
    """The paper's reduction against a baseline: ``1 - model / baseline`` per DoF, averaged
    over the six DoFs, for the mean and for the standard deviation (fractions, not %)."""
    return {k: float(np.mean([1.0 - stats[d][k] / baseline[d][k] for d in DOFS])) for k in ("mean", "std")}


def _mae(err: np.ndarray) -> dict[str, float]:
    """``{dof: mean}`` of absolute errors ``[..., 6]`` over every axis but the last."""
    return {d: float(err[..., i].mean()) for i, d in enumerate(DOFS)}


def one_step_mae(model, variables, view: DatasetView, floor: bool = True, embeddings=None) -> dict:
    """One-step mean absolute error per DoF (m, rad) on ``view``: ``{"transitions", "mae"}``
    and, with ``floor``, ``"mae_constant_velocity"`` (:class:`taljax.models.base.ConstantVelocity`).
    ``embeddings``: see :func:`one_step`."""
    pred, true = one_step(model, variables, view, embeddings=embeddings)
    err = pose_errors(pred, true)
    out = {"transitions": int(len(err)), "mae": _mae(err)}
    if floor:
        cv = base.ConstantVelocity()
        out["mae_constant_velocity"] = _mae(pose_errors(*one_step(cv, cv.init(), view)))
    return out


def open_loop_mae(model, variables, view: DatasetView, k: int) -> dict:
    """Open-loop K-step mean absolute error per DoF (m, rad) on ``view``, after the last
    step (``"mae_last"``) and averaged over the K steps (``"mae_mean"``)."""
    starts = view.sequence_starts(k)
    if len(starts) == 0:
        return {"rollouts": 0, "steps": k}
    err = pose_errors(*open_loop(model, variables, view, starts, k))
    return {"rollouts": int(len(err)), "steps": k, "mae_last": _mae(err[:, -1]), "mae_mean": _mae(err)}


@functools.partial(jax.jit, static_argnames=("model",))
def reconstruct_batch(model: tal.TAL, variables, heights, poses):
    """TAL stage-1 patches ``[Bm, J, n_l, n_w]`` (metres relative to the centre cell) for
    maps ``heights [Bm, n, n]`` at map-frame poses ``poses [Bm, J, 3]``."""
    bm, j = poses.shape[:2]
    z_m = model.map_embedding(variables, heights)[0]
    m_t = model.terrain(variables, jnp.repeat(z_m, j, axis=0), poses.reshape(bm * j, 3))
    n_l, n_w = model.config.patch_shape
    return (model._apply(variables, "d_tp", m_t) * variables["norm"]["map_scale"]).reshape(bm, j, n_l, n_w)


def patch_reconstruction(model: tal.TAL, variables, batches: Iterable, mean_patch: np.ndarray,
                         batch_maps: int) -> dict[str, float]:
    """Patch RMSE (m) over ``batches`` of ``(heights, poses, target)`` (at most ``batch_maps``
    maps each; :class:`taljax.train.batches.PatchBatch`), and that of predicting ``mean_patch``."""
    se = se_mean = 0.0
    count = patches = 0
    for heights, poses, target in batches:
        n = len(heights)
        # Fixed shapes (the last batch padded): one compilation for the whole evaluation.
        pred = np.asarray(reconstruct_batch(model, variables, jnp.asarray(pad_rows(heights, batch_maps)),
                                            jnp.asarray(pad_rows(poses, batch_maps))))[:n]
        se += float(np.sum(np.square(pred - target)))
        se_mean += float(np.sum(np.square(mean_patch - target)))
        count += target.size
        patches += int(np.prod(target.shape[:2]))
    return {"patch_rmse_m": math.sqrt(se / count), "mean_patch_rmse_m": math.sqrt(se_mean / count),
            "patches": patches}
