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


def _number(cast, low, inclusive: bool):
    """argparse type: ``cast`` the text and require it above (or at) ``low``, finite."""
    kind = "an integer" if cast is int else "a number"
    bound = f">= {low}" if inclusive else ("positive" if low == 0 else f"> {low}")

    def parse(v: str):
        try:
            x = cast(v)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not {kind}: {v!r}") from None
        if not (math.isfinite(x) and (x >= low if inclusive else x > low)):
            raise argparse.ArgumentTypeError(f"must be {bound}, got {v}")
        return x

    return parse


_positive = _number(float, 0, inclusive=False)
_seed = _number(int, 0, inclusive=True)
_jobs = _number(int, 1, inclusive=True)


def build_parser() -> argparse.ArgumentParser:
    from taljax import __version__
    from taljax.record import PRESETS
    from taljax.terrain import KINDS

    p = _Parser(prog="taljax", description="Terrain-Attentive Learning of 6-DoF kinodynamics, and planning with it.")
    p.add_argument("--version", action="version", version=f"taljax {__version__}")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    s = sub.add_parser("simulate", help="drive the simulated robot and record ROS 2 bags (MCAP)",
                       description="Drive the simulated Verti-4-Wheeler and record ROS 2 bags (MCAP), one per "
                                   "rock layout / planar run, in parallel processes.")
    s.add_argument("--terrain", choices=KINDS, default="rocks", help="terrain kind (default: rocks)")
    s.add_argument("--minutes", type=_positive, default=2.0, help="minutes of driving (default: 2)")
    s.add_argument("--preset", choices=PRESETS, help="a named recording; 'paper' = 30 min rocks over six "
                                                     "layouts + 30 min planar (ignores --terrain/--minutes)")
    s.add_argument("--seed", type=_seed, default=0, help="seed of layouts, driving and noise (default: 0)")
    s.add_argument("--out", default="bags", help="output directory (default: ./bags)")
    s.add_argument("--jobs", type=_jobs, default=None, help="worker processes (default: one per core)")
    s.add_argument("--bag-minutes", type=_positive, default=5.0, help="minutes per bag / rock layout (default: 5)")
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
    db.add_argument("--rate", type=_positive, default=10.0, help="model rate in Hz (default: 10)")
    db.add_argument("--map-cells", type=_jobs, default=64, help="model map size in cells (default: 64)")
    db.add_argument("--map-length", type=_positive, default=2.88, help="model map extent in m (default: 2.88)")
    db.add_argument("--patches-per-map", type=_seed, default=16, help="query poses per map (default: 16)")
    db.add_argument("--seed", type=_seed, default=0, help="seed of the split and patch poses (default: 0)")
    db.add_argument("--jobs", type=_jobs, default=None, help="worker processes (default: one per core)")
    db.add_argument("--skip-bad", action="store_true", help="leave out unreadable bags (listed in the manifest)")
    db.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    db.add_argument("--no-progress", action="store_true", help="no progress bar")
    db.add_argument("--json", action="store_true", help="print the manifest as JSON")
    di = dsub.add_parser("info", help="what a data set holds")
    di.add_argument("dir")
    di.add_argument("--json", action="store_true", help="machine-readable output")

    mo = sub.add_parser("model", help="inspect models")
    msub = mo.add_subparsers(dest="model_command", required=True, parser_class=_Parser)
    mi = msub.add_parser("info", help="parameter count of every component of a TAL preset")
    mi.add_argument("preset", help="reference or fast")
    mi.add_argument("--map-cells", type=_jobs, default=64, help="map size in cells (default: 64)")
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
                 record.plan(args.terrain, args.minutes, args.seed, args.bag_minutes, mc))
        record.check_out_dir(args.out)
    except (ValueError, OSError) as e:
        return _fail(str(e))
    manifest = record.record(specs, args.out, args.jobs, show_progress=not args.no_progress)
    if args.json:
        print(json.dumps(manifest, indent=1, sort_keys=True))
    else:
        run = manifest["last_run"]
        events = {k: sum(b.get("stats", {}).get(k, 0) for b in manifest["bags"]) for k in ("rollover", "stuck")}
        rtf = f", real-time factor {run['real_time_factor']}" if run["real_time_factor"] else ""
        print(f"{len(manifest['bags'])} bag(s) in {os.path.abspath(args.out)} "
              f"({run['recorded_sim_s'] / 60:.1f} min recorded in {run['wall_s']:.1f} s on {run['jobs']} "
              f"process(es){rtf}; {events['rollover']} rollovers, {events['stuck']} stuck)")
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
    if args.json:
        print(json.dumps(m, indent=1))
    else:
        print(_dataset_summary(m, os.path.abspath(args.out)))
    return 0


def _dataset_summary(m: dict, path: str) -> str:
    sp = m["split"]
    g = m["map_geometry"]
    lines = [f"data set {path}",
             f"  sources:     {len(m['sources'])} bag(s)" + (f", {len(m['skipped'])} skipped" if m["skipped"] else ""),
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

    try:
        m = dataset.info(args.dir)
    except dataset.DatasetError as e:
        return _fail(str(e))
    print(json.dumps(m, indent=1) if args.json else _dataset_summary(m, os.path.abspath(args.dir)))
    return 0


def _model_info(args) -> int:
    import jax

    from taljax.models import tal

    try:
        cfg = tal.preset(args.preset, map_cells=args.map_cells)
    except ValueError as e:
        return _fail(str(e))
    counts = tal.param_counts(tal.TAL(cfg).init(jax.random.PRNGKey(0)))
    if args.json:
        print(json.dumps({"preset": cfg.preset, "map_cells": cfg.map_cells, "params": counts}, indent=1))
    else:
        print(f"TAL preset {cfg.preset} ({cfg.map_cells} x {cfg.map_cells} maps)")
        for k, v in counts.items():
            print(f"  {k:<10} {v:>12,d}")
        print(f"  float32    {counts['total'] * 4 / 2**20:>10.1f} MiB")
    return 0


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if args.command == "simulate":
            return _simulate(args)
        if args.command == "bag" and args.bag_command == "info":
            return _bag_info(args)
        if args.command == "model":
            return _model_info(args)
        if args.command == "dataset":
            return _dataset_build(args) if args.dataset_command == "build" else _dataset_info(args)
    except KeyboardInterrupt:
        print("taljax: interrupted (finished bags are complete; nothing partial kept)", file=sys.stderr)
        return 130
    return _fail(f"unknown command {args.command}")


if __name__ == "__main__":
    sys.exit(main())
