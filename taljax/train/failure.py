"""TAL's failure head (:class:`taljax.models.tal.FailureHead`) from the robot's own driving.

A navigation-trial bag (``taljax navigate --bags``) says how its trial ended and when
(:mod:`taljax.dataset.trials`). A trial ends ``stuck`` once the robot has moved less than
the monitor's 5 cm in 5 s (:class:`taljax.sim.driver.MonitorConfig`), so it was stalled
from about ``stuck_window_s`` before that event; a rollover ends it at the event. A tick
is labelled a *failure soon* (1) if the robot stalls or rolls over within ``within_s``
of it (a stalled tick counts too: that is where the trap is), 0 in a trial that ended
otherwise (the goal, the time limit, a plan gone non-finite: no failure of the robot's)
and before that window in a failed one; ticks of bags without an outcome are left out.

Examples: each tick ``i`` with a map (the *anchor*) and each offset ``k`` of
``FailureConfig.offsets`` give the query pose of tick ``i + k`` (same bag, segment and split) on
tick ``i``'s map, labelled as tick ``i + k``: the planner queries the head at poses its
rollouts predict ahead of the robot on the current map, and those are what the offsets
show it. Poses outside ``map_length / 2 - margin`` of the map's centre are left out.

The head sees only the frozen model's terrain features at the pose
(:meth:`~taljax.models.tal.TAL.failure_features`); they are computed once, and only the
head trains (:func:`taljax.train.loop.fit`, :func:`taljax.train.losses.baseline_step`),
with the cross-entropy weighted so that failures and the rest count alike.
"""

from __future__ import annotations

import dataclasses
import functools
import os

import jax
import jax.numpy as jnp
import numpy as np

from taljax import checkpoint as ckpt
from taljax import geometry
from taljax.dataset import Dataset
from taljax.dataset.config import GUARD, TIME_EPS
from taljax.models import tal
from taljax.sim.driver import MonitorConfig
from taljax.train import loop, losses, runs
from taljax.train.config import FailureConfig, TrainError

TRAIN, TEST = 0, 1          # taljax.dataset's split labels
FAILURES = ("stuck", "rollover")


def tick_labels(ds: Dataset, events, within_s: float,
                stuck_window_s: float = MonitorConfig.stuck_window_s, stalled: bool = True) -> np.ndarray:
    """Per tick of ``ds``: 1 (a failure within ``within_s`` s), 0 (none) or -1 (left out:
    a bag with no trial outcome, not a trial or one that ended before any; with
    ``stalled`` False also the ticks from a failure's start on, so that only its approach
    counts). A stuck trial stalled from its bag's own monitor window before the event
    (:attr:`~taljax.dataset.trials.TrialEvents.stuck_window_s`), ``stuck_window_s`` for a
    bag that does not say. ``events``: :func:`taljax.dataset.trials.trial_events`."""
    bag = np.asarray(ds.arrays["tick_bag"])
    t = np.asarray(ds.arrays["tick_time"], np.float64)
    out = np.full(len(bag), -1, np.int8)
    for i, e in enumerate(events):
        mine = bag == i
        if e is None or e.outcome is None:
            continue
        out[mine] = 0
        if e.outcome in FAILURES:
            window = stuck_window_s if e.stuck_window_s is None else e.stuck_window_s
            start = e.outcome_t - (window if e.outcome == "stuck" else 0.0)
            out[mine & (t >= start - within_s - TIME_EPS)] = 1
            if not stalled:
                out[mine & (t >= start - TIME_EPS)] = -1
    return out


