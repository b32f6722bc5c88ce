"""Two-stage TAL training on :func:`taljax.train.loop.fit`.

* Stage 1 (``tal``): ``e_m``, ``e_ta``, fusion and ``d_tp`` end to end on the patch set.
  Batches are grouped by map: ``maps_per_batch`` maps with all their patches, so the map
  encoder runs once per map in the batch.
* Stage 2 (``kd``): ``e_m``, ``e_ta`` and fusion frozen; the map branch, ``e_sa`` and
  ``p_kd`` trained on transitions (:func:`taljax.geometry.heading_delta` increments).
  ``e_m`` is frozen, so its embeddings are computed once per map before training and
  gathered by index. With ``rollout_steps`` K > 1 the loss is on K-step open-loop
  rollouts (the model fed its own predictions, the map fixed at the start, as in a
  planner's rollout): a one-step loss never sees the errors a rollout compounds.
"""

from __future__ import annotations

import dataclasses
import functools
import os

import jax
import jax.numpy as jnp
import numpy as np

from taljax import checkpoint as ckpt
from taljax import evaluation
from taljax.dataset import Dataset, DatasetError
from taljax.models import tal
from taljax.train import batches as B
from taljax.train import loop, runs
from taljax.train.config import APPROACH_S, TrainConfig, TrainError
from taljax.train.losses import embed_maps


def _check_call(data, out, stage, tal_run, init, resume, overwrite, map_branch=None, prune=False) -> None:
    if prune and map_branch is None:
        raise TrainError("prune cuts --tal's map branch to the width --map-branch gives: give --map-branch")
    if map_branch is not None and (stage != "kd" or resume):
        raise TrainError("map_branch starts fresh stage-2 layers: stage kd only, and not with --resume "
                         "(a resumed run keeps its own)")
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
    runs.check_output(out, (("--tal", tal_run if stage == "kd" else None, tal_noun), ("--init", init, "run")),
                      data, resume=resume, overwrite=overwrite)


def _resumed(out, stage, cfg, provenance, preset, tal_run):
    start = ckpt.load(os.path.join(out, runs.CHECKPOINT), model="tal")
    if start.meta.get("stage") != stage or start.train_state is None:
        raise TrainError(f"{os.path.join(out, runs.CHECKPOINT)}: not a resumable stage-{stage} checkpoint")
    diff = runs.resume_differences(start.meta, cfg, provenance, preset if stage == "tal" else None,
                                   start.config.preset, tal_run if stage == "kd" else None)
    if diff:
        raise TrainError(f"--resume: {out} was trained with "
                         + ", ".join(f"{k}={runs.short(k, a)}" for k, a, _ in diff) + "; this call asks "
                         + ", ".join(f"{k}={runs.short(k, b)}" for k, _, b in diff))
    return start.config, start.variables, start.meta, start.train_state


def _fresh_stage2(config: tal.TALConfig, variables, width: int, seed: int):
    """``config`` with a ``width``-wide map branch and ``variables`` with fresh stage-2
    layers for it (drawn as :meth:`TAL.init` draws them from ``seed``), stage 1's kept."""
    config = dataclasses.replace(config, map_branch=(width, config.map_branch[1]))
    config.validate()
    fresh = tal.TAL(config).init(jax.random.PRNGKey(seed), only=tal.STAGE2)["params"]   # dense layers: quick
    params = {**variables["params"], **{k: fresh[k] for k in tal.STAGE2}}
    return config, {**variables, "params": params}


