"""Model Predictive Path Integral control (MPPI) with any taljax model, one XLA program per plan.

``plan(config, model, variables, state, obs) -> (control, new_state, info)`` is the jit
boundary: ``config`` and ``model`` are static (frozen, hashable), everything that changes
per call (map, robot state, goal, nominal sequence, key, even the model's variables) is
traced, so new maps, states and goals never recompile. Inside: the map embedding once
(``model.embed_map``, for TAL ``fast`` the exact fold of :mod:`taljax.models.tal`), then
``iterations`` rounds of sample -> ``vmap``-over-samples ``lax.scan``-over-steps rollout ->
cost -> weights -> update.

Choices where implementations disagree (``../shared/REFERENCE.md``), made once here:

* **Sampling.** ``v = clip(base + eps)``, ``eps ~ N(0, diag(sigma^2))``, ``base`` the nominal
  sequence; sample 0 is the nominal itself (no noise), and a fraction ``pure_noise`` of the
  samples uses ``base = 0`` (exploration away from a bad warm start). Controls are clipped to
  the bounds *before* rollout, so every rollout is of a feasible sequence and the update (a
  convex combination of clipped sequences) is feasible too.
* **Cost on the state after each step**: ``sum_t c(x_{t+1}, v_t) + phi(x_H)``; the start state
  is the same for every sample and carries no information.
* **Control cost**: the information-theoretic term ``gamma * lambda * sum_t u_t^T Sigma^-1
  (v_t - u_t)`` with the *clipped* perturbation; ``gamma = control_cost`` defaults to 0 (the
  reference TAL planner has none; smoothness comes from ``smoothing``).
* **Weights**: ``w = softmax(-(S - min S) / lambda)`` over finite costs; a non-finite cost
  (a model that returned NaN) gets weight 0; if no cost is finite the nominal is kept.
* **Update**: ``u <- sum_k w_k v_k``, then optionally a moving average of width
  ``smoothing`` over time (edges padded with the end values).
* **Shift after the update**: the first control of the updated sequence is returned; the
  warm start for the next call is that sequence shifted one step, the tail filled with its
  last control (``tail="repeat"``) or with zeros (``"zero"``).

Default cost (``running_cost=None``), per step after it, as the reference TAL planner:
``goal_weight * (d / d0)^2`` with ``d`` the distance to the goal and ``d0`` the start
distance (at least ``goal_scale`` m), ``roll_weight * |roll|`` and ``pitch_weight * |pitch|``
each counted only above ``tilt_threshold`` rad, ``map_weight`` while outside the map (less
a margin), ``obstacle_weight`` while the map rises more than ``obstacle_rise`` m from under
the robot to its bumper (the reference planner's obstacle term: a wall no model is asked
to drive through; tilt on what *can* be climbed is the model's to predict), and
``belly_weight`` (0 by default, as the reference planner) while the terrain under the
chassis middle rises more than ``belly_clearance`` above the ground under the wheels
(:func:`belly_rise`: a rock the robot would sit on, which no model here predicts: its
data hold few such stalls). With ``map_tilt`` (off by default) the tilt terms count the
larger of the model's |roll|, |pitch| and the ground's under the wheels (:func:`map_tilt`);
terminal ``terminal_weight * (d_H / d0)^2``. User costs replace these:
``running_cost(config, x_next [12], u [2], obs) -> []`` and ``terminal_cost(config, x_H, obs)``.

If several devices are visible, the samples are sharded across them (``K`` must divide).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from taljax.models.base import initial_state
from taljax.patches import map_height


@dataclasses.dataclass(frozen=True)
class MPPIConfig:
    """Static planner configuration (hashable; a ``jit`` static argument)."""

    samples: int = 400
    horizon: int = 20
    dt: float = 0.1                                   # s per step (the models' tick)
    noise_sigma: tuple[float, float] = (0.2, 0.5)     # throttle, steering
    temperature: float = 0.1                          # lambda
    u_min: tuple[float, float] = (-1.0, -1.0)
    u_max: tuple[float, float] = (1.0, 1.0)
    iterations: int = 1
    pure_noise: float = 0.01                          # fraction of samples around zero
    control_cost: float = 0.0                         # gamma
    smoothing: int = 1                                # moving-average width (1: off)
    tail: str = "repeat"                              # warm-start tail fill: "repeat" | "zero"
    goal_weight: float = 5.0
    goal_scale: float = 1.0                           # m: least goal-distance normaliser
    roll_weight: float = 2.0
    pitch_weight: float = 1.0
    tilt_threshold: float = 0.17                      # rad
    map_weight: float = 100.0
    obstacle_weight: float = 20.0
    obstacle_rise: float = 0.1                        # m: a rise ahead the wheels cannot climb
    obstacle_ahead: float = 0.5                       # m: probe ahead (bumper 0.26 m + room to turn)
    map_length: float = 2.88                          # m: side of the robot-centric map
    map_margin: float = 0.15                          # m
    belly_weight: float = 0.0                         # high-centring term (0: off)
    belly_clearance: float = 0.06                     # m: terrain under the chassis above its wheels' ground
    wheelbase: float = 0.312                          # m: the belly probe's wheel contacts (the
    track: float = 0.204                              # m: V4W's, sim.vehicle.VehicleParams; tested)
    map_tilt: bool = False                            # tilt terms on max(model, ground under wheels)
    terminal_weight: float = 5.0
    running_cost: Callable | None = None
    terminal_cost: Callable | None = None
    unroll: int | bool = 1                            # lax.scan unroll of the horizon loop

    def __post_init__(self):
        # Sequences given as lists (from JSON, a CLI) would make the config unhashable, and
        # so unusable as a static jit argument: store them as tuples of floats.
        for f in ("noise_sigma", "u_min", "u_max"):
            object.__setattr__(self, f, tuple(float(x) for x in getattr(self, f)))

    def validate(self) -> None:
        if len(self.noise_sigma) != 2 or len(self.u_min) != 2 or len(self.u_max) != 2:
            raise ValueError("noise_sigma, u_min and u_max need 2 values each (throttle, steering)")
        if self.samples < 2 or self.horizon < 1 or self.iterations < 1:
            raise ValueError("MPPI needs samples >= 2, horizon >= 1, iterations >= 1")
        if self.temperature <= 0 or min(self.noise_sigma) < 0:
            raise ValueError("temperature must be > 0 and noise sigma >= 0")
        if any(lo >= hi for lo, hi in zip(self.u_min, self.u_max)):
            raise ValueError(f"control bounds must have u_min < u_max, got {self.u_min}, {self.u_max}")
        if self.smoothing < 1 or self.smoothing % 2 == 0:
            raise ValueError("smoothing must be an odd width >= 1")
        if self.tail not in ("repeat", "zero"):
            raise ValueError(f"tail must be 'repeat' or 'zero', got {self.tail!r}")
        if not 0 <= self.pure_noise < 1:
            raise ValueError("pure_noise must be a fraction in [0, 1)")


class MPPIState(NamedTuple):
    """What carries from one plan to the next."""

    nominal: jax.Array   # [H, 2] warm-start control sequence
    key: jax.Array       # PRNG key


class Observation(NamedTuple):
    """What the planner sees at one cycle."""

    heights: jax.Array   # [n, n] elevation map (m), first index along +x
    center: jax.Array    # [2] world x, y of the map centre (m)
    state: jax.Array     # [12] model state: pose [6] and last increment [6]
    goal: jax.Array      # [2] world x, y of the goal (m)


class PlanInfo(NamedTuple):
    """For the view and for debugging (from the last iteration)."""

    rollouts: jax.Array      # [K, H, 6] sampled state trajectories (poses after each step)
    controls: jax.Array      # [K, H, 2] sampled (clipped) control sequences
    costs: jax.Array         # [K] total costs (non-finite where a model diverged)
    weights: jax.Array       # [K] softmax weights
    nominal: jax.Array       # [H, 6] trajectory of sample 0 (the warm start, for one iteration)
    chosen: jax.Array        # [H, 6] trajectory of the updated sequence
    sequence: jax.Array      # [H, 2] updated control sequence (before the shift)


def init_state(config: MPPIConfig, key: jax.Array) -> MPPIState:
    """Zero warm start."""
    return MPPIState(jnp.zeros((config.horizon, 2), jnp.float32), key)


def observation(heights, center, pose, goal, prev_delta=None) -> Observation:
    """An :class:`Observation` from a pose ``[6]`` (and the last increment, default standing)."""
    return Observation(jnp.asarray(heights, jnp.float32), jnp.asarray(center, jnp.float32),
                       initial_state(pose, prev_delta), jnp.asarray(goal, jnp.float32))


def obstacle_rise(config: MPPIConfig, x, obs: Observation):
    """Map rise (m) from under the pose ``x`` to ``obstacle_ahead`` in front of it (the
    highest of three points across the bumper): a wall the wheels cannot climb."""
    res = config.map_length / obs.heights.shape[0]
    c, s = jnp.cos(x[5]), jnp.sin(x[5])
    lat = jnp.array([-0.1, 0.0, 0.1])
    pts = x[:2] + config.obstacle_ahead * jnp.stack([c, s]) + lat[:, None] * jnp.stack([-s, c]) - obs.center
    under = map_height(obs.heights, res, x[:2] - obs.center)
    return jnp.max(map_height(obs.heights, res, pts)) - under


def _wheel_contacts(config: MPPIConfig, x, obs: Observation):
    """Map-frame x, y ``[4, 2]`` of the wheel contacts at pose ``x``: front-left,
    front-right, rear-left, rear-right."""
    c, s = jnp.cos(x[5]), jnp.sin(x[5])
    fwd, left = jnp.stack([c, s]), jnp.stack([-s, c])
    a = jnp.array([1.0, 1.0, -1.0, -1.0]) * config.wheelbase / 2
    b = jnp.array([1.0, -1.0, 1.0, -1.0]) * config.track / 2
    return x[:2] + a[:, None] * fwd + b[:, None] * left - obs.center


def belly_rise(config: MPPIConfig, x, obs: Observation):
    """Height (m) of the terrain under the chassis middle (the highest of three points
    along it) above the mean ground under the four wheels at pose ``x``: above the skid
    plate's clearance the robot sits on a rock, its wheels unloaded (high-centred)."""
    res = config.map_length / obs.heights.shape[0]
    fwd = jnp.stack([jnp.cos(x[5]), jnp.sin(x[5])])
    belly = x[:2] + jnp.array([-0.08, 0.0, 0.08])[:, None] * fwd - obs.center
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


