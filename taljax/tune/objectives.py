"""What scores a ``taljax tune`` candidate: the :class:`Objective` protocol, the
navigation trials of a planner on validation layouts (:class:`NavigationObjective`), a toy
problem with a known answer (:class:`SyntheticObjective`), the score, and the seed
ranges (:func:`parse_seeds`, :func:`check_seeds` against :data:`TEST_SEEDS`)."""

from __future__ import annotations

import dataclasses
import hashlib
import math
import re
from typing import TYPE_CHECKING, Protocol, Sequence

import numpy as np

from taljax.tune.space import Param, TuneError, _unit

if TYPE_CHECKING:
    from taljax.mppi.config import MPPIConfig

# Layouts the shipped navigation results were measured on (docs/results.md): Table 1
# (tricky 1000-1009), the 40-layout hard set (1000-1039) and the 200-layout hard set
# (2000-2199). Validation seeds may not overlap them; ``test_seeds`` declares more.
TEST_SEEDS = ((1000, 1039), (2000, 2199))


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
