"""Two-stage TAL training with the hand-written optimiser (:mod:`taljax.optim`).

* Stage 1 (``tal``): ``e_m``, ``e_ta``, fusion and ``d_tp`` end to end on the patch set,
  MSE of the reconstructed footprint patch (heights relative to the map's centre cell,
  in units of ``norm["map_scale"]``). Batches are grouped by map: ``maps_per_batch`` maps
  with all their patches, so the map encoder runs once per map in the batch.
* Stage 2 (``kd``): ``e_m``, ``e_ta`` and fusion frozen; the map branch, ``e_sa`` and
  ``p_kd`` trained on transitions, Huber (or MSE) of the normalised increment
  (:func:`taljax.geometry.heading_delta`). ``e_m`` is frozen, so its embeddings are
  computed once per map before training and gathered by index. With ``rollout_steps``
  K > 1 the loss is instead on K-step open-loop rollouts (the model fed its own
  predictions, the map fixed at the start, as in a planner's rollout): Huber of the pose
  errors after every step, scaled by :data:`ROLLOUT_SCALE`. A one-step loss never sees the
  errors a rollout compounds; this is the loss the planner's 20-step rollouts need.

The jit boundary is :func:`train_step` (and the evaluation functions); batches are
fixed-shape numpy arrays made on the host. Data parallel: a 1-D mesh over all visible
devices, the batch axis sharded and everything else replicated, so more devices (or
hosts, after ``jax.distributed.initialize``) need no code change. Batch order is a pure
function of ``(seed, epoch)``, so ``resume`` continues exactly where a run stopped.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import time
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from taljax import checkpoint as ckpt
from taljax import geometry, optim
from taljax._fs import atomic_file, within
from taljax.dataset import Dataset, DatasetView, pad_rows
from taljax.models import base, tal

STAGES = ("tal", "kd")
DOFS = ("x", "y", "z", "roll", "pitch", "yaw")
# Multi-step stage 2: pose errors (metres for x, y, z; radians for roll, pitch, yaw) are
# divided by these before the Huber loss. One unit is about one map cell (4.5 cm) or 3
# degrees: within it the loss is quadratic, beyond it linear, so a rollover's error of a
# metre or a radian does not outweigh the many ordinary rollouts.
ROLLOUT_SCALE = (0.05, 0.05, 0.05, 0.05, 0.05, 0.05)


class TrainError(RuntimeError):
    """Training cannot go on (bad input, or a non-finite loss); the message says why."""


class NonFiniteLoss(TrainError):
    """The loss became NaN or infinite; the last good checkpoint is kept."""


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Static training configuration."""

    stage: str = "tal"
    epochs: int = 10
    max_steps: int | None = None
    batch_size: int = 256            # stage 2: transitions per batch
    maps_per_batch: int = 16         # stage 1: maps per batch (each with all its patches)
    lr: float = 1e-3
    warmup_steps: int = 100
    final_lr_fraction: float = 0.05
    clip_norm: float = 1.0
    weight_decay: float = 0.0
    seed: int = 0
    # Stage 2 loss on the normalised residual: "huber" (delta 1) is robust to the heavy
    # tails of rock driving (drops, rollovers) and tracks the mean absolute error the
    # experiments report; "mse" is the plain alternative. Stage 1 is always MSE (the paper).
    kd_loss: str = "huber"
    # Stage 2 only: 1 = the paper's one-step loss; K > 1 = K-step open-loop rollouts.
    rollout_steps: int = 1
    # Steps between the checkpoints inside an epoch (the exact resume state, no test
    # evaluation; that stays at epoch ends), so an interrupt loses at most this many steps.
    # A save of the fast preset costs ~20 ms (stage 1, 9 MiB) / ~10 ms (stage 2, 6 MiB) on
    # a 2-core CPU; at 200 steps that is one save per ~66 s of stage 1 (330 ms steps) and
    # per ~3 s of stage 2 (15 ms steps): under 0.5 % of the training time either way.
    checkpoint_every: int = 200

    def validate(self, n_devices: int) -> None:
        if self.stage not in STAGES:
            raise TrainError(f"unknown stage {self.stage!r}; choose from {', '.join(STAGES)}")
        if self.rollout_steps < 1:
            raise TrainError(f"rollout steps must be >= 1, got {self.rollout_steps}")
        if self.stage == "tal" and self.rollout_steps != 1:
            raise TrainError("rollout steps are a stage-2 (kd) setting; stage 1 reconstructs patches")
        if self.kd_loss not in ("huber", "mse"):
            raise TrainError(f"unknown stage-2 loss {self.kd_loss!r}; choose huber or mse")
        if self.epochs < 1 or (self.max_steps is not None and self.max_steps < 1):
            raise TrainError("epochs and max steps must be >= 1")
        if self.checkpoint_every < 1:
            raise TrainError(f"checkpoint every must be >= 1 steps, got {self.checkpoint_every}")
        per = self.maps_per_batch if self.stage == "tal" else self.batch_size
        if per % n_devices:
            raise TrainError(f"batch of {per} does not split over {n_devices} devices")


class TrainState(NamedTuple):
    """What changes during training: trained params, optimiser state, BatchNorm statistics."""

    params: dict
    opt: optim.AdamState
    batch_stats: dict


# ---------------------------------------------------------------------------------------
# Losses and the jitted step

def _variables(model_vars, train_params, batch_stats):
    return {"params": {**model_vars["params"], **train_params}, "batch_stats": batch_stats,
            "norm": model_vars["norm"]}


def stage1_loss(model: tal.TAL, frozen, train_params, batch_stats, batch):
    """MSE (normalised heights) of reconstructed patches. batch: heights [Bm, n, n],
    poses [Bm, J, 3], target [Bm, J, n_l, n_w] (metres relative to the centre cell)."""
    v = _variables(frozen, train_params, batch_stats)
    bm, j = batch["poses"].shape[:2]
    z_m, new_stats = model.map_embedding(v, batch["heights"], train=True)
    z = jnp.repeat(z_m, j, axis=0)
    m_t = model.terrain(v, z, batch["poses"].reshape(bm * j, 3))
    pred = model._apply(v, "d_tp", m_t).reshape(batch["target"].shape)
    err = pred - batch["target"] / v["norm"]["map_scale"]
    return jnp.mean(jnp.square(err)), new_stats


def stage2_loss(model: tal.TAL, frozen, train_params, z_all, batch, kind: str = "huber"):
    """Loss on the normalised residual (Huber with delta 1, or MSE). batch: map_index [B],
    pose_map [B, 3], prev [B, 6], control [B, 2], target [B, 6] (normalised residuals)."""
    v = _variables(frozen, train_params, frozen["batch_stats"])
    pred = model.predict_normalised(v, z_all[batch["map_index"]], batch["pose_map"], batch["prev"], batch["control"])
    e = pred - batch["target"]
    return jnp.mean(jnp.square(e)) if kind == "mse" else jnp.mean(huber(e))


