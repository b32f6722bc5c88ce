"""How often a plan puts threads to sleep and wakes them: each thread's context switches
(Linux ``/proc/self/task/*/status``) over ``--plans`` plans, per plan, for TAL fast's 400 x
20 plan, taljax's plan on the peers' workload (the fold given, the simple cost, no
trajectories), ``mppi.Planner`` with two workers (no trajectories) and, with
``--jax-mppi-src``, jax_mppi's ``command`` on the same network.

XLA:CPU's thunk executor hands a program's independent operations to its thread pool
(threads named ``XLAEigen``); a pool thread with nothing to do sleeps, and waking it costs
a system call and, on a virtual machine, an inter-processor interrupt. ``voluntary``: the
thread went to sleep (and was woken again); ``involuntary``: it was preempted.

    python benchmarks/thread_wakeups.py [--plans N] [--jax-mppi-src CHECKOUT/src] [--json FILE]
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
import _peers  # noqa: E402
from planning_frequency import _obs  # noqa: E402  (the same observation as its rows)
from _util import cpu_info, write_json, default_out  # noqa: E402

from taljax import checkpoint as ckpt  # noqa: E402
from taljax import mppi  # noqa: E402

WARMUP = 20


def switches() -> dict[str, tuple[str, int, int]]:
    """Thread id -> (name, voluntary, involuntary context switches so far) for every
    thread of this process."""
    out = {}
    for tid in os.listdir("/proc/self/task"):
        try:
            with open(f"/proc/self/task/{tid}/status") as f:
                fields = dict(line.rstrip("\n").split(":\t", 1) for line in f if ":\t" in line)
            with open(f"/proc/self/task/{tid}/comm") as f:
                name = f.read().strip()
        except FileNotFoundError:      # the thread ended meanwhile
            continue
        out[tid] = (name, int(fields["voluntary_ctxt_switches"]), int(fields["nonvoluntary_ctxt_switches"]))
    return out


def per_plan(call, plans: int) -> dict:
    """Milliseconds and context switches per plan of ``call`` (each plan waited for), summed
    over the threads of each name."""
    for _ in range(WARMUP):
        jax.block_until_ready(call())
    before, t0 = switches(), time.perf_counter()
    for _ in range(plans):
        jax.block_until_ready(call())
    ms, after = (time.perf_counter() - t0) / plans * 1e3, switches()
    by_name = collections.defaultdict(lambda: [0, 0])
    for tid, (name, vol, inv) in after.items():
        if tid in before:
            by_name[name][0] += vol - before[tid][1]
            by_name[name][1] += inv - before[tid][2]
    return {"ms": ms, "threads": {n: {"voluntary": v / plans, "involuntary": i / plans}
                                  for n, (v, i) in sorted(by_name.items()) if v or i}}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--plans", type=int, default=200, help="plans counted per planner (default 200)")
    ap.add_argument("--jax-mppi-src", help="a jax_mppi source checkout's src folder (its PyPI release builds CUDA)")
    ap.add_argument("--json", default=default_out("thread_wakeups.json"))
    args = ap.parse_args(argv)
    if args.plans < 1:
        ap.error(f"--plans must be >= 1, got {args.plans}")

    c = ckpt.load_default()
    model, v = c.model, jax.tree_util.tree_map(jnp.asarray, c.variables)
    obs = _obs(np.random.default_rng(0))
    cfg = mppi.MPPIConfig(trajectories=False)
    state = mppi.init_state(cfg, jax.random.PRNGKey(0))
    ctx = jax.jit(model.embed_map)(v, obs.heights, obs.center)
    s_cfg, s_model, s_vars = _peers.taljax_same_workload(model, v, ctx)
    s_cfg = dataclasses.replace(s_cfg, trajectories=False)
    two = mppi.Planner(cfg, model, v, workers=2)
    calls = {"taljax plan": lambda: mppi.plan(cfg, model, v, state, obs),
             "taljax, peers' workload": lambda: mppi.plan(s_cfg, s_model, s_vars, state, obs),
             "taljax Planner(2)": lambda: two(state, obs)}
    try:
        cmd, jstate = _peers.jax_mppi_command(model, v, ctx, src=args.jax_mppi_src)
        calls["jax_mppi command"] = lambda: cmd(jstate, obs.state)
    except ImportError as e:
        print(f"jax_mppi not available ({e}); give --jax-mppi-src CHECKOUT/src")

    print(f"TAL fast, 400 x 20, no trajectories; context switches per plan over {args.plans} plans")
    rows = []
    for name, call in calls.items():
        r = {"planner": name, **per_plan(call, args.plans)}
        rows.append(r)
        sw = "  ".join(f"{n} {t['voluntary']:.1f} / {t['involuntary']:.1f}" for n, t in r["threads"].items())
        print(f"{name:26s} {r['ms']:7.2f} ms   voluntary / involuntary: {sw}", flush=True)
    two.close()
    write_json(args.json, {"machine": cpu_info(), "command": "python benchmarks/thread_wakeups.py "
                           + " ".join(argv if argv is not None else sys.argv[1:]), "plans": args.plans, "rows": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
