"""The tuned MPPI planners on fresh layouts: each planner's ``taljax tune`` best config
against ``NAV_MPPI`` and the tuned planners against each other, paired by layout.

    python experiments/tuning.py --studies runs/tune [--planners tal,mppi_kinematic,mppi_explicit]
        [--course hard] [--seed 2000] [--trials 200] [--out experiments/results/tuning]
        [--jobs N | --ray auto|HOST:PORT]

``--studies DIR`` holds one study folder a planner (``DIR/PLANNER``, as ``taljax tune
--out DIR/PLANNER`` writes it). For each planner: its study's validation figures (the
best evaluation and evaluation 0, ``NAV_MPPI``), then ``--trials`` lockstep trials from
``--seed`` of both its tuned config and ``NAV_MPPI`` (the test layouts: refused if a study
validated on any of them). Comparisons, exact two-sided sign test on the layouts only one
of the pair reached, Holm-adjusted over all of them: each tuned planner against its
``NAV_MPPI`` run, and tuned TAL-MPPI against each other tuned planner.

Writes ``tuning.json``, ``tuning.md`` and ``tuning.png`` (successes, both configs, each
planner, with 95% Wilson intervals) to ``--out``, and copies each study's ``tune.json``,
``tune.md``, ``tune.png`` and ``best_config.json`` to ``--out/PLANNER/``. Finished trials
are kept in ``--out/.tuning.trials.jsonl`` until the report is written: an interrupted
run, started again with the same command, runs only the trials it had not finished.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys

DEFAULT_OUT = os.path.join(os.path.dirname(__file__), "results", "tuning")
PLANNERS = ("tal", "mppi_kinematic", "mppi_explicit")


def _strip(r: dict) -> dict:
    """A result without the trials' paths (the report's JSON stays small)."""
    return {**r, "trials": [{k: v for k, v in t.items() if k != "path"} for t in r["trials"]]}


def run(args) -> dict:
    from taljax import _fs, mppi, navigate, planners
    from taljax import tune as tn

    test = range(args.seed, args.seed + args.trials)
    cfg = navigate.TrialConfig(level=args.course)
    journal = os.path.join(args.out, ".tuning.trials.jsonl")
    out = {"command": "python " + " ".join(sys.argv), "machine": f"{os.cpu_count()} CPU cores",
           "course": args.course, "seed": args.seed, "trials": args.trials, "planners": {}}
    runs = {}
    for p in args.planners:
        study = os.path.join(args.studies, p)
        with open(os.path.join(study, "tune.json")) as f:
            s = json.load(f)
        o = s["settings"]["objective"]
        if o.get("planner") != p:
            raise SystemExit(f"{study}: a study of {o.get('planner')!r}, not {p}")
        tn.check_seeds(test, [tuple(o["seeds"])])    # test layouts none of the studies validated on
        best = mppi.config_from_dict(s["best"]["config"], planners.NAV_MPPI, os.path.join(study, "tune.json"))
        entry = {"validation": {"seeds": o["seeds"], "course": o["course"], "evaluations": s["evaluations_done"],
                                "best": {k: s["best"][k] for k in ("evaluation", "successes", "n_trials",
                                                                   "time_s_mean", "score", "params")},
                                "nav_mppi": None if s["baseline"] is None else
                                {k: s["baseline"][k] for k in ("successes", "n_trials", "time_s_mean", "score")},
                                "wall_s_total": s["timing"]["wall_s_total"],
                                "wall_s_per_evaluation_median": s["timing"]["wall_s_per_evaluation_median"]},
                 "tuned_config": planners.overrides(best)}
        for name, kw in (("nav_mppi", {}), ("tuned", planners.overrides(best))):
            if name == "tuned" and s["best"]["evaluation"] == 0 and s["best"]["baseline"]:
                runs[(p, name)] = runs[(p, "nav_mppi")]       # the study kept NAV_MPPI: nothing new to test
                continue
            runs[(p, name)] = navigate.run_trials(p, args.trials, args.seed, cfg, mppi_kw=kw, jobs=args.jobs,
                                                  ray=args.ray, journal=journal)
            r = runs[(p, name)]
            entry[name] = {k: r[k] for k in ("successes", "n_trials", "time_s_mean", "outcomes", "roll_mean",
                                             "pitch_mean", "wall_s")}
        entry.setdefault("tuned", entry["nav_mppi"])
        out["planners"][p] = entry
        dst = os.path.join(args.out, p)
        os.makedirs(dst, exist_ok=True)
        for f in ("tune.json", "tune.md", "tune.png", "best_config.json"):
            if os.path.exists(os.path.join(study, f)):
                shutil.copyfile(os.path.join(study, f), os.path.join(dst, f))
    pairs = [((p, "tuned"), (p, "nav_mppi")) for p in args.planners]
    if "tal" in args.planners:
        pairs += [(("tal", "tuned"), (q, "tuned")) for q in args.planners if q != "tal"]
    comps = [navigate.paired_comparison(runs[a], runs[b]) for a, b in pairs]
    adj = navigate.holm_adjust([c["p_value"] for c in comps])
    out["comparisons"] = [{"a": "/".join(a), "b": "/".join(b), **c, "p_holm": h} for (a, b), c, h in
                          zip(pairs, comps, adj)]
    out["runs"] = {"/".join(k): _strip(v) for k, v in runs.items()}
    with _fs.atomic_file(os.path.join(args.out, "tuning.json"), "w") as f:
        json.dump(out, f, indent=1)
    with _fs.atomic_file(os.path.join(args.out, "tuning.md"), "w") as f:
        f.write(markdown(out))
    plot(out, os.path.join(args.out, "tuning.png"))
    navigate.TrialJournal(journal, "").remove()
    return out


def _t(v):
    return "–" if v is None else f"{v:.1f}"


def markdown(res: dict) -> str:
    lines = ["# Tuned MPPI weights on fresh layouts", "", f"Made by `{res['command']}` ({res['machine']}).", "",
             f"Validation: each planner's `taljax tune` study (its folder here); test: {res['trials']} "
             f"{res['course']} layouts from seed {res['seed']}, lockstep, 60 s, none of them seen by a study.", "",
             "| planner | validation: NAV_MPPI | validation: tuned (eval) | test: NAV_MPPI | test: tuned | "
             "study wall time |", "|---|---|---|---|---|---|"]
    for p, e in res["planners"].items():
        v = e["validation"]
        nv = "–" if v["nav_mppi"] is None else f"{v['nav_mppi']['successes']}/{v['nav_mppi']['n_trials']}"
        lines.append(f"| {p} | {nv} | {v['best']['successes']}/{v['best']['n_trials']} ({v['best']['evaluation']}) | "
                     f"{e['nav_mppi']['successes']}/{e['nav_mppi']['n_trials']} | "
                     f"{e['tuned']['successes']}/{e['tuned']['n_trials']} | {v['wall_s_total'] / 60:.0f} min "
                     f"({v['evaluations']} x {v['wall_s_per_evaluation_median']:.0f} s) |")
    lines += ["", "Paired by layout (exact two-sided sign test on the layouts only one reached; Holm over all rows):",
              "", "| a | b | both | only a | only b | neither | p | p (Holm) |", "|---|---|---|---|---|---|---|---|"]
    for c in res["comparisons"]:
        lines.append(f"| {c['a']} | {c['b']} | {c['both']} | {c['only_a']} | {c['only_b']} | {c['neither']} | "
                     f"{c['p_value']:.3f} | {c['p_holm']:.3f} |")
    lines += ["", "Tuned configs (fields that differ from NAV_MPPI):", ""]
    for p, e in res["planners"].items():
        kv = ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in e["tuned_config"].items())
        lines.append(f"- {p}: {kv or 'NAV_MPPI itself'}")
    return "\n".join(lines) + "\n"


def plot(res: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from taljax import _fs
    from taljax.navigate import wilson_interval

    ps = list(res["planners"])
    fig, ax = plt.subplots(figsize=(6, 3.2))
    for j, (name, color) in enumerate((("nav_mppi", "0.6"), ("tuned", "tab:blue"))):
        for i, p in enumerate(ps):
            e = res["planners"][p][name]
            lo, hi = wilson_interval(e["successes"], e["n_trials"])
            x = i + (j - 0.5) * 0.3
            ax.bar(x, e["successes"] / e["n_trials"], 0.28, color=color, label=name if i == 0 else None)
            ax.plot([x, x], [lo, hi], color="k", lw=1)
    ax.set_xticks(range(len(ps)), ps)
    ax.set_ylabel("success rate")
    ax.set_ylim(0, 1)
    ax.set_title(f"{res['trials']} {res['course']} test layouts (seeds {res['seed']}..)", fontsize=10)
    ax.legend(fontsize=8)
    fig.tight_layout()
    with _fs.atomic_file(path, "wb") as f:
        fig.savefig(f, format="png", dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--studies", required=True, help="folder of study folders, one a planner (DIR/PLANNER)")
    ap.add_argument("--planners", default=",".join(PLANNERS), help=f"comma-separated (default: {','.join(PLANNERS)})")
    ap.add_argument("--course", choices=("tricky", "hard"), default="hard")
    ap.add_argument("--seed", type=int, default=2000, help="first test layout (default: 2000)")
    ap.add_argument("--trials", type=int, default=200, help="test layouts (default: 200)")
    ap.add_argument("--out", default=DEFAULT_OUT, help=f"report folder (default: {DEFAULT_OUT})")
    ap.add_argument("--jobs", type=int, default=None)
    ap.add_argument("--ray", default=None)
    args = ap.parse_args(argv)
    args.planners = [p for p in args.planners.split(",") if p]
    for p in args.planners:
        if not os.path.isfile(os.path.join(args.studies, p, "tune.json")):
            ap.error(f"{os.path.join(args.studies, p)}: no study (taljax tune --out {os.path.join(args.studies, p)})")
    os.makedirs(args.out, exist_ok=True)
    res = run(args)
    print(markdown(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