def rollout_states(model: tal.TAL, variables, z_m, center, x0, controls):
    """Open-loop states ``[B, K, 12]`` from ``x0 [B, 12]`` under ``controls [B, K, 2]``, each
    sample on its own map (embedding ``z_m [B, 6, 6, 160]``, world centre ``center [B, 2]``),
    fixed for the whole rollout. The same arithmetic as :meth:`TAL.step` (unfolded, so it
    can be differentiated with respect to the map branch that the fold absorbs)."""
    def f(x, u):
        pose, prev = x[:, :6], x[:, 6:]
        pm = jnp.stack([pose[:, 0] - center[:, 0], pose[:, 1] - center[:, 1], pose[:, 5]], axis=-1)
        d_n = model.predict_normalised(variables, z_m, pm, prev, u)
        xn = jax.vmap(base.advance)(pose, tal.to_increment(variables, d_n, pose, prev))
        return xn, xn

    return jnp.swapaxes(jax.lax.scan(f, x0, jnp.swapaxes(controls, 0, 1))[1], 0, 1)


def rollout_errors(states, poses):
    """Pose errors ``[B, K, 6]`` of rollout states ``[B, K, 12]`` against true poses
    ``[B, K, 6]``; angles wrapped smoothly (``atan2``), so the loss has gradients everywhere."""
    e = states[..., :6] - poses
    return jnp.concatenate([e[..., :3], jnp.arctan2(jnp.sin(e[..., 3:]), jnp.cos(e[..., 3:]))], axis=-1)


def rollout_loss(model: tal.TAL, frozen, train_params, z_all, batch):
    """Huber of scaled pose errors over K-step rollouts. batch: map_index [B], center [B, 2],
    x0 [B, 12], controls [B, K, 2], poses [B, K, 6] (the true poses after each step)."""
    v = _variables(frozen, train_params, frozen["batch_stats"])
    xs = rollout_states(model, v, z_all[batch["map_index"]], batch["center"], batch["x0"], batch["controls"])
    return jnp.mean(huber(rollout_errors(xs, batch["poses"]) / jnp.asarray(ROLLOUT_SCALE)))


def huber(e, delta: float = 1.0):
    """Elementwise Huber loss: ``e^2 / 2`` within ``delta``, linear beyond (continuous slope)."""
    a = jnp.abs(e)
    return jnp.where(a <= delta, 0.5 * jnp.square(e), delta * (a - 0.5 * delta))


