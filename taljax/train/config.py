"""Training settings and errors: frozen dataclasses (``jit`` static arguments), no JAX import,
so the CLI reads its defaults from here without loading JAX for ``--help``.

Defaults are the settings the shipped checkpoints and the documented commands were
trained with (``taljax/checkpoints/*.json``): epochs per stage or model
(:data:`DEFAULT_EPOCHS`), batch 256 transitions or 16 maps, peak learning rate 1e-3.
"""

from __future__ import annotations

import dataclasses

STAGES = ("tal", "kd")
BASELINES = ("wmvct", "explicit", "bc")
BC_HEADS = ("mean", "bins")              # taljax.models.bc.HEADS (this module imports no JAX)
BC_DEMOS = ("hindsight", "trials")       # taljax.train.batches.BC_DEMOS
DOFS = ("x", "y", "z", "roll", "pitch", "yaw")
# Epochs when none are given: TAL's stage 1 and stage 2, and each baseline.
DEFAULT_EPOCHS = {"tal": 4, "kd": 60, "wmvct": 30, "explicit": 60, "bc": 30}
# Settings a resume may change: where to stop and how often to save (neither changes a step).
RESUME_MAY_CHANGE = ("max_steps", "checkpoint_every")
# Steps between the checkpoints inside an epoch (the exact resume state, no test
# evaluation; that stays at epoch ends), so an interrupt loses at most this many steps.
# A save of the fast preset costs ~20 ms (stage 1, 9 MiB) / ~10 ms (stage 2, 6 MiB) on
# a 2-core CPU; at 200 steps that is one save per ~66 s of stage 1 (330 ms steps) and
# per ~3 s of stage 2 (15 ms steps): under 0.5 % of the training time either way.
CHECKPOINT_EVERY = 200
# s: the approach to a failure that TrainConfig.approach_repeats weights, the planner's
# horizon (20 steps of 0.1 s): a rollout started there ends in the stall.
APPROACH_S = 2.0


class TrainError(RuntimeError):
    """Training cannot go on (bad input, or a non-finite loss); the message says why."""


class NonFiniteLoss(TrainError):
    """The loss became NaN or infinite; the last good checkpoint is kept."""


@dataclasses.dataclass(frozen=True)
class _Schedule:
    """The settings every trainer shares: epochs, batch, the optimiser's schedule, checkpoints."""

    epochs: int | None = None        # None: the stage's or model's default (DEFAULT_EPOCHS)
    max_steps: int | None = None
    batch_size: int = 256            # transitions (or examples) per batch
    lr: float = 1e-3
    warmup_steps: int = 100
    final_lr_fraction: float = 0.05
    clip_norm: float = 1.0
    weight_decay: float = 0.0
    seed: int = 0
    checkpoint_every: int = CHECKPOINT_EVERY

    def _check(self, per: int, n_devices: int) -> None:
        if self.epochs is None or self.epochs < 1 or (self.max_steps is not None and self.max_steps < 1):
            raise TrainError("epochs and max steps must be >= 1")
        if self.checkpoint_every < 1:
            raise TrainError(f"checkpoint every must be >= 1 steps, got {self.checkpoint_every}")
        if per % n_devices:
            raise TrainError(f"batch of {per} does not split over {n_devices} devices")

    @property
    def per_batch(self) -> int:
        """Items per batch."""
        return self.batch_size


@dataclasses.dataclass(frozen=True)
class TrainConfig(_Schedule):
    """Static training configuration of one TAL stage (``epochs=None``: the stage's default)."""

    stage: str = "tal"
    maps_per_batch: int = 16         # stage 1: maps per batch (each with all its patches)
    # Stage 2 loss on the normalised residual: "huber" (delta 1) is robust to the heavy
    # tails of rock driving (drops, rollovers) and tracks the mean absolute error the
    # experiments report; "mse" is the plain alternative. Stage 1 is always MSE (the paper).
    kd_loss: str = "huber"
    # Stage 2 only: 1 = the paper's one-step loss; K > 1 = K-step open-loop rollouts.
    rollout_steps: int = 1
    # Stage 2 only: each transition (or rollout start) of a trial bag's approach to a
    # failure, the APPROACH_S before a stall or rollover starts (taljax.train.failure:
    # tick_labels with stalled False), this many times an epoch; 1: as any other.
    approach_repeats: int = 1

    def __post_init__(self):
        if self.epochs is None and self.stage in DEFAULT_EPOCHS:
            object.__setattr__(self, "epochs", DEFAULT_EPOCHS[self.stage])

    def validate(self, n_devices: int) -> None:
        if self.stage not in STAGES:
            raise TrainError(f"unknown stage {self.stage!r}; choose from {', '.join(STAGES)}")
        if self.rollout_steps < 1:
            raise TrainError(f"rollout steps must be >= 1, got {self.rollout_steps}")
        if isinstance(self.approach_repeats, bool) or not isinstance(self.approach_repeats, int) \
                or self.approach_repeats < 1:
            raise TrainError(f"approach repeats must be an integer >= 1, got {self.approach_repeats!r}")
        if self.stage == "tal" and self.approach_repeats != 1:
            raise TrainError("approach repeats are a stage-2 (kd) setting; stage 1 reconstructs patches")
        if self.stage == "tal" and self.rollout_steps != 1:
            raise TrainError("rollout steps are a stage-2 (kd) setting; stage 1 reconstructs patches")
        if self.kd_loss not in ("huber", "mse"):
            raise TrainError(f"unknown stage-2 loss {self.kd_loss!r}; choose huber or mse")
        self._check(self.per_batch, n_devices)

    @property
    def per_batch(self) -> int:
        """Items per batch: maps (stage 1) or transitions / rollouts (stage 2)."""
        return self.maps_per_batch if self.stage == "tal" else self.batch_size