def examples(ds: Dataset, labels: np.ndarray, cfg: FailureConfig) -> dict[str, np.ndarray]:
    """``{"map" [E], "pose_map" [E, 3], "label" [E], "split" [E], "anchor" [E], "offset"
    [E]}``: every anchor tick with a label and a map, each offset that stays in its bag,
    segment and split, the target pose in the anchor map's frame (x, y from its centre, m;
    yaw, rad)."""
    a = ds.arrays
    n = len(labels)
    bag, seg = np.asarray(a["tick_bag"]), np.asarray(a["tick_segment"])
    tmap, split = np.asarray(a["tick_map"]), np.asarray(a["tick_split"])
    pose, center = np.asarray(a["tick_pose"]), np.asarray(a["map_center"])
    anchors = np.flatnonzero((labels >= 0) & (tmap >= 0) & (split != GUARD))
    half = ds.config.map_length / 2 - cfg.margin
    parts = []
    for k in cfg.offsets:
        i = anchors[anchors + k < n]
        j = i + k
        # The target in the anchor's bag, segment and split: a test tick never labels a train example.
        same = (bag[j] == bag[i]) & (seg[j] == seg[i]) & (split[j] == split[i]) & (labels[j] >= 0)
        i, j = i[same], j[same]
        rel = pose[j, :2] - center[tmap[i]]
        inside = np.all(np.abs(rel) <= half, axis=1)
        i, j, rel = i[inside], j[inside], rel[inside]
        parts.append((i, j, np.concatenate([rel, pose[j, 5:6]], axis=1)))
    i = np.concatenate([p[0] for p in parts])
    j = np.concatenate([p[1] for p in parts])
    pm = np.concatenate([p[2] for p in parts]).astype(np.float32)
    offset = np.concatenate([np.full(len(p[0]), k, np.int32) for k, p in zip(cfg.offsets, parts)])
    return {"map": tmap[i], "pose_map": pm, "label": labels[j].astype(np.float32), "split": split[i],
            "anchor": i, "offset": offset}


@functools.partial(jax.jit, static_argnames=("model",))
def _features(model, variables, heights, pose_map, prev):
    """Maps ``[B, n, n]`` (m), map-frame poses ``[B, 3]`` and last increments ``[B, 6]`` (or
    None) -> the head's input ``[B, 128]`` (``[B, 134]`` with the increments; the trainer's
    jit boundary, as :func:`taljax.train.losses.embed_maps`)."""
    z_m = model.map_embedding(variables, heights)[0]
    return model.failure_features(variables, z_m, pose_map, prev)


def features(model: tal.TAL, variables, ds: Dataset, ex: dict, chunk: int = 1024, motion: bool = False) -> np.ndarray:
    """The frozen model's :meth:`~taljax.models.tal.TAL.failure_features` ``[E, 128]`` of
    examples ``ex`` (:func:`examples`), each on its anchor's map; with ``motion`` the target
    tick's last increment too (:func:`taljax.geometry.heading_delta` from the tick before):
    ``[E, 134]``."""
    prev = None
    if motion:
        j = ex["anchor"] + ex["offset"]
        prev = geometry.heading_delta(ds.previous_pose(j), np.asarray(ds.arrays["tick_pose"])[j]).astype(np.float32)
    out = []
    for k in range(0, len(ex["map"]), chunk):
        m = ex["map"][k:k + chunk]
        out.append(np.asarray(_features(model, variables, jnp.asarray(ds.maps_at(m)),
                                        jnp.asarray(ex["pose_map"][k:k + chunk]),
                                        None if prev is None else jnp.asarray(prev[k:k + chunk]))))
    width = model.config.map_branch[0] + (6 if motion else 0)
    return np.concatenate(out) if out else np.zeros((0, width), np.float32)


def failure_loss(model, params, fixed, batch: dict):
    """Binary cross-entropy of the head's logits on ``batch["features"] [B, 128]`` against
    ``batch["label"] [B]``, each example weighted by ``batch["weight"] [B]``."""
    logit = model.failure_logit({**fixed, "params": {**fixed["params"], **params}}, batch["features"])
    y = batch["label"]
    ce = jnp.maximum(logit, 0) - logit * y + jnp.log1p(jnp.exp(-jnp.abs(logit)))
    return jnp.sum(batch["weight"] * ce) / jnp.sum(batch["weight"])


def auc(score: np.ndarray, label: np.ndarray) -> float | None:
    """Area under the ROC curve (the chance that a random failure scores above a random
    non-failure, ties half), by ranks; None without both classes."""
    score, label = np.asarray(score, np.float64), np.asarray(label) > 0.5
    n1, n0 = int(label.sum()), int((~label).sum())
    if not n1 or not n0:
        return None
    order = np.argsort(score, kind="mergesort")
    ranks = np.empty(len(score))
    s = score[order]
    # Average ranks over ties (1-based).
    first = np.r_[True, s[1:] != s[:-1]]
    group = np.cumsum(first) - 1
    starts = np.flatnonzero(first)
    ends = np.r_[starts[1:], len(s)]
    ranks[order] = ((starts + ends + 1) / 2)[group]
    return float((ranks[label].sum() - n1 * (n1 + 1) / 2) / (n1 * n0))


