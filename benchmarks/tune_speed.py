"""``taljax tune``'s compute: a short study of one planner on the local process pool and
on a local Ray instance with the same CPUs, in one run (the machine's noise hits both).

Each study evaluates ``--budget`` candidates on ``--layouts`` hard validation layouts
(the same candidates both times: the search is deterministic per seed). Reported: the
wall time per evaluation (median) and for the study, and Ray's over the pool's. A full
study's time is about ``budget x`` the per-evaluation time: 40 x 40 layouts is 40 of
these evaluations at 40 layouts each.

    python benchmarks/tune_speed.py                          # tal, 3 evaluations x 10 layouts, 2 CPUs
    python benchmarks/tune_speed.py --planner mppi_kinematic --layouts 40 --budget 2 --json out.json
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time
import warnings

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
from _util import cpu_info, default_out, write_json  # noqa: E402


def _study(planner: str, layouts: int, budget: int, **where) -> dict:
    from taljax import tune

    obj = tune.NavigationObjective(planner, range(1, layouts + 1), "hard", **where)
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        s = tune.tune(obj, os.path.join(d, "s"), budget, seed=0, startup=budget, show_progress=False)
        wall = time.perf_counter() - t0
    return {"wall_s": wall, "per_evaluation_s": [e["wall_s"] for e in s["evaluations"]],
            "scores": [e["score"] for e in s["evaluations"]]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--planner", default="tal")
    ap.add_argument("--layouts", type=int, default=10, help="validation layouts an evaluation (default: 10)")
    ap.add_argument("--budget", type=int, default=3, help="evaluations a study (default: 3)")
    ap.add_argument("--cpus", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--json", default=default_out("tune_speed.json"))
    args = ap.parse_args(argv)
    import statistics

    import ray

    rows = {"local": _study(args.planner, args.layouts, args.budget, jobs=args.cpus)}
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called", category=RuntimeWarning)
        ray.init(num_cpus=args.cpus, include_dashboard=False, log_to_driver=False)
    start = time.perf_counter() - t0
    try:
        rows["ray"] = _study(args.planner, args.layouts, args.budget, ray="auto")
    finally:
        ray.shutdown()
    same = rows["local"]["scores"] == rows["ray"]["scores"]
    print(f"{args.planner}: {args.budget} evaluations x {args.layouts} hard layouts, {args.cpus} CPUs "
          f"(Ray's start {start:.1f} s not counted); same scores on both: {same}")
    print(f"{'back end':<8}{'per evaluation s (median)':>27}{'study s':>9}")
    for k, r in rows.items():
        r["per_evaluation_s_median"] = statistics.median(r["per_evaluation_s"])
        print(f"{k:<8}{r['per_evaluation_s_median']:>27.1f}{r['wall_s']:>9.1f}")
    ratio = rows["local"]["wall_s"] / rows["ray"]["wall_s"]
    print(f"Ray's speed-up over the local pool: {ratio:.2f}x")
    write_json(args.json, {"command": "python benchmarks/tune_speed.py " + " ".join(argv or sys.argv[1:]),
                           "machine": {**cpu_info(), "cpus": os.cpu_count(), "python": platform.python_version()},
                           "planner": args.planner, "layouts": args.layouts, "budget": args.budget,
                           "cpus": args.cpus, "ray_start_s": start, "same_scores": same,
                           "ray_speedup": ratio, "runs": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
