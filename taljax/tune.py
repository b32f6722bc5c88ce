"""``taljax tune``: an MPPI planner's cost weights found by search, scored by navigation
trials on validation layouts, every planner with the same budget.

The search space is a table of :class:`Param` (:data:`SPACE`: the cost weights and
thresholds, the throttle floor, the temperature, the noise sigmas, the smoothing width;
ranges and log scales), overridable from a JSON file (:func:`load_space`). A candidate is
the base config (:data:`taljax.planners.NAV_MPPI`, or a ``--mppi-config``) with the
space's fields replaced; it is scored by an :class:`Objective`: for a planner,
:class:`NavigationObjective` drives it across the validation layouts
(:func:`taljax.navigate.run_trials`: a local process pool or Ray tasks) and
:func:`score` ranks success rate first, then the mean time of the successes.

The search is Optuna's TPE sampler (multivariate: the weights act together), a
maintained implementation of a sampler that works from a few dozen evaluations, with
SQLite storage that keeps every finished evaluation and can be read with Optuna's own
tools (``optuna-dashboard``, ``optuna.load_study``). The first evaluation is the base
config itself, when it lies in the space, so the study's best is never worse on
validation than where it started and the baseline's score is measured the same way.

Determinism: one candidate at a time (its layouts in parallel), each proposed by a
sampler seeded from ``(seed, number of finished evaluations)``: the candidates depend on
the seed and the finished evaluations only, so the same seed and budget give the same
study on a local pool or on Ray (lockstep trials are exact), and a study resumed after
an interrupt proposes what the uninterrupted one would have. An interrupt keeps every
finished evaluation in the study and the finished layouts of the one under way in a
journal beside it; the same call resumes without repeating either.

Outputs in ``out``: ``study.db`` (the Optuna study), ``tune.json`` (settings, every
evaluation with its layouts, the best, timings), ``best_config.json`` (the best config's
fields: what ``taljax navigate --mppi-config`` reads), ``tune.md`` and ``tune.png``
(score against evaluations).
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import math
import os
import re
import time
import warnings
from typing import TYPE_CHECKING, Any, Callable, Protocol, Sequence

import numpy as np

from taljax import _fs

if TYPE_CHECKING:
    from taljax.mppi.config import MPPIConfig


def config_dict(config: MPPIConfig) -> dict:
    # Imported when used: taljax.mppi loads JAX (3 s), which a unit of the synthetic
    # objective, in a freshly spawned process, does not need.
    from taljax.mppi.config import config_dict

    return config_dict(config)

STUDY_NAME = "taljax-tune"
STUDY_FILE = "study.db"
KINDS = ("float", "int", "odd")
# Evaluations drawn at random before TPE models the scores (Optuna's default): a quarter
# of a 40-evaluation budget, enough for the model's first split into good and bad.
STARTUP = 10
# Layouts the shipped navigation results were measured on (docs/results.md): Table 1
# (tricky 1000-1009), the 40-layout hard set (1000-1039) and the 200-layout hard set
# (2000-2199). Validation seeds may not overlap them; ``test_seeds`` declares more.
TEST_SEEDS = ((1000, 1039), (2000, 2199))
# Not weights of the planner but facts: the models' tick, the map's size, the robot's
# wheel contacts. A search would fit them to the validation layouts, not find them.
FIXED = {"dt": "the models' tick (0.1 s)", "map_length": "the robot-centric map's size",
         "wheelbase": "the robot's geometry", "track": "the robot's geometry"}
_PAIRS = ("noise_sigma", "u_min", "u_max")
_INT_FIELDS = ("samples", "horizon", "iterations", "smoothing")


class TuneError(ValueError):
    """Bad tuning input (space, seeds, budget, planner, output), with the reason."""


@dataclasses.dataclass(frozen=True)
class Param:
    """One dimension of the search: an :class:`MPPIConfig` field, or one of a pair's two
    values as ``FIELD[0]`` / ``FIELD[1]`` (throttle, steering: ``u_min[0]`` is the
    throttle floor), searched in ``[low, high]``, on a log scale where ``log``; ``kind``
    ``"int"`` for an integer field, ``"odd"`` for odd integers only (smoothing widths)."""

    name: str
    low: float
    high: float
    log: bool = False
    kind: str = "float"

    @property
    def field(self) -> tuple[str, int | None]:
        m = re.fullmatch(r"([a-z_]+)(?:\[([01])\])?", self.name)
        if m is None:
            raise TuneError(f"search space: {self.name!r} is not a field name (FIELD, or FIELD[0] / FIELD[1] for "
                            f"one of a pair)")
        return m.group(1), None if m.group(2) is None else int(m.group(2))


# The default search space. Ranges hold NAV_MPPI's values well inside, span what the
# hand tuning tried (docs/results.md, taljax.planners.NAV_MPPI's notes) and a factor of
# a few beyond; weights on a log scale (what matters is their ratios), thresholds in
# their units (rad, m) on a linear one.
SPACE: tuple[Param, ...] = (
    Param("goal_weight", 1.0, 40.0, log=True),
    Param("terminal_weight", 1.0, 40.0, log=True),
    Param("roll_weight", 2.0, 200.0, log=True),
    Param("pitch_weight", 1.0, 100.0, log=True),
    Param("tilt_threshold", 0.0, 0.2),                 # rad
    Param("obstacle_weight", 2.0, 200.0, log=True),
    Param("obstacle_rise", 0.05, 0.2),                 # m
    Param("belly_weight", 1.0, 100.0, log=True),
    Param("belly_clearance", 0.02, 0.08),              # m
    Param("u_min[0]", 0.2, 0.6),                       # throttle floor
    Param("temperature", 0.02, 1.0, log=True),
    Param("noise_sigma[0]", 0.05, 0.5, log=True),      # throttle
    Param("noise_sigma[1]", 0.1, 1.0, log=True),       # steering
    Param("smoothing", 1, 9, kind="odd"),
)


def check_space(space: Sequence[Param], base: MPPIConfig) -> None:
    """Raise :class:`TuneError` (one line) for an empty space, a repeated or unknown name,
    a field that is not a number or is a fact (:data:`FIXED`), a kind that does not fit
    the field, an empty or inverted range, a log range reaching 0, or ends that make an
    invalid config (a negative weight, a throttle floor above its ceiling)."""
    from taljax.mppi.config import MPPIConfig

    if not space:
        raise TuneError("search space: empty (name at least one field)")
    names = {f.name: f for f in dataclasses.fields(MPPIConfig)}
    seen = set()
    for p in space:
        field, index = p.field
        if p.name in seen:
            raise TuneError(f"search space: {p.name} appears twice")
        seen.add(p.name)
        if field not in names:
            raise TuneError(f"search space: unknown field {field!r} (an MPPIConfig field, e.g. goal_weight, "
                            f"u_min[0])")
        if field in FIXED:
            raise TuneError(f"search space: {field} is {FIXED[field]}, not a weight to tune")
        value = getattr(base, field)
        if field in _PAIRS and index is None:
            raise TuneError(f"search space: {field} is a pair (throttle, steering): name {field}[0] or {field}[1]")
        if field not in _PAIRS and index is not None:
            raise TuneError(f"search space: {field} is one number, not a pair: name it {field}")
        if field not in _PAIRS and not (isinstance(value, (int, float)) and not isinstance(value, bool)):
            raise TuneError(f"search space: {field} is not a number ({type(value).__name__}), nothing to search")
        if p.kind not in KINDS:
            raise TuneError(f"search space: {p.name}: kind {p.kind!r}, not one of {', '.join(KINDS)}")
        if (field in _INT_FIELDS) != (p.kind != "float"):
            want = "'int' or 'odd'" if field in _INT_FIELDS else "'float'"
            raise TuneError(f"search space: {p.name} is {'an integer' if field in _INT_FIELDS else 'a real'} field: "
                            f"kind {want}, not {p.kind!r}")
        lo, hi = p.low, p.high
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in (lo, hi)):
            raise TuneError(f"search space: {p.name}: low and high must be finite numbers, got {lo!r}, {hi!r}")
        if not lo < hi:
            raise TuneError(f"search space: {p.name}: {'empty' if lo == hi else 'inverted'} range [{lo:g}, {hi:g}] "
                            f"(low must be below high)")
        if p.log and lo <= 0:
            raise TuneError(f"search space: {p.name}: a log range must start above 0, got low {lo:g}")
        if p.kind != "float" and not (float(lo).is_integer() and float(hi).is_integer()):
            raise TuneError(f"search space: {p.name}: an integer range needs integer ends, got [{lo:g}, {hi:g}]")
        if p.kind == "odd" and not (int(lo) % 2 and int(hi) % 2):
            raise TuneError(f"search space: {p.name}: an odd range needs odd ends, got [{lo:g}, {hi:g}]")
    for end in ("low", "high"):
        try:
            apply(base, {p.name: getattr(p, end) for p in space}, space).validate()
        except ValueError as e:
            raise TuneError(f"search space: every {end} end together is no valid config: {e}") from None


def load_space(path: str) -> tuple[Param, ...]:
    """A search space from JSON: ``{"NAME": {"low": L, "high": H, "log": false, "kind":
    "float"}, ...}`` or ``{"NAME": [L, H], ...}`` (linear, the field's kind). It replaces
    :data:`SPACE` (fields it leaves out keep the base config's values). Raises
    :class:`TuneError` in one line; :func:`check_space` checks the values."""
    try:
        with open(path, encoding="utf-8") as f:
            raw = json.load(f)
    except OSError as e:
        raise TuneError(f"--space {path}: cannot read it ({e.strerror or e})") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise TuneError(f"--space {path}: not JSON ({e})") from None
    if not isinstance(raw, dict):
        raise TuneError(f"--space {path}: a JSON object of NAME: [low, high] or NAME: {{low, high, log, kind}}")
    space = []
    for name, v in raw.items():
        field = name.split("[")[0]
        kind = ("odd" if field == "smoothing" else "int") if field in _INT_FIELDS else "float"
        if isinstance(v, list) and len(v) == 2:
            space.append(Param(name, v[0], v[1], kind=kind))
        elif isinstance(v, dict) and {"low", "high"} <= set(v) and set(v) <= {"low", "high", "log", "kind"}:
            if not isinstance(v.get("log", False), bool):
                raise TuneError(f"--space {path}: {name}: log must be true or false")
            space.append(Param(name, v["low"], v["high"], v.get("log", False), v.get("kind", kind)))
        else:
            raise TuneError(f"--space {path}: {name}: give [low, high] or {{\"low\", \"high\"[, \"log\", \"kind\"]}}, "
                            f"got {json.dumps(v)}")
    return tuple(space)


def apply(base: MPPIConfig, params: dict[str, float], space: Sequence[Param]) -> MPPIConfig:
    """``base`` with the space's values ``params`` (name -> value) in place."""
    kinds = {p.name: p.kind for p in space}
    fields: dict[str, Any] = {}
    for name, v in params.items():
        field, index = Param(name, 0, 1).field
        v = int(round(v)) if kinds.get(name, "float") != "float" else float(v)
        if index is None:
            fields[field] = v
        else:
            pair = list(fields.get(field, getattr(base, field)))
            pair[index] = v
            fields[field] = tuple(pair)
    return dataclasses.replace(base, **fields)


def base_params(base: MPPIConfig, space: Sequence[Param]) -> dict[str, float] | None:
    """The base config's values of the space's fields, or None if one lies outside its range."""
    out = {}
    for p in space:
        field, index = p.field
        v = getattr(base, field)
        v = v[index] if index is not None else v
        if not p.low <= v <= p.high or (p.kind == "odd" and int(v) % 2 == 0):
            return None
        out[p.name] = v
    return out


def score(successes: int, time_s_mean: float | None, time_limit_s: float) -> float:
    """Successes first, then speed: ``successes + (1 - mean success time / time limit)``,
    0 with no success. The time term lies in [0, 1), so one more success outranks any
    speed-up, and of equal success counts the faster wins."""
    if successes == 0 or time_s_mean is None:
        return 0.0
    return float(successes + (1.0 - min(time_s_mean, time_limit_s) / time_limit_s))


class Objective(Protocol):
    """What scores a candidate config: ``key`` (JSON: what the study measures; a study of
    another key is refused) and ``evaluate(config, journal, show_progress)`` -> dict with
    ``successes``, ``n_trials``, ``time_s_mean`` (s or None), ``outcomes`` and
    ``layouts`` (``[seed, outcome, time_s]`` each); ``time_limit_s`` for :func:`score`."""

    key: dict
    time_limit_s: float

    def evaluate(self, config: MPPIConfig, journal: str | None, show_progress: bool) -> dict: ...


def parse_seeds(text: str) -> range:
    """``A:B`` (first and last, inclusive: ``1:40`` is 40 layouts) as a range."""
    m = re.fullmatch(r"\s*(\d+)\s*:\s*(\d+)\s*", text or "")
    if m is None:
        raise TuneError(f"seeds {text!r}: give FIRST:LAST, e.g. 1:40")
    a, b = int(m.group(1)), int(m.group(2))
    if b < a:
        raise TuneError(f"seeds {text}: the last seed is before the first")
    return range(a, b + 1)


def check_seeds(seeds: range, test_seeds: Sequence[tuple[int, int]] = TEST_SEEDS) -> None:
    """Raise :class:`TuneError` if a validation seed is one of the declared test seeds
    (inclusive ranges): weights tuned on test layouts would make the test say nothing."""
    for a, b in test_seeds:
        lo, hi = max(seeds.start, a), min(seeds.stop - 1, b)
        if lo <= hi:
            raise TuneError(f"validation seeds {seeds.start}:{seeds.stop - 1} overlap the declared test seeds "
                            f"{a}:{b} (at {lo}{'' if lo == hi else f'..{hi}'}): tune on other layouts")


@dataclasses.dataclass
class NavigationObjective:
    """A planner's navigation trials on validation layouts ``seeds`` of ``course``
    (lockstep, so a config's score is exact), on ``jobs`` local processes or Ray at ``ray``."""

    planner: str
    seeds: range
    course: str = "hard"
    time_limit_s: float = 60.0
    checkpoint: str | None = None
    jobs: int | None = None
    ray: str | None = None

    def __post_init__(self):
        from taljax import journal, navigate, planners

        spec = planners.REGISTRY.get(self.planner)
        if spec is None:
            raise TuneError(f"unknown planner {self.planner!r}; choose from {', '.join(planners.PLANNERS)}")
        if not spec.mppi:
            mppi_names = ", ".join(n for n, s in planners.REGISTRY.items() if s.mppi)
            raise TuneError(f"{self.planner} is not an MPPI planner (nothing of it to tune here); choose from "
                            f"{mppi_names}")
        self.trial_config = navigate.TrialConfig(time_limit_s=self.time_limit_s, level=self.course)
        try:
            self.trial_config.validate()
        except navigate.NavigationError as e:
            raise TuneError(str(e)) from None
        if not spec.shipped and self.checkpoint is None:
            raise TuneError(f"{self.planner} needs --checkpoint (its model is not shipped)")
        ck = journal.checkpoint_file(self.checkpoint)
        digest = None
        if ck:
            try:
                with open(ck, "rb") as f:
                    digest = hashlib.sha256(f.read()).hexdigest()
            except OSError as e:
                raise TuneError(f"--checkpoint {self.checkpoint}: cannot read it ({e.strerror or e})") from None
        self.key = {"kind": "navigation", "planner": self.planner, "course": self.course,
                    "seeds": [self.seeds.start, self.seeds.stop - 1], "time_limit_s": self.time_limit_s,
                    "checkpoint_sha256": digest}

    def evaluate(self, config: MPPIConfig, journal: str | None, show_progress: bool) -> dict:
        from taljax import navigate, planners

        r = navigate.run_trials(self.planner, len(self.seeds), self.seeds.start, self.trial_config,
                                checkpoint=self.checkpoint, mppi_kw=planners.overrides(config), jobs=self.jobs, ray=self.ray,
                                journal=journal, show_progress=show_progress)
        return {"successes": r["successes"], "n_trials": r["n_trials"], "time_s_mean": r["time_s_mean"],
                "outcomes": r["outcomes"], "roll_mean": r["roll_mean"], "pitch_mean": r["pitch_mean"],
                "layouts": [[t["seed"], t["outcome"], round(t["time_s"], 2)] for t in r["trials"]]}


# -- a problem with a known answer: the tests' (and a user's check of the search) -----------

def _unit(p: Param, v: float) -> float:
    """``v`` in ``p``'s range as a fraction of it, on the scale the search uses."""
    if p.log:
        return (math.log(v) - math.log(p.low)) / (math.log(p.high) - math.log(p.low))
    return (v - p.low) / (p.high - p.low)


def synthetic_trial(space: tuple[Param, ...], optimum: tuple[tuple[str, float], ...], width: float,
                    params: tuple[tuple[str, float], ...], seed: int) -> dict:
    """One layout of a toy planner whose best weights are ``optimum``: it succeeds with
    probability ``exp(-d^2 / 2)``, ``d`` the distance from the optimum in units of
    ``width`` fractions of each range (the search's scale), drawn with the layout's own
    generator (layouts are paired across candidates, as real ones are), in ``10 (1 +
    d^2)`` s. A unit of :mod:`taljax.executor`."""
    by = {p.name: p for p in space}
    opt = dict(optimum)
    d2 = sum(((_unit(by[k], v) - _unit(by[k], opt[k])) / width) ** 2 for k, v in params)
    ok = np.random.default_rng([seed, 7]).random() < math.exp(-0.5 * d2)
    return {"seed": seed, "outcome": "success" if ok else "stuck", "time_s": 10.0 * (1.0 + d2)}


@dataclasses.dataclass
class SyntheticObjective:
    """:func:`synthetic_trial` on layouts ``seeds``: a search problem whose answer is
    known (``optimum``), run over the same executors as navigation (``jobs`` local
    processes, 1: in this one; or Ray at ``ray``)."""

    space: tuple[Param, ...]
    optimum: dict[str, float]
    seeds: range
    width: float = 0.3
    time_limit_s: float = 60.0
    jobs: int | None = None
    ray: str | None = None

    def __post_init__(self):
        self.key = {"kind": "synthetic", "optimum": self.optimum, "width": self.width,
                    "seeds": [self.seeds.start, self.seeds.stop - 1]}

    def evaluate(self, config: MPPIConfig, journal: str | None, show_progress: bool) -> dict:
        from taljax import executor
        from taljax.journal import TrialJournal

        params = {}
        for p in self.space:
            field, index = p.field
            v = getattr(config, field)
            params[p.name] = float(v[index] if index is not None else v)
        items = tuple(sorted(params.items()))
        log = TrialJournal(journal, hashlib.sha256(repr(items).encode()).hexdigest()[:16]) if journal else None
        done = log.load() if log else {}
        todo = [s for s in self.seeds if s not in done]
        shared = (tuple(self.space), tuple(sorted(self.optimum.items())), self.width, items)
        if self.ray is None and self.jobs == 1:     # in this process: no pool to start
            units = ((i, synthetic_trial(*shared, s)) for i, s in enumerate(todo))
        else:
            units = executor.make(self.ray, self.jobs, max(1, len(todo))).run(synthetic_trial, [(s,) for s in todo],
                                                                               shared=shared)
        for i, rec in units:
            done[todo[i]] = rec
            if log:
                log.add(rec)
        recs = [done[s] for s in self.seeds]
        ok = [r for r in recs if r["outcome"] == "success"]
        return {"successes": len(ok), "n_trials": len(recs),
                "time_s_mean": float(np.mean([r["time_s"] for r in ok])) if ok else None,
                "outcomes": {o: sum(r["outcome"] == o for r in recs) for o in ("success", "stuck")},
                "layouts": [[r["seed"], r["outcome"], round(r["time_s"], 2)] for r in recs]}


# -- the study --------------------------------------------------------------------------------

def _import_optuna():
    try:
        import optuna
    except ImportError:
        raise TuneError("taljax tune needs Optuna: pip install 'optuna>=4'") from None
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    return optuna


def _sampler(optuna, seed: int, n_done: int, startup: int):
    """The sampler proposing evaluation ``n_done``: seeded from the study's seed and the
    number finished, so a resumed study proposes what an uninterrupted one would."""
    s = int.from_bytes(hashlib.sha256(f"{seed}:{n_done}".encode()).digest()[:4], "little")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        return optuna.samplers.TPESampler(seed=s, n_startup_trials=startup, multivariate=True)


def _distributions(optuna, space):
    d = optuna.distributions
    out = {}
    for p in space:
        if p.kind == "float":
            out[p.name] = d.FloatDistribution(float(p.low), float(p.high), log=p.log)
        else:
            out[p.name] = d.IntDistribution(int(p.low), int(p.high), log=p.log, step=2 if p.kind == "odd" else 1)
    return out


def _settings(objective: Objective, space, base: MPPIConfig, seed: int, startup: int) -> dict:
    return json.loads(json.dumps({"objective": objective.key, "space": [dataclasses.asdict(p) for p in space],
                                  "base": config_dict(base), "seed": seed, "startup": startup}))


def tune(objective: Objective, out: str, budget: int, seed: int = 0, space: Sequence[Param] = SPACE,
         base: MPPIConfig | None = None, startup: int = STARTUP, show_progress: bool = True,
         on_evaluation: Callable[[dict], None] | None = None) -> dict:
    """Search ``space`` around ``base`` (default :data:`taljax.planners.NAV_MPPI`) for the
    config ``objective`` scores highest, ``budget`` evaluations in all (those a study in
    ``out`` finished already count: a rerun resumes, a larger budget continues it), the
    first ``startup`` of them drawn at random (the base config first).
    Returns the summary written to ``out/tune.json``. ``on_evaluation(record)`` runs
    after each evaluation is stored. Raises :class:`TuneError` for bad input, before any
    evaluation, and :class:`taljax._fs.OutputBusy` while another process tunes into ``out``."""
    if base is None:
        from taljax.planners import NAV_MPPI as base
    space = tuple(space)
    if isinstance(budget, bool) or not isinstance(budget, int) or budget < 1:
        raise TuneError(f"budget must be an integer >= 1 (evaluations), got {budget!r}")
    if isinstance(startup, bool) or not isinstance(startup, int) or startup < 1:
        raise TuneError(f"startup must be an integer >= 1 (evaluations), got {startup!r}")
    check_space(space, base)
    optuna = _import_optuna()
    if os.path.lexists(out) and not os.path.isdir(out):
        raise TuneError(f"--out {out} is a file, not a folder for the study")
    with _fs.exclusive(out, "--out"):
        os.makedirs(out, exist_ok=True)
        storage = optuna.storages.RDBStorage(f"sqlite:///{os.path.abspath(os.path.join(out, STUDY_FILE))}")
        study = optuna.create_study(study_name=STUDY_NAME, storage=storage, direction="maximize",
                                    load_if_exists=True)
        settings = _settings(objective, space, base, seed, startup)
        stored = study.user_attrs.get("settings")
        if stored is None:
            study.set_user_attr("settings", settings)
        elif stored != settings:
            changed = ", ".join(k for k in settings if settings[k] != stored.get(k))
            raise TuneError(f"--out {out} holds a study of other settings ({changed} differ); resume it with "
                            f"the same ones or give another --out")
        _close_stale(optuna, study)
        journal = os.path.join(out, ".evaluation.trials.jsonl")
        dists = _distributions(optuna, space)
        start = base_params(base, space)
        from tqdm import tqdm

        done = _finished(optuna, study)
        bar = tqdm(total=budget, initial=min(len(done), budget), unit="eval", desc="tune",
                   disable=not show_progress)
        while len(done) < budget:
            study.sampler = _sampler(optuna, seed, len(done), startup)
            waiting = study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.WAITING,))
            if not done and start is not None and not waiting:
                study.enqueue_trial(start, user_attrs={"baseline": True})
            trial = study.ask(dists)
            config = apply(base, trial.params, space)
            t0 = time.perf_counter()
            ev = objective.evaluate(config, journal, show_progress)
            wall = time.perf_counter() - t0
            value = score(ev["successes"], ev["time_s_mean"], objective.time_limit_s)
            for k, v in {**ev, "wall_s": wall}.items():
                trial.set_user_attr(k, v)
            study.tell(trial, value)
            with contextlib.suppress(FileNotFoundError):
                os.unlink(journal)      # its trials are in the study now
            done = _finished(optuna, study)
            summary = _summary(study, done, settings, base, space, budget)
            _write_json(out, summary)
            bar.update()
            bar.set_postfix_str(f"best {summary['best']['successes']}/{summary['best']['n_trials']}")
            if on_evaluation is not None:
                on_evaluation(summary["evaluations"][-1])
        bar.close()
        summary = _summary(study, done, settings, base, space, budget)
        _write_json(out, summary)
        _write_report(out, summary)
        return summary