def metrics(model, variables, feats: np.ndarray, label: np.ndarray) -> dict:
    """AUC, the mean predicted probability of each class and the base rate of ``label``."""
    if not len(label):
        return {"examples": 0}
    p = np.asarray(jax.nn.sigmoid(model.failure_logit(variables, jnp.asarray(feats))))
    pos = label > 0.5
    return {"examples": int(len(label)), "failure_rate": float(pos.mean()), "auc": auc(p, label),
            "p_failure_mean": float(p[pos].mean()) if pos.any() else None,
            "p_other_mean": float(p[~pos].mean()) if (~pos).any() else None,
            "brier": float(np.mean(np.square(p - label)))}


def train_failure(data: str, out: str, tal_checkpoint: str, cfg: FailureConfig | None = None,
                  show_progress: bool = True, overwrite: bool = False) -> dict:
    """Train a failure head on trial bags ``data`` (a data set of ``taljax navigate
    --bags`` bags) for the TAL in ``tal_checkpoint`` (a checkpoint or run directory, its
    every other component kept as it is); writes ``out/checkpoint.msgpack`` (that TAL with
    the head: the ``tal`` planner's ``--checkpoint``) and ``out/metrics.json``; returns the
    metrics (test AUC and the rest: :func:`metrics`)."""
    with runs.writing(out):
        return _train(data, out, tal_checkpoint, cfg or FailureConfig(), show_progress, overwrite)


def _train(data, out, tal_checkpoint, cfg, show_progress, overwrite) -> dict:
    from taljax.dataset.trials import trial_events

    cfg.validate()
    # The TAL it extends is an input: an --out that is (or holds) it is refused, even with overwrite.
    runs.check_output(out, (("--tal", tal_checkpoint, "TAL run"),), data, resume=False, overwrite=overwrite,
                      resumable=False)
    start = ckpt.load(tal_checkpoint, model="tal")
    ds = Dataset.load(data)
    ex_labels = tick_labels(ds, trial_events(ds), cfg.within_s, cfg.stuck_window_s, cfg.stalled)
    if not (ex_labels >= 0).any():
        raise TrainError(f"{data}: no trial bags with an outcome (taljax navigate --bags records them)")
    ex = examples(ds, ex_labels, cfg)
    config = dataclasses.replace(start.config, failure_hidden=cfg.hidden, failure_motion=cfg.motion)
    model = tal.TAL(config)
    base = start.variables
    feats = features(model, base, ds, ex, motion=cfg.motion)      # the frozen parts only: no head read
    train = ex["split"] == TRAIN
    y = ex["label"]
    if not (y[train] > 0.5).any() or not (y[train] < 0.5).any():
        raise TrainError(f"{data}: the training split needs failures and non-failures alike; "
                         f"it has {int((y[train] > 0.5).sum())} of {int(train.sum())} examples failing")
    rate = float(y[train].mean())
    weight = np.where(y > 0.5, 0.5 / rate, 0.5 / (1 - rate)).astype(np.float32)
    head = model.init(jax.random.PRNGKey(cfg.seed), only=tal.FAILURE)["params"]
    frozen = {k: v for k, v in base.items() if k != "params"}
    frozen["params"] = dict(base["params"])
    arrays = {"features": feats[train], "label": y[train], "weight": weight[train]}
    test = ex["split"] == TEST

    def evaluate(variables):
        return {"train": metrics(model, variables, feats[train], y[train]),
                "test": metrics(model, variables, feats[test], y[test])}

    def join(fixed, state):
        return {**fixed, "params": {**fixed["params"], **state.params}}

    provenance = {"data": os.path.abspath(data), "sources": [s["sha256"] for s in ds.manifest["sources"]],
                  "examples_train": int(train.sum()), "tal": os.path.abspath(tal_checkpoint)}
    task = loop.Task(step=functools.partial(losses.baseline_step, loss=failure_loss), model=model, frozen=frozen,
                     n_items=int(train.sum()), batch=lambda sel: {k: v[sel] for k, v in arrays.items()},
                     evaluate=evaluate, join=join)
    state, step0 = loop.start_state(head, {}, None)
    meta = {"stage": "failure", "within_s": cfg.within_s, "stalled": cfg.stalled, "motion": cfg.motion,
            "offsets": list(cfg.offsets),
            "tal_meta": {k: start.meta.get(k) for k in ("stage", "provenance")}}
    run = loop.Run(out, cfg, config, meta, provenance, key="failure", stage="failure", label="train failure head",
                   overwrite=overwrite)
    return loop.fit(run, task, state, loop.mesh(1), step0, [], show_progress)
