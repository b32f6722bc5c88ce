"""Host-side batches: fixed-shape float32 numpy arrays made from a data set.

* :class:`PatchBatch` (stage 1): maps with all their patches;
* :class:`TransitionBatch` (stage 2): one transition per row, the map by index into the
  frozen embeddings;
* rollout batches (stage 2, K > 1): dicts of K-step sequences (:func:`rollout_batch`);
* baseline inputs (:func:`transition_inputs`, :func:`bc_examples`, :func:`wmvct_arrays`,
  :func:`explicit_arrays`).

Batch order is a pure function of ``(seed, epoch)`` (:func:`epoch_order`), so a resumed run
sees exactly the batches of one that never stopped.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from taljax import geometry
from taljax.dataset import Dataset, DatasetView, pad_rows
from taljax.interfaces import ATTITUDE, PLANAR
from taljax.train.config import BC_DEMOS, TrainError


class PatchBatch(NamedTuple):
    """Stage 1: ``heights [Bm, n, n]`` (m), ``poses [Bm, J, 3]`` (x, y in the map's frame in
    m, yaw in rad), ``target [Bm, J, n_l, n_w]`` (m, relative to the map's centre cell)."""

    heights: np.ndarray
    poses: np.ndarray
    target: np.ndarray


class TransitionBatch(NamedTuple):
    """Stage 2, one transition a row: ``map_index [B]`` (int32), ``pose_map [B, 3]`` (x, y
    relative to the map centre in m, yaw in rad), ``prev [B, 6]`` and ``control [B, 2]``
    (the model's inputs), ``target [B, 6]`` (the normalised residual)."""

    map_index: np.ndarray
    pose_map: np.ndarray
    prev: np.ndarray
    control: np.ndarray
    target: np.ndarray


def epoch_order(n: int, seed: int, epoch: int) -> np.ndarray:
    """The permutation of epoch ``epoch``: a pure function of (seed, epoch), so resumes are exact."""
    return np.random.default_rng([seed, epoch]).permutation(n)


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


def stage1_batch(ds: Dataset, groups: np.ndarray) -> PatchBatch:
    """The maps of ``groups [Bm, J]`` (:func:`patch_groups` rows) with all their patches."""
    a = ds.arrays
    heights = ds.maps_at(np.asarray(a["patch_map"])[groups[:, 0]])
    flat = groups.reshape(-1)
    patch = np.asarray(a["patch_patch"][flat]).reshape(groups.shape + a["patch_patch"].shape[1:])
    return PatchBatch(heights.astype(np.float32),
                      np.asarray(a["patch_pose"][flat]).reshape(groups.shape + (3,)).astype(np.float32),
                      (patch - _centre(heights)[:, None, None, None]).astype(np.float32))


def mean_train_patch(ds: Dataset) -> np.ndarray:
    """The train split's mean patch target (relative to the map centre), ``[n_l, n_w]``."""
    tr = patch_groups(ds.train)
    total = 0.0
    for k in range(0, len(tr), 256):  # streamed over the memory-mapped arrays
        total = total + stage1_batch(ds, tr[k:k + 256]).target.sum(axis=(0, 1))
    return total / tr.size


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


def _normalised_residual(pose, pose_next, prev, norm) -> np.ndarray:
    return (residual_target(pose, pose_next, prev) - np.asarray(norm["delta_mean"])) / np.asarray(norm["delta_std"])


def stage2_batch(view: DatasetView, idx: np.ndarray, norm) -> TransitionBatch:
    """The transitions ``idx`` of ``view`` with targets normalised by ``norm``."""
    t = view.transition_arrays(idx)
    prev = geometry.heading_delta(t["pose_prev"], t["pose"])
    target = _normalised_residual(t["pose"], t["pose_next"], prev, norm)
    return TransitionBatch(t["map_index"].astype(np.int32), t["pose_map"][:, PLANAR].astype(np.float32),
                           prev.astype(np.float32), t["control"].astype(np.float32), target.astype(np.float32))


def rollout_batch(ds: Dataset, starts: np.ndarray, k: int) -> dict[str, np.ndarray]:
    """K-step rollout examples from tick indices ``starts`` (:meth:`DatasetView.sequence_starts`),
    the map of the start tick fixed (see :func:`taljax.train.losses.rollout_loss` for the fields)."""
    q = ds.sequence_arrays(starts, k)
    poses = q["poses"]
    x0 = np.concatenate([poses[:, 0], geometry.heading_delta(q["pose_prev"], poses[:, 0])], axis=-1)
    return {"map_index": q["map_index"].astype(np.int32),
            "center": np.asarray(ds.arrays["map_center"][q["map_index"]], np.float32),
            "x0": x0.astype(np.float32), "controls": q["controls"].astype(np.float32),
            "poses": poses[:, 1:].astype(np.float32)}


def _map_frame(pose, center):
    """``[N, 3]`` (x, y relative to the map centre, yaw) of world poses ``[N, 6]``."""
    return np.stack([pose[:, 0] - center[:, 0], pose[:, 1] - center[:, 1], pose[:, 5]], -1).astype(np.float32)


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
    out: dict[str, list] = {k: [] for k in ("patch_now", "patch_next", "ref", "ground_next", "pose_prev", "pose",
                                            "pose_next", "control")}
    for t, h, c in view.transition_chunks(chunk):
        n = len(h)
        now, nxt = _map_frame(t["pose"], c), _map_frame(t["pose_next"], c)
        hp = jnp.asarray(pad_rows(h, chunk))
        out["patch_now"].append(np.asarray(cut(hp, jnp.asarray(pad_rows(now, chunk))))[:n])
        out["patch_next"].append(np.asarray(cut(hp, jnp.asarray(pad_rows(nxt, chunk))))[:n])
        out["ground_next"].append(np.asarray(ground(hp, jnp.asarray(pad_rows(nxt[:, :2], chunk))))[:n])
        m = h.shape[-1] // 2
        out["ref"].append(h[:, m, m])
        for key in ("pose_prev", "pose", "pose_next", "control"):
            out[key].append(t[key])
    return {k: np.concatenate(v) for k, v in out.items()}


def bc_demonstrations(model, view: DatasetView, demos: str = "hindsight", events=None):
    """Which ticks of ``view`` teach the policy, to which goal, with which command:
    ``(ticks [N], goals [N, 2] world m, controls [N, 2])``.

    * ``"hindsight"`` (the paper's): every tick with ``goal_ticks`` more in its block, the
      pose that many ticks later as its goal and the recorded command.
    * ``"trials"``: ticks of navigation-trial bags (:mod:`taljax.dataset.trials`), to the
      trial's own goal: with the teacher's command where the bag carries labels (DAgger:
      every trial, however it ended), else the recorded command of trials that reached
      their goal (demonstrations that succeeded, as a person's chosen runs would be).

    ``events``: :func:`taljax.dataset.trials.trial_events` of the data set (read if None).
    Raises :class:`TrainError` (one line) when nothing is left to learn from."""
    a = view.ds.arrays
    if demos == "hindsight":
        k = model.config.goal_ticks
        starts = view.sequence_starts(k)
        if not len(starts):
            raise TrainError(f"no {k}-tick sequences in the {view.split} split for behaviour cloning")
        return starts, np.asarray(a["tick_pose"])[starts + k, :2], np.asarray(a["tick_control"])[starts]
    if demos != "trials":
        raise TrainError(f"unknown demonstrations {demos!r}; choose from {', '.join(BC_DEMOS)}")
    from taljax.dataset.trials import trial_events

    events = trial_events(view.ds) if events is None else events
    trials = [i for i, e in enumerate(events) if e is not None]
    if not trials:
        raise TrainError(f"{view.ds.path}: none of its {len(events)} source bags is a navigation trial "
                         f"(taljax navigate --bags): no goal-directed demonstrations; use --demos hindsight")
    ticks = np.asarray(a["trans_tick"])[view.transitions]
    bag, t = np.asarray(a["tick_bag"])[ticks], np.asarray(a["tick_time"])[ticks]
    keep, goals, controls = [], [], []
    timeout = view.ds.config.cmd_timeout_s
    for i in trials:
        e, mine = events[i], np.nonzero(bag == i)[0]
        u, has = e.labels_at(t[mine], timeout)
        if e.label_t.size:
            sel, target = mine[has], u[has]
        elif e.outcome == "success":
            sel, target = mine, np.asarray(a["tick_control"])[ticks[mine]]
        else:
            continue
        keep.append(ticks[sel])
        goals.append(np.broadcast_to(e.goal, (len(sel), 2)))
        controls.append(target)
    n = sum(len(x) for x in keep)
    if n == 0:
        ok = sum(events[i].outcome == "success" for i in trials)
        raise TrainError(f"no demonstrations in the {view.split} split of {view.ds.path}: of its {len(trials)} "
                         f"trial bags {ok} reached the goal and none carries teacher labels")
    return (np.concatenate(keep).astype(np.int64), np.concatenate(goals).astype(np.float32),
            np.concatenate(controls).astype(np.float32))


def bc_examples(model, view: DatasetView, demos: str = "hindsight", chunk: int = 2048,
                events=None) -> dict[str, np.ndarray]:
    """Behaviour-cloning examples of :func:`bc_demonstrations`: ``features [N, F]`` (the
    policy's inputs, :meth:`taljax.models.bc.BCPolicy.features`) and ``control [N, 2]``."""
    a = view.ds.arrays
    starts, goals, controls = bc_demonstrations(model, view, demos, events)
    pose_all = np.asarray(a["tick_pose"])
    feat = jax.jit(jax.vmap(model.features))
    out = []
    for c in range(0, len(starts), chunk):
        s = starts[c:c + chunk]
        n = len(s)
        mi = np.asarray(a["tick_map"][s])
        pose = pose_all[s]
        prev = geometry.heading_delta(view.ds.previous_pose(s), pose)
        args = [view.ds.maps_at(mi), np.asarray(a["map_center"][mi]), pose, prev, goals[c:c + chunk]]
        args = [jnp.asarray(pad_rows(np.asarray(x, np.float32), chunk)) for x in args]
        out.append(np.asarray(feat(*args))[:n])
    return {"features": np.concatenate(out), "control": controls.astype(np.float32)}


def wmvct_arrays(inp: dict, norm) -> dict[str, np.ndarray]:
    """WMVCT's attitude examples from :func:`transition_inputs`: the patch at the next pose
    ``[N, n_l, n_w]`` (m) -> its roll and pitch ``[N, 2]`` (rad)."""
    return {"patch": inp["patch_next"].astype(np.float32), "target": inp["pose_next"][:, ATTITUDE].astype(np.float32)}


def explicit_arrays(inp: dict, norm) -> dict[str, np.ndarray]:
    """The explicit-patch model's examples from :func:`transition_inputs`: the patch at the
    pose relative to the map's centre cell, the last increment, the command -> the
    residual normalised by ``norm``."""
    prev = geometry.heading_delta(inp["pose_prev"], inp["pose"])
    target = _normalised_residual(inp["pose"], inp["pose_next"], prev, norm)
    return {"patch": (inp["patch_now"] - inp["ref"][:, None, None]).astype(np.float32),
            "prev": prev.astype(np.float32), "control": inp["control"].astype(np.float32),
            "target": target.astype(np.float32)}
