"""Training with the hand-written optimiser (:mod:`taljax.optim`), one module per part:

* :mod:`.config`: :class:`TrainConfig`, :class:`BaselineConfig`, the errors (no JAX: the
  CLI reads its defaults from here);
* :mod:`.losses`: the losses and the jitted steps (the jit boundaries);
* :mod:`.batches`: host-side batches (:class:`PatchBatch`, :class:`TransitionBatch`);
* :mod:`.runs`: where a run is written, what a resume must match;
* :mod:`.loop`: :func:`fit`, the one loop (device mesh, NaN stop at every step,
  checkpoints, exact resume) that every trainer runs;
* :mod:`.tal`, :mod:`.baselines`: the trainers, :func:`train` (TAL's two stages) and
  :func:`train_baseline` (WMVCT, explicit patch, behaviour cloning).

Test metrics come from :mod:`taljax.evaluation`. Everything but the configs loads on first
use (``taljax.train.train`` imports JAX; ``taljax.train.TrainConfig`` does not).
"""

from __future__ import annotations

import importlib

from taljax.train.config import (BASELINES, DEFAULT_EPOCHS, DOFS, RESUME_MAY_CHANGE, STAGES, BaselineConfig,
                                 FailureConfig, NonFiniteLoss, TrainConfig, TrainError)

_LAZY = {
    "taljax.train.losses": ("ROLLOUT_SCALE", "TrainState", "baseline_step", "bc_loss", "embed_maps", "explicit_loss",
                            "huber", "rollout_errors", "rollout_loss", "rollout_states", "stage1_loss", "stage2_loss",
                            "train_step", "wmvct_loss"),
    "taljax.train.batches": ("PatchBatch", "TransitionBatch", "bc_examples", "epoch_order", "mean_train_patch",
                             "patch_groups", "residual_stats", "residual_target", "rollout_batch", "stage1_batch",
                             "stage2_batch", "transition_inputs", "explicit_arrays", "wmvct_arrays"),
    "taljax.train.runs": ("CHECKPOINT", "METRICS", "RUN_FILES", "check_output", "recorded_config",
                          "resume_differences"),
    "taljax.train.loop": ("Run", "Task", "fit"),
    "taljax.train.tal": ("train",),
    "taljax.train.baselines": ("train_baseline",),
    "taljax.train.failure": ("train_failure",),
}
_WHERE = {name: mod for mod, names in _LAZY.items() for name in names}


def __getattr__(name: str):
    if name not in _WHERE:
        raise AttributeError(f"module 'taljax.train' has no attribute {name!r}")
    value = getattr(importlib.import_module(_WHERE[name]), name)
    globals()[name] = value                      # once: later look-ups (and monkeypatches) see it
    return value


def __dir__():
    return sorted(set(globals()) | set(_WHERE))


__all__ = ["BASELINES", "DEFAULT_EPOCHS", "DOFS", "RESUME_MAY_CHANGE", "STAGES", "BaselineConfig",
           "FailureConfig", "NonFiniteLoss", "TrainConfig", "TrainError", *sorted(_WHERE)]
