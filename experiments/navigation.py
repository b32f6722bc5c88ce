"""Closed-loop navigation: the paper's Table 1 in simulation, a harder set, and the
planning-frequency-versus-fidelity sweep in realtime mode.

    python experiments/navigation.py [--trials 10] [--seed 1000] [--hard-trials 40]
        [--hard-seed 1000] [--reference runs/kd_ref] [--out experiments/results]
        [--jobs N | --ray auto|HOST:PORT]

1. Table 1 (lockstep): every planner on the same ``--trials`` unseen "tricky corner"
   layouts (:func:`taljax.terrain.course`, seeds ``seed ..``, walled in along their length
   so the goal is only reached across the rocks): successes, time mean +- std
   over successes, mean and max |roll| and |pitch|, planning Hz.
2. The harder set (more and taller rocks): the same on ``--hard-trials`` layouts (seeds
   ``--hard-seed ..``; 40 by default: at 40-50% success ten layouts cannot rank planners),
   with each rate's 95% Wilson interval and TAL-MPPI paired against every other planner
   on the same layouts (layouts only one of the two got across, exact sign test).
3. Optionally (``--floors``), how the MPPI planners' throttle floor was chosen: TAL-MPPI
   on ``--val-trials`` validation layouts of both kinds (seeds ``--val-seed ..``, disjoint
   from the test seeds) for each floor.
4. Realtime sweep: TAL fast, TAL reference (with ``--reference``) and WMVCT with the
   measured planning time multiplied by each ``--scales`` value (a slower onboard
   computer); the simulation does not wait. Locally these trials run one at a time
   (whatever ``--jobs``): their outcome follows the planning time they measure.

Writes ``navigation.json``, ``navigation.md`` and PNG plots (trajectories over the first
layout of each set, success against compute scale) to ``--out``. ``--report JSON`` runs no
trials: it re-renders ``navigation.md`` from a ``navigation.json`` (after a change to the
report's format, without the 20 minutes of trials).

The trials run on ``--jobs`` local processes or, with ``--ray``, as tasks on a Ray cluster
(:mod:`taljax.executor`). Each finished trial is kept in ``--out/.navigation.trials.jsonl``
until the report is written: an interrupted run, started again with the same command,
runs only the trials it had not finished.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

TABLE1 = ("ol", "rb", "bc", "wmvct", "tal", "mppi_wmvct", "mppi_explicit", "mppi_kinematic")
HARD = ("ol", "rb", "bc", "wmvct", "tal", "mppi_wmvct", "mppi_explicit", "mppi_kinematic")
SWEEP = ("tal", "tal_reference", "wmvct")
DEFAULT_OUT = os.path.join(os.path.dirname(__file__), "results")
COLORS = {"ol": "0.5", "rb": "tab:orange", "bc": "tab:olive", "wmvct": "tab:red", "tal": "tab:blue",
          "tal_reference": "tab:purple", "mppi_wmvct": "tab:pink", "mppi_explicit": "tab:green",
          "mppi_kinematic": "tab:brown"}


def _row(name, r):
    ts = f"{r['time_s_mean']:.2f} ± {r['time_s_std']:.2f}" if r["time_s_mean"] is not None else "–"
    return (f"| {name} | {r['successes']}/{r['n_trials']} | {ts} | {np.degrees(r['roll_mean']):.1f}° / "
            f"{np.degrees(r['roll_max']):.0f}° | {np.degrees(r['pitch_mean']):.1f}° / {np.degrees(r['pitch_max']):.0f}° | "
            f"{r['outcomes']['rollover']} / {r['outcomes']['stuck']} / {r['outcomes']['timeout']} | "
            f"{r['planning_hz_median']:.1f} |")


HEADER = ["| planner | success | time (s) | mean / max roll | mean / max pitch | rollover / stuck / timeout | "
          "planning Hz |", "|---|---|---|---|---|---|---|"]


def _p(p: float) -> str:
    return "< 0.001" if p < 0.001 else f"{p:.3f}"


def markdown(res: dict, rendered_by: str | None = None) -> str:
    """The Markdown report of a result dict (``navigation.json``); ``rendered_by``: the
    command that re-rendered it from that JSON, said under the one that ran the trials."""
    from taljax.navigate import holm_adjust, wilson_interval

    made = f"Made by `{res['command']}` ({res['machine']})."
    if rendered_by:
        made += f" Rendered from its JSON by `{rendered_by}`."
    lines = ["# Navigation", "", made, "",
             "Success: within 0.3 m of the goal in 60 s, no rollover (|roll| or |pitch| > 75° for 0.5 s), "
             "never stuck (< 5 cm progress in 5 s). Time over successes; roll and pitch over every trial "
             "(mean of the per-trial mean |angle|, max over trials). Planning Hz: median of the planner's "
             "compute rate (lockstep) or of the realtime rate after the compute scale.", "",
             f"## Table 1: {res['trials']} unseen tricky-corner layouts (lockstep)", "", *HEADER]
    # A planner whose model has changed since the run: its row marked, the note under the tables.
    notes = res.get("notes") or {}

    def name(n):
        return f"{n} *" if n in notes else n

    lines += [_row(name(n), r) for n, r in res["table1"].items()]
    n_hard, s_hard = res["hard_trials"], res["hard_seed"]
    lines += ["", f"## Harder set: {n_hard} layouts (seeds {s_hard}..{s_hard + n_hard - 1}), more and taller rocks "
              "(lockstep)", "", HEADER[0] + " success 95% interval |", HEADER[1] + "---|"]
    for n, r in res["hard"].items():
        lo, hi = wilson_interval(r["successes"], r["n_trials"])
        lines.append(_row(name(n), r) + f" {100 * lo:.0f}-{100 * hi:.0f}% |")
    if res.get("hard_paired"):
        paired = res["hard_paired"]
        holm = dict(zip(paired, holm_adjust([c["p_value"] for c in paired.values()])))
        lines += ["", "TAL-MPPI (fast) paired with each planner on the same harder layouts: layouts both, only "
                  "TAL, only the other and neither got across; p: exact two-sided sign test on the layouts only "
                  f"one got across; Holm: p adjusted for the {len(paired)} comparisons (Holm's step-down), to "
                  "compare with 0.05 for all of them at once.", "",
                  "| other planner | both | only TAL | only other | neither | p | p (Holm) |",
                  "|---|---|---|---|---|---|---|"]
        for n, c in paired.items():
            lines.append(f"| {name(n)} | {c['both']} | {c['only_a']} | {c['only_b']} | {c['neither']} | "
                         f"{_p(c['p_value'])} | {_p(holm[n])} |")
    if notes:
        lines += [""] + [f"\\* {n}: {text}" for n, text in notes.items()]
    if res.get("floors"):
        lines += ["", f"## Choosing the throttle floor: TAL-MPPI on {res['val_trials']} validation layouts "
                  f"(seeds {res['val_seed']}..{res['val_seed'] + res['val_trials'] - 1})", "",
                  "| throttle floor | tricky success | hard success | tricky mean roll / pitch | hard mean roll / pitch |",
                  "|---|---|---|---|---|"]
        for f, by in res["floors"].items():
            t, h = by["tricky"], by["hard"]
            lines.append(f"| {f} | {t['successes']}/{t['n_trials']} | {h['successes']}/{h['n_trials']} | "
                         f"{np.degrees(t['roll_mean']):.1f}° / {np.degrees(t['pitch_mean']):.1f}° | "
                         f"{np.degrees(h['roll_mean']):.1f}° / {np.degrees(h['pitch_mean']):.1f}° |")
        lines += ["", f"The planners use the floor in `taljax.planners.NAV_MPPI` ({res['nav_floor']:g})."]
    if res.get("realtime"):
        lines += ["", f"## Realtime: compute time x scale ({res['sweep_trials']} tricky layouts each)", "",
                  "| planner | scale | success | time (s) | planning Hz | compute ms (median) |", "|---|---|---|---|---|---|"]
        for n, by in res["realtime"].items():
            for sc, r in by.items():
                ts = f"{r['time_s_mean']:.2f} ± {r['time_s_std']:.2f}" if r["time_s_mean"] is not None else "–"
                ms = np.median([t["compute_ms_median"] for t in r["trials"]])
                lines.append(f"| {n} | {sc} | {r['successes']}/{r['n_trials']} | {ts} | {r['planning_hz_median']:.2f} | "
                             f"{ms:.1f} |")
    lines += ["", f"Wall time: {res['wall_s'] / 60:.1f} min.", ""]
    return "\n".join(lines)


def plot_paths(results: dict, level: str, seed: int, path: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from taljax import terrain as T

    ter = T.course(seed, level)
    x0, x1, y0, y1 = ter.extent
    fig, ax = plt.subplots(figsize=(12, 4.2))
    im = ax.imshow(ter.heights.T, origin="lower", extent=[x0, x1, y0, y1], cmap="terrain", vmin=-0.05, vmax=0.5)
    marks = {"success": "o", "rollover": "x", "stuck": "s", "timeout": "^"}
    for name, r in results.items():
        t = r["trials"][0]
        p = np.asarray(t["path"])
        ax.plot(p[:, 0], p[:, 1], color=COLORS.get(name, "k"), lw=1.6, label=f"{name}: {t['outcome']}")
        ax.plot(p[-1, 0], p[-1, 1], marks[t["outcome"]], color=COLORS.get(name, "k"), ms=7)
    s, g = results[next(iter(results))]["trials"][0]["start"], results[next(iter(results))]["trials"][0]["goal"]
    ax.plot(s[0], s[1], "k>", ms=9)
    ax.plot(g[0], g[1], "k*", ms=14)
    ax.set_xlim(s[0] - 0.3, g[0] + 0.3)
    ax.set_ylim(-1.2, 1.2)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"{level} course, layout {seed}: paths (marker: where each trial ended)")
    ax.legend(fontsize=7, loc="upper left", ncol=3)
    fig.colorbar(im, ax=ax, label="height (m)", shrink=0.8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_sweep(sweep: dict, path: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for name, by in sweep.items():
        sc = [float(k) for k in by]
        axes[0].plot(sc, [r["successes"] / r["n_trials"] for r in by.values()], "o-", color=COLORS.get(name, "k"),
                     label=name)
        axes[1].plot(sc, [r["planning_hz_median"] for r in by.values()], "o-", color=COLORS.get(name, "k"), label=name)
    for ax in axes:
        ax.set_xscale("log")
        ax.set_xlabel("compute scale (x measured planning time)")
    axes[0].set_ylabel("success rate")
    axes[1].set_ylabel("planning Hz")
    axes[1].set_yscale("log")
    axes[0].legend()
    fig.suptitle("Realtime mode: the simulation does not wait for the planner")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _strip(r: dict) -> dict:
    """Summaries without the per-trial paths (they go into the plots, not the JSON)."""
    return {**r, "trials": [{k: v for k, v in t.items() if k != "path"} for t in r["trials"]]}


def _command(argv) -> str:
    """How this script was called, for the report."""
    return "python experiments/navigation.py " + " ".join(argv if argv is not None else sys.argv[1:])


def _report(args, argv) -> int:
    from taljax._fs import atomic_file

    try:
        with open(args.report) as f:
            res = json.load(f)
        text = markdown(res, _command(argv))
    except OSError as e:
        print(f"navigation: error: cannot read {args.report}: {e.strerror}", file=sys.stderr)
        return 2
    except (ValueError, KeyError, TypeError) as e:
        detail = f"missing {e}" if isinstance(e, KeyError) else str(e).splitlines()[0]
        print(f"navigation: error: {args.report}: not a navigation.json ({detail})", file=sys.stderr)
        return 2
    os.makedirs(args.out, exist_ok=True)
    with atomic_file(os.path.join(args.out, "navigation.md"), "w") as f:
        f.write(text)
    print(text)
    return 0


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", type=int, default=10)
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--hard-trials", type=int, default=40, help="layouts of the harder set (default: 40)")
    ap.add_argument("--hard-seed", type=int, default=1000, help="first layout of the harder set (default: 1000)")
    ap.add_argument("--reference", help="TAL reference checkpoint for the realtime sweep (not shipped)")
    ap.add_argument("--scales", default="1,3,10", help="realtime compute scales (comma-separated)")
    ap.add_argument("--sweep-trials", type=int, default=5)
    ap.add_argument("--sweep-workers", type=int, default=1,
                    help="host threads per plan of the sweep's MPPI planners (taljax.mppi.Planner; default: 1)")
    ap.add_argument("--planners", help="comma-separated subset for Table 1 and the harder set")
    ap.add_argument("--no-sweep", action="store_true")
    ap.add_argument("--floors", default="", help="MPPI throttle floors to compare on validation layouts, "
                    "e.g. 0.2,0.35,0.4 (default: none)")
    ap.add_argument("--val-seed", type=int, default=1)
    ap.add_argument("--val-trials", type=int, default=20)
    ap.add_argument("--jobs", type=int, default=None)
    ap.add_argument("--ray", metavar="auto|HOST:PORT", help="run the trials as tasks on a Ray cluster, one CPU each "
                    "(pip install 'taljax[cluster]')")
    ap.add_argument("--out", default=DEFAULT_OUT)
    ap.add_argument("--report", metavar="JSON", help="no trials: re-render navigation.md in --out from a "
                                                     "navigation.json this script wrote")
    return ap


def _check(args) -> tuple[list[float], list[float]] | str:
    """The realtime scales and throttle floors the arguments ask for, or what is wrong with them."""
    if min(args.trials, args.hard_trials, args.sweep_trials, args.val_trials, args.sweep_workers) < 1:
        return "--trials, --hard-trials, --sweep-trials, --val-trials and --sweep-workers must be >= 1"
    if min(args.seed, args.hard_seed, args.val_seed) < 0:    # layout seeds seed numpy generators
        return "--seed, --hard-seed and --val-seed must be >= 0"
    try:
        scales = [float(s) for s in args.scales.split(",")]
    except ValueError:
        return f"bad --scales {args.scales!r}"
    try:
        floors = [float(s) for s in args.floors.split(",") if s.strip()]
    except ValueError:
        return f"bad --floors {args.floors!r}"
    if not all(-1.0 <= f < 1.0 for f in floors):    # below the throttle's upper bound, 1
        return f"--floors must lie in [-1, 1), got {args.floors!r}"
    if floors and any(args.val_seed + args.val_trials > s and args.val_seed < s + n
                      for s, n in ((args.seed, args.trials), (args.hard_seed, args.hard_trials))):
        return "validation seeds overlap the test seeds"
    return scales, floors


def _journal_lines(path: str) -> int:
    try:
        with open(path) as f:
            return sum(1 for ln in f if ln.strip())
    except FileNotFoundError:
        return 0


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    from taljax import checkpoint as ckpt
    from taljax import navigate as N
    from taljax import planners
    from taljax.executor import ExecutorError

    if args.report:
        return _report(args, argv)
    checked = _check(args)
    if isinstance(checked, str):
        print(f"navigation: error: {checked}", file=sys.stderr)
        return 2
    scales, floors = checked
    # Every finished trial lands here as it finishes: a rerun of an interrupted experiment
    # (the same command) keeps them and runs only the rest.
    journal = os.path.join(args.out, ".navigation.trials.jsonl")
    t0 = time.perf_counter()
    chosen = args.planners.split(",") if args.planners else None
    res = {"command": _command(argv),
           "machine": f"{os.cpu_count()} CPU cores", "trials": args.trials, "seed": args.seed,
           "hard_trials": args.hard_trials, "hard_seed": args.hard_seed, "hard_paired": {},
           "sweep_trials": args.sweep_trials, "sweep_workers": args.sweep_workers,
           "table1": {}, "hard": {}, "realtime": {}, "floors": {},
           "val_seed": args.val_seed, "val_trials": args.val_trials, "nav_floor": planners.NAV_MPPI.u_min[0]}
    full: dict = {"table1": {}, "hard": {}}
    try:
        for key, level, names, n, seed in (("table1", "tricky", TABLE1, args.trials, args.seed),
                                           ("hard", "hard", HARD, args.hard_trials, args.hard_seed)):
            for name in names:
                if chosen and name not in chosen:
                    continue
                r = N.run_trials(name, n, seed, N.TrialConfig(level=level), jobs=args.jobs, ray=args.ray,
                                 journal=journal)
                full[key][name] = r
                res[key][name] = _strip(r)
                print(_row(name, r), flush=True)
        if "tal" in full["hard"]:
            res["hard_paired"] = {name: N.paired_comparison(full["hard"]["tal"], r)
                                  for name, r in full["hard"].items() if name != "tal"}
        for f in floors:
            res["floors"][f"{f:g}"] = {}
            for level in ("tricky", "hard"):
                r = N.run_trials("tal", args.val_trials, args.val_seed, N.TrialConfig(level=level),
                                 mppi_kw={"u_min": (f, planners.NAV_MPPI.u_min[1])}, jobs=args.jobs, ray=args.ray,
                                 journal=journal)
                res["floors"][f"{f:g}"][level] = _strip(r)
                print(f"floor {f:g} {level}: {r['successes']}/{r['n_trials']}", flush=True)
        if not args.no_sweep:
            for name in SWEEP:
                if name == "tal_reference" and not args.reference:
                    continue
                res["realtime"][name] = {}
                for sc in scales:
                    # One trial at a time on this machine: a realtime trial's outcome follows its
                    # measured planning time, which a second trial on the other core inflated
                    # (TAL fast at x10: 4.0 Hz and 1/5 with two at once, 7.8 Hz and 5/5 alone).
                    r = N.run_trials(name, args.sweep_trials, args.seed, N.TrialConfig(mode="realtime", compute_scale=sc),
                                     checkpoint=args.reference if name == "tal_reference" else None,
                                     jobs=args.jobs if args.ray else 1, ray=args.ray, journal=journal,
                                     workers=args.sweep_workers if planners.REGISTRY[name].mppi else 1)
                    res["realtime"][name][f"{sc:g}"] = _strip(r)
                    print(f"realtime {name} x{sc:g}: {r['successes']}/{r['n_trials']}, {r['planning_hz_median']:.2f} Hz",
                          flush=True)
    except (N.NavigationError, ckpt.CheckpointError, ExecutorError) as e:
        print(f"navigation: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"navigation: interrupted: {_journal_lines(journal)} finished trials kept in {journal}; the same "
              "command runs only the rest", file=sys.stderr)
        return 130
    res["wall_s"] = time.perf_counter() - t0
    os.makedirs(args.out, exist_ok=True)
    if full["table1"]:
        plot_paths(full["table1"], "tricky", args.seed, os.path.join(args.out, "navigation_tricky.png"))
    if full["hard"]:
        plot_paths(full["hard"], "hard", args.hard_seed, os.path.join(args.out, "navigation_hard.png"))
    if res["realtime"]:
        plot_sweep(res["realtime"], os.path.join(args.out, "navigation_realtime.png"))
    from taljax._fs import atomic_file

    with atomic_file(os.path.join(args.out, "navigation.json"), "w") as f:
        json.dump(res, f, indent=1)
    with atomic_file(os.path.join(args.out, "navigation.md"), "w") as f:
        f.write(markdown(res))
    N.TrialJournal(journal, "").remove()   # the trials are in navigation.json now
    print(markdown(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
