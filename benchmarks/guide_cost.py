"""What the guide (``MPPIConfig.guide_cells``, :mod:`taljax.mppi.guide`) costs a plan.

For each model (TAL fast, explicit patch, kinematic) with ``taljax.planners.NAV_MPPI``
(400 samples x 20 steps) and the guide off and at each ``--cells``: the median wall time of
a plan after compilation (``block_until_ready``), and, with the guide, of the field alone
(:func:`taljax.mppi.guide_field`) and of a plan given it (navigation computes the field
once a map and plans twice on it), in rotating blocks so that every variant sees the same
phases of a noisy machine (the median over blocks of each block's median), and the compile time (the first call) on its own. The map: what the robot sees
40% of the way across hard layout ``--seed`` (:func:`taljax.terrain.course`).

    python benchmarks/guide_cost.py [--cells 8,12,16] [--calls 20] [--blocks 5] [--json FILE]

Prints a table; writes ``{"rows": [{"model", "guide_cells", "what" (plan, field, plan given
the field), "plan_ms" (the call's), "hz", "compile_s", "probes"}], "cpu"}`` to ``--json``
(default ``benchmarks/out/guide_cost.json``; the committed one: ``--json benchmarks/results/guide_cost.json``).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.dirname(__file__))
from _util import cpu_info, default_out, rotated_medians, write_json  # noqa: E402

MODELS = ("tal", "mppi_explicit", "mppi_kinematic")


def _observation(seed: int):
    """What a planner sees in the rock field of hard layout ``seed``: the robot set down 40%
    of the way from the start to the goal, facing the goal, and the mapper's first map there."""
    import math

    import numpy as np

    from taljax import geometry, mppi, planners, terrain
    from taljax.sim.perception import ElevationMapper, MapConfig
    from taljax.sim.world import Simulator

    ter = terrain.course(seed, "hard")
    start, goal = np.asarray(ter.params["start"], float), np.asarray(ter.params["goal"], float)
    xy = start[:2] + 0.4 * (goal[:2] - start[:2])
    sim = Simulator(ter)
    sim.reset(xy[0], xy[1], math.atan2(goal[1] - xy[1], goal[0] - xy[0]))
    pose = sim.state().pose.copy()
    emap = ElevationMapper(ter, MapConfig(), np.random.default_rng(seed)).observe(pose, 0.0)
    return mppi.observation(planners.filled_map(emap, pose), emap.center, pose, goal[:2],
                            geometry.heading_delta(pose, pose))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cells", default="8,12,16", help="comma-separated guide_cells to time (besides off)")
    ap.add_argument("--calls", type=int, default=20, help="plans a block")
    ap.add_argument("--blocks", type=int, default=5)
    ap.add_argument("--seed", type=int, default=41, help="hard layout whose start the plans see")
    ap.add_argument("--json", default=default_out("guide_cost.json"))
    args = ap.parse_args(argv)
    try:
        cells = [int(c) for c in args.cells.split(",")]
    except ValueError:
        print(f"guide_cost: error: --cells must be comma-separated integers, got {args.cells!r}", file=sys.stderr)
        return 2
    if args.calls < 1 or args.blocks < 1 or any(c < 2 for c in cells):
        print("guide_cost: error: --calls and --blocks must be at least 1, every --cells at least 2", file=sys.stderr)
        return 2
    import jax

    from taljax import mppi, planners

    obs = _observation(args.seed)
    variants = []

    def add(name, g, what, cfg, call):
        t0 = time.perf_counter()
        jax.block_until_ready(call())
        variants.append({"model": name, "guide_cells": g, "what": what, "cfg": cfg, "call": call,
                         "compile_s": time.perf_counter() - t0, "blocks": []})

    for name in MODELS:
        p = planners.make(name)
        for g in [0] + cells:
            cfg = dataclasses.replace(planners.NAV_MPPI, guide_cells=g)
            state = mppi.init_state(cfg, jax.random.PRNGKey(0))
            add(name, g, "plan", cfg, lambda c=cfg, s=state, p=p: mppi.plan(c, p.model, p.variables, s, obs))
            if g:
                # Navigation computes the field once a map (5 Hz) and plans twice on it
                # (taljax.planners.MPPIPlanner): the field alone, and a plan given it.
                add(name, g, "field", cfg, lambda c=cfg, p=p: mppi.guide_field(c, p.model, p.variables, obs))
                field = mppi.guide_field(cfg, p.model, p.variables, obs)
                add(name, g, "plan given the field", cfg,
                    lambda c=cfg, s=state, p=p, f=field: mppi.plan(c, p.model, p.variables, s, obs._replace(guide=f)))
    for v, blocks in zip(variants, rotated_medians([v["call"] for v in variants], args.calls, args.blocks)):
        v["blocks"] = blocks
    rows = []
    print(f"{'model':16} {'guide':>5} {'what':22} {'ms':>7} {'Hz':>6} {'compile s':>9}")
    for v in variants:
        ms = statistics.median(v["blocks"]) * 1e3
        rows.append({"model": v["model"], "guide_cells": v["guide_cells"], "what": v["what"], "plan_ms": ms,
                     "hz": 1e3 / ms, "compile_s": v["compile_s"], "probes": mppi.config.guide_probes(v["cfg"]),
                     "block_ms": [b * 1e3 for b in v["blocks"]]})
        print(f"{v['model']:16} {v['guide_cells'] or 'off':>5} {v['what']:22} {ms:7.1f} {1e3 / ms:6.1f} "
              f"{v['compile_s']:9.2f}")
    write_json(args.json, {"command": "python benchmarks/guide_cost.py " + " ".join(argv or sys.argv[1:]),
                           "samples": planners.NAV_MPPI.samples, "horizon": planners.NAV_MPPI.horizon,
                           "calls": args.calls, "blocks": args.blocks, "seed": args.seed, "rows": rows,
                           "cpu": cpu_info()})
    return 0


if __name__ == "__main__":
    sys.exit(main())
