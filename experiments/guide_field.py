"""The guide's cost-to-go as each model sees it (:mod:`taljax.mppi.guide`): one figure.

For hard layout ``--seed``, the robot set down ``--along`` of the way from the start to
the goal (facing it), the mapper's map there (observed from 10 poses on the straight way
there), and for TAL fast and the kinematic model:
the edge factors of the probes heading towards the goal (how much longer the model makes
driving that way: its predicted stalls and the terrain terms) and the cost-to-go over
them (m), with the plan of 5 warm-started MPPI cycles with the guide drawn on it.

    python experiments/guide_field.py [--seed 41] [--along 0.4] [--cells 16]
        [--config experiments/results/guide/g16_goal20.json] [--out experiments/results/guide]

Writes ``guide_field.png`` and ``guide_field.json`` (the fields' numbers) to ``--out``.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _loop import save_png, write_report  # noqa: E402

MODELS = (("tal", "TAL fast"), ("mppi_kinematic", "kinematic"))


def field(name: str, cfg, obs):
    """``(factors toward the goal [G, G], cost-to-go [G, G], plan [H, 6])`` of planner ``name``."""
    import jax
    import numpy as np

    from taljax import mppi, planners
    from taljax.mppi import guide

    p = planners.make(name, mppi_config=cfg)
    ctx = p.model.embed_map(p.variables, obs.heights, obs.center)
    terrain = guide.terrain_config(cfg)
    f = guide.edge_factors(cfg, p.model, p.variables, ctx, obs,
                           lambda x: mppi.default_running_cost(terrain, x, None, obs, 1.0))
    ctg = guide.cost_to_go(cfg, f, obs.center, obs.goal)
    g = np.asarray(obs.goal) - np.asarray(obs.state[:2])
    k = int(round(math.atan2(g[1], g[0]) / (math.pi / 4))) % guide.HEADINGS    # the heading nearest the goal's
    state = mppi.init_state(cfg, jax.random.PRNGKey(0))
    for _ in range(5):
        _, state, info = mppi.plan(cfg, p.model, p.variables, state, obs)
    return np.asarray(f[..., k]), np.asarray(ctg), np.asarray(info.chosen)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seed", type=int, default=41, help="hard layout")
    ap.add_argument("--along", type=float, default=0.4, help="where the robot stands, start (0) to goal (1)")
    ap.add_argument("--cells", type=int, default=16, help="guide_cells (when --config does not set it)")
    ap.add_argument("--config", help="an MPPI config JSON over NAV_MPPI (default: NAV_MPPI with --cells)")
    ap.add_argument("--out", default="experiments/results/guide")
    args = ap.parse_args(argv)
    if not 0.0 <= args.along <= 1.0 or args.cells < 2:
        print("guide_field: error: --along must be in [0, 1] and --cells at least 2", file=sys.stderr)
        return 2
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from taljax import geometry, mppi, planners, terrain
    from taljax.sim.perception import ElevationMapper, MapConfig
    from taljax.sim.world import Simulator

    try:
        cfg = (mppi.load_config(args.config, planners.NAV_MPPI) if args.config
               else dataclasses.replace(planners.NAV_MPPI, guide_cells=args.cells))
    except ValueError as e:
        print(f"guide_field: error: {e}", file=sys.stderr)
        return 2
    if not cfg.guide_cells:
        cfg = dataclasses.replace(cfg, guide_cells=args.cells)
    ter = terrain.course(args.seed, "hard")
    start, goal = np.asarray(ter.params["start"], float), np.asarray(ter.params["goal"], float)
    yaw = math.atan2(goal[1] - start[1], goal[0] - start[0])
    sim = Simulator(ter)
    mapper = ElevationMapper(ter, MapConfig(), np.random.default_rng(args.seed))
    # the map as the robot has built it driving there: observed from 10 poses on the way
    for i, frac in enumerate(np.linspace(0.0, args.along, 10)):
        xy = start[:2] + frac * (goal[:2] - start[:2])
        sim.reset(xy[0], xy[1], yaw)
        pose = sim.state().pose.copy()
        emap = mapper.observe(pose, 0.2 * i)
    heights = planners.filled_map(emap, pose)
    obs = mppi.observation(heights, emap.center, pose, goal[:2], geometry.heading_delta(pose, pose))

    half = cfg.map_length / 2
    ext = [emap.center[1] - half, emap.center[1] + half, emap.center[0] - half, emap.center[0] + half]
    fig, axes = plt.subplots(1, 1 + 2 * len(MODELS), figsize=(4.2 * (1 + 2 * len(MODELS)), 4.2))
    # x along the image's vertical (the map's first index), y horizontal, as the arrays are laid out
    im = axes[0].imshow(heights, origin="lower", extent=ext, cmap="terrain")
    axes[0].set_title(f"hard layout {args.seed}: heights (m)")
    fig.colorbar(im, ax=axes[0], fraction=0.046)
    record = {"command": "python experiments/guide_field.py " + " ".join(argv or sys.argv[1:]),
              "seed": args.seed, "along": args.along, "pose": pose.tolist(), "goal": goal[:2].tolist(),
              "config": mppi.config_dict(cfg), "models": {}}
    for n, (name, label) in enumerate(MODELS):
        f, ctg, plan = field(name, cfg, obs)
        a, b = axes[1 + 2 * n], axes[2 + 2 * n]
        im = a.imshow(f, origin="lower", extent=ext, cmap="magma", vmin=1.0, vmax=1.0 / cfg.guide_min_ratio)
        a.set_title(f"{label}: edge factor toward the goal")
        fig.colorbar(im, ax=a, fraction=0.046)
        im = b.imshow(ctg, origin="lower", extent=ext, cmap="viridis")
        b.plot(plan[:, 1], plan[:, 0], "w-", lw=2, label="plan")
        b.set_title(f"{label}: cost-to-go (m)")
        fig.colorbar(im, ax=b, fraction=0.046)
        record["models"][name] = {"factors_toward_goal": np.round(f, 3).tolist(), "cost_to_go": np.round(ctg, 3).tolist(),
                                  "plan_xy": np.round(plan[:, :2], 3).tolist(),
                                  "stalled_share": float(np.mean(f >= 0.99 / cfg.guide_min_ratio))}
    for a in axes:
        a.plot(pose[1], pose[0], "r^", ms=9)
        a.set_xlabel("y (m)")
        a.set_ylabel("x (m)")
    os.makedirs(args.out, exist_ok=True)
    save_png(fig, os.path.join(args.out, "guide_field.png"))
    lines = [f"# The guide's field, hard layout {args.seed}", "", f"Made by `{record['command']}`.", "",
             "| model | probes toward the goal at the stall factor | cost-to-go at the robot (m) | straight (m) |",
             "|---|---|---|---|"]
    straight = float(np.linalg.norm(goal[:2] - pose[:2]))
    for name, label in MODELS:
        m = record["models"][name]
        here = float(mppi.goal_distance(cfg, obs.state, obs._replace(guide=np.asarray(m["cost_to_go"], np.float32))))
        m["at_robot"] = here
        lines.append(f"| {label} | {m['stalled_share']:.0%} | {here:.2f} | {straight:.2f} |")
    write_report(args.out, "guide_field", record, "\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
