"""Navigation trials per minute: `experiments/navigation.py` on the local process pool and
on Ray, with the same CPUs, so a user can judge when a cluster pays.

Runs the experiment's Table 1 and harder set for the chosen planners (no realtime sweep)
twice in this process: with ``--jobs CPUS`` and with ``--ray`` on a local Ray instance
of ``CPUS`` CPUs that this script starts (its start-up is timed on its own: a cluster is
started once and serves many runs). Each run compiles its planners afresh (no
compilation cache), as a first run on a new cluster does. Ray's overhead per trial is
the difference of the two walls over the trials.

    python benchmarks/cluster_throughput.py                       # tal, 4 + 4 trials, 2 CPUs
    python benchmarks/cluster_throughput.py --planners tal,rb --trials 6
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.join(HERE, "..", "experiments"))
from _util import write_json, default_out  # noqa: E402


def _experiment(planners: str, trials: int, extra: list[str]) -> float:
    """Wall seconds of one experiments/navigation.py run (Table 1 + harder set)."""
    import navigation

    with tempfile.TemporaryDirectory() as out:
        t0 = time.perf_counter()
        code = navigation.main(["--planners", planners, "--trials", str(trials), "--hard-trials", str(trials),
                                "--no-sweep", "--out", out, *extra])
        wall = time.perf_counter() - t0
    if code != 0:
        raise SystemExit(f"experiments/navigation.py exited with {code}")
    return wall


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--planners", default="tal")
    ap.add_argument("--trials", type=int, default=4, help="layouts of each set (default: 4, so 8 trials a planner)")
    ap.add_argument("--cpus", type=int, default=2)
    ap.add_argument("--out", default=default_out("cluster_throughput.json"))
    args = ap.parse_args(argv)
    os.environ["TALJAX_COMPILATION_CACHE"] = "off"
    import ray

    n = 2 * args.trials * len(args.planners.split(","))
    local = _experiment(args.planners, args.trials, ["--jobs", str(args.cpus)])
    t0 = time.perf_counter()
    ray.init(num_cpus=args.cpus, include_dashboard=False, log_to_driver=False)
    start = time.perf_counter() - t0
    try:
        on_ray = _experiment(args.planners, args.trials, ["--ray", "auto"])
    finally:
        ray.shutdown()
    rows = {"local pool": local, "Ray": on_ray}
    print(f"\n{n} trials ({args.planners}; {args.trials} tricky + {args.trials} hard layouts each), "
          f"{args.cpus} CPUs, {os.cpu_count()} cores on this machine")
    print("| back end | wall (s) | trials / min |\n|---|---|---|")
    for name, wall in rows.items():
        print(f"| {name} | {wall:.1f} | {60 * n / wall:.1f} |")
    per_trial = (on_ray - local) / n
    print(f"Ray start-up (once a cluster): {start:.1f} s; Ray's overhead: {per_trial:+.2f} s a trial")
    write_json(args.out, {
        "command": "python benchmarks/cluster_throughput.py " + " ".join(sys.argv[1:] if argv is None else argv),
        "machine": f"{platform.machine()}, {os.cpu_count()} cores", "ray": ray.__version__, "cpus": args.cpus,
        "planners": args.planners, "trials": n, "local_wall_s": round(local, 2), "ray_wall_s": round(on_ray, 2),
        "local_trials_per_min": round(60 * n / local, 2), "ray_trials_per_min": round(60 * n / on_ray, 2),
        "ray_overhead_s_per_trial": round(per_trial, 3), "ray_start_s": round(start, 2)})


if __name__ == "__main__":
    main()
