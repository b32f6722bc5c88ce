"""The ``taljax tune`` study: Optuna's TPE over the space, one candidate at a time,
resumable from its SQLite storage; ``tune.json``, ``best_config.json``, ``tune.md`` and
``tune.png``."""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import os
import time
import warnings
from typing import TYPE_CHECKING, Callable, Sequence

import numpy as np

from taljax import _fs
from taljax.tune.objectives import Objective, score
from taljax.tune.space import SPACE, Param, TuneError, apply, base_params, check_space, config_dict

if TYPE_CHECKING:
    from taljax.mppi.config import MPPIConfig

STUDY_NAME = "taljax-tune"
STUDY_FILE = "study.db"
# Evaluations drawn at random before TPE models the scores (Optuna's default): a quarter
# of a 40-evaluation budget, enough for the model's first split into good and bad.
STARTUP = 10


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
