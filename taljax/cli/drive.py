"""``taljax navigate``, ``taljax demo``, ``taljax view``: driving with a planner and watching it."""

from __future__ import annotations

import json
import os

from taljax.cli import _common as c


# s: in a terminal, how long the demo waits for the address it printed to be opened (the
# drive itself takes about 8 s: started at once, it is over before a browser is there).
DEMO_WAIT_S = 30.0


def add_parsers(sub) -> None:
    from taljax.navigate import MAX_TRIALS

    nv = sub.add_parser("navigate", help="closed-loop navigation trials across rock courses",
                        description="Drive a planner across generated rock courses (or a terrain file) to a goal, "
                                    "trial after trial, in parallel processes: each trial's outcome, time, path "
                                    "and attitude, and the number of successes.")
    # The names of taljax.planners.REGISTRY, written out: importing it here would load JAX
    # for every command's --help (2 s); a test keeps the two equal.
    nv.add_argument("--planner", required=True, help="tal, tal_reference, mppi_kinematic, mppi_explicit, "
                    "mppi_wmvct, wmvct, rb, bc, ol")
    nv.add_argument("--trials", type=c.number(int, 1, inclusive=True, high=MAX_TRIALS), default=10,
                    help=f"number of trials, at most {MAX_TRIALS} (default: 10)")
    nv.add_argument("--seed", type=c.seed, default=1000, help="first course layout / noise seed (default: 1000)")
    nv.add_argument("--course", choices=("tricky", "hard"), default="tricky",
                    help="generated course when no --terrain is given (default: tricky)")
    nv.add_argument("--terrain", help="a terrain file (.npz, as taljax.terrain.Terrain.save writes it) to drive on "
                                      "instead")
    nv.add_argument("--goal", type=float, nargs=2, metavar=("X", "Y"), help="goal (world x, y) instead of the course's")
    nv.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep",
                    help="lockstep: the simulation waits for the planner (default); realtime: it does not")
    nv.add_argument("--compute-scale", type=c.positive, default=1.0,
                    help="realtime: multiply measured planning time (emulate a slower computer)")
    nv.add_argument("--time-limit", type=c.seconds, default=60.0, help="seconds per trial (default: 60)")
    nv.add_argument("--goal-tolerance", type=c.positive, default=0.3, help="success radius, m (default: 0.3)")
    nv.add_argument("--checkpoint", help="model checkpoint for the planner (default: the shipped one)")
    _add_mppi_config(nv)
    nv.add_argument("--samples", type=c.number(int, 2, inclusive=True, high=1_000_000), default=None,
                    help="MPPI samples (default: the config's, 400)")
    nv.add_argument("--horizon", type=c.number(int, 1, inclusive=True, high=10_000), default=None,
                    help="MPPI steps (default: the config's, 20)")
    nv.add_argument("--jobs", type=c.jobs, default=None, help="processes (default: all cores)")
    nv.add_argument("--workers", type=c.number(int, 1, inclusive=True, high=256), default=1,
                    help="MPPI planners: host threads sharing each plan's rollouts (default: 1; with --jobs 1, "
                         "2 on a 2-core machine plans faster, which realtime trials gain from)")
    c.add_ray(nv, "trials")
    nv.add_argument("--json", help="write the trials to this JSON file (checked before the trials run); finished "
                                   "trials are kept beside it as they come, so an interrupted run resumes")
    nv.add_argument("--record", metavar="DIR", help="write each trial's replay into this folder (made if needed), one "
                    "self-contained HTML file a trial (PLANNER_SEED.html; opens in any browser, offline)")
    nv.add_argument("--bags", metavar="DIR", help="write each trial as a ROS 2 bag into this folder (made if needed; "
                    "PLANNER_SEED.mcap): odometry, maps, commands, terrain and the trial's events, as taljax simulate "
                    "records them, for taljax dataset build")
    nv.add_argument("--teacher", metavar="PLANNER", default=None,
                    help="with --bags: ask this shipped planner (e.g. tal) on every observation too and record "
                         "its command in the bag as a label event beside the one sent (DAgger's data: taljax "
                         "train bc --demos trials learns the labels)")
    nv.add_argument("--beta", type=c.number(float, 0.0, inclusive=True, high=1.0), default=0.0,
                    help="with --teacher: the chance that the teacher's command is sent on a tick (default: 0)")
    nv.add_argument("--overwrite", action="store_true", help="replace an existing --json file, replays or bags")
    nv.add_argument("--no-progress", action="store_true", help="no progress bar")

    de = sub.add_parser("demo", help="one navigation episode with TAL-MPPI, live in the browser (the whole system)")
    de.add_argument("--port", type=c.port, default=8080, help="viewer port (default: 8080; a busy one moves on)")
    de.add_argument("--seed", type=c.seed, default=1000, help="rock layout (default: 1000)")
    de.add_argument("--planner", default="tal", help="planner (default: tal, TAL-MPPI with the shipped checkpoint)")
    de.add_argument("--course", choices=("tricky", "hard"), default="tricky", help="course (default: tricky)")
    de.add_argument("--time-limit", type=c.seconds, default=40.0, help="seconds of driving at most (default: 40)")
    de.add_argument("--wait-client", type=c.number(float, 0, inclusive=True, high=86400.0), default=None,
                    metavar="S", help=f"wait up to S seconds for a browser before driving (default: "
                                      f"{DEMO_WAIT_S:g} in a terminal, so that the drive can be watched "
                                      f"from its start; 0 otherwise)")
    de.add_argument("--keep-open", action="store_true", help="keep serving the view after the episode")
    de.add_argument("--headless", action="store_true", help="no viewer: drive and report only")
    de.add_argument("--json", help="write the episode record to this file")
    de.add_argument("--record", metavar="FILE.html", help="write the episode as one self-contained HTML file that "
                    "replays it in any browser, offline, with a timeline (checked before the episode; with "
                    "--headless about 0.3 MiB a second driven)")
    de.add_argument("--overwrite", action="store_true", help="replace an existing --json or --record file")
    de.add_argument("--workers", type=c.number(int, 1, inclusive=True, high=256), default=1,
                    help="MPPI planners: host threads sharing each plan's rollouts (default: 1)")
    _add_mppi_config(de)

    vw = sub.add_parser("view", help="serve a terrain, or replay a bag with TAL and WMVCT predictions")
    src = vw.add_mutually_exclusive_group(required=True)
    src.add_argument("--bag", help="a bag to replay (needs elevation maps)")
    src.add_argument("--terrain", help="a terrain file (.npz) to show")
    vw.add_argument("--port", type=c.port, default=8080, help="viewer port (default: 8080)")
    vw.add_argument("--horizon", type=c.number(int, 1, inclusive=True, high=10_000), default=40, help="replay: prediction steps (default: 40)")
    vw.add_argument("--speed", type=c.positive, default=1.0, help="replay speed (default: real time)")
    vw.add_argument("--seconds", type=c.seconds, default=None, help="stop after this many seconds")
    nv.set_defaults(func=_navigate, compiles_planners=True)
    de.set_defaults(func=_demo, compiles_planners=True)
    vw.set_defaults(func=_view, compiles_planners=True)


