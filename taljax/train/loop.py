"""The one training loop, :func:`fit`, that both TAL stages and every baseline run.

A run is a :class:`Task` (the jitted step, the untrained variables, how to make a batch and
how to evaluate) and a :class:`Run` (where it is written and what its checkpoints record).
:func:`fit` shards each batch over a 1-D device mesh (the batch axis split, everything else
replicated; more devices or hosts need no code change), stops on a non-finite loss at any
step, checkpoints the exact resume state every ``cfg.checkpoint_every`` steps inside an
epoch and at every epoch end (the latter with the test evaluation), resumes bitwise, and
writes ``metrics.json`` when the run ends. Batch order is a pure function of ``(seed,
epoch)`` (:func:`taljax.train.batches.epoch_order`).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from taljax import checkpoint as ckpt
from taljax import distributed, optim
from taljax.train import runs
from taljax.train.batches import epoch_order
from taljax.train.config import NonFiniteLoss, TrainError, step_config
from taljax.train.losses import TrainState


@dataclasses.dataclass(frozen=True)
class Task:
    """What a run trains.

    ``step(state, frozen, batch, aux, model, cfg, total_steps) -> (state, metrics)`` is the
    jitted step (:mod:`taljax.train.losses`); ``frozen`` the untrained variables; ``aux()``
    the per-run constant arrays every step reads (stage 2's map embeddings), made only once
    the run is known to need steps; ``batch(sel)`` the host batch of the sorted item
    indices ``sel``; ``evaluate(variables)`` the test metrics; ``join(frozen, state)`` the
    model's full variables.
    """

    step: Callable
    model: Any
    frozen: dict
    n_items: int
    batch: Callable[[np.ndarray], Any]
    evaluate: Callable[[dict], dict]
    join: Callable[[dict, TrainState], dict]
    aux: Callable[[], Any] = lambda: jnp.zeros((1,))


@dataclasses.dataclass(frozen=True)
class Run:
    """Where a run is written and what its checkpoints record: ``cfg`` (a
    :class:`TrainConfig` or :class:`BaselineConfig`), the model ``config``, ``meta`` carried
    into every checkpoint, the data ``provenance``, ``key`` the entry of the test metrics
    (``stage1``, ``stage2`` or, for a baseline, ``test``), ``stage`` and the progress label."""

    out: str
    cfg: Any
    config: Any
    meta: dict
    provenance: dict
    key: str
    stage: str
    label: str
    resume: bool = False
    overwrite: bool = False
    preset: str | None = None

    @property
    def checkpoint(self) -> str:
        return os.path.join(self.out, runs.CHECKPOINT)


def mesh(devices: int | None = None) -> Mesh:
    """A 1-D ``("data",)`` mesh over the first ``devices`` of ``jax.devices()`` (default: all)."""
    avail = jax.devices()
    n = len(avail) if devices is None else devices
    if not 1 <= n <= len(avail):
        raise TrainError(f"cannot train on {n} device(s): {len(avail)} visible")
    return Mesh(np.array(avail[:n]), ("data",))


@functools.partial(jax.jit, static_argnums=0)
def init_variables(model, key: jax.Array) -> dict:
    """``model.init(key)`` as one compiled program: bitwise the op-by-op initialisation's
    values (the same threefry draws and initialiser arithmetic), without its hundred or
    more small compiles, each of which costs a fresh process ~0.1 s (TAL: 22 s op by op,
    11 s compiled; the explicit-patch baseline's 6 s op by op, and its whole test fixture's
    training 8.2 s before, 3.8 s after). ``model`` is a frozen,
    hashable model object: the static argument."""
    return model.init(key)


def start_state(params: dict, batch_stats: dict, train_state: dict | None = None) -> tuple[TrainState, int]:
    """``(state, step)``: a fresh optimiser at step 0, or a checkpoint's resume state."""
    if train_state is None:
        return TrainState(params, optim.adam_init(params), batch_stats), 0
    opt = optim.AdamState(jnp.asarray(train_state["count"], jnp.int32),
                          jax.tree_util.tree_map(jnp.asarray, train_state["mu"]),
                          jax.tree_util.tree_map(jnp.asarray, train_state["nu"]))
    return TrainState(params, opt, batch_stats), int(train_state["count"])


def _nonfinite(loss: float, step: int, kept: str | None, old_run: str | None) -> str:
    if kept is not None:
        return f"loss became {loss} at step {step}; stopped, the last good checkpoint is kept in {kept}"
    if old_run is not None and any(os.path.lexists(os.path.join(old_run, f)) for f in runs.RUN_FILES):
        return f"loss became {loss} at step {step}; stopped before any checkpoint, {old_run} still holds the old run"
    return f"loss became {loss} at step {step}; stopped before any checkpoint"


class _Writer:
    """Checkpoints of one call of :func:`fit`. Once this call's first checkpoint is in
    place (even if an interrupt came just after the rename), the old metrics (of the run
    overwritten, or of this run's last call) describe other weights: they go, before the
    interrupt propagates."""

    def __init__(self, run: Run, task: Task, n_dev: int):
        self.run, self.task, self.n_dev = run, task, n_dev
        self.wrote = False

    def save(self, state: TrainState, frozen, step: int, history: list, metrics_now: dict) -> None:
        if not distributed.is_writer():         # over several processes, process 0 alone writes
            return
        r = self.run
        v = jax.device_get(self.task.join(frozen, state))
        m = {**r.meta, "stage": r.stage, "provenance": r.provenance, "train_config": dataclasses.asdict(r.cfg),
             "devices": self.n_dev, "history": history, "steps": step, **metrics_now}
        ts = {"count": np.asarray(state.opt.count), "mu": jax.device_get(state.opt.mu),
              "nu": jax.device_get(state.opt.nu)}
        before = runs.file_id(r.checkpoint)
        try:
            ckpt.save(r.checkpoint, r.config, v, m, ts)
        finally:
            if not self.wrote and runs.file_id(r.checkpoint) != before:
                runs.clear_stale(r.out)
                self.wrote = True


def _schedule(cfg, n_items: int) -> tuple[int, int, int]:
    """``(steps per epoch, last step, schedule length)``. The schedule spans the configured
    epochs; ``max_steps`` only stops early, so a run cut short and resumed follows the same
    learning-rate curve as one that never stopped."""
    per_epoch = n_items // cfg.per_batch
    if per_epoch < 1:
        raise TrainError(f"the train split is smaller than one batch ({n_items} items)")
    total = cfg.epochs * per_epoch if cfg.max_steps is None else min(cfg.max_steps, cfg.epochs * per_epoch)
    return per_epoch, total, max(cfg.epochs * per_epoch, cfg.warmup_steps + 1)


def fit(run: Run, task: Task, state: TrainState, mesh_: Mesh, step0: int = 0, history: list | None = None,
        show_progress: bool = True) -> dict:
    """Train ``task`` from ``state`` at step ``step0`` (a resume's, with its ``history``) to
    the end of the schedule (or ``cfg.max_steps``); returns the run's metrics, also written
    to ``out/metrics.json``. A run already at its last step is left as it is (no file
    written) and its metrics returned with ``"already_complete": True``. A non-finite loss
    raises :class:`NonFiniteLoss` and keeps the last good checkpoint; an interrupt
    propagates and leaves the last complete checkpoint."""
    per_epoch, total, schedule_len = _schedule(run.cfg, task.n_items)
    history = list(history or [])
    n_dev = mesh_.devices.size
    if run.resume:
        distributed.same_everywhere(step0, "the step to resume from")
    if step0 > total:
        raise TrainError(f"--resume: {run.out} is at step {step0}, past this call's last step {total} "
                         f"(--max-steps {run.cfg.max_steps})")
    if run.resume and step0 == total:               # nothing to train: leave every file as it is
        return runs.stored_result(run.out, run.checkpoint, run.meta, run.key, run.preset, n_dev)
    # A resumed run's test metrics of its last epoch end describe older weights than the
    # checkpoints to come inside an epoch; epoch ends write them anew.
    run = dataclasses.replace(run, meta={k: v for k, v in run.meta.items() if k != run.key})
    repl = NamedSharding(mesh_, PartitionSpec())
    shard = NamedSharding(mesh_, PartitionSpec("data"))
    # Over several processes (taljax.distributed) the mesh spans all their devices: each
    # puts only its own rows of every batch, and process 0 alone writes.
    state = distributed.put_replicated(state, repl)
    frozen = distributed.put_replicated(task.frozen, repl)
    aux = distributed.put_replicated(task.aux(), repl)
    rows = distributed.local_rows(run.cfg.per_batch, mesh_)
    writes = distributed.is_writer()
    if writes:
        runs.make_out(run.out)
    writer = _Writer(run, task, n_dev)
    step_cfg = step_config(run.cfg)
    from tqdm import tqdm

    bar = tqdm(total=total, initial=step0, unit="step", desc=run.label, disable=not show_progress or not writes,
               dynamic_ncols=True)
    step, t_last, seen, metrics_now = step0, time.perf_counter(), 0, {}
    if step < total:
        bar.set_postfix_str("compiling the train step")   # the first step's seconds are XLA's, not a hang
    try:
        while step < total:
            epoch, offset = divmod(step, per_epoch)
            order = epoch_order(task.n_items, run.cfg.seed, epoch)
            for b in range(offset, per_epoch):
                if step >= total:
                    break
                sel = np.sort(order[b * run.cfg.per_batch:(b + 1) * run.cfg.per_batch])[rows]
                batch = distributed.put_batch(task.batch(sel), shard, run.cfg.per_batch)
                state, m = task.step(state, frozen, batch, aux, task.model, step_cfg, schedule_len)
                loss = float(m["loss"])
                if not math.isfinite(loss):
                    kept = run.checkpoint if writer.wrote or run.resume else None
                    raise NonFiniteLoss(_nonfinite(loss, step + 1, kept, run.out if run.overwrite else None))
                step += 1
                seen += run.cfg.per_batch
                now = time.perf_counter()
                if now - t_last > 1.0 or step == step0 + 1:
                    bar.set_postfix(loss=f"{loss:.4f}", items_per_s=f"{seen / (now - t_last):.0f}")
                    t_last, seen = now, 0
                bar.update()
                # Inside an epoch: the resume state only (the epoch end below evaluates).
                if step % run.cfg.checkpoint_every == 0 and b + 1 < per_epoch and step < total:
                    writer.save(state, frozen, step, history, {})
            # End of an epoch (or of the run): evaluate on the test split and checkpoint.
            ev = task.evaluate(distributed.local(task.join(frozen, state)))
            history.append({"step": step, "epoch": step / per_epoch, "train_loss": loss, "test": ev})
            metrics_now = {run.key: ev}
            writer.save(state, frozen, step, history, metrics_now)
    finally:
        bar.close()
    result = {"checkpoint": run.checkpoint, "stage": run.stage, "preset": run.preset, "steps": step,
              "devices": n_dev, "test": runs.result_test(run.key, metrics_now.get(run.key, {})), "history": history}
    if writes:
        runs.write_metrics(run.out, result)
    return result
