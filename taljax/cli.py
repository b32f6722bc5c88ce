"""``taljax`` command line: a thin layer over the library (no logic lives only here).

Exit codes: 0 success, 1 runtime failure, 2 bad input (one line on stderr saying why),
130 interrupted.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2, like argparse but without the usage dump
        self.exit(2, f"{self.prog}: error: {message}\n")


def _fail(msg: str, code: int = 2):
    print(f"taljax: error: {msg}", file=sys.stderr)
    return code


def _number(cast, low, inclusive: bool, high=None):
    """argparse type: ``cast`` the text and require it above (or at) ``low``, finite, and at
    most ``high`` (a bound on what one run can hold: counts that would exhaust memory)."""
    kind = "an integer" if cast is int else "a number"
    bound = f">= {low}" if inclusive else ("positive" if low == 0 else f"> {low}")
    if high is not None:
        bound = f"in [{low}, {high}]" if inclusive else f"in ({low}, {high}]"

    def parse(v: str):
        try:
            x = cast(v)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not {kind}: {v!r}") from None
        if not (math.isfinite(x) and (x >= low if inclusive else x > low) and (high is None or x <= high)):
            raise argparse.ArgumentTypeError(f"must be {bound}, got {v}")
        return x

    return parse


# Seeds reach numpy's generators and jax.random.PRNGKey: 32 bits fit both everywhere
# (a course's layout is seed + trial, checked against the same bound).
MAX_SEED = 2**32 - 1
_positive = _number(float, 0, inclusive=False)
_seed = _number(int, 0, inclusive=True, high=MAX_SEED)
_jobs = _number(int, 1, inclusive=True, high=1024)
_count = _number(int, 1, inclusive=True)                         # epochs, steps, batches: bounded by time only
_port = _number(int, 1, inclusive=True, high=65535)
_minutes = _number(float, 0, inclusive=False, high=6000.0)       # 100 h of driving in one command
_rate = _number(float, 0, inclusive=False, high=1000.0)          # Hz: no robot logs odometry faster
_cells = _number(int, 1, inclusive=True, high=4096)
_seconds = _number(float, 0, inclusive=False, high=86400.0)


def build_parser() -> argparse.ArgumentParser:
    from taljax import __version__
    from taljax.navigate import MAX_TRIALS
    from taljax.record import PRESETS
    from taljax.terrain import KINDS

    p = _Parser(prog="taljax", description="Terrain-Attentive Learning of 6-DoF kinodynamics, and planning with it.")
    p.add_argument("--version", action="version", version=f"taljax {__version__}")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    s = sub.add_parser("simulate", help="drive the simulated robot and record ROS 2 bags (MCAP)",
                       description="Drive the simulated Verti-4-Wheeler and record ROS 2 bags (MCAP), one per "
                                   "rock layout / planar run, in parallel processes.")
    s.add_argument("--terrain", choices=KINDS, default="rocks", help="terrain kind (default: rocks)")
    s.add_argument("--minutes", type=_minutes, default=2.0, help="minutes of driving (default: 2)")
    s.add_argument("--preset", choices=PRESETS, help="a named recording; 'paper' = 30 min rocks over six "
                                                     "layouts + 30 min planar; 'courses' = 30 min each on tricky "
                                                     "and hard course layouts; 'walled' = the same on other layouts, "
                                                     "walled in as in navigation (ignores --terrain/--minutes/--walls)")
    s.add_argument("--walls", action="store_true", help="course terrains: record them walled in, as navigation "
                                                        "drives them")
    s.add_argument("--seed", type=_seed, default=0, help="seed of layouts, driving and noise (default: 0)")
    s.add_argument("--out", default="bags", help="output directory (default: ./bags)")
    s.add_argument("--jobs", type=_jobs, default=None, help="worker processes (default: one per core)")
    s.add_argument("--bag-minutes", type=_minutes, default=5.0, help="minutes per bag / rock layout (default: 5)")
    s.add_argument("--map-resolution", type=_positive, default=None,
                   help="elevation-map cell size in metres (default 0.045; the real robot's is 0.008)")
    s.add_argument("--no-progress", action="store_true", help="no progress bar")
    s.add_argument("--json", action="store_true", help="print the manifest as JSON")

    d = sub.add_parser("dataset", help="build and inspect training data sets")
    dsub = d.add_subparsers(dest="dataset_command", required=True, parser_class=_Parser)
    db = dsub.add_parser("build", help="build a data set (transitions, maps, patches, split) from bags",
                         description="Align bags to the model rate, extract transitions and terrain patches, "
                                     "split 9:1 by blocks of time, and write a memory-mappable data set.")
    db.add_argument("inputs", nargs="+", metavar="BAG_OR_DIR", help="MCAP bags, or directories of them")
    db.add_argument("--out", required=True, help="output directory (must not exist, see --overwrite)")
    db.add_argument("--topics", default="sim", help="topic preset (sim, real) or a JSON file of topic names")
    db.add_argument("--kind", default=None, help="terrain kind for bags without taljax metadata (e.g. rocks)")
    db.add_argument("--rate", type=_rate, default=10.0, help="model rate in Hz (default: 10)")
    db.add_argument("--map-cells", type=_cells, default=64, help="model map size in cells (default: 64)")
    db.add_argument("--map-length", type=_positive, default=2.88, help="model map extent in m (default: 2.88)")
    db.add_argument("--patches-per-map", type=_number(int, 0, inclusive=True, high=4096), default=16, help="query poses per map (default: 16)")
    db.add_argument("--seed", type=_seed, default=0, help="seed of the split and patch poses (default: 0)")
    db.add_argument("--jobs", type=_jobs, default=None, help="worker processes (default: one per core)")
    db.add_argument("--skip-bad", action="store_true", help="leave out unreadable bags (listed in the manifest)")
    db.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    db.add_argument("--no-progress", action="store_true", help="no progress bar")
    db.add_argument("--json", action="store_true", help="print the manifest as JSON")
    di = dsub.add_parser("info", help="what a data set holds")
    di.add_argument("dir")
    di.add_argument("--json", action="store_true", help="machine-readable output")

    tr = sub.add_parser("train", help="train TAL (stage 1 tal, then stage 2 kd) or a baseline (wmvct, explicit)")
    tsub = tr.add_subparsers(dest="train_command", required=True, parser_class=_Parser)
    for name, hlp in (("wmvct", "the WMVCT baseline: fitted Ackermann gains and ride height, attitude MLP"),
                      ("explicit", "the explicit-patch model: TAL's heads on the real footprint patch"),
                      ("bc", "the behaviour-cloning navigation policy (hindsight goals)")):
        t = tsub.add_parser(name, help=hlp)
        t.add_argument("--data", required=True, help="data set directory (taljax dataset build)")
        t.add_argument("--out", required=True, help="run directory (checkpoint.msgpack, metrics.json)")
        t.add_argument("--epochs", type=_count, default={"wmvct": 30, "explicit": 60, "bc": 30}[name],
                       help="epochs (default: 30 for wmvct and bc, 60 for explicit)")
        t.add_argument("--lr", type=_positive, default=1e-3, help="peak learning rate (default: 1e-3)")
        t.add_argument("--batch", type=_count, default=256, help="transitions per batch (default: 256)")
        t.add_argument("--seed", type=_seed, default=0, help="initialisation and batch order seed")
        t.add_argument("--overwrite", action="store_true",
                       help="replace a run in --out (kept until the new checkpoint is written)")
        t.add_argument("--no-progress", action="store_true", help="no progress bar")
    for name, hlp in (("tal", "stage 1: map and terrain-attentive encoders, fusion, patch decoder"),
                      ("kd", "stage 2: kinodynamics heads on a frozen stage-1 model")):
        t = tsub.add_parser(name, help=hlp)
        t.add_argument("--data", required=True, help="data set directory (taljax dataset build)")
        t.add_argument("--out", required=True, help="run directory (checkpoint.msgpack, metrics.json)")
        if name == "tal":
            t.add_argument("--preset", choices=("fast", "reference"), default=None, help="model preset (default: fast)")
            t.add_argument("--init", default=None,
                           help="start from this TAL run or checkpoint (its preset; fresh optimiser and schedule)")
        else:
            t.add_argument("--tal", required=True,
                           help="stage-1 run directory or checkpoint (a stage-2 one: fine-tune its heads)")
            t.add_argument("--rollout-steps", type=_count, default=None,
                           help="loss on K-step open-loop rollouts (default 1: the paper's one-step loss)")
        # Settings default to None ("not given"): a new run fills in the defaults below, a
        # --resume keeps the run's own and refuses one given that differs.
        t.add_argument("--epochs", type=_count, default=None, help="epochs (default: 4 for tal, 60 for kd)")
        t.add_argument("--max-steps", type=_count, default=None, help="stop after this many steps")
        t.add_argument("--lr", type=_positive, default=None, help="peak learning rate (default: 1e-3)")
        t.add_argument("--batch", type=_count, default=None,
                       help="batch: maps per batch (tal, default 16) or transitions (kd, default 256)")
        t.add_argument("--seed", type=_seed, default=None, help="initialisation and batch order seed (default: 0)")
        t.add_argument("--checkpoint-every", type=_count, default=None,
                       help="also checkpoint every N steps inside an epoch, so an interrupt loses at most N "
                            "(default: 200)")
        t.add_argument("--resume", action="store_true",
                       help="continue the run in --out exactly (settings given must match the run's)")
        t.add_argument("--overwrite", action="store_true",
                       help="replace a run in --out (kept until the new run's first checkpoint)")
        t.add_argument("--devices", type=_jobs, default=None,
                       help="train on the first N visible devices, batch split over them (default: all)")
        t.add_argument("--no-progress", action="store_true", help="no progress bar")

    nv = sub.add_parser("navigate", help="closed-loop navigation trials across rock courses")
    # The names of taljax.planners.REGISTRY, written out: importing it here would load JAX
    # for every command's --help (2 s); a test keeps the two equal.
    nv.add_argument("--planner", required=True, help="tal, tal_reference, mppi_kinematic, mppi_explicit, "
                    "mppi_wmvct, wmvct, rb, bc, ol")
    nv.add_argument("--trials", type=_number(int, 1, inclusive=True, high=MAX_TRIALS), default=10,
                    help=f"number of trials, at most {MAX_TRIALS} (default: 10)")
    nv.add_argument("--seed", type=_seed, default=1000, help="first course layout / noise seed (default: 1000)")
    nv.add_argument("--course", choices=("tricky", "hard"), default="tricky",
                    help="generated course when no --terrain is given (default: tricky)")
    nv.add_argument("--terrain", help="a terrain file (.npz, as taljax.terrain.Terrain.save writes it) to drive on "
                                      "instead")
    nv.add_argument("--goal", type=float, nargs=2, metavar=("X", "Y"), help="goal (world x, y) instead of the course's")
    nv.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep",
                    help="lockstep: the simulation waits for the planner (default); realtime: it does not")
    nv.add_argument("--compute-scale", type=_positive, default=1.0,
                    help="realtime: multiply measured planning time (emulate a slower computer)")
    nv.add_argument("--time-limit", type=_seconds, default=60.0, help="seconds per trial (default: 60)")
    nv.add_argument("--goal-tolerance", type=_positive, default=0.3, help="success radius, m (default: 0.3)")
    nv.add_argument("--checkpoint", help="model checkpoint for the planner (default: the shipped one)")
    nv.add_argument("--samples", type=_number(int, 2, inclusive=True, high=1_000_000), default=400, help="MPPI samples (default: 400)")
    nv.add_argument("--horizon", type=_number(int, 1, inclusive=True, high=10_000), default=20, help="MPPI steps (default: 20)")
    nv.add_argument("--jobs", type=_jobs, default=None, help="processes (default: all cores)")
    nv.add_argument("--json", help="write the trials to this JSON file (checked before the trials run)")
    nv.add_argument("--overwrite", action="store_true", help="replace an existing --json file")
    nv.add_argument("--no-progress", action="store_true", help="no progress bar")

    de = sub.add_parser("demo", help="one navigation episode with TAL-MPPI, live in the browser (the whole system)")
    de.add_argument("--port", type=_port, default=8080, help="viewer port (default: 8080; a busy one moves on)")
    de.add_argument("--seed", type=_seed, default=1000, help="rock layout (default: 1000)")
    de.add_argument("--planner", default="tal", help="planner (default: tal, TAL-MPPI with the shipped checkpoint)")
    de.add_argument("--course", choices=("tricky", "hard"), default="tricky", help="course (default: tricky)")
    de.add_argument("--time-limit", type=_seconds, default=40.0, help="seconds of driving at most (default: 40)")
    de.add_argument("--wait-client", type=_seconds, default=None,
                    help="wait up to this many seconds for a browser before driving")
    de.add_argument("--keep-open", action="store_true", help="keep serving the view after the episode")
    de.add_argument("--headless", action="store_true", help="no viewer: drive and report only")
    de.add_argument("--json", help="write the episode record to this file")
    de.add_argument("--overwrite", action="store_true", help="replace an existing --json file")

    vw = sub.add_parser("view", help="serve a terrain, or replay a bag with TAL and WMVCT predictions")
    src = vw.add_mutually_exclusive_group(required=True)
    src.add_argument("--bag", help="a bag to replay (needs elevation maps)")
    src.add_argument("--terrain", help="a terrain file (.npz) to show")
    vw.add_argument("--port", type=_port, default=8080, help="viewer port (default: 8080)")
    vw.add_argument("--horizon", type=_number(int, 1, inclusive=True, high=10_000), default=40, help="replay: prediction steps (default: 40)")
    vw.add_argument("--speed", type=_positive, default=1.0, help="replay speed (default: real time)")
    vw.add_argument("--seconds", type=_seconds, default=None, help="stop after this many seconds")

    mo = sub.add_parser("model", help="inspect models")
    msub = mo.add_subparsers(dest="model_command", required=True, parser_class=_Parser)
    mi = msub.add_parser("info", help="parameter counts of a TAL preset or of any checkpoint (with its data and losses)")
    mi.add_argument("preset", metavar="PRESET|CHECKPOINT", help="reference, fast, or a checkpoint file / run directory")
    mi.add_argument("--map-cells", type=_cells, default=64, help="map size in cells (default: 64)")
    me = msub.add_parser("export", help="copy a run's checkpoint without its resume state (the file to ship)")
    me.add_argument("run", help="run directory or checkpoint")
    me.add_argument("out", help="output checkpoint file (must not exist, see --overwrite)")
    me.add_argument("--overwrite", action="store_true", help="replace an existing output file")
    mi.add_argument("--json", action="store_true", help="machine-readable output")

    b = sub.add_parser("bag", help="inspect bags")
    bsub = b.add_subparsers(dest="bag_command", required=True, parser_class=_Parser)
    bi = bsub.add_parser("info", help="topics, types, counts and duration of a bag (like `ros2 bag info`)")
    bi.add_argument("file")
    bi.add_argument("--json", action="store_true", help="machine-readable output")
    return p


def _simulate(args) -> int:
    import dataclasses

    from taljax import record
    from taljax.sim.perception import MapConfig

    mc = MapConfig()
    if args.map_resolution is not None:
        mc = dataclasses.replace(mc, resolution=args.map_resolution)
        try:
            mc.validate()
        except ValueError as e:
            return _fail(str(e))
    try:
        specs = (record.preset(args.preset, args.seed, mc) if args.preset else
                 record.plan(args.terrain, args.minutes, args.seed, args.bag_minutes, mc, walls=args.walls))
        record.check_out_dir(args.out, specs)   # before anything is written: what --out holds must fit
    except (ValueError, OSError) as e:
        return _fail(str(e))
    manifest = record.record(specs, args.out, args.jobs, show_progress=not args.no_progress)
    if args.json:
        print(json.dumps(manifest, indent=1, sort_keys=True))
    else:
        run = manifest["last_run"]
        now = set(run["recorded"])
        events = {k: sum(b.get("stats", {}).get(k, 0) for b in manifest["bags"] if b["file"] in now)
                  for k in ("rollover", "stuck")}
        rtf = f", real-time factor {run['real_time_factor']}" if run["real_time_factor"] else ""
        print(f"{len(now)} bag(s) recorded into {os.path.abspath(args.out)} "
              f"({run['recorded_sim_s'] / 60:.1f} min in {run['wall_s']:.1f} s on {run['jobs']} "
              f"process(es){rtf}; {events['rollover']} rollovers, {events['stuck']} stuck); it holds "
              f"{len(manifest['bags'])} bag(s), {manifest['total_sim_s'] / 60:.1f} min")
    return 0


def _bag_info(args) -> int:
    from taljax.bag import BagError, bag_info, format_info

    try:
        info = bag_info(args.file)
    except BagError as e:
        return _fail(str(e))
    print(json.dumps(info, indent=1) if args.json else format_info(info))
    return 0


def _dataset_build(args) -> int:
    from taljax import dataset

    try:
        topics = dataset.load_topics(args.topics)
        cfg = dataset.DatasetConfig(rate_hz=args.rate, map_cells=args.map_cells, map_length=args.map_length,
                                    patches_per_map=args.patches_per_map, seed=args.seed)
        m = dataset.build(args.inputs, args.out, topics, cfg, jobs=args.jobs, skip_bad=args.skip_bad,
                          kind=args.kind, overwrite=args.overwrite, show_progress=not args.no_progress)
    except dataset.DatasetError as e:
        return _fail(str(e))
    for d in m.get("duplicates", []):
        print(f"taljax: note: {d['path']} is the {d['reason']} as {d['same_as']}; read once", file=sys.stderr)
    if args.json:
        print(json.dumps(m, indent=1))
    else:
        print(_dataset_summary(m, os.path.abspath(args.out)))
    return 0


def _dataset_summary(m: dict, path: str) -> str:
    sp = m["split"]
    g = m["map_geometry"]
    lines = [f"data set {path}",
             f"  sources:     {len(m['sources'])} bag(s)" + (f", {len(m['skipped'])} skipped" if m["skipped"] else "")
             + (f", {len(m['duplicates'])} duplicate(s) read once" if m.get("duplicates") else ""),
             f"  kinds:       {', '.join(m['kinds'])}",
             f"  rate:        {m['config']['rate_hz']:g} Hz",
             f"  maps:        {g['cells']} x {g['cells']} cells over {g['length']:g} m ({g['resolution']:.4f} m)",
             f"  patches:     {m['patch_geometry']['shape'][0]} x {m['patch_geometry']['shape'][1]} cells "
             f"({m['patch_geometry']['footprint'][0]:g} m x {m['patch_geometry']['footprint'][1]:g} m)"]
    for name in ("train", "test"):
        s = sp[name]
        kinds = ", ".join(f"{k} {v}" for k, v in s["by_kind"].items())
        lines.append(f"  {name + ':':<12} {s['transitions']} transitions ({kinds}), {s['maps']} maps, "
                     f"{s['patches']} patches")
    for sk in m["skipped"]:
        lines.append(f"  skipped:     {sk['reason']}")
    return "\n".join(lines)


def _dataset_info(args) -> int:
    from taljax import dataset

    if not os.path.isdir(args.dir):
        return _fail(f"{args.dir}: not a data set directory" if os.path.exists(args.dir) else
                     f"{args.dir}: no such data set")
    try:
        m = dataset.info(args.dir)
    except dataset.DatasetError as e:
        return _fail(str(e))
    print(json.dumps(m, indent=1) if args.json else _dataset_summary(m, os.path.abspath(args.dir)))
    return 0


def _model_info(args) -> int:
    import jax

    from taljax import checkpoint
    from taljax.models import tal

    meta = None
    if args.preset in tal.PRESETS:
        try:
            cfg = tal.preset(args.preset, map_cells=args.map_cells)
        except ValueError as e:
            return _fail(str(e))
        # Shapes are all a count needs: trace the initialiser, never run it (seconds, not 30).
        variables = jax.eval_shape(tal.TAL(cfg).init, jax.random.PRNGKey(0))
    else:
        path = os.path.join(args.preset, "checkpoint.msgpack") if os.path.isdir(args.preset) else args.preset
        if not os.path.exists(path):
            return _fail(f"{args.preset}: not a preset ({', '.join(tal.PRESETS)}) nor a checkpoint")
        try:
            ck = checkpoint.load(path)
        except checkpoint.CheckpointError as e:
            return _fail(str(e))
        cfg, variables, meta = ck.config, ck.variables, ck.meta
        if ck.kind != "tal":
            return _baseline_info(ck, args.json)
    counts = tal.param_counts(variables)
    info = {"preset": cfg.preset, "map_cells": cfg.map_cells, "params": counts}
    if meta is not None:
        info.update({k: meta.get(k) for k in ("stage", "provenance", "stage1", "stage2", "steps")})
    if args.json:
        print(json.dumps(info, indent=1))
        return 0
    print(f"TAL preset {cfg.preset} ({cfg.map_cells} x {cfg.map_cells} maps)")
    for k, v in counts.items():
        print(f"  {k:<10} {v:>12,d}")
    print(f"  float32    {counts['total'] * 4 / 2**20:>10.1f} MiB")
    if meta is not None:
        prov = meta.get("provenance", {})
        print(f"  trained:   stage {meta.get('stage')}, {meta.get('steps')} steps on {prov.get('data')} "
              f"({prov.get('transitions_train')} train transitions, {prov.get('patches_train')} patches)")
        if meta.get("stage1"):
            s1 = meta["stage1"]
            print(f"  stage 1:   test patch RMSE {s1['patch_rmse_m'] * 100:.2f} cm "
                  f"(mean patch {s1['mean_patch_rmse_m'] * 100:.2f} cm)")
        if meta.get("stage2"):
            s2 = meta["stage2"]
            print("  stage 2:   test one-step MAE " + ", ".join(
                f"{d} {s2['mae'][d]:.4f} (cv {s2['mae_constant_velocity'][d]:.4f})" for d in s2["mae"]))
    return 0


def _baseline_info(ck, as_json: bool) -> int:
    import jax
    import numpy as np

    n = sum(int(np.prod(np.shape(x))) for x in jax.tree_util.tree_leaves(ck.variables.get("params", {})))
    info = {"model": ck.kind, "map_cells": ck.config.map_cells, "params": {"total": n},
            **{k: ck.meta.get(k) for k in ("stage", "provenance", "gains", "steps", "test")}}
    if as_json:
        print(json.dumps(info, indent=1))
        return 0
    print(f"{ck.kind} model ({ck.config.map_cells} x {ck.config.map_cells} maps), {n:,d} trained parameters")
    if ck.meta.get("gains"):
        print("  gains:     " + ", ".join(f"{k} {v:.4f}" for k, v in ck.meta["gains"].items()))
    if ck.meta.get("test"):
        print("  test one-step MAE " + ", ".join(f"{d} {v:.4f}" for d, v in ck.meta["test"]["mae"].items()))
    return 0


def _model_export(args) -> int:
    from taljax import checkpoint
    from taljax._fs import check_output_file

    try:
        check_output_file(args.out, args.overwrite, "output")
        c = checkpoint.export(args.run, args.out)
    except (checkpoint.CheckpointError, ValueError) as e:
        return _fail(str(e))
    what = f"preset {c.config.preset}" if c.kind == "tal" else f"model {c.kind}"
    print(f"{args.out}: {os.path.getsize(args.out) / 2**20:.2f} MiB, {what}, stage {c.meta.get('stage')}")
    return 0


_TRAIN_DEFAULTS = {"tal": {"epochs": 4}, "kd": {"epochs": 60}}   # the rest: TrainConfig's own


def _train(args) -> int:
    import dataclasses

    from taljax import train

    if args.train_command in train.BASELINES:
        cfg = train.BaselineConfig(epochs=args.epochs, batch_size=args.batch, lr=args.lr, seed=args.seed)
        try:
            r = train.train_baseline(args.train_command, args.data, args.out, cfg, show_progress=not args.no_progress,
                                     overwrite=args.overwrite)
        except (train.TrainError, ValueError) as e:
            return _fail(str(e), 1 if isinstance(e, train.NonFiniteLoss) else 2)
        print(f"checkpoint: {r['checkpoint']} ({r['steps']} steps)")
        for d, v in r["test"]["mae"].items():
            print(f"test one-step MAE {d:<6} {v:.5f}")
        return 0

    stage = args.train_command
    given = {k: v for k, v in (("epochs", args.epochs), ("lr", args.lr), ("seed", args.seed),
                               ("rollout_steps", getattr(args, "rollout_steps", None)),
                               ("checkpoint_every", args.checkpoint_every),
                               ("maps_per_batch" if stage == "tal" else "batch_size", args.batch)) if v is not None}
    try:
        if args.resume:   # the run's settings, with what this call gives (train refuses a differing one)
            cfg = dataclasses.replace(train.recorded_config(args.out), max_steps=args.max_steps, **given)
        else:
            cfg = train.TrainConfig(stage=stage, max_steps=args.max_steps, **{**_TRAIN_DEFAULTS[stage], **given})
        r = train.train(args.data, args.out, stage=stage, preset=getattr(args, "preset", None),
                        tal_run=getattr(args, "tal", None), cfg=cfg, resume=args.resume,
                        show_progress=not args.no_progress, devices=args.devices, init=getattr(args, "init", None),
                        overwrite=args.overwrite)
    except (train.TrainError, ValueError) as e:
        return _fail(str(e), 1 if isinstance(e, train.NonFiniteLoss) else 2)
    if r.get("already_complete"):
        print(f"{args.out}: already complete ({r['steps']} steps); nothing to do")
        return 0
    print(f"checkpoint: {r['checkpoint']} ({r['steps']} steps on {r['devices']} device(s))")
    t = r["test"]
    if "stage1" in t:
        print(f"test patch RMSE {t['stage1']['patch_rmse_m'] * 100:.2f} cm "
              f"(predicting the mean patch: {t['stage1']['mean_patch_rmse_m'] * 100:.2f} cm)")
    if "stage2" in t:
        for d, v in t["stage2"]["mae"].items():
            print(f"test one-step MAE {d:<6} {v:.5f}   constant velocity {t['stage2']['mae_constant_velocity'][d]:.5f}")
        r_ev = t["stage2"].get("rollout")
        if r_ev and r_ev["rollouts"]:
            print(f"test {r_ev['steps']}-step open-loop MAE after the last step: "
                  + ", ".join(f"{d} {v:.4f}" for d, v in r_ev["mae_last"].items()))
    return 0


def _navigate(args) -> int:
    from taljax import checkpoint, navigate
    from taljax._fs import atomic_file, check_output_file

    if args.seed + args.trials - 1 > MAX_SEED:
        return _fail(f"--seed {args.seed} with --trials {args.trials} runs past the last seed {MAX_SEED}")
    if args.json:
        try:  # before the trials: minutes of driving must not be lost to a bad path at the end
            check_output_file(args.json, args.overwrite, "--json")
        except ValueError as e:
            return _fail(str(e))
    cfg = navigate.TrialConfig(time_limit_s=args.time_limit, goal_tolerance=args.goal_tolerance, mode=args.mode,
                               compute_scale=args.compute_scale, level=args.course)
    try:
        r = navigate.run_trials(args.planner, args.trials, args.seed, cfg, terrain_path=args.terrain,
                                checkpoint=args.checkpoint, mppi_kw={"samples": args.samples, "horizon": args.horizon},
                                jobs=args.jobs, goal=args.goal, show_progress=not args.no_progress)
    except (navigate.NavigationError, checkpoint.CheckpointError, ValueError) as e:
        return _fail(str(e))
    print(f"{'seed':>6} {'outcome':<9}{'time s':>8}{'path m':>8}{'|roll| mean/max':>17}{'|pitch| mean/max':>18}"
          f"{'plan Hz':>9}")
    for t in r["trials"]:
        print(f"{t['seed']:>6} {t['outcome']:<9}{t['time_s']:>8.1f}{t['path_length_m']:>8.2f}"
              f"{t['roll_mean']:>9.3f}/{t['roll_max']:.2f}{t['pitch_mean']:>10.3f}/{t['pitch_max']:.2f}"
              f"{t['planning_hz']:>9.1f}")
    ts = f", time {r['time_s_mean']:.1f} +- {r['time_s_std']:.1f} s" if r["time_s_mean"] is not None else ""
    print(f"{args.planner}: {r['successes']}/{r['n_trials']} successes{ts} ({args.mode}"
          f"{f', compute x{args.compute_scale:g}' if args.mode == 'realtime' else ''}; {r['wall_s']:.0f} s wall)")
    if args.json:
        with atomic_file(args.json, "w") as f:
            json.dump(r, f, indent=1)
    return 0


def _demo(args) -> int:
    from taljax import navigate, planners, viewer
    from taljax._fs import atomic_file, check_output_file

    if args.planner not in planners.SHIPPED:
        return _fail(f"unknown demo planner {args.planner!r}; choose from {', '.join(planners.SHIPPED)}")
    try:
        if args.json:
            check_output_file(args.json, args.overwrite, "--json")
        rec = viewer.run_demo(port=args.port, seed=args.seed, planner=args.planner, course=args.course,
                              time_limit=args.time_limit, keep_open=args.keep_open, headless=args.headless,
                              wait_client_s=args.wait_client or 0.0)
    except (navigate.NavigationError, viewer.ViewerError, ValueError) as e:
        return _fail(str(e))
    if args.json:
        with atomic_file(args.json, "w") as f:
            json.dump(rec, f)
    return 0


def _view(args) -> int:
    from taljax import viewer
    from taljax.bag import BagError
    from taljax.terrain import Terrain, TerrainError

    if args.terrain:
        try:
            ter = Terrain.load(args.terrain)
        except (OSError, TerrainError, ValueError) as e:
            return _fail(f"{args.terrain}: cannot load the terrain ({e})")
        try:
            viewer.view_terrain(ter, port=args.port, seconds=args.seconds)
        except viewer.ViewerError as e:
            return _fail(str(e))
        return 0
    if not os.path.isfile(args.bag):
        return _fail(f"{args.bag}: no such bag")
    try:
        viewer.replay_bag(args.bag, port=args.port, horizon=args.horizon, speed=args.speed, seconds=args.seconds)
    except (BagError, viewer.ViewerError) as e:
        return _fail(str(e))
    return 0


# What an interrupt leaves behind, by command: the one line printed with exit 130.
_INTERRUPTED = {
    "simulate": "finished bags are complete, their manifest up to date; nothing partial kept",
    "dataset": "no data set written; an existing --out is unchanged",
    "train": lambda a: (f"the last complete checkpoint in {a.out} is kept" +
                        (" (an --overwrite keeps the old run's until the new one's first)" if a.overwrite else
                         " (--resume continues from it)")
                        if os.path.exists(os.path.join(a.out, "checkpoint.msgpack")) else
                        f"no checkpoint written to {a.out}"),
    "navigate": "no trials written",
    "demo": "episode stopped",
    "view": "stopped",
    "model": "nothing written",
    "bag": "nothing written",
}


def _run(args) -> int:
    if args.command in ("demo", "navigate", "view"):   # the commands that compile planners
        from taljax import _cache

        _cache.enable()
    if args.command == "simulate":
        return _simulate(args)
    if args.command == "bag" and args.bag_command == "info":
        return _bag_info(args)
    if args.command == "model" and args.model_command == "export":
        return _model_export(args)
    if args.command == "model":
        return _model_info(args)
    if args.command == "train":
        return _train(args)
    if args.command == "navigate":
        return _navigate(args)
    if args.command == "demo":
        return _demo(args)
    if args.command == "view":
        return _view(args)
    if args.command == "dataset":
        return _dataset_build(args) if args.dataset_command == "build" else _dataset_info(args)
    return _fail(f"unknown command {args.command}")


def _interrupted(command: str | None, args) -> int:
    from taljax import _interrupt

    _interrupt.end()
    what = _INTERRUPTED.get(command, "nothing written")
    what = (what(args) if args is not None else "nothing written") if callable(what) else what
    print(f"taljax: interrupted ({_interrupt.received() or 'SIGINT'}); {what}", file=sys.stderr)
    return 130


def main(argv=None) -> int:
    from taljax import _interrupt

    # First of all, before argparse imports the stages and any of them starts JAX / XLA:
    # from here on SIGINT and SIGTERM end the command with exit 130, whenever they come.
    with _interrupt.handling():
        return _main(argv)


def _main(argv) -> int:
    from taljax import _interrupt

    args = None
    # The command's name, for the message of an interrupt that comes before parsing ends.
    command = next((a for a in (sys.argv[1:] if argv is None else argv) if not a.startswith("-")), None)
    try:
        args = build_parser().parse_args(argv)
        code = _run(args)
        sys.stdout.flush()  # here, where a closed pipe is caught, not at exit
        return code
    except BrokenPipeError:
        # The reader went away (`taljax model info ... | head -1`): stop quietly, as a
        # program killed by SIGPIPE would, without a second error when Python flushes.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    except KeyboardInterrupt:
        return _interrupted(command, args)
    except Exception:
        # An interrupt can surface as another error: numpy's C import, interrupted,
        # reports an ImportError. After a signal, whatever ends the command is that signal.
        if _interrupt.received() is None:
            raise
        return _interrupted(command, args)


def entry() -> None:
    """The ``taljax`` program: :func:`main`, then exit with its code. After an interrupt the
    process ends once the exit handlers ran (outputs are already committed or cleaned up by
    then), without the interpreter's teardown, which can crash while XLA threads that the
    signal cut short are still compiling (seen as a segmentation fault after the message)."""
    code = main()
    if code == 130:
        import atexit

        # The exit handlers (multiprocessing's: semaphores, the resource tracker) still run;
        # what is skipped is the interpreter's own teardown.
        atexit._run_exitfuncs()
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(130)
    sys.exit(code)


if __name__ == "__main__":
    entry()