def _close_stale(optuna, study) -> None:
    """An evaluation left running by an interrupted process is failed: it is proposed
    again, the same, by the sampler of its place (:func:`_sampler`). (A queued base config
    that was never asked stays queued: the next ask takes it.)"""
    from optuna.trial import TrialState

    for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        study.tell(t.number, state=TrialState.FAIL)


def _finished(optuna, study) -> list:
    from optuna.trial import TrialState

    return sorted(study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,)), key=lambda t: t.number)


def _record(t, i: int, base: MPPIConfig, space) -> dict:
    a = t.user_attrs
    cfg = apply(base, t.params, space)
    return {"evaluation": i, "baseline": bool(a.get("baseline", False)), "params": dict(t.params),
            "score": t.value, "successes": a["successes"], "n_trials": a["n_trials"],
            "time_s_mean": a["time_s_mean"], "outcomes": a["outcomes"], "wall_s": a["wall_s"],
            "config": config_dict(cfg), "layouts": a["layouts"]}


def _summary(study, done, settings, base, space, budget) -> dict:
    evals = [_record(t, i, base, space) for i, t in enumerate(done)]
    best = max(evals, key=lambda e: (e["score"], -e["evaluation"]))    # ties: the earlier
    baseline = next((e for e in evals if e["baseline"]), None)
    walls = [e["wall_s"] for e in evals]
    return {"settings": settings, "budget": budget, "evaluations_done": len(evals), "machine": f"{os.cpu_count()} CPU cores",
            "score_rule": "successes + (1 - mean success time / time limit); 0 without a success",
            "best": best, "baseline": baseline,
            "timing": {"wall_s_per_evaluation_median": float(np.median(walls)), "wall_s_total": float(sum(walls))},
            "evaluations": evals}