def default_running_cost(config: MPPIConfig, x, u, obs: Observation, d0):
    d = jnp.linalg.norm(x[:2] - obs.goal)
    roll, pitch = jnp.abs(x[3]), jnp.abs(x[4])
    if config.map_tilt:
        ground = map_tilt(config, x, obs)
        roll, pitch = jnp.maximum(roll, ground[0]), jnp.maximum(pitch, ground[1])
    half = config.map_length / 2 - config.map_margin
    rel = jnp.abs(x[:2] - obs.center)
    outside = jnp.any(rel > half)
    blocked = obstacle_rise(config, x, obs) > config.obstacle_rise
    return (config.goal_weight * jnp.square(d / d0)
            + config.roll_weight * jnp.where(roll > config.tilt_threshold, roll, 0.0)
            + config.pitch_weight * jnp.where(pitch > config.tilt_threshold, pitch, 0.0)
            + config.map_weight * outside + config.obstacle_weight * blocked
            + config.belly_weight * (belly_rise(config, x, obs) > config.belly_clearance))


def default_terminal_cost(config: MPPIConfig, x, obs: Observation, d0):
    return config.terminal_weight * jnp.square(jnp.linalg.norm(x[:2] - obs.goal) / d0)


def _shard_samples(x):
    """Shard the leading (sample) axis over all visible devices (a no-op on one)."""
    devs = jax.devices()
    if len(devs) < 2 or x.shape[0] % len(devs):
        return x
    mesh = Mesh(np.array(devs), ("samples",))
    spec = PartitionSpec("samples", *([None] * (x.ndim - 1)))
    return jax.lax.with_sharding_constraint(x, NamedSharding(mesh, spec))


