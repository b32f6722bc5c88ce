"""TAL-MPPI through ROS 1 against the same planner called directly.

Runs on one tricky layout with the shipped TAL (400 samples, 20 steps):

* ``ros 10 Hz``: ``taljax ros1 sim`` and ``taljax ros1 drive`` through a private roscore,
  the node at its fixed 10 Hz. Map-to-command latency: from a map's header stamp (taken
  when the simulator publishes it) to the first command made from it (the wall clock of
  one machine); it holds serialising, transport and decoding, the wait for the node's
  next tick (maps come at 5 Hz, ticks at 10 Hz, not in phase) and the plan. The
  receipt-to-command part leaves the transport out.
* ``ros free``: the same with ``--rate 1000``: the node plans back to back, so its plan
  rate is the most it gets through ROS (callbacks and the simulator share the cores).
* ``direct in trial``: ``navigate.run_trial`` (lockstep) on the same layout: the planner
  called in-process between simulation steps (its median compute time per plan).
* ``direct 10 Hz`` / ``direct free``: the same planner object re-planning on that trial's
  observations, paced at 10 Hz as the node is, and back to back: the planner alone, with
  no simulation and no ROS in its process. Plan Hz of the direct rows is 1 / median.

    python benchmarks/ros1_latency.py [--seed 1001] [--json benchmarks/results/ros1_latency.json]

Needs ROS 1 (Debian: ros-core python3-rospy python3-nav-msgs python3-geometry-msgs
python3-visualization-msgs).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import subprocess
import sys
import tempfile

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _util import default_out, write_json  # noqa: E402


def _through_ros(seed: int, rate: float | None, time_limit: float) -> dict:
    from taljax.ros1._node import Roscore

    with tempfile.TemporaryDirectory() as tmp, Roscore(tmp) as core:
        env = dict(core.env, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
        sim_json, drive_json = os.path.join(tmp, "trial.json"), os.path.join(tmp, "drive.json")
        sim = subprocess.Popen([sys.executable, "-m", "taljax", "ros1", "sim", "--seed", str(seed), "--time-limit",
                                str(time_limit), "--json", sim_json], env=env, stdout=subprocess.DEVNULL)
        drive = subprocess.Popen([sys.executable, "-m", "taljax", "ros1", "drive", "--topics", "sim", "--json",
                                  drive_json] + (["--rate", str(rate)] if rate else []), env=env,
                                 stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        sim.wait()
        drive.send_signal(signal.SIGINT)
        drive.wait()
        with open(sim_json) as f:
            trial = json.load(f)
        with open(drive_json) as f:
            rep = json.load(f)
    return {"outcome": trial["outcome"], "time_s": trial["time_s"], "command_hz": trial["ros"]["command_hz"],
            "realtime_factor": trial["ros"]["realtime_factor"], "planning_hz": rep["planning_hz"],
            "plan_ms": {k: (v * 1e3 if isinstance(v, float) else v) for k, v in rep["plan_s"].items()},
            "map_to_command_ms": {k: (v * 1e3 if isinstance(v, float) else v)
                                  for k, v in rep["map_to_command_s"].items()},
            "receipt_to_command_ms": {k: (v * 1e3 if isinstance(v, float) else v)
                                      for k, v in rep["receipt_to_command_s"].items()},
            "overruns": rep["overruns"]}


class _Recorder:
    """The planner, keeping every observation it was given (to re-plan on them directly)."""

    def __init__(self, planner):
        self.planner, self.observations = planner, []
        self.name = planner.name

    @property
    def last_plan(self):
        return self.planner.last_plan

    def reset(self, goal, seed=0):
        self.planner.reset(goal, seed)

    def act(self, obs):
        self.observations.append(obs)
        return self.planner.act(obs)


def _direct(seed: int, time_limit: float) -> dict:
    """A lockstep trial (the planner between simulation steps, one process), then the same
    planner re-planning on that trial's observations: paced at 10 Hz as the node is, and
    back to back."""
    import time

    import numpy as np

    from taljax import navigate, planners
    from taljax import terrain as T

    rec_planner = _Recorder(planners.make("tal"))
    trial = navigate.run_trial(rec_planner, T.course(seed, "tricky"), seed, navigate.TrialConfig(time_limit_s=time_limit))
    obs = rec_planner.observations[2:]           # without the warm-up plans
    p = rec_planner.planner

    def replan(period):
        p.reset(obs[0].goal, seed)
        times, next_t = [], time.monotonic()
        for o in obs:
            c0 = time.perf_counter()
            p.act(o)
            times.append(time.perf_counter() - c0)
            next_t += period
            time.sleep(max(0.0, next_t - time.monotonic()))
        return np.asarray(times) * 1e3

    def row(a, outcome):
        return {"outcome": outcome, "time_s": trial["time_s"], "planning_hz": 1e3 / float(np.median(a)),
                "plan_ms": {"n": int(a.size), "median": float(np.median(a)), "p90": float(np.percentile(a, 90)),
                            "max": float(a.max())}}

    return {"direct in trial": {**row(np.asarray([trial["compute_ms_median"]]), trial["outcome"]),
                                "plan_ms": {"n": trial["plans"], "median": trial["compute_ms_median"], "p90": None,
                                            "max": None}},
            "direct 10 Hz": row(replan(0.1), "replay"), "direct free": row(replan(0.0), "replay")}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seed", type=int, default=1001)
    ap.add_argument("--time-limit", type=float, default=30.0)
    ap.add_argument("--json", default=default_out("ros1_latency.json"))
    args = ap.parse_args()
    rows = {"ros 10 Hz": _through_ros(args.seed, None, args.time_limit),
            "ros free": _through_ros(args.seed, 1000.0, args.time_limit),
            **_direct(args.seed, args.time_limit)}
    print(f"{'run':<16}{'outcome':>9}{'time s':>8}{'plan Hz':>9}{'cmd Hz':>8}{'plan ms p50/p90':>17}"
          f"{'map->cmd ms p50/p90':>21}{'recv->cmd p50':>15}")
    for name, r in rows.items():
        m2c, r2c = r.get("map_to_command_ms"), r.get("receipt_to_command_ms")
        print(f"{name:<16}{r['outcome']:>9}{r['time_s']:>8.1f}{r['planning_hz']:>9.1f}"
              f"{r.get('command_hz') or float('nan'):>8.1f}"
              f"{r['plan_ms']['median']:>10.1f}/{r['plan_ms']['p90'] or float('nan'):<6.1f}"
              + (f"{m2c['median']:>14.1f}/{m2c['p90']:<6.1f}{r2c['median']:>15.1f}" if m2c else f"{'-':>21}{'-':>15}"))
    write_json(args.json, {"command": "python benchmarks/ros1_latency.py" + (f" --seed {args.seed}" if args.seed != 1001
                                                                              else ""),
                           "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
                           "seed": args.seed, "rows": rows,
                           "load_average": os.getloadavg(), "note": "one run each; a shared machine: noisy"})


if __name__ == "__main__":
    main()