def _add_mppi_config(p) -> None:
    p.add_argument("--mppi-config", metavar="FILE", help="MPPI planners: a JSON object of MPPIConfig fields over "
                   "taljax.planners.NAV_MPPI's (taljax tune's best_config.json)")


def mppi_config(args):
    """``--mppi-config``'s config (NAV_MPPI's where not given or for the fields it leaves
    out), with ``--samples`` / ``--horizon`` over it where given. ValueError in one line."""
    import dataclasses

    from taljax import mppi, planners

    cfg = mppi.load_config(args.mppi_config, planners.NAV_MPPI) if args.mppi_config else planners.NAV_MPPI
    given = {k: getattr(args, k, None) for k in ("samples", "horizon")}
    return dataclasses.replace(cfg, **{k: v for k, v in given.items() if v is not None})


INTERRUPTED = {
    "navigate": lambda a: (("" if a is None or not a.json else f"no trials written to {a.json}; ") + (
        f"those finished are kept in {_journal(a.json)} (the same command resumes)"
        if a is not None and a.json and os.path.exists(_journal(a.json)) else
        "no trials kept" if a is not None and a.json else
        "no trials written (with --json the finished ones are kept to resume)")),
    "demo": "episode stopped",
    "view": "stopped",
}


def _journal(json_path: str) -> str:
    """Where ``navigate --json FILE`` keeps the finished trials until FILE is written."""
    d, name = os.path.split(os.path.abspath(json_path))
    return os.path.join(d, f".{name}.trials.jsonl")


