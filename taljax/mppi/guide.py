"""A cost-to-go over the map from the model's own probes (``MPPIConfig.guide_cells > 0``).

MPPI sees 2 s ahead. Where a rock blocks the direct line, a sample that steers round it
gains little on the straight-line goal distance within the horizon, and the planner
pushes on into the rock. The guide replaces that distance by a cost-to-go over the whole
map (once per map: :func:`taljax.mppi.guide_field`; navigation plans twice on each), in
which the model itself decides where the robot can drive:

* **Probes.** A coarse grid of ``G x G`` cells over the map (``G = guide_cells``, cell
  ``(i, j)`` centred at ``center + ((i + 0.5) s - L / 2, (j + 0.5) s - L / 2)``, ``s = L /
  G``, the first index along +x as the map's) and 8 headings (yaw ``k pi / 4``, ``k = 0..7``,
  the directions of the 8 neighbours). From each cell and heading the model drives
  ``guide_steps`` steps at throttle ``guide_throttle``, steering 0, from a state the
  kinematic model gives (two of its steps onto the cell: the map's height and plane
  attitude there, and its increment at that throttle as the last motion).
* **Edge factors** ``[G, G, 8]``: ``(1 + c / guide_scale) / max(r, guide_min_ratio)``, with
  ``c`` the mean of the default running cost's terrain terms (tilt, obstacle, high-centring;
  no goal and map-edge terms) on the probe's states, and ``r`` the probe's progress along
  its heading over the kinematic model's, at most 1 (1: it drives as on flat ground; 0:
  it stalls).
  A model that predicts a stall there makes the edge up to ``1 / guide_min_ratio`` times
  as long; the kinematic model (progress follows the throttle) gives ``r = 1`` everywhere,
  so its guide sees only the map's terms. A non-finite probe (a model's NaN) counts as a
  stall.
* **Cost-to-go** ``[G, G]`` (m): Bellman-Ford over the 8-neighbour grid (edge ``(c, k)``:
  ``s`` or ``s sqrt 2`` times its factor), rounds until none shortens a path (the
  shortest paths exactly, as Dijkstra's), from the exits: every border cell
  and the cells within one cell of the goal start at their straight-line distance to it
  (beyond the map nothing is known, so the straight line is the estimate there).
  :func:`taljax.costs.goal_distance` reads it at a pose, bilinearly.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from taljax.interfaces import STATE_DIM, XY, YAW
from taljax.models.base import rollout_inputs, samples_axis, step_batch
from taljax.models import kinematic

HEADINGS = 8   # yaw k pi / 4: the directions of a cell's 8 neighbours
# Neighbour offsets (di, dj) of heading k, the first index along +x: E, NE, N, NW, W, SW, S, SE.
OFFSETS = ((1, 0), (1, 1), (0, 1), (-1, 1), (-1, 0), (-1, -1), (0, -1), (1, -1))


def cell_centres(config, center) -> jax.Array:
    """World x, y ``[G, G, 2]`` of the coarse cells' centres (m) around the map centre ``[2]``."""
    g = config.guide_cells
    s = config.map_length / g
    off = (jnp.arange(g, dtype=jnp.float32) + 0.5) * s - config.map_length / 2
    return jnp.stack(jnp.meshgrid(center[0] + off, center[1] + off, indexing="ij"), axis=-1)


def probe_starts(config, heights, center) -> jax.Array:
    """Model states ``[G * G * 8, 12]`` at the cells' centres, heading ``k pi / 4`` (cells
    row-major, headings fastest): the kinematic model's state after two steps at
    ``guide_throttle`` that end there (map height, plane attitude, its increment)."""
    kin = kinematic(heights.shape[0], config.map_length)
    kv = kin.init()
    kctx = kin.embed_map(kv, heights, center)
    ds = kv["gains"]["v_fwd"] * config.guide_throttle * config.dt
    xy = jnp.repeat(cell_centres(config, center).reshape(-1, 2), HEADINGS, axis=0)
    yaw = jnp.tile(jnp.arange(HEADINGS, dtype=jnp.float32) * (np.pi / 4), config.guide_cells ** 2)
    back = xy - 2 * ds * jnp.stack([jnp.cos(yaw), jnp.sin(yaw)], axis=-1)
    zeros = jnp.zeros_like(yaw)
    x0 = jnp.concatenate([jnp.stack([back[:, 0], back[:, 1], zeros, zeros, zeros, yaw], axis=-1),
                          jnp.zeros((yaw.shape[0], STATE_DIM - 6))], axis=-1)
    u = jnp.array([config.guide_throttle, 0.0], jnp.float32)
    step = jax.vmap(kin.step, in_axes=(None, None, 0, None))
    return step(kv, kctx, step(kv, kctx, x0, u), u)


