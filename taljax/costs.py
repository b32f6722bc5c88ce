"""The planner's default cost terms and its unknown-cell fill (:mod:`taljax.mppi`, which
re-exports them): pure, jittable functions of one state and one map.

Arguments: ``config`` an :class:`taljax.mppi.MPPIConfig` (only its weights, thresholds and
probe sizes are read), ``x`` a model state ``[12]`` (pose in the world frame, metres,
radians; :mod:`taljax.interfaces`), ``obs`` an :class:`taljax.mppi.Observation` (its
``heights [n, n]`` in metres, first index along +x, centred at the world point
``center [2]``; ``goal [2]``), ``d0`` the goal-distance normaliser (m). Map look-ups are
bilinear (:func:`taljax.patches.map_height`) in the map frame.

* :func:`default_running_cost`, :func:`default_terminal_cost`: the planner's default cost
  (the terms are listed in :mod:`taljax.mppi`'s docstring);
* :func:`obstacle_rise`, :func:`belly_rise`, :func:`map_tilt`: what the terms probe;
* :func:`predicted_stall`: the trajectory term on a rollout the model predicts to stall;
* :func:`goal_distance`: the distance the goal terms pay, straight or the guide's
  cost-to-go (:mod:`taljax.mppi.guide`) where the observation holds one;
* :func:`fill_unknown`: unknown (non-finite) cells take the nearest known cell's height.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp

from taljax.interfaces import PITCH, ROLL, XY, YAW
from taljax.patches import map_height

if TYPE_CHECKING:     # annotations only: mppi imports this module
    from taljax.mppi import MPPIConfig, Observation


def fill_unknown(heights: jax.Array) -> jax.Array:
    """``heights [n, m]`` (m) with each unknown (non-finite) cell set to the height of the
    nearest known cell: exact Euclidean distance in cell units, ties to the smallest
    (row, col) in row-major order. Known cells come back bitwise unchanged; a map with no
    known cell comes back all unknown. Pure and jittable.

    Exact in ``[n, n, m]`` work (262 k for 64 x 64), not the brute force's ``[n m, n m]``:
    the nearest known cell to ``(i, j)`` within row ``i'`` is the nearest known column left
    or right of ``j`` there, so per row a cumulative max / min of column indices finds it,
    and a minimum over the ``n`` rows finishes."""
    h = jnp.asarray(heights)
    n, m = h.shape
    known = jnp.isfinite(h)
    col = jnp.arange(m, dtype=jnp.int32)
    left = jax.lax.cummax(jnp.where(known, col, -1), axis=1)                  # -1: none at or left
    right = jax.lax.cummin(jnp.where(known, col, m), axis=1, reverse=True)    # m: none at or right
    # Farther than any cell on the map, so that a row without a known cell never wins; small
    # enough that its square stays far inside int32.
    far = n + m
    d_left = jnp.where(left >= 0, col - left, far)
    d_right = jnp.where(right < m, right - col, far)
    # Equidistant left and right: the left, the smaller column of the tie-break.
    near_col = jnp.where(d_left <= d_right, left, right)                      # [n (i'), m (j)]
    row = jnp.arange(n, dtype=jnp.int32)
    d2 = (jnp.square(row[:, None, None] - row[None, :, None])
          + jnp.square(jnp.minimum(d_left, d_right))[None])                   # [i, i', j]
    src_row = jnp.argmin(d2, axis=1)                                          # first minimum: smallest row
    src_col = jnp.clip(jnp.take_along_axis(near_col, src_row, axis=0), 0, m - 1)
    return jnp.where(known, h, h[src_row, src_col])


def _fill_if_unknown(heights):
    # A fully known map (every map navigation passes in) costs one reduction: off a vmap,
    # cond runs one branch.
    return jax.lax.cond(jnp.any(~jnp.isfinite(heights)), fill_unknown, lambda h: h, heights)


def obstacle_rise(config: MPPIConfig, x, obs: Observation):
    """Map rise (m) from under the pose ``x`` to ``obstacle_ahead`` in front of it (the
    highest of three points across the bumper): a wall the wheels cannot climb."""
    res = config.map_length / obs.heights.shape[0]
    c, s = jnp.cos(x[YAW]), jnp.sin(x[YAW])
    lat = jnp.array([-0.1, 0.0, 0.1])
    pts = x[XY] + config.obstacle_ahead * jnp.stack([c, s]) + lat[:, None] * jnp.stack([-s, c]) - obs.center
    under = map_height(obs.heights, res, x[XY] - obs.center)
    return jnp.max(map_height(obs.heights, res, pts)) - under


def _wheel_contacts(config: MPPIConfig, x, obs: Observation):
    """Map-frame x, y ``[4, 2]`` of the wheel contacts at pose ``x``: front-left,
    front-right, rear-left, rear-right."""
    c, s = jnp.cos(x[YAW]), jnp.sin(x[YAW])
    fwd, left = jnp.stack([c, s]), jnp.stack([-s, c])
    a = jnp.array([1.0, 1.0, -1.0, -1.0]) * config.wheelbase / 2
    b = jnp.array([1.0, -1.0, 1.0, -1.0]) * config.track / 2
    return x[XY] + a[:, None] * fwd + b[:, None] * left - obs.center


def belly_rise(config: MPPIConfig, x, obs: Observation):
    """Height (m) of the terrain under the chassis middle (the highest of three points
    along it) above the mean ground under the four wheels at pose ``x``: above the skid
    plate's clearance the robot sits on a rock, its wheels unloaded (high-centred)."""
    res = config.map_length / obs.heights.shape[0]
    fwd = jnp.stack([jnp.cos(x[YAW]), jnp.sin(x[YAW])])
    belly = x[XY] + jnp.array([-0.08, 0.0, 0.08])[:, None] * fwd - obs.center
    wheels = map_height(obs.heights, res, _wheel_contacts(config, x, obs))
    return jnp.max(map_height(obs.heights, res, belly)) - jnp.mean(wheels)