def _navigate(args) -> int:
    import contextlib

    from taljax import _fs, checkpoint, navigate
    from taljax.executor import ExecutorError
    from taljax.trial_outputs import TrialOutputs

    if args.seed + args.trials - 1 > c.MAX_SEED:
        return c.fail(f"--seed {args.seed} with --trials {args.trials} runs past the last seed {c.MAX_SEED}")
    with contextlib.ExitStack() as held:
        try:  # before the trials: minutes of driving must not be lost to a bad path at the end
            from taljax import planners

            mppi_kw = planners.overrides(mppi_config(args))
            if args.teacher and not args.bags:
                raise ValueError("--teacher records its labels in the trial bags: give --bags DIR")
            if args.teacher and mppi_kw and not planners.REGISTRY[args.planner].mppi:
                raise ValueError(f"the MPPI settings given would reach neither {args.planner} (no MPPI planner) nor "
                                 f"the teacher (it plans with NAV_MPPI)")
            planners.check_teacher(args.teacher, args.beta)
            _check_navigate_outputs(args)
            _hold_outputs(held, args)
            for flag, folder in (("--record", args.record), ("--bags", args.bags)):
                if not folder:
                    continue
                _check_trial_folder(args, flag, folder)
                if not os.path.isdir(folder):   # made as --out folders are; gone again if left empty
                    made = _missing(folder)
                    os.makedirs(folder)
                    held.callback(_remove_if_empty, made)
        except ValueError as e:
            return c.fail(str(e))
        cfg = navigate.TrialConfig(time_limit_s=args.time_limit, goal_tolerance=args.goal_tolerance,
                                   mode=args.mode, compute_scale=args.compute_scale, level=args.course)
        try:
            r = navigate.run_trials(args.planner, args.trials, args.seed, cfg, terrain_path=args.terrain,
                                    checkpoint=args.checkpoint,
                                    mppi_kw=mppi_kw, jobs=args.jobs,
                                    goal=args.goal, show_progress=not args.no_progress, ray=args.ray,
                                    journal=_journal(args.json) if args.json else None,
                                    outputs=TrialOutputs(replays=args.record, bags=args.bags), workers=args.workers,
                                    teacher=args.teacher, beta=args.beta)
        except (navigate.NavigationError, checkpoint.CheckpointError, ValueError, ExecutorError) as e:
            return c.fail(str(e))
        print(f"{'seed':>6} {'outcome':<11}{'time s':>8}{'path m':>8}{'|roll| mean/max':>17}"
              f"{'|pitch| mean/max':>18}{'plan Hz':>9}")
        for t in r["trials"]:
            print(f"{t['seed']:>6} {t['outcome']:<11}{t['time_s']:>8.1f}{t['path_length_m']:>8.2f}"
                  f"{t['roll_mean']:>9.3f}/{t['roll_max']:.2f}{t['pitch_mean']:>10.3f}/{t['pitch_max']:.2f}"
                  f"{t['planning_hz']:>9.1f}")
        ts = f", time {r['time_s_mean']:.1f} +- {r['time_s_std']:.1f} s" if r["time_s_mean"] is not None else ""
        print(f"{args.planner}: {r['successes']}/{r['n_trials']} successes{ts} ({args.mode}"
              f"{f', compute x{args.compute_scale:g}' if args.mode == 'realtime' else ''}; {r['wall_s']:.0f} s wall)")
        if args.json:
            with _fs.atomic_file(args.json, "w") as f:
                json.dump(r, f, indent=1)
            navigate.TrialJournal(_journal(args.json), "").remove()   # the trials are in --json now
            print(f"trials: {os.path.abspath(args.json)}")
        if args.record:
            print(f"replays: {args.trials} HTML file(s) in {os.path.abspath(args.record)} (open any in a browser)")
        if args.bags:
            print(f"bags: {args.trials} trial bag(s) in {os.path.abspath(args.bags)} (taljax dataset build reads them)")
    return 0


def _hold_outputs(held, args) -> None:
    """One writer an output: the locks of ``--json``, ``--record`` and ``--bags`` into ``held`` (an
    ExitStack; a second run onto either is refused, naming this one), then ``--json``
    checked under its lock (an existing one is replaced only by --overwrite, only if JSON)."""
    from taljax import _fs

    for flag, path in (("--json", args.json), ("--record", args.record), ("--bags", getattr(args, "bags", None))):
        if path:
            held.enter_context(_fs.exclusive(path, flag))
    if args.json:
        _fs.check_output_file(args.json, args.overwrite, "--json", "a JSON file", _fs.is_json_file)


def _check_navigate_outputs(args) -> None:
    """The outputs (``--json``, every replay ``--record`` and bag ``--bags`` would write) are
    distinct and none is an input (``--checkpoint``, ``--terrain``). Raises ValueError
    naming both."""
    from taljax import _fs
    from taljax.journal import checkpoint_file
    from taljax.trial_outputs import file_name

    inputs = {"--checkpoint": checkpoint_file(args.checkpoint), "--terrain": args.terrain,
              "--mppi-config": args.mppi_config}
    outputs = {"--json": args.json}
    for flag, folder, kind, what in (("--record", args.record, "replays", "replays"),
                                     ("--bags", args.bags, "bags", "bags")):
        if not folder:
            continue
        names = [file_name(args.planner, s, kind) for s in range(args.seed, args.seed + args.trials)]
        files = {os.path.realpath(os.path.join(folder, n)): n for n in names}
        if args.json and os.path.realpath(args.json) in files:
            raise ValueError(f"--json {args.json} is one of {flag}'s {what} "
                             f"({files[os.path.realpath(args.json)]}); give the JSON another path")
        outputs.update({f"{flag}'s {n}": os.path.join(folder, n) for n in names})
    for flag, path in outputs.items():
        _fs.check_distinct({flag: path}, inputs)


