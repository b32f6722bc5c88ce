"""Baseline training on :func:`taljax.train.loop.fit`: the WMVCT model, the explicit-patch
model and the behaviour-cloning policy.

* WMVCT: Ackermann gains by least squares and the ride height as the mean of z above the
  map (closed form, :func:`taljax.models.wmvct.fit_ackermann`), then the attitude MLP on
  (patch at the next pose -> its roll and pitch), MSE.
* Explicit patch: the map branch and heads on TAL's residual targets, Huber, as TAL's stage 2.
* Behaviour cloning: the recorded command from hindsight-goal features, MSE.
"""

from __future__ import annotations

import dataclasses
import functools
import os
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from taljax import checkpoint as ckpt
from taljax import evaluation
from taljax.dataset import Dataset
from taljax.models import bc, explicit, tal, wmvct
from taljax.train import batches as B
from taljax.train import loop, runs
from taljax.train.config import BASELINES, BaselineConfig, TrainError
from taljax.train.losses import baseline_step


def _model(kind: str, ds: Dataset):
    dc = ds.config
    shape = tuple(ds.manifest["patch_geometry"]["shape"])
    if kind == "wmvct":
        return wmvct.WMVCT(wmvct.WMVCTConfig(dc.map_cells, dc.map_length, shape))
    if kind == "bc":
        return bc.BCPolicy(bc.BCConfig(dc.map_cells, dc.map_length))
    return explicit.ExplicitPatch(explicit.ExplicitConfig(dc.map_cells, dc.map_length, shape))


def _fixed_variables(kind: str, model, ds: Dataset, inp: dict, seed: int) -> tuple[dict, dict]:
    """``(variables, meta)``: the initial variables with the closed-form parts fitted."""
    variables = jax.tree_util.tree_map(jnp.asarray, model.init(jax.random.PRNGKey(seed)))
    meta: dict[str, Any] = {}
    if kind == "wmvct":
        gains = wmvct.fit_ackermann(inp["pose"], inp["pose_next"], inp["control"])
        gains["ride"] = float(np.mean(inp["pose_next"][:, 2] - inp["ground_next"]))
        rel = inp["patch_next"] - inp["patch_next"].mean(axis=(1, 2), keepdims=True)
        variables["gains"] = {k: jnp.float32(v) for k, v in gains.items()}
        variables["norm"] = {"patch_scale": jnp.float32(max(float(rel.std()), 1e-4))}
        meta["gains"] = gains
    elif kind == "explicit":
        variables["norm"] = {**tal.norm_from_stats(ds.stats), **B.residual_stats(ds.train)}
    return jax.tree_util.tree_map(jnp.asarray, variables), meta


def _bc_eval(model, examples, variables):
    ex = examples()
    err = np.abs(np.asarray(model.apply(variables, jnp.asarray(ex["features"]))) - ex["control"])
    return {"examples": int(len(err)), "mae": {"throttle": float(err[:, 0].mean()), "steering": float(err[:, 1].mean())}}


def _join(frozen, state):
    return {**frozen, "params": state.params}


def _check_call(kind, data, out, resume, overwrite) -> None:
    if kind not in BASELINES:
        raise TrainError(f"unknown baseline {kind!r}; choose from {', '.join(BASELINES)}")
    if resume and overwrite:
        raise TrainError("--resume continues the run in --out and --overwrite replaces it; choose one")
    # No --resume on the baseline commands (yet): the remedy named is --overwrite.
    runs.check_output(out, data=data, resume=resume, overwrite=overwrite, resumable=False)


def _resumed(kind: str, out: str, cfg: BaselineConfig, provenance: dict):
    start = ckpt.load(os.path.join(out, runs.CHECKPOINT), model=kind)
    if start.train_state is None:
        raise TrainError(f"{os.path.join(out, runs.CHECKPOINT)}: not a resumable {kind} checkpoint")
    diff = runs.resume_differences(start.meta, cfg, provenance)
    if diff:
        raise TrainError(f"--resume: {out} was trained with "
                         + ", ".join(f"{k}={runs.short(k, a)}" for k, a, _ in diff) + "; this call asks "
                         + ", ".join(f"{k}={runs.short(k, b)}" for k, _, b in diff))
    return start


def train_baseline(kind: str, data: str, out: str, cfg: BaselineConfig | None = None,
                   show_progress: bool = True, overwrite: bool = False, resume: bool = False,
                   devices: int | None = None) -> dict:
    """Train the baseline ``kind`` (``"wmvct"``, ``"explicit"`` or ``"bc"``); writes
    ``out/checkpoint.msgpack`` and ``out/metrics.json`` (test one-step MAE per DoF, or per
    command for ``bc``); returns the metrics.

    Outputs, checkpoints, resume and devices as :func:`taljax.train.train`
    (:func:`taljax.train.runs.check_output`, :func:`taljax.train.loop.fit`): with
    ``resume``, ``cfg=None`` takes the run's settings and a given one must equal them but
    in ``max_steps`` and ``checkpoint_every``.
    """
    _check_call(kind, data, out, resume, overwrite)
    if cfg is None:
        cfg = runs.recorded_config(out, BaselineConfig) if resume else BaselineConfig()
        cfg = dataclasses.replace(cfg, max_steps=None)
    cfg = cfg.for_model(kind)
    mesh = loop.mesh(devices)
    cfg.validate(mesh.devices.size)
    ds = Dataset.load(data)
    model = _model(kind, ds)
    res = ds.config.map_length / ds.config.map_cells
    shape = tuple(ds.manifest["patch_geometry"]["shape"])
    inp = B.bc_examples(model, ds.train) if kind == "bc" else B.transition_inputs(ds.train, res, shape)
    provenance = {"data": os.path.abspath(data), "sources": [s["sha256"] for s in ds.manifest["sources"]],
                  "transitions_train": len(ds.train)}
    variables, meta = _fixed_variables(kind, model, ds, inp, cfg.seed)
    train_state = None
    if resume:
        start = _resumed(kind, out, cfg, provenance)
        variables, meta, train_state = start.variables, start.meta, start.train_state
    arrays = inp if kind == "bc" else B.baseline_arrays(model, inp, variables["norm"])
    if kind == "bc":
        evaluate = functools.partial(_bc_eval, model, functools.cache(lambda: B.bc_examples(model, ds.test)))
    else:
        evaluate = functools.partial(evaluation.one_step_mae, model, view=ds.test, floor=False)
    fixed = {k: v for k, v in variables.items() if k != "params"}
    task = loop.Task(step=baseline_step, model=model, frozen=fixed, n_items=len(next(iter(arrays.values()))),
                     batch=lambda sel: {k: v[sel] for k, v in arrays.items()}, evaluate=evaluate, join=_join)
    state, step0 = loop.start_state(variables["params"], {}, train_state)
    run = loop.Run(out, cfg, model.config, {**meta, "stage": kind}, provenance, key="test", stage=kind,
                   label=f"train {kind}", resume=resume, overwrite=overwrite)
    return loop.fit(run, task, state, mesh, step0, meta.get("history", []) if resume else [], show_progress)