def _pruned_stage2(config: tal.TALConfig, variables, width: int):
    """``config`` with a ``width``-wide map branch and ``variables``' own stage-2 layers with
    the map branch cut to its ``width`` most important hidden units: those with the largest
    product of their input column's and output row's norms (a unit's reach from the terrain
    representation to the heads), kept in their order with their weights and biases; the
    heads, and stage 1, as they are."""
    p = variables["params"]
    w1, b1 = np.asarray(p["map_dense1"]["kernel"]), np.asarray(p["map_dense1"]["bias"])   # [2304, N0], [N0]
    w2 = np.asarray(p["map_branch"]["dense2"]["kernel"])                                 # [N0, 16]
    if not 1 <= width <= w1.shape[1]:
        raise TrainError(f"prune keeps units of the {w1.shape[1]}-wide map branch of --tal: "
                         f"--map-branch must be 1 to {w1.shape[1]}, got {width}")
    score = np.linalg.norm(w1, axis=0) * np.linalg.norm(w2, axis=1)
    keep = np.sort(np.argsort(-score, kind="stable")[:width])
    config = dataclasses.replace(config, map_branch=(width, config.map_branch[1]))
    config.validate()
    params = {**p, "map_dense1": {"kernel": jnp.asarray(w1[:, keep]), "bias": jnp.asarray(b1[keep])},
              "map_branch": {"dense2": {"kernel": jnp.asarray(w2[keep]), "bias": p["map_branch"]["dense2"]["bias"]}}}
    return config, {**variables, "params": params}


def _start(ds: Dataset, out, stage, cfg, provenance, preset, tal_run, init, resume, map_branch=None, prune=False):
    """``(model config, variables, meta, train_state or None)`` this call starts from."""
    if resume:
        return _resumed(out, stage, cfg, provenance, preset, tal_run)
    if stage == "kd":
        if tal_run is None:
            raise TrainError("stage kd needs the stage-1 run (--tal RUN)")
        start = ckpt.load(tal_run, model="tal")
        if start.meta.get("stage") not in ("tal", "kd"):
            raise TrainError(f"{tal_run}: not a trained TAL checkpoint")
        meta = {"stage1": start.meta.get("stage1"), "tal_run": runs.real(runs.checkpoint_file(tal_run))}
        # Stage 2's output normalisation comes from its own training data; the map scale
        # stays the one the frozen encoder was trained with.
        norm = {**tal.norm_from_stats(ds.stats), **B.residual_stats(ds.train),
                "map_scale": jnp.asarray(start.variables["norm"]["map_scale"])}
        config, variables = start.config, {**start.variables, "norm": norm}
        if map_branch is not None:
            config, variables = (_pruned_stage2(config, variables, map_branch) if prune
                                 else _fresh_stage2(config, variables, map_branch, cfg.seed))
            meta["map_branch"] = map_branch
            meta["map_branch_init"] = "pruned" if prune else "fresh"
        return config, variables, meta, None
    if init is not None:
        start = ckpt.load(init, model="tal")
        meta = {"init": {"checkpoint": os.path.abspath(init), "stage1": start.meta.get("stage1"),
                         "steps": start.meta.get("steps")}}
        return start.config, start.variables, meta, None
    config = tal.preset(preset or "fast", map_cells=ds.config.map_cells, map_length=ds.config.map_length,
                        patch_shape=tuple(ds.manifest["patch_geometry"]["shape"]))
    variables = loop.init_variables(tal.TAL(config), jax.random.PRNGKey(cfg.seed))
    variables["norm"] = tal.norm_from_stats(ds.stats)
    return config, variables, {}, None


def _join(frozen, state):
    return {"params": {**frozen["params"], **state.params}, "batch_stats": state.batch_stats,
            "norm": frozen["norm"]}


def _stage1_eval(model, ds: Dataset, mean_patch, variables, batch_maps: int = 32):
    groups = B.patch_groups(ds.test)
    parts = (B.stage1_batch(ds, groups[k:k + batch_maps]) for k in range(0, len(groups), batch_maps))
    return evaluation.patch_reconstruction(model, variables, parts, mean_patch(), batch_maps)


def _stage2_eval(model, ds: Dataset, k: int, embeddings, variables):
    # From the run's frozen embeddings (the same every epoch: stage 2 trains no e_m).
    ev = evaluation.one_step_mae(model, variables, ds.test, embeddings=embeddings())
    if k > 1:
        ev["rollout"] = evaluation.open_loop_mae(model, variables, ds.test, k)
    return ev