def _smooth(u, width: int):
    if width == 1:
        return u
    p = width // 2
    padded = jnp.concatenate([jnp.repeat(u[:1], p, 0), u, jnp.repeat(u[-1:], p, 0)])
    kernel = jnp.ones(width) / width
    return jax.vmap(lambda c: jnp.convolve(c, kernel, mode="valid"), in_axes=1, out_axes=1)(padded)


def _rollout_costs(config, model, variables, ctx, obs, controls, d0):
    """States ``[K, H, 12]`` and total costs ``[K]`` of control sequences ``[K, H, 2]``."""
    run = config.running_cost or functools.partial(default_running_cost, d0=d0)
    term = config.terminal_cost or functools.partial(default_terminal_cost, d0=d0)

    def one(seq):
        def f(x, u):
            xn = model.step(variables, ctx, x, u)
            return xn, (xn, run(config, xn, u, obs))

        x_last, (xs, cs) = jax.lax.scan(f, obs.state, seq, unroll=config.unroll)
        return xs, jnp.sum(cs) + term(config, x_last, obs)

    return jax.vmap(one)(controls)


@functools.partial(jax.jit, static_argnames=("config", "model"))
def plan(config: MPPIConfig, model, variables: Any, state: MPPIState, obs: Observation):
    """One planning cycle. Returns ``(control [2], new MPPIState, PlanInfo)``."""
    k_, h = config.samples, config.horizon
    lo = jnp.asarray(config.u_min, jnp.float32)
    hi = jnp.asarray(config.u_max, jnp.float32)
    sigma = jnp.asarray(config.noise_sigma, jnp.float32)
    ctx = model.embed_map(variables, obs.heights, obs.center)
    d0 = jnp.maximum(jnp.linalg.norm(obs.state[:2] - obs.goal), config.goal_scale)
    n_pure = int(round(config.pure_noise * k_)) if k_ > 2 else 0
    is_pure = (jnp.arange(k_) >= k_ - n_pure)[:, None, None]
    nominal = jnp.clip(state.nominal.astype(jnp.float32), lo, hi)
    key = state.key

    def iteration(carry, _):
        nominal, key = carry
        key, sub = jax.random.split(key)
        eps = jax.random.normal(sub, (k_, h, 2)) * sigma
        eps = eps.at[0].set(0.0)                               # sample 0: the nominal itself
        base = jnp.where(is_pure, 0.0, nominal[None])
        v = _shard_samples(jnp.clip(base + eps, lo, hi))
        xs, costs = _rollout_costs(config, model, variables, ctx, obs, v, d0)
        if config.control_cost:
            pert = (v - nominal[None]) / jnp.square(jnp.maximum(sigma, 1e-6))
            costs = costs + config.control_cost * config.temperature * jnp.sum(nominal[None] * pert, axis=(1, 2))
        finite = jnp.isfinite(costs)
        s_min = jnp.min(jnp.where(finite, costs, jnp.inf))
        s_min = jnp.where(jnp.isfinite(s_min), s_min, 0.0)
        w = jnp.where(finite, jnp.exp(-(jnp.where(finite, costs, s_min) - s_min) / config.temperature), 0.0)
        total = jnp.sum(w)
        w = jnp.where(total > 0, w / jnp.where(total > 0, total, 1.0), jax.nn.one_hot(0, k_))
        new = _smooth(jnp.einsum("k,khc->hc", w, v), config.smoothing)
        new = jnp.clip(new, lo, hi)
        return (new, key), (xs, v, costs, w)

    (new, key), (xs, v, costs, w) = jax.lax.scan(iteration, (nominal, key), None, length=config.iterations)
    xs, v, costs, w = xs[-1], v[-1], costs[-1], w[-1]

    def traj(seq):
        return jax.lax.scan(lambda x, u: (model.step(variables, ctx, x, u),) * 2, obs.state, seq)[1][:, :6]

    chosen = traj(new)
    fill = new[-1:] if config.tail == "repeat" else jnp.zeros((1, 2), new.dtype)
    shifted = jnp.concatenate([new[1:], fill])
    info = PlanInfo(rollouts=xs[:, :, :6], controls=v, costs=costs, weights=w, nominal=xs[0, :, :6],
                    chosen=chosen, sequence=new)
    return new[0], MPPIState(shifted, key), info
