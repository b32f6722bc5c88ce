"""``taljax simulate``, ``taljax bag``, ``taljax dataset``: recording bags and building data sets."""

from __future__ import annotations

import json
import os
import sys

from taljax.cli import _common as c


def add_parsers(sub) -> None:
    from taljax.record import PRESETS
    from taljax.terrain import KINDS

    s = sub.add_parser("simulate", help="drive the simulated robot and record ROS 2 bags (MCAP)",
                       description="Drive the simulated Verti-4-Wheeler and record ROS 2 bags (MCAP), one per "
                                   "rock layout / planar run, in parallel processes.")
    s.add_argument("--terrain", choices=KINDS, default="rocks", help="terrain kind (default: rocks)")
    s.add_argument("--minutes", type=c.minutes, default=2.0, help="minutes of driving (default: 2)")
    s.add_argument("--preset", choices=PRESETS, help="a named recording; 'paper' = 30 min rocks over six "
                                                     "layouts + 30 min planar; 'courses' = 30 min each on tricky "
                                                     "and hard course layouts; 'walled' = the same on other layouts, "
                                                     "walled in as in navigation (ignores --terrain/--minutes/--walls)")
    s.add_argument("--walls", action="store_true", help="course terrains: record them walled in, as navigation "
                                                        "drives them")
    s.add_argument("--seed", type=c.seed, default=0, help="seed of layouts, driving and noise (default: 0)")
    s.add_argument("--out", default="bags", help="output directory (default: ./bags)")
    s.add_argument("--jobs", type=c.jobs, default=None, help="worker processes (default: one per core)")
    c.add_ray(s, "bags")
    s.add_argument("--bag-minutes", type=c.minutes, default=5.0, help="minutes per bag / rock layout (default: 5)")
    s.add_argument("--map-resolution", type=c.positive, default=None,
                   help="elevation-map cell size in metres (default 0.045; the real robot's is 0.008)")
    s.add_argument("--no-progress", action="store_true", help="no progress bar")
    s.add_argument("--json", action="store_true", help="print the manifest as JSON")
    s.set_defaults(func=_simulate)

    d = sub.add_parser("dataset", help="build and inspect training data sets")
    dsub = d.add_subparsers(dest="dataset_command", required=True, parser_class=c.Parser)
    db = dsub.add_parser("build", help="build a data set (transitions, maps, patches, split) from bags",
                         description="Align bags to the model rate, extract transitions and terrain patches, "
                                     "split 9:1 by blocks of time, and write a memory-mappable data set.")
    db.add_argument("inputs", nargs="+", metavar="BAG_OR_DIR",
                    help="bags (.mcap, ROS 1 .bag, ROS 2 bag folders) or folders holding them at any depth")
    db.add_argument("--out", required=True, help="output directory (must not exist, see --overwrite)")
    db.add_argument("--topics", default="sim", help="topic preset (sim, real) or a JSON file of topic names")
    db.add_argument("--kind", default=None, help="terrain kind for bags without taljax metadata (e.g. rocks)")
    db.add_argument("--rate", type=c.rate, default=10.0, help="model rate in Hz (default: 10)")
    db.add_argument("--map-cells", type=c.cells, default=64, help="model map size in cells (default: 64)")
    db.add_argument("--map-length", type=c.positive, default=2.88, help="model map extent in m (default: 2.88)")
    db.add_argument("--patches-per-map", type=c.number(int, 0, inclusive=True, high=4096), default=16, help="query poses per map (default: 16)")
    db.add_argument("--seed", type=c.seed, default=0, help="seed of the split and patch poses (default: 0)")
    db.add_argument("--jobs", type=c.jobs, default=None, help="worker processes (default: one per core)")
    db.add_argument("--skip-bad", action="store_true", help="leave out unreadable bags (listed in the manifest)")
    db.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    db.add_argument("--no-progress", action="store_true", help="no progress bar")
    db.add_argument("--json", action="store_true", help="print the manifest as JSON")
    di = dsub.add_parser("info", help="what a data set holds")
    di.add_argument("dir")
    di.add_argument("--json", action="store_true", help="machine-readable output")
    db.set_defaults(func=_dataset_build)
    di.set_defaults(func=_dataset_info)

    b = sub.add_parser("bag", help="inspect and convert bags")
    bsub = b.add_subparsers(dest="bag_command", required=True, parser_class=c.Parser)
    bi = bsub.add_parser("info", help="format, topics, types, counts and duration of bags (like `ros2 bag info`)")
    bi.add_argument("file", metavar="BAG_OR_DIR", help="a bag (.mcap, .bag, ROS 2 bag folder) or a folder of bags")
    bi.add_argument("--json", action="store_true", help="machine-readable output")
    bi.set_defaults(func=_bag_info)
    bc = bsub.add_parser("convert", help="a ROS 1 or ROS 2 sqlite3 bag to ROS 2 MCAP (messages in ROS 2 types)",
                         description="Convert a ROS 1 .bag or a ROS 2 sqlite3 bag to ROS 2 MCAP with the same "
                                     "messages in ROS 2 (Humble) types: OUT ending in .mcap is one MCAP file, "
                                     "anything else a ROS 2 bag folder.")
    bc.add_argument("input", metavar="IN")
    bc.add_argument("out", metavar="OUT")
    bc.add_argument("--overwrite", action="store_true", help="replace an existing OUT (only a bag)")
    bc.add_argument("--json", action="store_true", help="print what was written as JSON")
    bc.set_defaults(func=_bag_convert)


