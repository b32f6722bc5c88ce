"""``taljax tune``: an MPPI planner's cost weights by search on validation layouts."""

from __future__ import annotations

import os

from taljax.cli import _common as c

# The MPPI planners of taljax.planners.REGISTRY, written out (importing it loads JAX for
# every --help); a test keeps the two equal.
MPPI_PLANNERS = ("tal", "tal_reference", "mppi_kinematic", "mppi_explicit", "mppi_wmvct")


def add_parsers(sub) -> None:
    from taljax import tune as tn    # no JAX: the space and the test seeds are plain data

    tests = ", ".join(f"{a}:{b}" for a, b in tn.TEST_SEEDS)
    p = sub.add_parser("tune", help="an MPPI planner's cost weights by search on validation layouts",
                       description="Search an MPPI planner's cost weights, thresholds, throttle floor, temperature, "
                                   "noise and smoothing (Optuna's TPE) for the config that gets across the most "
                                   "validation layouts, then the fastest; one evaluation drives every layout. The "
                                   "first evaluation is the base config. Writes study.db (resumable), tune.json, "
                                   "best_config.json (for navigate/demo --mppi-config), tune.md and tune.png to "
                                   "--out; the same command resumes an interrupted study, a larger --budget "
                                   "continues one.")
    p.add_argument("--planner", required=True, help=", ".join(MPPI_PLANNERS))
    p.add_argument("--course", choices=("tricky", "hard"), default="hard", help="course kind (default: hard)")
    p.add_argument("--seeds", default="1:40", help="validation layouts FIRST:LAST, inclusive (default: 1:40)")
    p.add_argument("--test-seeds", action="append", default=[], metavar="FIRST:LAST",
                   help=f"layouts held out for testing, which --seeds must not overlap (repeatable; always "
                        f"held out: {tests})")
    p.add_argument("--budget", type=c.number(int, 1, inclusive=True, high=100_000), default=40,
                   help="evaluations in all, the finished ones of a resumed study included (default: 40)")
    p.add_argument("--startup", type=c.number(int, 1, inclusive=True, high=100_000), default=tn.STARTUP,
                   help=f"evaluations drawn at random before TPE models the scores (default: {tn.STARTUP})")
    p.add_argument("--space", metavar="FILE", help="search space JSON ({\"NAME\": [low, high] or {\"low\", \"high\", "
                                                   "\"log\", \"kind\"}}) instead of the built-in table")
    p.add_argument("--mppi-config", metavar="FILE", help="base config (JSON of MPPIConfig fields) instead of "
                                                         "taljax.planners.NAV_MPPI")
    p.add_argument("--seed", type=c.seed, default=0, help="sampler seed (default: 0)")
    p.add_argument("--time-limit", type=c.seconds, default=60.0, help="seconds per trial (default: 60)")
    p.add_argument("--checkpoint", help="model checkpoint for the planner (default: the shipped one)")
    p.add_argument("--jobs", type=c.jobs, default=None, help="processes (default: all cores)")
    c.add_ray(p, "trials of each evaluation")
    p.add_argument("--out", required=True, help="study folder (made if needed)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_tune, compiles_planners=True)


INTERRUPTED = {
    "tune": lambda a: ("nothing written" if a is None or not os.path.exists(os.path.join(a.out, "study.db")) else
                       f"the finished evaluations are kept in {os.path.join(a.out, 'study.db')} (the same command "
                       f"resumes)"),
}


def _tune(args) -> int:
    from taljax import _fs, mppi, planners
    from taljax import tune as tn
    from taljax.executor import ExecutorError
    from taljax.navigate import NavigationError

    try:
        if args.planner not in planners.REGISTRY:
            raise tn.TuneError(f"unknown planner {args.planner!r}; choose from {', '.join(MPPI_PLANNERS)}")
        seeds = tn.parse_seeds(args.seeds)
        if seeds.stop - 1 > c.MAX_SEED:
            raise tn.TuneError(f"--seeds {args.seeds} runs past the last seed {c.MAX_SEED}")
        held_out = list(tn.TEST_SEEDS) + [(r.start, r.stop - 1) for r in map(tn.parse_seeds, args.test_seeds)]
        tn.check_seeds(seeds, held_out)
        space = tn.load_space(args.space) if args.space else tn.SPACE
        base = mppi.load_config(args.mppi_config, planners.NAV_MPPI) if args.mppi_config else planners.NAV_MPPI
        _fs.check_distinct({"--out": args.out}, {"--space": args.space, "--mppi-config": args.mppi_config,
                                                 "--checkpoint": args.checkpoint})
        objective = tn.NavigationObjective(args.planner, seeds, args.course, args.time_limit, args.checkpoint,
                                           args.jobs, args.ray)
        s = tn.tune(objective, args.out, args.budget, args.seed, space, base, startup=args.startup,
                    show_progress=not args.no_progress)
    except (tn.TuneError, NavigationError, ExecutorError, ValueError) as e:
        return c.fail(str(e))
    b, base_ev = s["best"], s["baseline"]
    print(f"{'':<12}{'evaluation':>11}{'successes':>11}{'time s':>8}{'score':>9}")
    for name, e in (("best", b), ("base config", base_ev)):
        if e is not None:
            t = "-" if e["time_s_mean"] is None else f"{e['time_s_mean']:.1f}"
            print(f"{name:<12}{e['evaluation']:>11}{e['successes']:>6}/{e['n_trials']:<4}{t:>8}{e['score']:>9.3f}")
    print(f"{args.planner}: {s['evaluations_done']} evaluations, {s['timing']['wall_s_total']:.0f} s of "
          f"evaluation ({s['timing']['wall_s_per_evaluation_median']:.0f} s each, median)")
    print(f"best config: {os.path.abspath(os.path.join(args.out, 'best_config.json'))} "
          f"(taljax navigate --mppi-config FILE)")
    return 0
