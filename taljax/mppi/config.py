"""The planner's static configuration, :class:`MPPIConfig`, and what it must be before
anything is traced: its fields' types and ranges and the size budget of one plan
(:func:`plan_bytes`, :func:`check_budget`), checked once per distinct config
(:func:`_validated`)."""

from __future__ import annotations

import dataclasses
import functools
import os
from typing import Callable

import numpy as np

from taljax.robot import VehicleParams


V4W = VehicleParams()   # the robot the default probes are sized for


@dataclasses.dataclass(frozen=True)
class MPPIConfig:
    """Static planner configuration (hashable; a ``jit`` static argument)."""

    samples: int = 400
    horizon: int = 20
    dt: float = 0.1                                   # s per step (the models' tick)
    noise_sigma: tuple[float, float] = (0.2, 0.5)     # throttle, steering
    temperature: float = 0.1                          # lambda
    u_min: tuple[float, float] = (-1.0, -1.0)
    u_max: tuple[float, float] = (1.0, 1.0)
    iterations: int = 1
    pure_noise: float = 0.01                          # fraction of samples around zero
    control_cost: float = 0.0                         # gamma
    smoothing: int = 1                                # moving-average width (1: off)
    tail: str = "repeat"                              # warm-start tail fill: "repeat" | "zero"
    goal_weight: float = 5.0
    goal_scale: float = 1.0                           # m: least goal-distance normaliser
    roll_weight: float = 2.0
    pitch_weight: float = 1.0
    tilt_threshold: float = 0.17                      # rad
    map_weight: float = 100.0
    obstacle_weight: float = 20.0
    obstacle_rise: float = 0.1                        # m: a rise ahead the wheels cannot climb
    obstacle_ahead: float = 0.5                       # m: probe ahead (bumper 0.26 m + room to turn)
    map_length: float = 2.88                          # m: side of the robot-centric map
    map_margin: float = 0.15                          # m
    belly_weight: float = 0.0                         # high-centring term (0: off)
    belly_clearance: float = 0.06                     # m: terrain under the chassis above its wheels' ground
    wheelbase: float = V4W.wheelbase                  # m: the belly probe's wheel contacts (the
    track: float = V4W.track                          # m: robot's, taljax.robot.VehicleParams)
    map_tilt: bool = False                            # tilt terms on max(model, ground under wheels)
    stall_weight: float = 0.0                         # predicted-stall term (0: off)
    stall_progress: float = 0.15                      # m: less planar progress over the horizon is a stall
    # The failure head's term (0: off): each step pays failure_weight times the model's
    # probability of a stall or rollover soon after its state (TAL with a failure head:
    # taljax.models.tal.FailureHead; a model without one is refused).
    failure_weight: float = 0.0
    # The model's cost-to-go over the map in place of the straight-line goal distance
    # (taljax.mppi.guide): a coarse grid of guide_cells x guide_cells (0: off), probes of
    # guide_steps at guide_throttle, edges guide_scale of terrain cost longer per length,
    # a stalled probe's edge at most 1 / guide_min_ratio as long.
    guide_cells: int = 0
    guide_steps: int = 5
    guide_throttle: float = 0.6
    guide_scale: float = 10.0
    guide_min_ratio: float = 0.1
    terminal_weight: float = 5.0
    running_cost: Callable | None = None
    terminal_cost: Callable | None = None
    unroll: int | bool = 1                            # lax.scan unroll of the horizon loop
    # PlanInfo's trajectories (rollouts, nominal, chosen: what the view, recorded plans and
    # the ROS 1 node's path show). False leaves them None: the rollout loop stores no
    # [K, H, 6] poses and the updated sequence is not rolled out; everything else the same.
    trajectories: bool = True

    def __post_init__(self):
        # Sequences given as lists (from JSON, a CLI) would make the config unhashable, and
        # so unusable as a static jit argument: store them as tuples, their numbers as
        # floats. Anything else stays as given, for validate() to name.
        for f in ("noise_sigma", "u_min", "u_max"):
            v = getattr(self, f)
            if hasattr(v, "__iter__") and not isinstance(v, (str, bytes)):
                object.__setattr__(self, f, tuple(_as_float(x) for x in v))
        # The fields' types, for the cache of validated configs (not a field: equality and
        # hashing ignore it): a config equal to a valid one can still be invalid, as
        # horizon=3.0 == 3 and iterations=True == 1 hash alike.
        object.__setattr__(self, "_types", tuple(type(getattr(self, f.name)) for f in dataclasses.fields(self)))

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first field out of range (one line).

        Types first, so that no comparison below (nor jax, later) meets a wrong one:
        ``samples``, ``horizon``, ``iterations``, ``smoothing`` are integers (not bool, not
        float: they are array shapes and loop lengths); ``unroll`` an integer >= 1 or a
        bool; every other number a finite real (a NaN weight or noise turns every cost or
        control NaN, an infinite one every cost). Ranges, per field:

        * ``dt``, ``map_length``, ``temperature``, ``goal_scale`` (the goal distance's
          least normaliser: 0 divides by zero at the goal), ``wheelbase``, ``track``
          (the ground tilt's divisors): > 0;
        * the weights (``goal_weight``, ``roll_weight``, ``pitch_weight``, ``map_weight``,
          ``obstacle_weight``, ``belly_weight``, ``stall_weight``, ``failure_weight``,
          ``terminal_weight``, ``control_cost``):
          >= 0: each term is a penalty, and a negative weight would reward what it
          penalises (driving away from the goal, tilting, leaving the map);
        * the thresholds and probe distances (``tilt_threshold`` rad, ``obstacle_rise``,
          ``obstacle_ahead``, ``belly_clearance``, ``stall_progress`` m): >= 0: below 0
          flat ground counts as tilted, blocked or high-centring, the probe looks behind
          the robot, or nothing is a stall;
        * ``map_margin`` in ``[0, map_length / 2)``: at half the map every pose is outside;
        * the guide (:mod:`taljax.mppi.guide`): ``guide_cells`` 0 (off) or >= 2,
          ``guide_steps`` >= 1, ``guide_throttle`` in ``(0, u_max[0]]`` (with the guide on),
          ``guide_scale`` > 0,
          ``guide_min_ratio`` in ``(0, 1]``;
        * ``noise_sigma`` >= 0, ``u_min < u_max``, ``pure_noise`` in ``[0, 1)``;
        * the size budget: :func:`plan_bytes` at most :data:`PLAN_MEMORY_LIMIT` and
          ``samples * horizon * iterations`` (plus the guide's probe steps) at most
          :data:`MAX_SAMPLE_STEPS`.
        """
        for f in _INT_FIELDS:
            if not _is_int(getattr(self, f)):
                raise ValueError(f"MPPIConfig.{f} must be an integer, got {getattr(self, f)!r}")
        if not (isinstance(self.unroll, (bool, np.bool_)) or (_is_int(self.unroll) and self.unroll >= 1)):
            raise ValueError(f"MPPIConfig.unroll must be an integer >= 1 or a bool, got {self.unroll!r}")
        for f in ("noise_sigma", "u_min", "u_max"):
            v = getattr(self, f)
            if not isinstance(v, tuple) or len(v) != 2:
                raise ValueError(f"MPPIConfig.{f} needs 2 values (throttle, steering), got {v!r}")
            if not all(_is_real(x) and np.isfinite(x) for x in v):
                raise ValueError(f"MPPIConfig.{f} must be 2 finite numbers (throttle, steering), got {v!r}")
        for f in _FLOAT_FIELDS:
            v = getattr(self, f)
            if not (_is_real(v) and np.isfinite(v)):
                raise ValueError(f"MPPIConfig.{f} must be a finite number, got {v!r}")
        for f in ("samples", "horizon", "iterations"):
            least = 2 if f == "samples" else 1      # one sample has nothing to weigh against
            if getattr(self, f) < least:
                raise ValueError(f"MPPIConfig.{f} must be >= {least}, got {getattr(self, f)}")
        for f in _POSITIVE_FIELDS:
            if not getattr(self, f) > 0:
                raise ValueError(f"MPPIConfig.{f} must be > 0, got {getattr(self, f)}")
        for f in _NON_NEGATIVE_FIELDS:
            if getattr(self, f) < 0:
                raise ValueError(f"MPPIConfig.{f} must be >= 0 ({_NON_NEGATIVE_FIELDS[f]}), got {getattr(self, f)}")
        if not self.map_margin < self.map_length / 2:
            raise ValueError(f"MPPIConfig.map_margin must be < map_length / 2 ({self.map_length / 2:g} m: beyond it "
                             f"every pose is outside the map), got {self.map_margin}")
        if min(self.noise_sigma) < 0:
            raise ValueError(f"MPPIConfig.noise_sigma must be >= 0, got {self.noise_sigma}")
        if any(not lo < hi for lo, hi in zip(self.u_min, self.u_max)):
            raise ValueError(f"MPPIConfig control bounds must have u_min < u_max, got u_min={self.u_min}, "
                             f"u_max={self.u_max}")
        if self.guide_cells == 1 or self.guide_cells < 0:
            raise ValueError(f"MPPIConfig.guide_cells must be 0 (off) or >= 2 (a grid with a border and an inside), "
                             f"got {self.guide_cells}")
        if self.guide_steps < 1:
            raise ValueError(f"MPPIConfig.guide_steps must be >= 1 (a probe's steps), got {self.guide_steps}")
        if self.guide_cells and not 0 < self.guide_throttle <= self.u_max[0]:
            raise ValueError(f"MPPIConfig.guide_throttle must be in (0, u_max throttle {self.u_max[0]:g}] (the "
                             f"probes drive forward), got {self.guide_throttle}")
        if not 0 < self.guide_min_ratio <= 1:
            raise ValueError(f"MPPIConfig.guide_min_ratio must be in (0, 1] (a stalled edge is at most 1 / it as "
                             f"long), got {self.guide_min_ratio}")
        if self.smoothing < 1 or self.smoothing % 2 == 0:
            raise ValueError(f"MPPIConfig.smoothing must be an odd width >= 1, got {self.smoothing}")
        if self.tail not in ("repeat", "zero"):
            raise ValueError(f"MPPIConfig.tail must be 'repeat' or 'zero', got {self.tail!r}")
        for f in ("trajectories", "map_tilt"):
            if not isinstance(getattr(self, f), (bool, np.bool_)):
                raise ValueError(f"MPPIConfig.{f} must be True or False, got {getattr(self, f)!r}")
        for f in ("running_cost", "terminal_cost"):
            if getattr(self, f) is not None and not callable(getattr(self, f)):
                raise ValueError(f"MPPIConfig.{f} must be None or a function, got {getattr(self, f)!r}")
        if not 0 <= self.pure_noise < 1:
            raise ValueError(f"MPPIConfig.pure_noise must be a fraction in [0, 1), got {self.pure_noise}")
        check_budget(self)


def _as_float(x):
    """``x`` as a float where it is a real number (a 0-d array too), else ``x`` itself."""
    if isinstance(x, (bool, np.bool_, str, bytes)):
        return x
    try:
        return float(x)
    except (TypeError, ValueError):
        return x


def _is_int(x) -> bool:
    """A Python or NumPy integer, not a bool (``True`` is an int to Python)."""
    return isinstance(x, (int, np.integer)) and not isinstance(x, (bool, np.bool_))


def _is_real(x) -> bool:
    """A Python or NumPy real number, not a bool."""
    return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, (bool, np.bool_))


_INT_FIELDS = ("samples", "horizon", "iterations", "smoothing", "guide_cells", "guide_steps")
# MPPIConfig's real-valued fields (besides the three pairs), by the range validate() asks.
_POSITIVE_FIELDS = ("dt", "temperature", "goal_scale", "map_length", "wheelbase", "track", "guide_scale")
_NON_NEGATIVE_FIELDS = {
    **{f: "a penalty's weight; a negative one rewards what it penalises" for f in (
        "goal_weight", "roll_weight", "pitch_weight", "map_weight", "obstacle_weight", "belly_weight",
        "stall_weight", "failure_weight", "terminal_weight", "control_cost")},
    "tilt_threshold": "below 0 level ground counts as tilted",
    "obstacle_rise": "below 0 flat ground counts as blocked",
    "obstacle_ahead": "below 0 the probe looks behind the robot",
    "belly_clearance": "below 0 flat ground counts as high-centring",
    "stall_progress": "a distance: below 0 nothing counts as a stall",
    "map_margin": "a margin inside the map's edge",
}
_FLOAT_FIELDS = _POSITIVE_FIELDS + tuple(_NON_NEGATIVE_FIELDS) + ("pure_noise", "guide_throttle", "guide_min_ratio")


# The size budget, checked before anything is traced (MPPIConfig.validate). One plan's
# memory, estimated from the config alone (the model is not known there) with figures
# that hold for every model the planner runs: XLA's own analysis of the compiled plan
# (``_plan.lower(...).compile().memory_analysis()``, temporaries + outputs, CPU, 64 x 64
# map) measured per sample, per sample-step and per extra iteration's sample-step:
# * per sample (the step's working set of one sample, held for all K at once): TAL
#   reference 46 kB (its dense fusion of the 6 x 6 map embedding: the embedding is 6 x 6
#   for every map size), TAL fast and the others under 0.1 kB;
# * per sample-step: TAL fast 325 B (its control branch for every step before the loop,
#   [H, 32, K] float32 = 128 B, and its intermediates; the noise and controls [K, H, 2],
#   the rollouts [K, H, 6] and their transpose, the running costs), the others 100-135 B;
# * per extra iteration and sample-step: 30-40 B (the iteration scan stacks each
#   iteration's controls [K, H, 2] and rollouts [K, H, 6] before the last is taken).
# Each figure below is about 1.5x the largest measured, rounded up to a power of two.
PLAN_BYTES_PER_SAMPLE = 64 * 2 ** 10
PLAN_BYTES_PER_SAMPLE_STEP = 512
PLAN_BYTES_PER_SAMPLE_STEP_ITERATION = 64
# Without an answer from the OS (no sysconf), a small machine's memory: refuse early
# rather than late.
FALLBACK_MEMORY = 8 * 2 ** 30


def physical_memory() -> int:
    """Bytes of memory this process may use: the machine's physical memory
    (``sysconf``), less where a cgroup (a container) limits it; :data:`FALLBACK_MEMORY`
    where the OS does not say."""
    try:
        total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (AttributeError, ValueError, OSError):
        total = 0
    total = total if total > 0 else FALLBACK_MEMORY
    for f in ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory/memory.limit_in_bytes"):
        try:
            with open(f) as fh:
                limit = int(fh.read().strip())    # "max" (no limit) is not an int
        except (OSError, ValueError):
            continue
        if 0 < limit < total:
            total = limit
    return total


# Half the memory: the plan's estimate is conservative, but the process holds more than
# the plan (the model, the simulation, the view) and the machine runs more than this.
PLAN_MEMORY_LIMIT = physical_memory() // 2
# Compute: samples * horizon * iterations model steps a plan. The shipped models took
# 1.5-2.6 us a sample-step on the 2-core development machine (400 x 20 and 2000 x 50, the
# least of 8-30 plans, the machine shared with other work: TAL fast's 400 x 20 in 14.5 ms
# against 6.7 alone), so 2.5e7 of them are about a minute of the slowest: a plan that long
# is no longer planning. 4000 x 100 (4e5) is well inside, the default 400 x 20 is 8000.
# (TAL reference, not shipped, is no real-time planner: 450 us a sample-step there, 3.6 s
# for 400 x 20; this bound is minutes of it, not one.)
MAX_SAMPLE_STEPS = 25_000_000


def plan_bytes(config: MPPIConfig) -> int:
    """A conservative estimate (bytes) of the memory one plan of ``config`` holds, any
    model: ``K * (PLAN_BYTES_PER_SAMPLE + H * (PLAN_BYTES_PER_SAMPLE_STEP + (I - 1) *
    PLAN_BYTES_PER_SAMPLE_STEP_ITERATION))`` for ``K`` samples, ``H`` steps and ``I``
    iterations (the figures' derivation is beside them)."""
    k, h, i = int(config.samples), int(config.horizon), int(config.iterations)
    per_step = PLAN_BYTES_PER_SAMPLE_STEP + (i - 1) * PLAN_BYTES_PER_SAMPLE_STEP_ITERATION
    # The guide's probes (guide_probes) are samples of guide_steps steps, held once.
    probes = guide_probes(config)
    return k * (PLAN_BYTES_PER_SAMPLE + h * per_step) + probes * (PLAN_BYTES_PER_SAMPLE
                                                                 + int(config.guide_steps) * PLAN_BYTES_PER_SAMPLE_STEP)


def guide_probes(config: MPPIConfig) -> int:
    """The guide's probes a plan (:mod:`taljax.mppi.guide`): ``guide_cells^2 * 8``, 0 when off."""
    return int(config.guide_cells) ** 2 * 8


def _gib(n: float) -> str:
    return f"{n / 2 ** 30:.3g} GiB"


def check_budget(config: MPPIConfig, plans: int = 1) -> None:
    """Raise ``ValueError`` if one plan of ``config`` would take more memory than
    :data:`PLAN_MEMORY_LIMIT` (:func:`plan_bytes`; with ``plans`` N, :func:`plan_batch`'s
    N results held together, ``[K, H, 8]`` float32 each) or more model steps than
    :data:`MAX_SAMPLE_STEPS`, saying the estimate, the limit and what to lower."""
    k, h, i = int(config.samples), int(config.horizon), int(config.iterations)
    need = plan_bytes(config) + max(plans - 1, 0) * k * h * 8 * 4    # the others' rollouts and controls
    if need > PLAN_MEMORY_LIMIT:
        what = f"{plans} plans of " if plans > 1 else ""
        what_to = (["samples", "horizon"] + (["iterations"] if i > 1 else []) + (["the batch"] if plans > 1 else [])
                   + (["guide_cells"] if config.guide_cells else []))
        lower = ", ".join(what_to[:-1]) + " or " + what_to[-1]
        raise ValueError(f"MPPIConfig samples={k}, horizon={h}, iterations={i}: {what}an estimated {_gib(need)} of "
                         f"memory, above the limit of {_gib(PLAN_MEMORY_LIMIT)} (half of this machine's): lower "
                         f"{lower}")
    probe_steps = guide_probes(config) * int(config.guide_steps)
    steps = k * h * i + probe_steps
    if steps > MAX_SAMPLE_STEPS:
        guide = f" + the guide's {probe_steps:.3g}" if probe_steps else ""
        raise ValueError(f"MPPIConfig samples x horizon x iterations = {k} x {h} x {i}{guide} = {steps:.3g} model "
                         f"steps a plan, above the limit of {MAX_SAMPLE_STEPS:.3g} (about a minute a plan on 2 CPU "
                         f"cores): lower samples, horizon or iterations" + (", or guide_cells" if probe_steps else ""))


@functools.lru_cache(maxsize=64)
def _validated_once(config: MPPIConfig, types: tuple) -> bool:
    # Once per distinct config and field types: a config is static, so a valid one stays
    # valid (an invalid one raises, and lru_cache does not remember exceptions).
    config.validate()
    return True


def _validated(config: MPPIConfig) -> bool:
    """:meth:`MPPIConfig.validate` once per distinct config (a cache look-up after the
    first: about a microsecond a plan). ``ValueError`` for an invalid or unhashable one
    (jit takes the config as a static argument: it must hash)."""
    try:
        return _validated_once(config, config._types)
    except (TypeError, AttributeError) as e:   # validate() raises only ValueError: say which it is
        if not isinstance(config, MPPIConfig):
            raise ValueError(f"config must be an mppi.MPPIConfig, got {type(config).__name__}") from None
        config.validate()
        raise ValueError(f"MPPIConfig must be hashable (a static jit argument): {e}") from None


# -- configs as JSON (taljax tune writes them; --mppi-config reads them) --------------------

# Fields a JSON config cannot hold: functions (a custom cost is code, given in Python).
_CODE_FIELDS = ("running_cost", "terminal_cost")
MAX_CONFIG_BYTES = 1 << 20     # a config is a few hundred bytes; anything this big is not one


def config_dict(config: MPPIConfig) -> dict:
    """The config's fields as JSON values (pairs as lists), every field but the cost
    functions, which a file cannot hold: :func:`config_from_dict` reads it back equal."""
    if any(getattr(config, f) is not None for f in _CODE_FIELDS):
        raise ValueError("an MPPIConfig with a custom running_cost or terminal_cost cannot be written as JSON "
                         "(a function is code, not a value)")
    out = {}
    for f in dataclasses.fields(config):
        if f.name in _CODE_FIELDS:
            continue
        v = getattr(config, f.name)
        out[f.name] = list(v) if isinstance(v, tuple) else (v.item() if isinstance(v, np.generic) else v)
    return out


def config_from_dict(values, base: MPPIConfig, source: str = "config") -> MPPIConfig:
    """``base`` with the fields in ``values`` (a dict of field name to JSON value; any
    subset), validated. Raises ``ValueError`` (one line, naming ``source``) for what is not
    a dict, a name that is no field or a cost function, or a value out of range."""
    if not isinstance(values, dict):
        raise ValueError(f"{source}: an MPPI config is a JSON object of MPPIConfig fields, got "
                         f"{type(values).__name__}")
    names = {f.name for f in dataclasses.fields(MPPIConfig)}
    for k in values:
        if k not in names:
            raise ValueError(f"{source}: {k!r} is no MPPIConfig field (fields: {', '.join(sorted(names - set(_CODE_FIELDS)))})")
        if k in _CODE_FIELDS:
            raise ValueError(f"{source}: {k} is a function, which a JSON config cannot hold")
    # JSON has one number type: an integer field written as 3.0 is still 3, and 3.5 not.
    fixed = {}
    for k, v in values.items():
        if k in _INT_FIELDS and isinstance(v, float) and v.is_integer():
            v = int(v)
        fixed[k] = v
    config = dataclasses.replace(base, **fixed)
    try:
        config.validate()
    except ValueError as e:
        raise ValueError(f"{source}: {e}") from None
    return config


def load_config(path: str, base: MPPIConfig) -> MPPIConfig:
    """An MPPI config from a JSON file (``taljax tune``'s ``best_config.json``, or any
    object of MPPIConfig fields), on top of ``base`` for the fields it leaves out.
    Raises ``ValueError`` in one line naming the file: unreadable, not JSON, too large,
    or a field unknown or out of range."""
    from taljax import _fs

    try:
        size = os.path.getsize(path)
    except OSError as e:
        raise ValueError(f"{path}: cannot read the MPPI config ({e.strerror or e})") from None
    if size > MAX_CONFIG_BYTES:
        raise ValueError(f"{path}: {size} bytes is no MPPI config (at most {MAX_CONFIG_BYTES})")
    values = _fs.read_json(path, f"{path}: cannot read the MPPI config", f"{path}: not a JSON MPPI config")
    return config_from_dict(values, base, path)