# What an interrupt leaves behind: the one line printed with exit 130.
INTERRUPTED = {
    "simulate": "finished bags are complete and kept (the manifest lists them, or the next run reads their "
                "specs from them); nothing partial kept",
    "dataset": "no data set written; an existing --out is unchanged",
    "bag": "nothing written (a conversion leaves no OUT)",
}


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
            return c.fail(str(e))
    from taljax.executor import ExecutorError, connect

    try:
        specs = (record.preset(args.preset, args.seed, mc) if args.preset else
                 record.plan(args.terrain, args.minutes, args.seed, args.bag_minutes, mc, walls=args.walls))
        if args.ray:
            connect(args.ray)   # before --out is created: a cluster that is not there leaves nothing
        record.check_out_dir(args.out, specs)   # before anything is written: what --out holds must fit
    except (ValueError, OSError, ExecutorError) as e:
        return c.fail(str(e))
    try:
        manifest = record.record(specs, args.out, args.jobs, show_progress=not args.no_progress, ray=args.ray)
    except (ValueError, ExecutorError) as e:   # ValueError: another recorder holds --out
        return c.fail(str(e))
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
              f"{'Ray CPU(s)' if run['executor'] == 'ray' else 'process(es)'}{rtf}; {_plural(events['rollover'], 'rollover')}, {events['stuck']} stuck); it holds "
              f"{len(manifest['bags'])} bag(s), {manifest['total_sim_s'] / 60:.1f} min")
    return 0


def _plural(n: int, noun: str) -> str:
    return f"{n} {noun}" + ("" if n == 1 else "s")


def _bag_info(args) -> int:
    from taljax.bag import BagError, bag_info, format_info
    from taljax.bag.sources import find_bags

    try:
        # A folder that is no bag itself: every bag in it, at any depth.
        paths = [args.file] if not os.path.isdir(args.file) else find_bags([args.file])
        infos = [bag_info(p) for p in paths]
    except BagError as e:
        return c.fail(str(e))
    if args.json:
        print(json.dumps(infos[0] if len(infos) == 1 and paths[0] == args.file else infos, indent=1))
    else:
        print("\n\n".join(format_info(i) for i in infos))
    return 0


def _bag_convert(args) -> int:
    from taljax.bag import BagError
    from taljax.bag.convert import convert

    try:
        r = convert(args.input, args.out, overwrite=args.overwrite)
    except BagError as e:
        return c.fail(str(e))
    print(json.dumps(r, indent=1) if args.json else
          f"{r['messages']} messages on {len(r['topics'])} topics: {r['in']} ({r['from_format']}) -> "
          f"{r['out']} ({r['format']})")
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
        return c.fail(str(e))
    for w in m.get("warnings", []):
        print(f"taljax: warning: {w}", file=sys.stderr)
    for d in m.get("duplicates", []):
        print(f"taljax: note: {d['path']} is the {d['reason']} as {d['same_as']}; used once", file=sys.stderr)
    if args.json:
        print(json.dumps(m, indent=1))
    else:
        print(_dataset_summary(m, os.path.abspath(args.out)))
    return 0


def _formats(sources: list[dict]) -> str:
    """``"2 ros1, 1 mcap"``: the sources' bag formats (data sets built before formats were
    recorded read as mcap, the only format then)."""
    counts: dict[str, int] = {}
    for s in sources:
        counts[s.get("format", "mcap")] = counts.get(s.get("format", "mcap"), 0) + 1
    return ", ".join(f"{n} {f}" for f, n in sorted(counts.items()))


def _dataset_summary(m: dict, path: str) -> str:
    sp = m["split"]
    g = m["map_geometry"]
    lines = [f"data set {path}",
             f"  sources:     {len(m['sources'])} bag(s) ({_formats(m['sources'])})"
             + (f", {len(m['skipped'])} skipped" if m["skipped"] else "")
             + (f", {len(m['duplicates'])} duplicate(s) used once" if m.get("duplicates") else ""),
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
        return c.fail(f"{args.dir}: not a data set directory" if os.path.exists(args.dir) else
                     f"{args.dir}: no such data set")
    try:
        m = dataset.info(args.dir)
    except dataset.DatasetError as e:
        return c.fail(str(e))
    print(json.dumps(m, indent=1) if args.json else _dataset_summary(m, os.path.abspath(args.dir)))
    return 0
