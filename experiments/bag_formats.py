"""The same drive in three formats gives the same data set, and its maps are the known terrain.

    python experiments/bag_formats.py [--seconds 60] [--out experiments/results/bag_formats.json]

Writes one drive (``--seconds``, 360 x 360 maps at 0.008 m and 5 Hz, the real robot's
topics) with rosbags' writers (not taljax) as a ROS 1 bag (lz4 chunks), a ROS 2 sqlite3
folder and a ROS 2 MCAP folder; builds a data set from each (64-cell maps, as the shipped
checkpoints expect) and one at native size (``map_cells=360``) from the ROS 1 bag; compares
ticks, poses, controls and maps across formats, the maps with the terrain at the model's
cell centres, and builds once more from a parent folder holding the bags at two depths.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "benchmarks"))
import _rosbag_drive as RD  # noqa: E402
from _util import write_json  # noqa: E402

COMPARED = ("tick_time", "tick_pose", "tick_quat", "tick_twist", "tick_control", "tick_map", "map_heights",
            "map_known", "map_center", "patch_patch", "trans_tick", "tick_split")


def _terrain_error(a) -> float:
    """Largest |map - terrain| over every map cell, metres (model cell centres)."""
    n = a["map_heights"].shape[1]
    off = (np.arange(n) - (n - 1) / 2) * (2.88 / n)
    worst = 0.0
    for h, (cx, cy) in zip(a["map_heights"], a["map_center"]):
        x, y = np.meshgrid(cx + off, cy + off, indexing="ij")
        worst = max(worst, float(np.abs(h - RD.terrain_height(x, y)).max()))
    return worst


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "bag_formats.json"))
    args = ap.parse_args(argv)

    from taljax import bag, dataset as D

    drive = RD.Drive(duration=args.seconds)
    work = tempfile.mkdtemp(prefix="taljax-formats-")
    topics = bag.Topics(**RD.TOPICS)
    try:
        root = os.path.join(work, "robot")
        os.makedirs(os.path.join(root, "day2"))
        paths = {"ros1 (lz4)": RD.write_ros1(os.path.join(root, "drive.bag"), drive, "lz4"),
                 "ros2 sqlite3": RD.write_ros2(os.path.join(root, "day2", "sqlite3"), drive, "sqlite3"),
                 "ros2 mcap": RD.write_ros2(os.path.join(work, "mcap"), drive, "mcap")}
        arrays, rows = {}, {}
        for name, p in paths.items():
            out = os.path.join(work, "ds-" + name.split()[1].strip("()"))
            m = D.build([p], out, topics=topics, kind="rocks", show_progress=False, jobs=1)
            arrays[name] = D.Dataset.load(out, mmap=False).arrays
            rows[name] = {"format": m["sources"][0]["format"], "ticks": m["sources"][0]["counts"]["ticks"],
                          "maps_used": m["sources"][0]["counts"]["maps_used"],
                          "map_source": m["sources"][0]["map_source"]}
        ref = arrays["ros1 (lz4)"]
        diffs = {name: {k: float(np.abs(np.asarray(a[k], np.float64) - np.asarray(ref[k], np.float64)).max())
                        for k in COMPARED} for name, a in arrays.items()}
        native = D.build([paths["ros1 (lz4)"]], os.path.join(work, "ds-native"), topics=topics, kind="rocks",
                         cfg=D.DatasetConfig(map_cells=360), show_progress=False, jobs=1)
        nat = D.Dataset.load(os.path.join(work, "ds-native"), mmap=False).arrays
        parent = D.build([root], os.path.join(work, "ds-parent"), topics=topics, kind="rocks",
                         show_progress=False, jobs=1)
        result = {"experiment": "bag_formats", "command": "python experiments/bag_formats.py"
                  + (f" --seconds {args.seconds:g}" if args.seconds != 60.0 else ""), "drive_s": args.seconds, "map_cells": drive.map_cells,
                  "map_resolution": drive.map_resolution, "written_by": "rosbags", "bags": rows,
                  "max_abs_diff_vs_ros1": diffs,
                  "identical": all(v == 0.0 for d in diffs.values() for v in d.values()),
                  "terrain_error_m": {"64 cells": _terrain_error(ref), "360 cells (native)": _terrain_error(nat)},
                  "native": {"cells": native["map_geometry"]["cells"], "maps": int(len(nat["map_heights"]))},
                  "parent_folder": {"sources": [os.path.relpath(s["path"], root) for s in parent["sources"]],
                                    "formats": [s["format"] for s in parent["sources"]],
                                    "transitions": parent["split"]["train"]["transitions"]
                                    + parent["split"]["test"]["transitions"]}}
    finally:
        shutil.rmtree(work, ignore_errors=True)
    for name, r in rows.items():
        worst = max(diffs[name].values())
        print(f"{name:<14} {r['format']:<13} {r['ticks']} ticks, {r['maps_used']} maps; max |diff| vs ROS 1: {worst:g}")
    print(f"maps vs terrain: {result['terrain_error_m']}")
    print(f"parent folder: {result['parent_folder']}")
    write_json(args.out, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
