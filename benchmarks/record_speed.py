"""Recording speed: the paper preset (60 min of driving) on this machine's cores.

Target (issue 2): at most 3 minutes wall and 2 GiB of memory on a 2-core machine.
Peak memory is the largest sum of resident memory over the whole process tree
(main process, pool workers and the progress-queue manager), sampled every 0.2 s.

    python benchmarks/record_speed.py                  # paper preset, writes benchmarks/results/record_speed.json
    python benchmarks/record_speed.py --minutes 4      # a quicker look: 2 min rocks + 2 min planar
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

from taljax import record  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=None, help="total minutes, half rocks half planar "
                                                               "(default: the paper preset, 60 min)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--jobs", type=int, default=None)
    ap.add_argument("--out", default=default_out("record_speed.json"))
    ap.add_argument("--keep", default=None, help="keep the bags in this directory")
    args = ap.parse_args(argv)

    if args.minutes is None:
        specs, label = record.preset("paper", args.seed), "paper preset"
    else:
        half = args.minutes / 2
        specs = record.plan("rocks", half, args.seed) + record.plan("planar", half, args.seed)
        label = f"{args.minutes:g} min"
    bag_dir = args.keep or tempfile.mkdtemp(prefix="taljax-bench-")
    with PeakMemory() as mem:
        t0 = time.perf_counter()
        manifest = record.record(specs, bag_dir, args.jobs, show_progress=True)
        wall = time.perf_counter() - t0
    peak = [mem.peak]
    sim_s = sum(s.duration_s for s in specs)
    size = sum(os.path.getsize(os.path.join(bag_dir, b["file"])) for b in manifest["bags"])
    rows = {}
    for kind in ("rocks", "planar"):
        bs = [b for b in manifest["bags"] if b["spec"]["terrain"] == kind]
        if bs:
            cpu = sum(b["stats"]["wall_s"] for b in bs)
            dur = sum(b["spec"]["duration_s"] for b in bs)
            rows[kind] = {"sim_s": dur, "worker_s": round(cpu, 2), "rtf_per_process": round(dur / cpu, 2),
                          "rollovers": sum(b["stats"]["rollover"] for b in bs),
                          "stuck": sum(b["stats"]["stuck"] for b in bs),
                          "max_penetration_m": max(b["stats"]["max_penetration_m"] for b in bs)}
    result = {"benchmark": "record_speed", "workload": label, "bags": len(specs), "jobs": manifest["last_run"]["jobs"],
              "cpus": os.cpu_count(), "sim_minutes": sim_s / 60, "wall_s": round(wall, 2),
              "real_time_factor": round(sim_s / wall, 2), "peak_rss_mib": round(peak[0] / 2**20, 1),
              "bag_mib": round(size / 2**20, 2), "per_terrain": rows,
              "targets": {"wall_s_max": 180.0 * sim_s / 3600, "peak_rss_mib_max": 2048},
              "python": sys.version.split()[0]}
    print(f"\n{'workload':<14}{'bags':>5}{'jobs':>5}{'sim min':>9}{'wall s':>9}{'RTF':>8}{'peak MiB':>10}{'bags MiB':>10}")
    print(f"{label:<14}{len(specs):>5}{result['jobs']:>5}{sim_s / 60:>9.1f}{wall:>9.1f}{result['real_time_factor']:>8.1f}"
          f"{result['peak_rss_mib']:>10.0f}{result['bag_mib']:>10.1f}")
    for k, r in rows.items():
        print(f"  {k:<8} RTF per process {r['rtf_per_process']:>6.1f}  rollovers {r['rollovers']:>4}  stuck {r['stuck']:>4}"
              f"  max tyre penetration {r['max_penetration_m'] * 1e3:.1f} mm")
    write_json(args.out, result)
    if not args.keep:
        shutil.rmtree(bag_dir, ignore_errors=True)


if __name__ == "__main__":
    main()
