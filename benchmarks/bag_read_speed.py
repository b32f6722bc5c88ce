"""Bag reading speed: taljax's numpy reader against mcap_ros2's generic decoder, same bag;
and with ``--formats``, what each bag format costs to read into numpy.

    python benchmarks/bag_read_speed.py [BAG] [--repeats 3]
    python benchmarks/bag_read_speed.py --formats [--minutes 5] [--repeats 1]

``--formats`` writes one drive (``--minutes`` of it: 360 x 360 maps at 0.008 m and 5 Hz,
odometry at 50 Hz, commands at 20 Hz, the real robot's topics) with rosbags' writers as
ROS 1 bags (chunks uncompressed, lz4, and bz2 on a ``--bz2-minutes`` drive), ROS 2 sqlite3 and MCAP folders, and a bare MCAP
file (``taljax bag convert`` of the ROS 1 bag); then times ``taljax.bag.read_bag`` on each
(the fast numpy path for MCAP, rosbags for the others) and writes
benchmarks/out/bag_read_speed_formats.json (--out: elsewhere) with the real-time factor of each (drive
seconds per wall second read, and per CPU second of the process: on a shared machine the
wall figure carries the other processes' load).

Without BAG, records a 5-minute rock bag first (64 x 64 maps at 5 Hz, odometry at 50 Hz).
Reports the median of repeats for each reader and writes benchmarks/out/bag_read_speed.json (--out: elsewhere).
The mcap_ros2 path decodes every message into Python objects and then converts map layers
(Python lists) to numpy, which is what a naive ingest would do.
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from _util import write_json, default_out  # noqa: E402


def _mcap_ros2_read(path):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    maps, odom = [], []
    with open(path, "rb") as f:
        for _s, ch, _m, msg in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            if ch.topic == "/elevation_map":
                lay = msg.data[msg.layers.index("elevation")]
                maps.append(np.asarray(lay.data, np.float32))
            elif ch.topic == "/odom":
                p = msg.pose.pose.position
                odom.append((p.x, p.y, p.z))
    return len(maps), len(odom)


def _median_time(fn, repeats: int, cpu: bool = False):
    """Median wall seconds of ``repeats`` calls (with ``cpu``: and median process CPU seconds)."""
    times, cpus = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        times.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    return (statistics.median(times), statistics.median(cpus)) if cpu else statistics.median(times)


def formats(minutes: float, repeats: int, out: str, bz2_minutes: float = 0.5, work: str | None = None) -> dict:
    """Write the drive in every format, time reading each; the results table."""
    import _rosbag_drive as RD

    from taljax import bag
    from taljax.bag.convert import convert

    drive = RD.Drive(duration=minutes * 60.0)
    # bz2 barely compresses float maps and both ways cost ~1 s per MB here: a shorter drive.
    short = RD.Drive(duration=min(minutes, bz2_minutes) * 60.0)
    work = work or tempfile.mkdtemp(prefix="taljax-formatbench-")
    paths = {"ros1 (no compression)": RD.write_ros1(os.path.join(work, "none.bag"), drive),
             "ros1 lz4": RD.write_ros1(os.path.join(work, "lz4.bag"), drive, "lz4"),
             "ros1 bz2": RD.write_ros1(os.path.join(work, "bz2.bag"), short, "bz2"),
             "ros2 sqlite3": RD.write_ros2(os.path.join(work, "sqlite3"), drive, "sqlite3"),
             "ros2 mcap folder": RD.write_ros2(os.path.join(work, "mcap"), drive, "mcap")}
    convert(paths["ros1 (no compression)"], os.path.join(work, "bare.mcap"))
    paths["mcap (bare, converted)"] = os.path.join(work, "bare.mcap")
    topics = bag.Topics(**RD.TOPICS)
    rows = {}
    for name, p in paths.items():
        info = bag.bag_info(p)
        seconds = info["duration_s"] + 1.0 / drive.odom_hz   # the drive's length: first to last message + one period
        t, c = _median_time(lambda: bag.read_bag(p, topics), repeats, cpu=True)
        maps = {x["topic"]: x["count"] for x in info["topics"]}[topics.elevation_map]
        rows[name] = {"format": info["format"], "mib": round(info["size_bytes"] / 2**20, 1), "read_s": round(t, 3),
                      "cpu_s": round(c, 3), "maps": maps, "messages": info["messages"],
                      "drive_s": round(seconds, 1), "realtime_factor": round(seconds / t, 1),
                      "realtime_factor_cpu": round(seconds / c, 1)}
        shutil.rmtree(p) if os.path.isdir(p) else os.unlink(p)
    os.rmdir(work)
    print(f"\n{minutes:g}-minute drive, 360 x 360 maps at 5 Hz, odometry 50 Hz, commands 20 Hz "
          f"(median of {repeats})")
    print(f"{'bag':<26}{'format':<14}{'drive s':>8}{'MiB':>8}{'read s':>9}{'x real time':>13}{'CPU s':>8}"
          f"{'x (CPU)':>9}")
    for name, r in rows.items():
        print(f"{name:<26}{r['format']:<14}{r['drive_s']:>8.0f}{r['mib']:>8.1f}{r['read_s']:>9.2f}"
              f"{r['realtime_factor']:>13.1f}{r['cpu_s']:>8.2f}{r['realtime_factor_cpu']:>9.1f}")
    result = {"benchmark": "bag_read_speed_formats",
              "command": f"python benchmarks/bag_read_speed.py --formats --minutes {minutes:g} --repeats {repeats}",
              "drive_s": drive.duration, "map_cells": drive.map_cells,
              "map_resolution": drive.map_resolution, "repeats": repeats, "cpu_count": os.cpu_count(),
              "rows": rows}
    write_json(out, result)
    return result


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("bag", nargs="?")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--formats", action="store_true", help="time every bag format on one written drive")
    ap.add_argument("--minutes", type=float, default=5.0, help="length of the --formats drive (default: 5)")
    ap.add_argument("--bz2-minutes", type=float, default=0.5, help="length of the bz2 bag's drive (default: 0.5)")
    ap.add_argument("--out", default=None, help="result JSON (default: benchmarks/out/<name>.json)")
    args = ap.parse_args(argv)
    if args.formats:
        formats(args.minutes, args.repeats, args.out or default_out("bag_read_speed_formats.json"),
                args.bz2_minutes)
        return 0
    args.out = args.out or default_out("bag_read_speed.json")

    from taljax import bag, record

    path = args.bag
    if path is None:
        path = os.path.join(tempfile.mkdtemp(prefix="taljax-readbench-"), "rocks.mcap")
        print("recording a 5-minute rock bag ...", flush=True)
        record.record_bag(record.plan("rocks", 5.0, seed=0)[0], path)
    info = bag.bag_info(path)
    counts = {t["topic"]: t["count"] for t in info["topics"]}
    rows = {}
    for name, fn in (("taljax.bag.read_bag", lambda: bag.read_bag(path)), ("mcap_ros2 decoder", lambda: _mcap_ros2_read(path))):
        rows[name] = _median_time(fn, args.repeats)
    size = os.path.getsize(path) / 2**20
    print(f"\nbag: {path} ({size:.1f} MiB, {info['messages']} messages, {counts.get('/elevation_map', 0)} maps, "
          f"{info['duration_s']:.0f} s)")
    print(f"{'reader':<24}{'median s':>10}{'msgs/s':>12}{'speed-up':>10}")
    base = rows["mcap_ros2 decoder"]
    for name, t in rows.items():
        print(f"{name:<24}{t:>10.3f}{info['messages'] / t:>12.0f}{base / t:>10.1f}x")
    result = {"benchmark": "bag_read_speed", "bag_mib": round(size, 2), "messages": info["messages"],
              "maps": counts.get("/elevation_map", 0), "duration_s": info["duration_s"], "repeats": args.repeats,
              "median_s": {k: round(v, 4) for k, v in rows.items()},
              "speedup_vs_mcap_ros2": round(base / rows["taljax.bag.read_bag"], 2),
              "realtime_factor_taljax": round(info["duration_s"] / rows["taljax.bag.read_bag"], 1)}
    write_json(args.out, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
