"""Data-set building speed and memory: the paper preset's 60 min of bags.

Target (issue 3): at most 60 s on this 2-core machine, peak memory under 4 GiB (all
processes together, sampled every 0.2 s).

    python benchmarks/dataset_build_speed.py [--bags DIR]   # default: record the paper preset first

Writes benchmarks/out/dataset_build_speed.json (git-ignored; --out names another file).
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _util import PeakMemory, write_json, default_out  # noqa: E402

from taljax import dataset, record  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bags", default=None, help="directory of bags (default: record the paper preset)")
    ap.add_argument("--jobs", type=int, default=None)
    ap.add_argument("--out", default=default_out("dataset_build_speed.json"))
    args = ap.parse_args(argv)
    work = tempfile.mkdtemp(prefix="taljax-dsbench-")
    bags = args.bags
    if bags is None:
        bags = os.path.join(work, "bags")
        print("recording the paper preset (60 min of driving) ...", flush=True)
        record.record(record.preset("paper", 0), bags, show_progress=True)
    n_bags = len([f for f in os.listdir(bags) if f.endswith(".mcap")])
    bag_mib = sum(os.path.getsize(os.path.join(bags, f)) for f in os.listdir(bags) if f.endswith(".mcap")) / 2**20
    with PeakMemory() as mem:
        t0 = time.perf_counter()
        m = dataset.build([bags], os.path.join(work, "ds"), jobs=args.jobs, show_progress=True)
        wall = time.perf_counter() - t0
    ds_mib = sum(os.path.getsize(os.path.join(work, "ds", f)) for f in os.listdir(os.path.join(work, "ds"))) / 2**20
    sp = m["split"]
    result = {"benchmark": "dataset_build_speed", "bags": n_bags, "bag_mib": round(bag_mib, 1),
              "cpus": os.cpu_count(), "wall_s": round(wall, 2), "peak_rss_mib": round(mem.peak / 2**20, 1),
              "dataset_mib": round(ds_mib, 1),
              "transitions": {k: sp[k]["transitions"] for k in sp}, "patches": {k: sp[k]["patches"] for k in sp},
              "maps": {k: sp[k]["maps"] for k in sp}, "targets": {"wall_s_max": 60.0, "peak_rss_mib_max": 4096}}
    print(f"\n{'bags':>5}{'bags MiB':>10}{'wall s':>9}{'peak MiB':>10}{'data set MiB':>14}{'train':>8}{'test':>7}")
    print(f"{n_bags:>5}{bag_mib:>10.1f}{wall:>9.1f}{result['peak_rss_mib']:>10.0f}{ds_mib:>14.1f}"
          f"{sp['train']['transitions']:>8}{sp['test']['transitions']:>7}")
    write_json(args.out, result)
    shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