def _write_json(out: str, summary: dict) -> None:
    with _fs.atomic_file(os.path.join(out, "tune.json"), "w") as f:
        json.dump(summary, f, indent=1)
    with _fs.atomic_file(os.path.join(out, "best_config.json"), "w") as f:
        json.dump(summary["best"]["config"], f, indent=1)


def _write_report(out: str, summary: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ev = summary["evaluations"]
    s = summary["settings"]["objective"]
    fig, ax = plt.subplots(figsize=(6, 3.5))
    x = [e["evaluation"] + 1 for e in ev]
    ax.plot(x, [e["score"] for e in ev], "o", ms=4, color="tab:blue", label="evaluation")
    ax.plot(x, np.maximum.accumulate([e["score"] for e in ev]), "-", color="tab:red", label="best so far")
    if summary["baseline"] is not None:
        ax.axhline(summary["baseline"]["score"], color="0.5", ls="--", lw=1, label="base config")
    ax.set_xlabel("evaluation")
    ax.set_ylabel("score (successes + speed)")
    ax.set_title(f"tune {s.get('planner', s['kind'])}: {len(ev)} evaluations", fontsize=10)
    ax.legend(fontsize=8)
    fig.tight_layout()
    with _fs.atomic_file(os.path.join(out, "tune.png"), "wb") as f:
        fig.savefig(f, format="png", dpi=110)
    plt.close(fig)
    b, base = summary["best"], summary["baseline"]
    lines = [f"# Tuning: {s.get('planner', s['kind'])}", "",
             f"Objective: `{json.dumps(s)}`; {summary['evaluations_done']} evaluations (budget {summary['budget']}), "
             f"sampler seed {summary['settings']['seed']}; score: {summary['score_rule']}.", "",
             "| | evaluation | successes | mean time (s) | score |", "|---|---|---|---|---|"]
    for name, e in (("best", b), ("base config", base)):
        if e is not None:
            t = "–" if e["time_s_mean"] is None else f"{e['time_s_mean']:.1f}"
            lines.append(f"| {name} | {e['evaluation']} | {e['successes']}/{e['n_trials']} | {t} | {e['score']:.3f} |")
    lines += ["", "Best parameters:", ""] + [f"- `{k}` = {v:.4g}" for k, v in b["params"].items()]
    tm = summary["timing"]
    lines += ["", f"Wall time: {tm['wall_s_per_evaluation_median']:.0f} s per evaluation (median), "
                  f"{tm['wall_s_total']:.0f} s in all ({summary['machine']}).", ""]
    with _fs.atomic_file(os.path.join(out, "tune.md"), "w") as f:
        f.write("\n".join(lines))