def _all_embeddings(model, variables, ds: Dataset):
    heights = ds.arrays["map_heights"]
    return jnp.concatenate([embed_maps(model, variables, jnp.asarray(np.asarray(heights[k:k + 256])))
                            for k in range(0, len(heights), 256)])


def _task(model: tal.TAL, variables, ds: Dataset, cfg: TrainConfig) -> loop.Task:
    """The stage's step, batches and evaluation."""
    from taljax import train as api            # looked up per call: a test may wrap the step

    trained = tal.STAGE1 if cfg.stage == "tal" else tal.STAGE2
    frozen = {"params": {k: v for k, v in variables["params"].items() if k not in trained},
              "batch_stats": variables["batch_stats"], "norm": variables["norm"]}
    common = {"step": api.train_step, "model": model, "frozen": frozen, "join": _join}
    if cfg.stage == "tal":
        groups = B.patch_groups(ds.train)
        mean_patch = functools.cache(lambda: B.mean_train_patch(ds))
        return loop.Task(n_items=len(groups), batch=lambda sel: B.stage1_batch(ds, groups[sel]),
                         evaluate=functools.partial(_stage1_eval, model, ds, mean_patch), **common)
    aux = functools.cache(functools.partial(_all_embeddings, model, variables, ds))   # made once a run
    evaluate = functools.partial(_stage2_eval, model, ds, cfg.rollout_steps, aux)
    if cfg.rollout_steps > 1:
        starts = approach_repeated(ds, ds.train.sequence_starts(cfg.rollout_steps), cfg.approach_repeats)
        return loop.Task(n_items=len(starts), batch=lambda sel: B.rollout_batch(ds, starts[sel], cfg.rollout_steps),
                         evaluate=evaluate, aux=aux, **common)
    trans = ds.train.transitions
    trans = trans[approach_repeated(ds, np.asarray(ds.arrays["trans_tick"])[trans], cfg.approach_repeats,
                                    index=True)]
    return loop.Task(n_items=len(trans), batch=lambda sel: B.stage2_batch(ds.train, trans[sel], frozen["norm"]),
                     evaluate=evaluate, aux=aux, **common)


def approach_repeated(ds: Dataset, ticks: np.ndarray, repeats: int, index: bool = False) -> np.ndarray:
    """``ticks`` with each one in the approach to a trial's failure (the :data:`APPROACH_S`
    before a stall or rollover starts, :func:`taljax.train.failure.tick_labels` with
    ``stalled`` False) ``repeats`` times, the others once; with ``index``, the positions
    in ``ticks`` of that sequence instead. ``repeats`` 1: ``ticks`` as they are (no trial
    events read). Refuses (:class:`TrainError`) a data set with no such tick."""
    pos = np.arange(len(ticks))
    if repeats > 1:
        from taljax.dataset.trials import trial_events
        from taljax.train import failure

        try:
            labels = failure.tick_labels(ds, trial_events(ds), APPROACH_S, stalled=False)
        except DatasetError as e:
            raise TrainError(str(e)) from None
        near = pos[labels[ticks] == 1]
        if not len(near):
            raise TrainError(f"{ds.path}: approach repeats {repeats} need trial bags with a stall or rollover "
                             f"(taljax navigate --bags); none of its training ticks is in such an approach")
        pos = np.concatenate([pos] + [near] * (repeats - 1))
    return pos if index else ticks[pos]