@dataclasses.dataclass(frozen=True)
class BaselineConfig(_Schedule):
    """Static training configuration of a baseline (one stage, on transitions or, for the
    behaviour-cloning policy, on its demonstrations). ``epochs=None``: the model's default,
    filled in by :meth:`for_model`. ``bc_head`` and ``bc_demos``: the policy's head
    (:data:`taljax.models.bc.HEADS`) and what it learns from
    (:func:`taljax.train.batches.bc_demonstrations`); the behaviour-cloning policy only."""

    bc_head: str = "mean"
    bc_demos: str = "hindsight"

    def for_model(self, kind: str) -> BaselineConfig:
        """This config with the default epochs of baseline ``kind`` where none are given."""
        if kind not in BASELINES:
            raise TrainError(f"unknown baseline {kind!r}; choose from {', '.join(BASELINES)}")
        return self if self.epochs is not None else dataclasses.replace(self, epochs=DEFAULT_EPOCHS[kind])

    def validate(self, n_devices: int = 1) -> None:
        if self.batch_size < 1:
            raise TrainError("epochs and batch size must be >= 1")
        if self.bc_head not in BC_HEADS:
            raise TrainError(f"unknown policy head {self.bc_head!r}; choose from {', '.join(BC_HEADS)}")
        if self.bc_demos not in BC_DEMOS:
            raise TrainError(f"unknown demonstrations {self.bc_demos!r}; choose from {', '.join(BC_DEMOS)}")
        self._check(self.batch_size, n_devices)


@dataclasses.dataclass(frozen=True)
class FailureConfig(_Schedule):
    """Static training configuration of TAL's failure head (:mod:`taljax.train.failure`):
    ``within_s`` (s) how soon a failure counts, ``stuck_window_s`` (s) the stuck monitor's
    window for bags that do not record the one their trial ran with (a stuck robot stalled
    that long before the event: :class:`taljax.sim.driver.MonitorConfig`), ``stalled`` whether the ticks from a failure's
    start on count as failures (False: left out, the approach alone), ``motion`` whether the
    head also reads the state's last increment (``TALConfig.failure_motion``), ``offsets`` (ticks)
    how far ahead of each
    anchor tick its map is queried, ``margin`` (m) how far inside the map's edge a query
    pose must lie, ``hidden`` the head's width. One epoch is a pass over every example
    (about five per tick, one per offset)."""

    epochs: int | None = 10
    batch_size: int = 512
    within_s: float = 2.0
    stuck_window_s: float = 5.0
    stalled: bool = True
    motion: bool = False
    offsets: tuple[int, ...] = (0, 5, 10, 15, 20)
    margin: float = 0.15
    hidden: int = 32

    def validate(self, n_devices: int = 1) -> None:
        if self.batch_size < 1:
            raise TrainError(f"batch size must be >= 1, got {self.batch_size}")
        for f in ("stalled", "motion"):
            if not isinstance(getattr(self, f), bool):
                raise TrainError(f"{f} must be True or False, got {getattr(self, f)!r}")
        for f in ("within_s", "stuck_window_s"):
            v = getattr(self, f)
            if not (v >= 0 and v < float("inf")):
                raise TrainError(f"{f.replace('_s', '').replace('_', ' ')} must be a finite number of seconds >= 0, "
                                 f"got {v}")
        if not self.offsets or any(not isinstance(k, int) or isinstance(k, bool) or k < 0 for k in self.offsets) \
                or len(set(self.offsets)) != len(self.offsets):
            raise TrainError(f"offsets must be distinct ticks >= 0, at least one, got {self.offsets}")
        if not self.margin >= 0:
            raise TrainError(f"margin must be >= 0 m, got {self.margin}")
        if self.hidden < 1:
            raise TrainError(f"the failure head's width must be >= 1, got {self.hidden}")
        self._check(self.batch_size, n_devices)


def step_config(cfg):
    """``cfg`` as the jitted step sees it: where to stop and how often to save do not change
    a step, so a cut run, its resume and an uninterrupted run share one compilation."""
    return dataclasses.replace(cfg, max_steps=None, checkpoint_every=CHECKPOINT_EVERY)


def config_of(cls, saved: dict):
    """``cls`` from a recorded ``train_config``: fields a newer taljax recorded and this one
    lacks are dropped; fields an older one did not record take their defaults."""
    names = {f.name for f in dataclasses.fields(cls)}
    return cls(**{k: v for k, v in saved.items() if k in names})