@functools.partial(jax.jit, static_argnames=("model", "cfg", "total_steps"))
def train_step(state: TrainState, frozen, batch, z_all, model: tal.TAL, cfg: TrainConfig, total_steps: int):
    """One optimisation step (the jit boundary). Returns (state, metrics).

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


def _descend(grads, opt: optim.AdamState, params, cfg, total_steps: int):
    """Clip, schedule, Adam: the update every training step shares. Returns
    ``(params, opt, grad_norm, lr)``."""
    grads, gnorm = optim.clip_by_global_norm(grads, cfg.clip_norm)
    lr = optim.warmup_cosine(opt.count, cfg.lr, cfg.warmup_steps, total_steps, cfg.final_lr_fraction)
    params, opt = optim.adam_update(grads, opt, params, lr, optim.AdamConfig(weight_decay=cfg.weight_decay))
    return params, opt, gnorm, lr


@functools.partial(jax.jit, static_argnames=("model",))
def embed_maps(model: tal.TAL, variables, heights):
    """Frozen ``e_m`` on ``[B, n, n]`` maps -> ``[B, 6, 6, 160]``."""
    return model.map_embedding(variables, heights)[0]


@functools.partial(jax.jit, static_argnames=("model",))
def reconstruct_eval(model: tal.TAL, variables, heights, poses):
    """Stage-1 predictions (metres relative to the centre cell): ``[Bm, J, n_l, n_w]``."""
    bm, j = poses.shape[:2]
    z_m = model.map_embedding(variables, heights)[0]
    m_t = model.terrain(variables, jnp.repeat(z_m, j, axis=0), poses.reshape(bm * j, 3))
    n_l, n_w = model.config.patch_shape
    return (model._apply(variables, "d_tp", m_t) * variables["norm"]["map_scale"]).reshape(bm, j, n_l, n_w)


@functools.partial(jax.jit, static_argnames=("model",))
def predict_eval(model: tal.TAL, variables, z_m, pose_map, prev, control, pose):
    """Stage-2 increments ``[B, 6]`` in the reference form (absolute roll and pitch)."""
    d = model.predict_normalised(variables, z_m, pose_map, prev, control)
    return tal.to_increment(variables, d, pose, prev)


# ---------------------------------------------------------------------------------------
# Host-side batches

def _centre(heights):
    n = heights.shape[-1]
    return heights[..., n // 2, n // 2]


def patch_groups(view: DatasetView) -> np.ndarray:
    """``[G, J]`` patch indices of this view, one row per map (patches are stored map-major)."""
    a = view.ds.arrays
    idx = np.sort(view.patches)
    j = view.ds.config.patches_per_map
    if len(idx) % j:
        raise TrainError("patch set is not grouped by map (rebuild the data set)")
    groups = idx.reshape(-1, j)
    maps = np.asarray(a["patch_map"])[groups]
    if not np.all(maps == maps[:, :1]):
        raise TrainError("patch set is not grouped by map (rebuild the data set)")
    return groups


def stage1_batch(ds: Dataset, groups: np.ndarray) -> dict[str, np.ndarray]:
    a = ds.arrays
    heights = ds.maps_at(np.asarray(a["patch_map"])[groups[:, 0]])
    flat = groups.reshape(-1)
    patch = np.asarray(a["patch_patch"][flat]).reshape(groups.shape + a["patch_patch"].shape[1:])
    return {"heights": heights.astype(np.float32),
            "poses": np.asarray(a["patch_pose"][flat]).reshape(groups.shape + (3,)).astype(np.float32),
            "target": (patch - _centre(heights)[:, None, None, None]).astype(np.float32)}


def residual_target(pose, pose_next, prev):
    """Stage-2 target ``[..., 6]`` before normalisation (the inverse of
    :func:`taljax.models.tal.to_increment`): the increment minus the last one for dx, dy,
    dz, dyaw; the wrapped change for roll and pitch."""
    d = geometry.heading_delta(pose, pose_next)
    r = d.copy()
    r[..., :3] -= prev[..., :3]
    r[..., 5] = geometry.wrap_angle(d[..., 5] - prev[..., 5])
    r[..., 3:5] = geometry.wrap_angle(pose_next[..., 3:5] - pose[..., 3:5])
    return r


def residual_stats(view: DatasetView, chunk: int = 8192) -> dict[str, np.ndarray]:
    """Mean and std of :func:`residual_target` over a split (stage 2's output normalisation)."""
    rs = []
    for k in range(0, len(view), chunk):
        t = view.transition_arrays(view.transitions[k:k + chunk])
        rs.append(residual_target(t["pose"], t["pose_next"], geometry.heading_delta(t["pose_prev"], t["pose"])))
    r = np.concatenate(rs)
    return {"delta_mean": r.mean(axis=0).astype(np.float32), "delta_std": np.maximum(r.std(axis=0), 1e-8).astype(
        np.float32)}


def stage2_batch(view: DatasetView, idx: np.ndarray, norm) -> dict[str, np.ndarray]:
    t = view.transition_arrays(idx)
    prev = geometry.heading_delta(t["pose_prev"], t["pose"])
    target = (residual_target(t["pose"], t["pose_next"], prev) - np.asarray(norm["delta_mean"])) / np.asarray(
        norm["delta_std"])
    return {"map_index": t["map_index"].astype(np.int32), "pose_map": t["pose_map"][:, [0, 1, 5]].astype(np.float32),
            "prev": prev.astype(np.float32), "control": t["control"].astype(np.float32),
            "target": target.astype(np.float32)}


def rollout_batch(ds: Dataset, starts: np.ndarray, k: int) -> dict[str, np.ndarray]:
    """K-step rollout examples from tick indices ``starts`` (:meth:`DatasetView.sequence_starts`),
    the map of the start tick fixed (see :func:`rollout_loss` for the fields)."""
    q = ds.sequence_arrays(starts, k)
    poses = q["poses"]
    x0 = np.concatenate([poses[:, 0], geometry.heading_delta(q["pose_prev"], poses[:, 0])], axis=-1)
    return {"map_index": q["map_index"].astype(np.int32),
            "center": np.asarray(ds.arrays["map_center"][q["map_index"]], np.float32),
            "x0": x0.astype(np.float32), "controls": q["controls"].astype(np.float32),
            "poses": poses[:, 1:].astype(np.float32)}


def epoch_order(n: int, seed: int, epoch: int) -> np.ndarray:
    """The permutation of epoch ``epoch``: a pure function of (seed, epoch), so resumes are exact."""
    return np.random.default_rng([seed, epoch]).permutation(n)


# ---------------------------------------------------------------------------------------
# Evaluation

def mean_train_patch(ds: Dataset) -> np.ndarray:
    """The train split's mean patch target (relative to the map centre), ``[n_l, n_w]``."""
    tr = patch_groups(ds.train)
    total = 0.0
    for k in range(0, len(tr), 256):  # streamed over the memory-mapped arrays
        total = total + stage1_batch(ds, tr[k:k + 256])["target"].sum(axis=(0, 1))
    return total / tr.size


def evaluate_stage1(model, variables, ds: Dataset, mean_patch: np.ndarray, split: str = "test",
                    batch_maps: int = 32) -> dict[str, float]:
    """Patch RMSE (m) on a split, and that of predicting the train split's mean patch."""
    groups = patch_groups(ds.view(split))
    se = se_mean = 0.0
    count = 0
    for k in range(0, len(groups), batch_maps):
        b = stage1_batch(ds, groups[k:k + batch_maps])
        n = len(b["heights"])
        # Fixed shapes (the last batch padded): one compilation for the whole evaluation.
        pred = np.asarray(reconstruct_eval(model, variables, jnp.asarray(pad_rows(b["heights"], batch_maps)),
                                           jnp.asarray(pad_rows(b["poses"], batch_maps))))[:n]
        se += float(np.sum(np.square(pred - b["target"])))
        se_mean += float(np.sum(np.square(mean_patch - b["target"])))
        count += b["target"].size
    return {"patch_rmse_m": math.sqrt(se / count), "mean_patch_rmse_m": math.sqrt(se_mean / count),
            "patches": int(groups.size)}


def evaluate_stage2(model, variables, z_all, ds: Dataset, split: str = "test", batch: int = 1024) -> dict[str, Any]:
    """One-step mean absolute error per DoF (m, rad) on a split, TAL and constant velocity."""
    view = ds.view(split)
    err_m, err_cv = [], []
    for k in range(0, len(view), batch):
        idx = view.transitions[k:k + batch]
        n = len(idx)
        t = view.transition_arrays(np.concatenate([idx, np.repeat(idx[-1:], batch - n)]))  # fixed shape
        prev = geometry.heading_delta(t["pose_prev"], t["pose"])
        d = np.asarray(predict_eval(model, variables, z_all[jnp.asarray(t["map_index"])],
                                    jnp.asarray(t["pose_map"][:, [0, 1, 5]], jnp.float32),
                                    jnp.asarray(prev, jnp.float32), jnp.asarray(t["control"], jnp.float32),
                                    jnp.asarray(t["pose"], jnp.float32)))[:n]
        t = {key: val[:n] for key, val in t.items()}
        prev = prev[:n]
        for pred, out in ((geometry.apply_heading_delta(t["pose"], d), err_m),
                          (geometry.apply_heading_delta(t["pose"], prev), err_cv)):
            e = pred - t["pose_next"]
            e[:, 3:] = geometry.wrap_angle(e[:, 3:])
            out.append(np.abs(e))
    em, ec = np.concatenate(err_m), np.concatenate(err_cv)
    return {"transitions": int(len(em)),
            "mae": {d: float(em[:, i].mean()) for i, d in enumerate(DOFS)},
            "mae_constant_velocity": {d: float(ec[:, i].mean()) for i, d in enumerate(DOFS)}}


@functools.partial(jax.jit, static_argnames=("model",))
def _rollout_eval(model: tal.TAL, variables, z_all, batch):
    xs = rollout_states(model, variables, z_all[batch["map_index"]], batch["center"], batch["x0"], batch["controls"])
    return jnp.abs(rollout_errors(xs, batch["poses"]))


def evaluate_rollout(model, variables, z_all, ds: Dataset, k: int, split: str = "test",
                     batch: int = 512) -> dict[str, Any]:
    """Open-loop K-step mean absolute error per DoF (m, rad) on a split: after the last step
    and averaged over the K steps."""
    starts = ds.view(split).sequence_starts(k)
    if len(starts) == 0:
        return {"rollouts": 0, "steps": k}
    errs = []
    for i in range(0, len(starts), batch):
        s = starts[i:i + batch]
        b = rollout_batch(ds, pad_rows(s, batch), k)
        errs.append(np.asarray(_rollout_eval(model, variables, z_all, b))[:len(s)])
    e = np.concatenate(errs)
    return {"rollouts": int(len(e)), "steps": k,
            "mae_last": {d: float(e[:, -1, i].mean()) for i, d in enumerate(DOFS)},
            "mae_mean": {d: float(e[:, :, i].mean()) for i, d in enumerate(DOFS)}}


# ---------------------------------------------------------------------------------------
# Where a run is written: one rule for every training command
#
# A run directory holds a run's files only: ``checkpoint.msgpack``, ``metrics.json`` and
# their temporary ``.<name>.*.partial`` files (:func:`taljax._fs.atomic_file`). Training
# never replaces a run unless asked (``overwrite``), never replaces anything but a run,
# and never writes where its own inputs are.

CHECKPOINT = "checkpoint.msgpack"
METRICS = "metrics.json"
RUN_FILES = (CHECKPOINT, METRICS)
# Settings a resume may change: where to stop and how often to save (neither changes a step).
RESUME_MAY_CHANGE = ("max_steps", "checkpoint_every")


def _is_run_file(name: str) -> bool:
    return name in RUN_FILES or any(name.startswith(f".{f}.") and name.endswith(".partial") for f in RUN_FILES)


def _real(path: str) -> str:
    return os.path.realpath(os.fspath(path))


def _checkpoint_file(run: str) -> str:
    """The checkpoint a run argument names: a run directory's ``checkpoint.msgpack``, or the file."""
    return os.path.join(run, CHECKPOINT) if os.path.isdir(run) else run


def _run_summary(out: str) -> str:
    """"checkpoint.msgpack, 120 steps": which run files ``out`` holds and how far the run got."""
    held = [f for f in RUN_FILES if os.path.lexists(os.path.join(out, f))]
    steps = None
    try:
        steps = ckpt.read_meta(os.path.join(out, CHECKPOINT)).get("steps")
    except ckpt.CheckpointError:
        try:
            with open(os.path.join(out, METRICS)) as f:
                steps = json.load(f).get("steps")
        except (OSError, ValueError, AttributeError):
            pass
    return ", ".join(held) + (f", {steps} steps" if isinstance(steps, int) else "")


def check_output(out: str, inputs: tuple[tuple[str, str, str], ...] = (), data: str | None = None,
                 resume: bool = False, overwrite: bool = False, resumable: bool = True) -> None:
    """Refuse (:class:`TrainError`) an output directory that training must not write; writes nothing.

    ``inputs``: the runs a call starts from, ``(flag, path, noun)`` (a run directory or a
    checkpoint file, e.g. ``("--tal", "runs/tal1", "stage-1 run")``); ``data``: its data
    set. Refused, in this order and even with ``overwrite``: ``out`` that is such a run's
    directory or contains its checkpoint, or is or contains the data set; ``out`` that
    exists and is not a directory, or cannot be made (a file above it). Then, with
    ``resume``: ``out`` without a checkpoint; without: ``out`` that holds a run (a
    checkpoint or metrics), unless ``overwrite``; with ``overwrite``: ``out`` that holds
    anything but a run's files (only a run is replaced, so no ``--out ~ --overwrite`` can
    destroy anything). ``resumable``: whether the command can resume (the remedy named).
    """
    for flag, path, noun in inputs:
        if path is None:
            continue
        ck = _checkpoint_file(path)
        if os.path.isdir(path) and _real(path) == _real(out):
            raise TrainError(f"--out {out} is the {noun} {flag} {path}; {_elsewhere(flag)}")
        if os.path.lexists(ck) and within(ck, out):
            how = "is" if _real(ck) == _real(out) else "contains"
            raise TrainError(f"--out {out} {how} the {noun} {flag} {path}; {_elsewhere(flag)}")
    if data is not None and os.path.lexists(data) and within(data, out):
        how = "is" if _real(data) == _real(out) else "contains"
        raise TrainError(f"--out {out} {how} the data set --data {data}; write the run elsewhere")
    if os.path.lexists(out) and not os.path.isdir(out):
        raise TrainError(f"--out {out} exists and is not a directory")
    up = os.path.dirname(os.path.abspath(out))
    while not os.path.lexists(up):
        up = os.path.dirname(up)
    if not os.path.isdir(up):                        # fail now, not when the first checkpoint is due
        raise TrainError(f"cannot create --out {out}: {up} is not a directory")
    if resume:
        if not os.path.isfile(os.path.join(out, CHECKPOINT)):
            raise TrainError(f"--resume: no checkpoint in {out}")
        return
    if not os.path.isdir(out):
        return
    if any(os.path.lexists(os.path.join(out, f)) for f in RUN_FILES) and not overwrite:
        remedy = "use --resume to continue it or --overwrite to replace it" if resumable else \
            "use --overwrite to replace it"
        raise TrainError(f"{out} already holds a run ({_run_summary(out)}); {remedy}")
    if overwrite:
        others = sorted(n for n in os.listdir(out) if not _is_run_file(n))
        if others:
            listed = ", ".join(others[:3]) + (f" and {len(others) - 3} more" if len(others) > 3 else "")
            raise TrainError(f"--overwrite: {out} holds other files than a run's ({listed}); "
                             f"only a run directory is replaced")


def _elsewhere(flag: str) -> str:
    return "write stage 2 elsewhere" if flag == "--tal" else "write the new run elsewhere"


def _make_out(out: str) -> None:
    try:
        os.makedirs(out, exist_ok=True)
    except OSError as e:
        raise TrainError(f"cannot create --out {out}: {e.strerror or e}") from None


def _file_id(path: str) -> tuple[int, int] | None:
    """``(device, inode)`` of a file, or None: a checkpoint renamed into place has a new one."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return None
    return st.st_dev, st.st_ino


def _clear_stale(out: str) -> None:
    """Remove what is left of the run ``out`` held before this call's first checkpoint: its
    metrics (they describe other weights now) and temporary files of a killed writer."""
    for name in os.listdir(out):
        if name == METRICS or (_is_run_file(name) and name.endswith(".partial")):
            try:
                os.unlink(os.path.join(out, name))
            except FileNotFoundError:
                pass


def _write_metrics(out: str, result: dict) -> None:
    with atomic_file(os.path.join(out, METRICS), "w") as f:
        json.dump(result, f, indent=1)


def recorded_config(out: str) -> TrainConfig:
    """The settings the run in ``out`` was trained with (its checkpoint's ``train_config``).

    For a resume that names only what it changes (where to stop, how often to save):
    ``dataclasses.replace(recorded_config(out), max_steps=...)``; a resume with other
    settings is refused by :func:`train`.
    """
    path = os.path.join(out, CHECKPOINT)
    if not os.path.isfile(path):
        raise TrainError(f"--resume: no checkpoint in {out}")
    try:
        saved = ckpt.read_meta(path).get("train_config")
    except ckpt.CheckpointError as e:
        raise TrainError(str(e)) from None
    if not isinstance(saved, dict):
        raise TrainError(f"{path}: not a resumable checkpoint (no training settings)")
    return _config_of(saved)


def _config_of(saved: dict) -> TrainConfig:
    # Fields a newer taljax recorded and this one lacks are dropped; fields an older one did
    # not record take their defaults.
    names = {f.name for f in dataclasses.fields(TrainConfig)}
    return TrainConfig(**{k: v for k, v in saved.items() if k in names})


def _short(key: str, v) -> str:
    if key.endswith("sources") and isinstance(v, list):  # sha256 digests: their first 8 hex digits
        return "[" + ", ".join(str(h)[:8] for h in v[:3]) + (f", +{len(v) - 3}" if len(v) > 3 else "") + "]"
    return repr(v) if isinstance(v, str) and key in ("stage", "kd_loss", "preset") else str(v)


def resume_differences(meta: dict, cfg: TrainConfig, provenance: dict, preset: str | None = None,
                       run_preset: str | None = None, tal_run: str | None = None) -> list[tuple[str, Any, Any]]:
    """``[(setting, recorded, asked)]`` where a resume asks other than the run had (its
    checkpoint's ``meta``, and ``run_preset`` its model's preset): every :class:`TrainConfig`
    field but :data:`RESUME_MAY_CHANGE`, the data (path, sources' sha256, split sizes),
    ``preset`` (stage 1) and the stage-1 checkpoint ``tal_run``, where given and recorded."""
    rec = _config_of(meta.get("train_config") or {})
    diff = [(f.name, getattr(rec, f.name), getattr(cfg, f.name)) for f in dataclasses.fields(TrainConfig)
            if f.name not in RESUME_MAY_CHANGE and getattr(rec, f.name) != getattr(cfg, f.name)]
    if preset is not None and run_preset is not None and preset != run_preset:
        diff.append(("preset", run_preset, preset))
    if tal_run is not None and meta.get("tal_run") is not None and \
            _real(meta["tal_run"]) != _real(_checkpoint_file(tal_run)):
        diff.append(("tal", meta["tal_run"], _real(_checkpoint_file(tal_run))))
    rec_p = meta.get("provenance") or {}
    for k, v in provenance.items():
        if k not in rec_p:
            continue
        same = _real(rec_p[k]) == _real(v) if k == "data" else rec_p[k] == v
        if not same:
            diff.append(("data" if k == "data" else f"data {k}", rec_p[k], v))
    return diff


def _stored_result(out: str, ck_path: str, meta: dict, key: str, preset: str, n_dev: int) -> dict:
    """The metrics of the finished run in ``out``: its ``metrics.json`` (left as it is), or,
    where that is missing or from another step (an interrupt between the last checkpoint and
    the metrics), the same rebuilt from the checkpoint and written."""
    try:
        with open(os.path.join(out, METRICS)) as f:
            r = json.load(f)
    except (OSError, ValueError):
        r = None
    if not isinstance(r, dict) or r.get("steps") != meta.get("steps"):
        r = {"checkpoint": ck_path, "stage": meta["stage"], "preset": preset, "steps": meta["steps"],
             "devices": meta.get("devices", n_dev), "test": {key: meta[key]} if key in meta else {},
             "history": meta.get("history", [])}
        _write_metrics(out, r)
    return {**r, "already_complete": True}


# ---------------------------------------------------------------------------------------
# The training loop

def _mesh(devices: int | None = None):
    avail = jax.devices()
    n = len(avail) if devices is None else devices
    if not 1 <= n <= len(avail):
        raise TrainError(f"cannot train on {n} device(s): {len(avail)} visible")
    return Mesh(np.array(avail[:n]), ("data",))


def _step_config(cfg: TrainConfig) -> TrainConfig:
    # Where to stop and how often to save do not change a step: one compilation of
    # train_step for a cut run, its resume and an uninterrupted run.
    return dataclasses.replace(cfg, max_steps=None, checkpoint_every=TrainConfig.checkpoint_every)


def train(data: str, out: str, stage: str = "tal", preset: str | None = None, tal_run: str | None = None,
          cfg: TrainConfig | None = None, resume: bool = False, show_progress: bool = True,
          devices: int | None = None, init: str | None = None, overwrite: bool = False) -> dict:
    """Train one stage; writes ``out/checkpoint.msgpack`` and ``out/metrics.json``; returns the metrics.

    Stage ``kd`` starts from the stage-1 checkpoint in ``tal_run`` (from a stage-2 one, its
    heads too: fine-tuning). Stage ``tal`` starts from fresh weights of ``preset`` (default
    "fast"), or with ``init`` (a TAL run or checkpoint) from that model's weights, preset and
    normalisation, with a fresh optimiser and schedule: more training of a finished run.
    ``devices``: train on the first N of ``jax.devices()`` (default: all of them).

    Outputs (:func:`check_output`): ``out`` must not be or contain an input (``tal_run``,
    ``init``, ``data``), and must not already hold a run, unless ``resume`` (continue it)
    or ``overwrite`` (replace it; only a directory of a run's files is replaced). With
    ``overwrite`` the old run's files stay as they were until this run writes its first
    checkpoint (an interrupt or a NaN before then leaves the old run intact); that first
    checkpoint replaces the old one and removes the old metrics.

    Checkpoints, each with the exact resume state, are written every
    ``cfg.checkpoint_every`` steps inside an epoch and at each epoch end (the latter with
    the test evaluation); ``metrics.json`` when the run ends. An interrupt
    (``KeyboardInterrupt``) propagates and leaves the last complete checkpoint and no
    temporary files; ``resume`` continues from that checkpoint and ends bitwise as a run
    that never stopped.

    ``resume`` continues the run in ``out`` with the settings it was trained with:
    ``cfg=None`` takes them (to the end of the schedule), a given ``cfg`` must equal them in
    every field but ``max_steps`` and ``checkpoint_every``, and ``data``, ``preset`` (stage
    1, if given) and ``tal_run`` (stage 2, if given and recorded) must be the run's; else a
    :class:`TrainError` lists what differs. A run already at its last step is left as it
    is (no file written) and its metrics returned with ``"already_complete": True``.
    """
    from tqdm import tqdm

    if init is not None and (stage != "tal" or resume):
        raise TrainError("init starts a new stage-1 run; stage kd starts from --tal, and --resume from --out")
    if resume and overwrite:
        raise TrainError("--resume continues the run in --out and --overwrite replaces it; choose one")
    tal_noun = "stage-1 run"
    if stage == "kd" and tal_run is not None:
        try:
            tal_noun = "stage-2 run" if ckpt.read_meta(tal_run).get("stage") == "kd" else tal_noun
        except ckpt.CheckpointError:
            pass                                     # reported when it is loaded
    check_output(out, (("--tal", tal_run if stage == "kd" else None, tal_noun), ("--init", init, "run")),
                 data, resume=resume, overwrite=overwrite)
    if cfg is None:
        cfg = dataclasses.replace(recorded_config(out), max_steps=None) if resume else TrainConfig(stage=stage)
    cfg = dataclasses.replace(cfg, stage=stage)
    mesh = _mesh(devices)
    n_dev = mesh.devices.size
    cfg.validate(n_dev)
    ds = Dataset.load(data)
    ck_path = os.path.join(out, CHECKPOINT)
    provenance = {"data": os.path.abspath(data), "sources": [s["sha256"] for s in ds.manifest["sources"]],
                  "transitions_train": len(ds.train), "patches_train": int(len(ds.train.patches))}
    key = "stage1" if stage == "tal" else "stage2"  # the test metrics' entry

    if resume:
        start = ckpt.load(ck_path, model="tal")
        config, variables, meta = start.config, start.variables, start.meta
        if meta.get("stage") != stage or start.train_state is None:
            raise TrainError(f"{ck_path}: not a resumable stage-{stage} checkpoint")
        diff = resume_differences(meta, cfg, provenance, preset if stage == "tal" else None, config.preset,
                                  tal_run if stage == "kd" else None)
        if diff:
            raise TrainError(f"--resume: {out} was trained with "
                             + ", ".join(f"{k}={_short(k, a)}" for k, a, _ in diff) + "; this call asks "
                             + ", ".join(f"{k}={_short(k, b)}" for k, _, b in diff))
    elif stage == "kd":
        if tal_run is None:
            raise TrainError("stage kd needs the stage-1 run (--tal RUN)")
        start = ckpt.load(tal_run, model="tal")
        if start.meta.get("stage") not in ("tal", "kd"):
            raise TrainError(f"{tal_run}: not a trained TAL checkpoint")
        config, variables = start.config, start.variables
        meta = {"stage1": start.meta.get("stage1"), "tal_run": _real(_checkpoint_file(tal_run))}
        # Stage 2's output normalisation comes from its own training data; the map scale
        # stays the one the frozen encoder was trained with.
        variables = {**variables, "norm": {**tal.norm_from_stats(ds.stats), **residual_stats(ds.train),
                                           "map_scale": jnp.asarray(variables["norm"]["map_scale"])}}
    elif init is not None:
        start = ckpt.load(init, model="tal")
        config, variables = start.config, start.variables
        meta = {"init": {"checkpoint": os.path.abspath(init), "stage1": start.meta.get("stage1"),
                         "steps": start.meta.get("steps")}}
    else:
        n = ds.config.map_cells
        config = tal.preset(preset or "fast", map_cells=n, map_length=ds.config.map_length,
                            patch_shape=tuple(ds.manifest["patch_geometry"]["shape"]))
        variables = tal.TAL(config).init(jax.random.PRNGKey(cfg.seed))
        variables["norm"] = tal.norm_from_stats(ds.stats)
        meta = {}
    try:
        ckpt.check_dataset(config, ds.manifest)
    except ckpt.CheckpointError as e:
        raise TrainError(str(e)) from None
    model = tal.TAL(config)
    variables = jax.tree_util.tree_map(jnp.asarray, variables)
    trained = tal.STAGE1 if stage == "tal" else tal.STAGE2
    train_params = {k: variables["params"][k] for k in trained}
    frozen = {"params": {k: v for k, v in variables["params"].items() if k not in trained},
              "batch_stats": variables["batch_stats"], "norm": variables["norm"]}

    starts = None
    if stage == "tal":
        groups = patch_groups(ds.train)
        n_items, per_item = len(groups), cfg.maps_per_batch
    else:
        starts = ds.train.sequence_starts(cfg.rollout_steps) if cfg.rollout_steps > 1 else None
        n_items, per_item = (len(ds.train) if starts is None else len(starts)), cfg.batch_size
    per_epoch = n_items // per_item
    if per_epoch < 1:
        raise TrainError(f"the train split is smaller than one batch ({n_items} items)")
    # The schedule spans the configured epochs; --max-steps only stops early, so a run cut
    # short and resumed follows the same learning-rate curve as one that never stopped.
    total = cfg.epochs * per_epoch if cfg.max_steps is None else min(cfg.max_steps, cfg.epochs * per_epoch)
    schedule_len = max(cfg.epochs * per_epoch, cfg.warmup_steps + 1)

    state = TrainState(train_params, optim.adam_init(train_params), frozen["batch_stats"])
    step0, history = 0, []
    if resume:
        ts = start.train_state
        state = TrainState(train_params, optim.AdamState(jnp.asarray(ts["count"], jnp.int32),
                                                         jax.tree_util.tree_map(jnp.asarray, ts["mu"]),
                                                         jax.tree_util.tree_map(jnp.asarray, ts["nu"])),
                           frozen["batch_stats"])
        step0, history = int(ts["count"]), meta.get("history", [])
        if step0 > total:
            raise TrainError(f"--resume: {out} is at step {step0}, past this call's last step {total} "
                             f"(--max-steps {cfg.max_steps})")
        if step0 == total:                           # nothing to train: leave every file as it is
            return _stored_result(out, ck_path, meta, key, config.preset, n_dev)
        # This run's test metrics of its last epoch end describe older weights than the
        # checkpoints to come inside an epoch; epoch ends write them anew.
        meta = {k: v for k, v in meta.items() if k != key}

    if stage == "tal":
        z_all = jnp.zeros((1,))
        mean_patch = mean_train_patch(ds)
    else:
        heights = ds.arrays["map_heights"]
        z_all = jnp.concatenate([embed_maps(model, variables, jnp.asarray(np.asarray(heights[k:k + 256])))
                                 for k in range(0, len(heights), 256)])
    repl = NamedSharding(mesh, PartitionSpec())
    shard = NamedSharding(mesh, PartitionSpec("data"))
    state = jax.device_put(state, repl)
    frozen = jax.device_put(frozen, repl)
    z_all = jax.device_put(z_all, repl)
    step_cfg = _step_config(cfg)
    _make_out(out)
    wrote = False                                    # has this call written a checkpoint?

    def save(step, metrics_now):
        nonlocal wrote
        v = {"params": {**jax.device_get(frozen["params"]), **jax.device_get(state.params)},
             "batch_stats": jax.device_get(state.batch_stats), "norm": jax.device_get(frozen["norm"])}
        m = {**meta, "stage": stage, "provenance": provenance, "train_config": dataclasses.asdict(cfg),
             "devices": n_dev, "history": history, "steps": step, **metrics_now}
        ts = {"count": np.asarray(state.opt.count), "mu": jax.device_get(state.opt.mu),
              "nu": jax.device_get(state.opt.nu)}
        before = _file_id(ck_path)
        try:
            ckpt.save(ck_path, config, v, m, ts)
        finally:
            # Once this call's first checkpoint is in place (even if an interrupt came just
            # after the rename), the old metrics (of the run overwritten, or of this run's
            # last call) describe other weights: they go, before the interrupt propagates.
            if not wrote and _file_id(ck_path) != before:
                _clear_stale(out)
                wrote = True

    bar = tqdm(total=total, initial=step0, unit="step", desc=f"stage {stage} ({config.preset})",
               disable=not show_progress, dynamic_ncols=True)
    step, t_last, seen = step0, time.perf_counter(), 0
    metrics_now: dict = {}
    try:
        while step < total:
            epoch, offset = divmod(step, per_epoch)
            order = epoch_order(n_items, cfg.seed, epoch)
            for b in range(offset, per_epoch):
                if step >= total:
                    break
                sel = np.sort(order[b * per_item:(b + 1) * per_item])
                if stage == "tal":
                    host = stage1_batch(ds, groups[sel])
                elif starts is not None:
                    host = rollout_batch(ds, starts[sel], cfg.rollout_steps)
                else:
                    host = stage2_batch(ds.train, ds.train.transitions[sel], frozen["norm"])
                batch = jax.device_put(host, shard)
                state, m = train_step(state, frozen, batch, z_all, model, step_cfg, schedule_len)
                loss = float(m["loss"])
                if not math.isfinite(loss):
                    raise NonFiniteLoss(_nonfinite(loss, step + 1, ck_path if wrote or resume else None,
                                                   out if overwrite else None))
                step += 1
                seen += per_item
                now = time.perf_counter()
                if now - t_last > 1.0:
                    bar.set_postfix(loss=f"{loss:.4f}", items_per_s=f"{seen / (now - t_last):.0f}")
                    t_last, seen = now, 0
                bar.update()
                # Inside an epoch: the resume state only (the epoch end below evaluates).
                if step % cfg.checkpoint_every == 0 and b + 1 < per_epoch and step < total:
                    save(step, {})
            # End of an epoch (or of the run): evaluate on the test split and checkpoint.
            v = {"params": {**frozen["params"], **state.params}, "batch_stats": state.batch_stats,
                 "norm": frozen["norm"]}
            if stage == "tal":
                ev = evaluate_stage1(model, v, ds, mean_patch)
            else:
                ev = evaluate_stage2(model, v, z_all, ds)
                if cfg.rollout_steps > 1:
                    ev["rollout"] = evaluate_rollout(model, v, z_all, ds, cfg.rollout_steps)
            history.append({"step": step, "epoch": step / per_epoch, "train_loss": loss, "test": ev})
            metrics_now = {key: ev}
            save(step, metrics_now)
    finally:
        bar.close()
    result = {"checkpoint": ck_path, "stage": stage, "preset": config.preset, "steps": step,
              "devices": n_dev, "test": metrics_now, "history": history}
    _write_metrics(out, result)
    return result


def _nonfinite(loss: float, step: int, kept: str | None, old_run: str | None) -> str:
    if kept is not None:
        return f"loss became {loss} at step {step}; stopped, the last good checkpoint is kept in {kept}"
    if old_run is not None and any(os.path.lexists(os.path.join(old_run, f)) for f in RUN_FILES):
        return f"loss became {loss} at step {step}; stopped before any checkpoint, {old_run} still holds the old run"
    return f"loss became {loss} at step {step}; stopped before any checkpoint"


# ---------------------------------------------------------------------------------------
# Baselines: the WMVCT model and the explicit-patch model

BASELINES = ("wmvct", "explicit", "bc")


@dataclasses.dataclass(frozen=True)
class BaselineConfig:
    """Static training configuration of a baseline (one stage, on transitions)."""

    epochs: int = 60
    batch_size: int = 256
    lr: float = 1e-3
    warmup_steps: int = 100
    final_lr_fraction: float = 0.05
    clip_norm: float = 1.0
    weight_decay: float = 0.0
    seed: int = 0

    def validate(self) -> None:
        if self.epochs < 1 or self.batch_size < 1:
            raise TrainError("epochs and batch size must be >= 1")


def transition_inputs(view: DatasetView, resolution: float, patch_shape, chunk: int = 2048) -> dict[str, np.ndarray]:
    """Per-transition model inputs for the baselines, from the map in force at each tick:

    ``patch_now`` / ``patch_next`` ``[N, n_l, n_w]`` (metres) at the current and the next
    pose, ``ref`` ``[N]`` the map's centre-cell height, ``ground_next`` ``[N]`` the map
    height under the next pose, and the transition arrays.
    """
    from taljax import patches

    geom = patches.PatchGeometry.of_shape(resolution, patch_shape)
    cut = jax.jit(jax.vmap(lambda h, p: patches.extract_patch(h, geom, p)))
    ground = jax.jit(jax.vmap(lambda h, xy: patches.map_height(h, resolution, xy)))
    a = view.ds.arrays
    out: dict[str, list] = {k: [] for k in ("patch_now", "patch_next", "ref", "ground_next", "pose_prev", "pose",
                                            "pose_next", "control")}
    for k in range(0, len(view), chunk):
        idx = view.transitions[k:k + chunk]
        t = view.transition_arrays(idx)
        n = len(idx)
        mi = t["map_index"]
        h = view.ds.maps_at(mi)
        c = np.asarray(a["map_center"][mi], np.float32)
        now = np.stack([t["pose"][:, 0] - c[:, 0], t["pose"][:, 1] - c[:, 1], t["pose"][:, 5]], -1)
        nxt = np.stack([t["pose_next"][:, 0] - c[:, 0], t["pose_next"][:, 1] - c[:, 1], t["pose_next"][:, 5]], -1)
        hp = jnp.asarray(pad_rows(h, chunk))
        out["patch_now"].append(np.asarray(cut(hp, jnp.asarray(pad_rows(now.astype(np.float32), chunk))))[:n])
        out["patch_next"].append(np.asarray(cut(hp, jnp.asarray(pad_rows(nxt.astype(np.float32), chunk))))[:n])
        out["ground_next"].append(np.asarray(ground(hp, jnp.asarray(pad_rows(nxt[:, :2].astype(np.float32),
                                                                               chunk))))[:n])
        m = h.shape[-1] // 2
        out["ref"].append(h[:, m, m])
        for key in ("pose_prev", "pose", "pose_next", "control"):
            out[key].append(t[key])
    return {k: np.concatenate(v) for k, v in out.items()}


def bc_examples(model, view: DatasetView, chunk: int = 2048) -> dict[str, np.ndarray]:
    """Behaviour-cloning examples with hindsight goals: from every tick with
    ``goal_ticks`` more in its block, the pose that many ticks later is the goal and the
    recorded command the target. Returns ``features [N, F]`` and ``control [N, 2]``."""
    a = view.ds.arrays
    k = model.config.goal_ticks
    starts = view.sequence_starts(k)
    pose_all = np.asarray(a["tick_pose"])
    feat = jax.jit(jax.vmap(model.features))
    out = []
    for c in range(0, len(starts), chunk):
        s = starts[c:c + chunk]
        n = len(s)
        mi = np.asarray(a["tick_map"][s])
        pose = pose_all[s]
        prev = geometry.heading_delta(view.ds.previous_pose(s), pose)
        args = [view.ds.maps_at(mi), np.asarray(a["map_center"][mi]), pose, prev, pose_all[s + k, :2]]
        args = [jnp.asarray(pad_rows(np.asarray(x, np.float32), chunk)) for x in args]
        out.append(np.asarray(feat(*args))[:n])
    if not out:
        raise TrainError(f"no {k}-tick sequences in the {view.split} split for behaviour cloning")
    return {"features": np.concatenate(out), "control": np.asarray(a["tick_control"][starts], np.float32)}


def _baseline_loss(model, params, variables, batch):
    v = {**variables, "params": params}
    if model.name == "bc":
        return jnp.mean(jnp.square(model.apply(v, batch["features"]) - batch["control"]))
    if model.name == "wmvct":
        roll, pitch = model.attitude(v, batch["patch"])
        return jnp.mean(jnp.square(roll - batch["target"][:, 0]) + jnp.square(pitch - batch["target"][:, 1]))
    pred = model.predict_normalised(v, batch["patch"], batch["prev"], batch["control"])
    return jnp.mean(huber(pred - batch["target"]))


@functools.partial(jax.jit, static_argnames=("model", "cfg", "total_steps"))
def baseline_step(params, opt: optim.AdamState, variables, batch, model, cfg: BaselineConfig, total_steps: int):
    """One optimisation step of a baseline's learned part (the jit boundary)."""
    loss, grads = jax.value_and_grad(lambda p: _baseline_loss(model, p, variables, batch))(params)
    params, opt, gnorm, _ = _descend(grads, opt, params, cfg, total_steps)
    return params, opt, {"loss": loss, "grad_norm": gnorm}


def _baseline_arrays(model, inp: dict, norm) -> dict[str, np.ndarray]:
    """Training inputs and targets for a baseline from :func:`transition_inputs`."""
    if model.name == "wmvct":
        return {"patch": inp["patch_next"].astype(np.float32), "target": inp["pose_next"][:, 3:5].astype(np.float32)}
    prev = geometry.heading_delta(inp["pose_prev"], inp["pose"])
    target = (residual_target(inp["pose"], inp["pose_next"], prev) - np.asarray(norm["delta_mean"])) / np.asarray(
        norm["delta_std"])
    return {"patch": (inp["patch_now"] - inp["ref"][:, None, None]).astype(np.float32),
            "prev": prev.astype(np.float32), "control": inp["control"].astype(np.float32),
            "target": target.astype(np.float32)}


def train_baseline(kind: str, data: str, out: str, cfg: BaselineConfig | None = None,
                   show_progress: bool = True, overwrite: bool = False) -> dict:
    """Fit the WMVCT model (``kind="wmvct"``) or train the explicit-patch model (``"explicit"``).

    WMVCT: Ackermann gains by least squares and the ride height as the mean of z above the
    map (closed form, :func:`taljax.models.wmvct.fit_ackermann`), then the attitude MLP on
    (patch at the next pose -> its roll and pitch), MSE. Explicit-patch: the map branch and
    heads on TAL's residual targets, Huber, as TAL's stage 2. Writes ``out/checkpoint.msgpack``
    and ``out/metrics.json`` (test one-step MAE per DoF) when training ends; returns the metrics.

    Outputs as :func:`train` (:func:`check_output`; there is no resume): ``out`` must not be
    or contain ``data`` nor hold a run unless ``overwrite``, which replaces only a run
    directory, and leaves the old run as it was until the new checkpoint is written.
    """
    from tqdm import tqdm

    from taljax import evaluation
    from taljax.models import bc, explicit, wmvct

    if kind not in BASELINES:
        raise TrainError(f"unknown baseline {kind!r}; choose from {', '.join(BASELINES)}")
    cfg = cfg or BaselineConfig()
    cfg.validate()
    check_output(out, data=data, overwrite=overwrite, resumable=False)
    ds = Dataset.load(data)
    dc = ds.config
    shape = tuple(ds.manifest["patch_geometry"]["shape"])
    if kind == "wmvct":
        config = wmvct.WMVCTConfig(dc.map_cells, dc.map_length, shape)
        model = wmvct.WMVCT(config)
    elif kind == "bc":
        config = bc.BCConfig(dc.map_cells, dc.map_length)
        model = bc.BCPolicy(config)
    else:
        config = explicit.ExplicitConfig(dc.map_cells, dc.map_length, shape)
        model = explicit.ExplicitPatch(config)
    res = dc.map_length / dc.map_cells
    inp = transition_inputs(ds.train, res, shape) if kind != "bc" else bc_examples(model, ds.train)
    n_have = len(inp["control"])
    if n_have < cfg.batch_size:
        raise TrainError(f"the train split is smaller than one batch ({n_have} examples)")
    variables = jax.tree_util.tree_map(jnp.asarray, model.init(jax.random.PRNGKey(cfg.seed)))
    meta: dict[str, Any] = {"stage": kind}
    if kind == "bc":
        pass
    elif kind == "wmvct":
        gains = wmvct.fit_ackermann(inp["pose"], inp["pose_next"], inp["control"])
        gains["ride"] = float(np.mean(inp["pose_next"][:, 2] - inp["ground_next"]))
        rel = inp["patch_next"] - inp["patch_next"].mean(axis=(1, 2), keepdims=True)
        variables["gains"] = {k: jnp.float32(v) for k, v in gains.items()}
        variables["norm"] = {"patch_scale": jnp.float32(max(float(rel.std()), 1e-4))}
        meta["gains"] = gains
    else:
        variables["norm"] = {**tal.norm_from_stats(ds.stats), **residual_stats(ds.train)}
    variables = jax.tree_util.tree_map(jnp.asarray, variables)
    arrays = inp if kind == "bc" else _baseline_arrays(model, inp, variables["norm"])
    n = len(next(iter(arrays.values())))
    per_epoch = n // cfg.batch_size
    total = cfg.epochs * per_epoch
    params = variables["params"]
    opt = optim.adam_init(params)
    fixed = {k: v for k, v in variables.items() if k != "params"}
    loss = float("nan")
    _make_out(out)                                   # before training: a bad --out fails now, not after it
    with tqdm(total=total, unit="step", desc=f"train {kind}", disable=not show_progress, dynamic_ncols=True) as bar:
        for epoch in range(cfg.epochs):
            order = epoch_order(n, cfg.seed, epoch)
            for b in range(per_epoch):
                sel = np.sort(order[b * cfg.batch_size:(b + 1) * cfg.batch_size])
                batch = {k: jnp.asarray(v[sel]) for k, v in arrays.items()}
                params, opt, m = baseline_step(params, opt, fixed, batch, model, cfg, max(total, cfg.warmup_steps + 1))
                bar.update()
            loss = float(m["loss"])
            if not math.isfinite(loss):
                raise NonFiniteLoss(f"loss became {loss} in epoch {epoch + 1}; stopped before any checkpoint")
            bar.set_postfix(loss=f"{loss:.4f}")
    variables = {**fixed, "params": params}
    if kind == "bc":
        ex = bc_examples(model, ds.test)
        err = np.abs(np.asarray(model.apply(variables, jnp.asarray(ex["features"]))) - ex["control"])
        ev = {"examples": int(len(err)), "mae": {"throttle": float(err[:, 0].mean()),
                                                  "steering": float(err[:, 1].mean())}}
    else:
        pred, true = evaluation.one_step(model, variables, ds.test)
        err = evaluation.pose_errors(pred, true)
        ev = {"transitions": int(len(err)), "mae": {d: float(err[:, i].mean()) for i, d in enumerate(DOFS)}}
    ck_path = os.path.join(out, CHECKPOINT)
    provenance = {"data": os.path.abspath(data), "sources": [s["sha256"] for s in ds.manifest["sources"]],
                  "transitions_train": len(ds.train)}
    meta.update({"provenance": provenance, "train_config": dataclasses.asdict(cfg), "steps": total,
                 "final_train_loss": loss, "test": ev})
    before = _file_id(ck_path)
    try:
        ckpt.save(ck_path, config, jax.device_get(variables), meta)
    finally:
        if _file_id(ck_path) != before:              # an overwritten run's metrics are not this one's
            _clear_stale(out)
    result = {"checkpoint": ck_path, "stage": kind, "steps": total, "test": ev}
    _write_metrics(out, result)
    return result
