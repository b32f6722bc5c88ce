"""Baseline training on :func:`taljax.train.loop.fit`: the WMVCT model, the explicit-patch
model and the behaviour-cloning policy.

* WMVCT: Ackermann gains by least squares and the ride height as the mean of z above the
  map (closed form, :func:`taljax.models.wmvct.fit_ackermann`), then the attitude MLP on
  (patch at the next pose -> its roll and pitch), MSE.
* Explicit patch: the map branch and heads on TAL's residual targets, Huber, as TAL's stage 2.
* Behaviour cloning: the demonstrated command from the policy's features (hindsight goals
  on a recording, or trial bags to their goals), MSE or, with the bins head, cross-entropy.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import weakref
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from taljax import checkpoint as ckpt
from taljax import evaluation
from taljax.dataset import Dataset
from taljax.models import bc, explicit, tal, wmvct
from taljax.train import batches as B
from taljax.train import losses, loop, runs
from taljax.train.config import BASELINES, BaselineConfig, TrainError


def _shape(ds: Dataset) -> tuple[int, int]:
    return tuple(ds.manifest["patch_geometry"]["shape"])


def _transitions(model, ds: Dataset, cfg: BaselineConfig) -> dict:
    res = ds.config.map_length / ds.config.map_cells
    return B.transition_inputs(ds.train, res, _shape(ds))


def _wmvct_fixed(variables: dict, ds: Dataset, inp: dict) -> tuple[dict, dict]:
    gains = wmvct.fit_ackermann(inp["pose"], inp["pose_next"], inp["control"])
    gains["ride"] = float(np.mean(inp["pose_next"][:, 2] - inp["ground_next"]))
    rel = inp["patch_next"] - inp["patch_next"].mean(axis=(1, 2), keepdims=True)
    variables["gains"] = {k: jnp.float32(v) for k, v in gains.items()}
    variables["norm"] = {"patch_scale": jnp.float32(max(float(rel.std()), 1e-4))}
    return variables, {"gains": gains}


def _explicit_fixed(variables: dict, ds: Dataset, inp: dict) -> tuple[dict, dict]:
    variables["norm"] = {**tal.norm_from_stats(ds.stats), **B.residual_stats(ds.train)}
    return variables, {}


# A data set's trial events, read (and its source bags hashed) once for its train and test
# examples.
_EVENTS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _bc_examples(model, view, cfg: BaselineConfig) -> dict:
    events = None
    if cfg.bc_demos == "trials":
        if view.ds not in _EVENTS:
            from taljax.dataset.trials import trial_events

            _EVENTS[view.ds] = trial_events(view.ds)
        events = _EVENTS[view.ds]
    return B.bc_examples(model, view, cfg.bc_demos, events=events)


def _bc_eval(model, ds: Dataset, cfg: BaselineConfig):
    examples = functools.cache(lambda: _bc_examples(model, ds.test, cfg))

    def evaluate(variables):
        ex = examples()
        err = np.abs(np.asarray(model.apply(variables, jnp.asarray(ex["features"]))) - ex["control"])
        return {"examples": int(len(err)),
                "mae": {"throttle": float(err[:, 0].mean()), "steering": float(err[:, 1].mean())}}
    return evaluate


def _one_step_eval(model, ds: Dataset, cfg: BaselineConfig):
    return functools.partial(evaluation.one_step_mae, model, view=ds.test, floor=False)


@dataclasses.dataclass(frozen=True)
class BaselineSpec:
    """How one baseline trains: ``build(ds, cfg)`` its model for the data set's geometry,
    ``inputs(model, ds, cfg)`` its train-split inputs, ``fixed(variables, ds, inputs)`` the
    closed-form parts fitted before training (-> variables, meta), ``arrays(inputs, norm)``
    the examples, ``loss`` (:mod:`taljax.train.losses`) and ``evaluate(model, ds, cfg)`` the
    test metrics as a function of the variables (``cfg``: the :class:`BaselineConfig`)."""

    build: Callable[[Dataset], Any]
    inputs: Callable[[Any, Dataset], dict]
    fixed: Callable[[dict, Dataset, dict], tuple[dict, dict]]
    arrays: Callable[[dict, Any], dict]
    loss: Callable
    evaluate: Callable[[Any, Dataset], Callable[[dict], dict]]


SPECS: dict[str, BaselineSpec] = {
    "wmvct": BaselineSpec(
        lambda ds, cfg: wmvct.WMVCT(wmvct.WMVCTConfig(ds.config.map_cells, ds.config.map_length, _shape(ds))),
        _transitions, _wmvct_fixed, B.wmvct_arrays, losses.wmvct_loss, _one_step_eval),
    "explicit": BaselineSpec(
        lambda ds, cfg: explicit.ExplicitPatch(explicit.ExplicitConfig(ds.config.map_cells, ds.config.map_length,
                                                                  _shape(ds))),
        _transitions, _explicit_fixed, B.explicit_arrays, losses.explicit_loss, _one_step_eval),
    "bc": BaselineSpec(
        lambda ds, cfg: bc.BCPolicy(bc.BCConfig(ds.config.map_cells, ds.config.map_length, head=cfg.bc_head)),
        lambda model, ds, cfg: _bc_examples(model, ds.train, cfg), lambda v, ds, inp: (v, {}),
        lambda inp, norm: inp, losses.bc_loss, _bc_eval),
}
assert tuple(SPECS) == BASELINES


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
    with runs.writing(out):
        return _train_baseline(kind, data, out, cfg, show_progress, overwrite, resume, devices)


def _train_baseline(kind, data, out, cfg, show_progress, overwrite, resume, devices) -> dict:
    _check_call(kind, data, out, resume, overwrite)
    if cfg is None:
        cfg = runs.recorded_config(out, BaselineConfig) if resume else BaselineConfig()
        cfg = dataclasses.replace(cfg, max_steps=None)
    cfg = cfg.for_model(kind)
    mesh = loop.mesh(devices)
    cfg.validate(mesh.devices.size)
    ds = Dataset.load(data)
    spec = SPECS[kind]
    model = spec.build(ds, cfg)
    inp = spec.inputs(model, ds, cfg)
    provenance = {"data": os.path.abspath(data), "sources": [s["sha256"] for s in ds.manifest["sources"]],
                  "transitions_train": len(ds.train)}
    variables = loop.init_variables(model, jax.random.PRNGKey(cfg.seed))
    variables, meta = spec.fixed(variables, ds, inp)
    variables = jax.tree_util.tree_map(jnp.asarray, variables)
    train_state = None
    if resume:
        start = _resumed(kind, out, cfg, provenance)
        variables, meta, train_state = start.variables, start.meta, start.train_state
    arrays = spec.arrays(inp, variables.get("norm"))
    fixed = {k: v for k, v in variables.items() if k != "params"}
    task = loop.Task(step=functools.partial(losses.baseline_step, loss=spec.loss), model=model, frozen=fixed,
                     n_items=len(next(iter(arrays.values()))), batch=lambda sel: {k: v[sel] for k, v in arrays.items()},
                     evaluate=spec.evaluate(model, ds, cfg), join=_join)
    state, step0 = loop.start_state(variables["params"], {}, train_state)
    run = loop.Run(out, cfg, model.config, {**meta, "stage": kind}, provenance, key="test", stage=kind,
                   label=f"train {kind}", resume=resume, overwrite=overwrite)
    return loop.fit(run, task, state, mesh, step0, meta.get("history", []) if resume else [], show_progress)
