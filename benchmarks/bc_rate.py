"""How fast the behaviour-cloning policy decides: ``bc_control`` (jitted) per call, the
whole ``BehaviourCloning.act`` (map filling, transfers) per call, and the policy's share
of a navigation trial's wall time, against TAL-MPPI's ``plan`` on the same observations.

    python benchmarks/bc_rate.py [--checkpoint CK] [--calls 1000] [--repeats 5]
        [--seed 1000] [--json FILE]

Each timing is the median over ``--repeats`` runs of the median of ``--calls`` calls on
one trial's observations (recorded from a lockstep trial of the policy on tricky layout
``--seed``), after compiling (the process's first call, with its compile, timed on its
own); every call waits for its result (``block_until_ready`` / the host array). The share: the policy's compute time summed over
the trial against the trial's wall time (simulation, mapping and the policy), lockstep.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.dirname(__file__))
from _util import cpu_info, default_out, write_json  # noqa: E402


def _observations(planner, seed: int) -> tuple[list, dict, float, float]:
    """The observations of one lockstep trial of ``planner`` on tricky layout ``seed``, its
    record, wall time (s) and the time of the process's first call (s: with the compile)."""
    from taljax import navigate, terrain

    seen, first = [], []

    class Recorder:
        name, last_plan = planner.name, None

        def reset(self, goal, seed=0):
            planner.reset(goal, seed)

        def act(self, obs):
            seen.append(obs)
            t0 = time.perf_counter()
            u = planner.act(obs)
            first.append(time.perf_counter() - t0)
            return u

    ter = terrain.course(seed, "tricky")
    navigate.run_trial(Recorder(), ter, seed)          # compiled and warmed once
    compile_s = first[0]
    seen.clear()
    t0 = time.perf_counter()
    rec = navigate.run_trial(Recorder(), ter, seed)
    return seen[1:], rec, time.perf_counter() - t0, compile_s    # seen[0]: the warm-up call's


def _median_call(fn, items, calls: int) -> float:
    times = []
    for i in range(calls):
        x = items[i % len(items)]
        t0 = time.perf_counter()
        fn(x)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", default=None, help="behaviour-cloning checkpoint (default: the shipped bc)")
    ap.add_argument("--calls", type=int, default=1000)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--json", default=default_out("bc_rate.json"))
    args = ap.parse_args(argv)
    if args.calls < 1 or args.repeats < 1:
        print("bc_rate: error: --calls and --repeats must be at least 1", file=sys.stderr)
        return 2
    import jax
    import jax.numpy as jnp

    from taljax import planners

    bc = planners.make("bc", args.checkpoint)
    obs, rec, wall, compile_s = _observations(bc, args.seed)
    inputs = [(jnp.asarray(planners.filled_map(o.emap, o.pose)), jnp.asarray(o.emap.center, jnp.float32),
               jnp.asarray(o.pose, jnp.float32), jnp.asarray(o.prev_delta, jnp.float32),
               jnp.asarray(o.goal, jnp.float32)) for o in obs]
    jax.block_until_ready(inputs)
    control = lambda x: jax.block_until_ready(planners.bc_control(bc.model, bc.variables, *x))   # noqa: E731
    rows = {"bc_control": [], "bc_act": [], "tal_mppi_act": []}
    tal = planners.make("tal")
    tal.reset(obs[0].goal, 0)
    tal.act(obs[0])                                      # compiled outside the timing
    for _ in range(args.repeats):
        rows["bc_control"].append(_median_call(control, inputs, args.calls))
        rows["bc_act"].append(_median_call(bc.act, obs, args.calls))
        rows["tal_mppi_act"].append(_median_call(tal.act, obs, min(args.calls, 200)))
    med = {k: statistics.median(v) for k, v in rows.items()}
    share = rec["plans"] * med["bc_act"] / wall
    out = {"command": "python " + " ".join(sys.argv), "cpu": cpu_info(), "cores": os.cpu_count(),
           "checkpoint": args.checkpoint or "shipped bc", "calls": args.calls, "repeats": args.repeats,
           "observations": len(obs), "first_call_s": compile_s,
           "median_s": med, "rate_hz": {k: 1.0 / v for k, v in med.items()}, "repeats_s": rows,
           "trial": {"seed": args.seed, "outcome": rec["outcome"], "plans": rec["plans"], "wall_s": wall,
                     "policy_share": share}}
    print(f"{'':<14}{'median ms':>10}{'rate Hz':>10}")
    for k, v in med.items():
        print(f"{k:<14}{v * 1e3:>10.3f}{1.0 / v:>10.0f}")
    print(f"first call (compile) {compile_s:.2f} s; trial {args.seed}: {rec['outcome']}, {rec['plans']} decisions in "
          f"{wall:.2f} s wall, the policy {share:.1%} of it")
    write_json(args.json, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