def edge_factors(config, model, variables, ctx, obs, terrain_cost) -> jax.Array:
    """``[G, G, 8]`` multipliers of each edge's length (module docstring): ``terrain_cost(x)``
    the terrain terms of one state ``[12]``."""
    x0 = probe_starts(config, obs.heights, obs.center)
    p = x0.shape[0]
    controls = jnp.broadcast_to(jnp.array([config.guide_throttle, 0.0], jnp.float32), (p, config.guide_steps, 2))
    aux, inputs = rollout_inputs(model, variables, ctx, controls)
    axis = samples_axis(model)
    x = x0.T if axis else x0
    cost_k = jax.vmap(terrain_cost, in_axes=axis)

    def f(x, inp):
        xn = step_batch(model, aux, x, inp)
        return xn, cost_k(xn)

    x_last, cs = jax.lax.scan(f, x, inputs)
    x_last = x_last.T if axis else x_last
    heading = jnp.stack([jnp.cos(x0[:, YAW]), jnp.sin(x0[:, YAW])], axis=-1)
    nominal = config.guide_steps * jnp.linalg.norm(x0[:, 6:8], axis=-1)    # the kinematic increment's length
    ratio = jnp.minimum(jnp.sum((x_last[:, XY] - x0[:, XY]) * heading, axis=-1) / jnp.maximum(nominal, 1e-6), 1.0)
    factor = (1.0 + jnp.mean(cs, axis=0) / config.guide_scale) / jnp.maximum(ratio, config.guide_min_ratio)
    factor = jnp.where(jnp.isfinite(factor), factor, 1.0 / config.guide_min_ratio)
    return factor.reshape(config.guide_cells, config.guide_cells, HEADINGS)


def cost_to_go(config, factors, center, goal) -> jax.Array:
    """Cost-to-go ``[G, G]`` (m) to ``goal [2]`` from edge factors ``[G, G, 8]`` (module
    docstring): Bellman-Ford from the exits, rounds until none shortens a path."""
    g = config.guide_cells
    s = config.map_length / g
    centres = cell_centres(config, center)
    straight = jnp.linalg.norm(centres - goal, axis=-1)
    border = np.zeros((g, g), bool)
    border[0, :] = border[-1, :] = border[:, 0] = border[:, -1] = True
    exits = jnp.asarray(border) | (straight <= s * np.sqrt(2))
    lengths = jnp.asarray([s * np.hypot(di, dj) for di, dj in OFFSETS], jnp.float32)
    edges = factors * lengths

    def shifted(v, di, dj):
        # value of the neighbour (i + di, j + dj) at (i, j); inf beyond the grid
        p = jnp.pad(v, 1, constant_values=jnp.inf)
        return p[1 + di:1 + di + g, 1 + dj:1 + dj + g]

    def relax(v):
        cand = jnp.stack([edges[..., k] + shifted(v, di, dj) for k, (di, dj) in enumerate(OFFSETS)], axis=-1)
        return jnp.minimum(v, jnp.min(cand, axis=-1))

    def more(carry):
        v, prev, n = carry
        return jnp.any(v < prev) & (n < g * g)

    def body(carry):
        v, _, n = carry
        return relax(v), v, n + 1

    # Until nothing shortens (a shortest path has at most G^2 cells): exact, as Dijkstra.
    v0 = jnp.where(exits, straight, jnp.inf)
    return jax.lax.while_loop(more, body, (relax(v0), v0, jnp.int32(1)))[0]


def guide(config, model, variables, ctx, obs, terrain_cost) -> jax.Array:
    """The cost-to-go ``[G, G]`` (m) of one plan (module docstring)."""
    return cost_to_go(config, edge_factors(config, model, variables, ctx, obs, terrain_cost), obs.center, obs.goal)


def terrain_config(config):
    """``config`` with the goal and map-edge terms off: what a probe's states pay."""
    return dataclasses.replace(config, goal_weight=0.0, map_weight=0.0, running_cost=None)


__all__ = ["HEADINGS", "OFFSETS", "cell_centres", "cost_to_go", "edge_factors", "guide", "probe_starts",
           "terrain_config"]