def _missing(folder: str) -> list[str]:
    """``folder`` and those above it that do not exist, deepest first."""
    made, d = [], os.path.abspath(folder)
    while not os.path.lexists(d):
        made.append(d)
        d = os.path.dirname(d)
    return made


def _remove_if_empty(folders: list[str]) -> None:
    for d in folders:
        try:
            os.rmdir(d)
        except OSError:
            return     # it holds replays: kept, and so is everything above it


# What each trial folder holds: the file kind its --overwrite may replace.
_TRIAL_FILES = {"--record": ("replays", "an HTML replay"), "--bags": ("bags", "an MCAP bag")}


def _check_trial_folder(args, flag: str, folder: str) -> None:
    """``--record DIR`` / ``--bags DIR`` must be a writable folder or one that can be made,
    and hold none of the trials' files (unless --overwrite, and then only files of the
    kind it writes): checked before the first trial. Raises ValueError."""
    from taljax import _fs
    from taljax.trial_outputs import file_name

    if not os.path.lexists(folder):
        _fs.check_creatable(folder, flag)
        return
    if not os.path.isdir(folder):
        raise ValueError(f"{flag} {folder} is not a folder")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise ValueError(f"{flag} {folder}: the folder is not writable")
    kind, what = _TRIAL_FILES[flag]
    if kind == "bags":
        from taljax.bag import is_mcap_file as test
    else:
        test = _fs.is_html_file
    for seed in range(args.seed, args.seed + args.trials):
        p = os.path.join(folder, file_name(args.planner, seed, kind))
        if os.path.lexists(p):
            if not args.overwrite:
                raise ValueError(f"{flag} {folder}: {os.path.basename(p)} already exists (use --overwrite to "
                                 f"replace it)")
            _fs.check_replaceable(p, flag, what, test)


def _demo(args) -> int:
    import contextlib

    from taljax import _fs, navigate, planners, viewer

    if args.planner not in planners.SHIPPED:
        return c.fail(f"unknown demo planner {args.planner!r}; choose from {', '.join(planners.SHIPPED)}")
    with contextlib.ExitStack() as held:
        try:
            planners.check_workers(args.planner, args.workers)
            base = mppi_config(args)
            _fs.check_distinct({"--json": args.json, "--record": args.record}, {"--mppi-config": args.mppi_config})
            if args.record:   # its folder must exist: checked before the lock makes folders for itself
                viewer.check_record_path(args.record, args.overwrite)
            _hold_outputs(held, args)
            if args.record:
                viewer.check_record_path(args.record, args.overwrite)
            rec = viewer.run_demo(port=args.port, seed=args.seed, planner=args.planner, course=args.course,
                                  time_limit=args.time_limit, keep_open=args.keep_open, headless=args.headless,
                                  wait_client_s=_demo_wait(args), record=args.record,
                                  overwrite=args.overwrite, workers=args.workers, mppi_config=base)
        except (navigate.NavigationError, viewer.ViewerError, ValueError) as e:
            return c.fail(str(e))
        if args.json:
            with _fs.atomic_file(args.json, "w") as f:
                json.dump(rec, f)
    return 0


def _demo_wait(args) -> float:
    """--wait-client, or its default: :data:`DEMO_WAIT_S` when a person runs the demo in a
    terminal and a view is served, else none (scripts, tests, CI, --headless)."""
    import sys

    if args.wait_client is not None:
        return args.wait_client
    return DEMO_WAIT_S if not args.headless and sys.stdin.isatty() and sys.stdout.isatty() else 0.0


def _view(args) -> int:
    from taljax import viewer
    from taljax.bag import BagError
    from taljax.terrain import Terrain, TerrainError

    if args.terrain:
        try:
            ter = Terrain.load(args.terrain)
        except (OSError, TerrainError, ValueError) as e:
            return c.fail(f"{args.terrain}: cannot load the terrain ({e})")
        try:
            viewer.view_terrain(ter, port=args.port, seconds=args.seconds)
        except viewer.ViewerError as e:
            return c.fail(str(e))
        return 0
    if not os.path.exists(args.bag):    # a file, or a ROS 2 bag folder
        return c.fail(f"{args.bag}: no such bag")
    try:
        viewer.replay_bag(args.bag, port=args.port, horizon=args.horizon, speed=args.speed, seconds=args.seconds)
    except (BagError, viewer.ViewerError) as e:
        return c.fail(str(e))
    return 0