def map_tilt(config: MPPIConfig, x, obs: Observation):
    """|roll|, |pitch| (rad) ``[2]`` of the ground under the four wheel contacts at pose
    ``x`` (the left-right and front-rear height differences over track and wheelbase):
    the attitude the terrain alone imposes there, whatever the model predicts."""
    res = config.map_length / obs.heights.shape[0]
    h = map_height(obs.heights, res, _wheel_contacts(config, x, obs))
    side = (h[0] + h[2] - h[1] - h[3]) / 2
    along = (h[0] + h[1] - h[2] - h[3]) / 2
    return jnp.abs(jnp.arctan(jnp.stack([side / config.track, along / config.wheelbase])))


def goal_distance(config: MPPIConfig, x, obs: Observation):
    """Distance (m) from pose ``x`` to the goal that the goal terms pay: the straight line,
    or where ``obs.guide`` holds a cost-to-go ``[G, G]`` (the plan computes it, or is given it, when
    ``config.guide_cells > 0``), that field read bilinearly between the coarse cells'
    centres (:func:`taljax.mppi.guide.cell_centres`) plus the straight distance from the
    nearest point of their span (beyond it: off the map). The cells are a map of
    resolution ``map_length / G`` (:func:`taljax.patches.map_height`'s geometry)."""
    if obs.guide is None:
        return jnp.linalg.norm(x[:2] - obs.goal)
    g = obs.guide.shape[0]
    s = config.map_length / g
    f = (x[:2] - obs.center) / s + (g - 1) / 2                           # fractional cell index
    return map_height(obs.guide, s, x[:2] - obs.center) + s * jnp.linalg.norm(f - jnp.clip(f, 0.0, g - 1.0))


def default_running_cost(config: MPPIConfig, x, u, obs: Observation, d0):
    d = goal_distance(config, x, obs)
    roll, pitch = jnp.abs(x[ROLL]), jnp.abs(x[PITCH])
    if config.map_tilt:
        ground = map_tilt(config, x, obs)
        roll, pitch = jnp.maximum(roll, ground[0]), jnp.maximum(pitch, ground[1])
    half = config.map_length / 2 - config.map_margin
    rel = jnp.abs(x[:2] - obs.center)
    outside = jnp.any(rel > half)
    blocked = obstacle_rise(config, x, obs) > config.obstacle_rise
    cost = (config.goal_weight * jnp.square(d / d0)
            + config.roll_weight * jnp.where(roll > config.tilt_threshold, roll, 0.0)
            + config.pitch_weight * jnp.where(pitch > config.tilt_threshold, pitch, 0.0)
            + config.map_weight * outside + config.obstacle_weight * blocked)
    if config.belly_weight:   # seven map look-ups a sample and step: none when the term is off
        cost = cost + config.belly_weight * (belly_rise(config, x, obs) > config.belly_clearance)
    return cost


def predicted_stall(config: MPPIConfig, x_last, controls, obs: Observation):
    """1.0 where one sample's rollout pushes forward (mean throttle of ``controls [H, 2]``
    above 0) and yet its final state ``x_last [12]`` lies less than ``stall_progress`` m
    (planar) from the start ``obs.state``: the model predicts a stall; else 0.0. A model
    that cannot predict a stall (kinematic: progress follows the throttle) never pays it;
    one that can makes the planner prefer the samples it predicts to move."""
    progress = jnp.linalg.norm(x_last[:2] - obs.state[:2])
    return jnp.where((jnp.mean(controls[:, 0]) > 0) & (progress < config.stall_progress), 1.0, 0.0)


def default_terminal_cost(config: MPPIConfig, x, obs: Observation, d0):
    return config.terminal_weight * jnp.square(goal_distance(config, x, obs) / d0)