def train(data: str, out: str, stage: str = "tal", preset: str | None = None, tal_run: str | None = None,
          cfg: TrainConfig | None = None, resume: bool = False, show_progress: bool = True,
          devices: int | None = None, init: str | None = None, overwrite: bool = False,
          map_branch: int | None = None, prune: bool = False) -> dict:
    """Train one stage; writes ``out/checkpoint.msgpack`` and ``out/metrics.json``; returns the metrics.

    Stage ``kd`` starts from the stage-1 checkpoint in ``tal_run`` (from a stage-2 one, its
    heads too: fine-tuning). Stage ``tal`` starts from fresh weights of ``preset`` (default
    "fast"), or with ``init`` (a TAL run or checkpoint) from that model's weights, preset and
    normalisation, with a fresh optimiser and schedule: more training of a finished run.
    ``devices``: train on the first N of ``jax.devices()`` (default: all of them).
    ``map_branch`` (stage ``kd`` only): start fresh stage-2 layers whose map branch is that
    wide (``TALConfig.map_branch[0]``, 128 in the presets) instead of ``tal_run``'s; stage 1
    stays frozen as it is. A narrower branch is a cheaper planning step. With ``prune``,
    ``tal_run``'s own stage-2 layers are kept instead, the map branch cut to its
    ``map_branch`` most important units (:func:`_pruned_stage2`): trained heads to start from.

    Outputs (:func:`taljax.train.runs.check_output`): ``out`` must not be or contain an
    input (``tal_run``, ``init``, ``data``), and must not already hold a run, unless
    ``resume`` (continue it) or ``overwrite`` (replace it; only a directory of a run's files
    is replaced). With ``overwrite`` the old run's files stay as they were until this run
    writes its first checkpoint (an interrupt or a NaN before then leaves the old run
    intact); that first checkpoint replaces the old one and removes the old metrics.
    Checkpoints and resume: :func:`taljax.train.loop.fit`.

    ``resume`` continues the run in ``out`` with the settings it was trained with:
    ``cfg=None`` takes them (to the end of the schedule), a given ``cfg`` must equal them in
    every field but ``max_steps`` and ``checkpoint_every``, and ``data``, ``preset`` (stage
    1, if given) and ``tal_run`` (stage 2, if given and recorded) must be the run's; else a
    :class:`TrainError` lists what differs.
    """
    with runs.writing(out):
        return _train(data, out, stage, preset, tal_run, cfg, resume, show_progress, devices, init, overwrite,
                      map_branch, prune)


def _train(data, out, stage, preset, tal_run, cfg, resume, show_progress, devices, init, overwrite, map_branch,
           prune) -> dict:
    _check_call(data, out, stage, tal_run, init, resume, overwrite, map_branch, prune)
    if cfg is None:
        cfg = dataclasses.replace(runs.recorded_config(out), max_steps=None) if resume else TrainConfig(stage=stage)
    cfg = dataclasses.replace(cfg, stage=stage)
    mesh = loop.mesh(devices)
    cfg.validate(mesh.devices.size)
    ds = Dataset.load(data)
    provenance = {"data": os.path.abspath(data), "sources": [s["sha256"] for s in ds.manifest["sources"]],
                  "transitions_train": len(ds.train), "patches_train": int(len(ds.train.patches))}
    config, variables, meta, train_state = _start(ds, out, stage, cfg, provenance, preset, tal_run, init, resume,
                                                  map_branch, prune)
    try:
        ckpt.check_dataset(config, ds.manifest)
    except ckpt.CheckpointError as e:
        raise TrainError(str(e)) from None
    model = tal.TAL(config)
    variables = jax.tree_util.tree_map(jnp.asarray, variables)
    task = _task(model, variables, ds, cfg)
    trained = tal.STAGE1 if stage == "tal" else tal.STAGE2
    state, step0 = loop.start_state({k: variables["params"][k] for k in trained}, variables["batch_stats"],
                                    train_state)
    run = loop.Run(out, cfg, config, meta, provenance, key="stage1" if stage == "tal" else "stage2", stage=stage,
                   label=f"stage {stage} ({config.preset})", resume=resume, overwrite=overwrite,
                   preset=config.preset)
    return loop.fit(run, task, state, mesh, step0, meta.get("history", []) if resume else [], show_progress)
