"""Bag reading speed: taljax's numpy reader against mcap_ros2's generic decoder, same bag.

    python benchmarks/bag_read_speed.py [BAG] [--repeats 3]

Without BAG, records a 5-minute rock bag first (64 x 64 maps at 5 Hz, odometry at 50 Hz).
Reports the median of repeats for each reader and writes benchmarks/results/bag_read_speed.json.
The mcap_ros2 path decodes every message into Python objects and then converts map layers
(Python lists) to numpy, which is what a naive ingest would do.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from _util import write_json  # noqa: E402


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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("bag", nargs="?")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "bag_read_speed.json"))
    args = ap.parse_args(argv)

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
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t0)
        rows[name] = statistics.median(times)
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
