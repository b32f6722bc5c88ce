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


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if args.command == "simulate":
            return _simulate(args)
        if args.command == "bag" and args.bag_command == "info":
            return _bag_info(args)
    except KeyboardInterrupt:
        print("taljax: interrupted (finished bags are complete; nothing partial kept)", file=sys.stderr)
        return 130
    return _fail(f"unknown command {args.command}")


if __name__ == "__main__":
    sys.exit(main())
