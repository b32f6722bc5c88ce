"""The planner as one XLA program per plan: :func:`plan`, :func:`plan_batch`, their
state and outputs (the config: :mod:`taljax.mppi.config`), and the stages (:func:`_prepare`, :func:`_sample`,
:func:`_rollout_costs`, :func:`_update`, :func:`_finish`) that :mod:`taljax.mppi.workers`
runs as separate programs. The conventions (sampling, costs, weights, update, shift, what
fails how) are :mod:`taljax.mppi`'s docstring."""

from __future__ import annotations

import functools
import warnings
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from taljax.costs import _fill_if_unknown, default_running_cost, default_terminal_cost, goal_distance, predicted_stall
from taljax.interfaces import POSE
from taljax.models.base import (batch_states, batched_rollout, initial_state, rollout_inputs, samples_axis,
                                samples_first, step_batch)
from taljax.mppi import guide
from taljax.mppi.config import MPPIConfig, _validated, check_budget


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
    # [G, G] the guide's cost-to-go (m; taljax.mppi.guide) when config.guide_cells > 0: None,
    # and the plan computes it; a caller planning again on the same map passes the one
    # mppi.guide_field made. With guide_cells 0 it must be None (the straight line).
    guide: jax.Array | None = None


class PlanInfo(NamedTuple):
    """For the view and for debugging (from the last iteration). The three trajectories are
    ``None`` where ``MPPIConfig.trajectories`` is False."""

    rollouts: jax.Array | None   # [K, H, 6] sampled state trajectories (poses after each step)
    controls: jax.Array          # [K, H, 2] sampled (clipped) control sequences
    costs: jax.Array             # [K] total costs (non-finite where a model diverged)
    weights: jax.Array           # [K] softmax weights
    nominal: jax.Array | None    # [H, 6] trajectory of sample 0 (the warm start, for one iteration)
    chosen: jax.Array | None     # [H, 6] trajectory of the updated sequence
    sequence: jax.Array          # [H, 2] updated control sequence (before the shift)
    # Last so that positional users are unaffected; None only where built outside plan.
    finite: jax.Array | None = None  # [] int32, samples with a finite total cost (last iteration)


def init_state(config: MPPIConfig, key: jax.Array) -> MPPIState:
    """Zero warm start ``[H, 2]``; ``ValueError`` for an invalid config (as :func:`plan`)."""
    _validated(config)
    return MPPIState(jnp.zeros((config.horizon, 2), jnp.float32), key)


def observation(heights, center, pose, goal, prev_delta=None) -> Observation:
    """An :class:`Observation` from a pose ``[6]`` (and the last increment, default standing)."""
    return Observation(jnp.asarray(heights, jnp.float32), jnp.asarray(center, jnp.float32),
                       initial_state(pose, prev_delta), jnp.asarray(goal, jnp.float32))


def _shard_samples(x, axis: int = 0):
    """Shard the sample axis ``axis`` over all visible devices (a no-op on one)."""
    devs = jax.devices()
    if len(devs) < 2 or x.shape[axis] % len(devs):
        return x
    mesh = Mesh(np.array(devs), ("samples",))
    spec = [None] * x.ndim
    spec[axis] = "samples"
    return jax.lax.with_sharding_constraint(x, NamedSharding(mesh, PartitionSpec(*spec)))


def _smooth(u, width: int):
    if width == 1:
        return u
    p = width // 2
    padded = jnp.concatenate([jnp.repeat(u[:1], p, 0), u, jnp.repeat(u[-1:], p, 0)])
    kernel = jnp.ones(width) / width
    return jax.vmap(lambda c: jnp.convolve(c, kernel, mode="valid"), in_axes=1, out_axes=1)(padded)


def _rollout_costs(config, model, variables, ctx, obs, controls, d0):
    """Poses ``[K, H, 6]`` (``None`` unless ``config.trajectories``) and total costs ``[K]``
    of control sequences ``[K, H, 2]``.

    One ``lax.scan`` over the steps of all samples at once (:func:`taljax.models.base.step_batch`:
    the model's batched step where it has one, its states ``[12, K]``, else ``vmap`` of its
    step, ``[K, 12]``: :func:`~taljax.models.base.samples_axis`), the running cost of each
    step inside the loop, ``vmap`` over the same axis (after it, on the whole ``[K, H]``
    trajectory, the cost's map look-ups ran at half the speed)."""
    aux, inputs = rollout_inputs(model, variables, ctx, controls)
    return _scan_costs(config, model, aux, inputs, obs, controls, d0)


def _scan_costs(config, model, aux, inputs, obs, controls, d0):
    """:func:`_rollout_costs` from the model's per-plan rollout inputs
    (:func:`taljax.models.base.rollout_inputs` of ``controls``)."""
    run = config.running_cost or functools.partial(default_running_cost, d0=d0)
    term = config.terminal_cost or functools.partial(default_terminal_cost, d0=d0)
    axis = samples_axis(model)
    run_k = jax.vmap(lambda x, u: run(config, x, u, obs), in_axes=(axis, 0))
    x0 = _shard_samples(batch_states(model, obs.state, controls.shape[0]), axis)

    def f(x, step_in):
        inp, u = step_in
        xn = step_batch(model, aux, x, inp)
        pose = (xn[POSE] if axis else xn[:, POSE]) if config.trajectories else None
        cost = run_k(xn, u)
        if config.failure_weight:   # the model's failure head at each new state (_check_inputs: it has one)
            cost = cost + config.failure_weight * model.failure_batch(aux, xn)
        return xn, (pose, cost)

    x_last, (poses, cs) = jax.lax.scan(f, x0, (inputs, jnp.swapaxes(controls, 0, 1)), unroll=config.unroll)
    costs = jnp.sum(cs, axis=0) + jax.vmap(lambda x: term(config, x, obs), in_axes=axis)(x_last)
    if config.stall_weight:     # a trajectory term (the run's start and end): off, it costs nothing
        costs = costs + config.stall_weight * jax.vmap(lambda x, u: predicted_stall(config, x, u, obs),
                                                       in_axes=(axis, 0))(x_last, controls)
    return (samples_first(model, poses) if config.trajectories else None), costs


@functools.lru_cache(maxsize=64)
def compiler_options(model) -> dict | None:
    """The XLA compiler options the planner's programs for ``model`` compile with: the
    model's own ``compiler_options`` attribute (``(name, value)`` pairs; none if it has
    none), on the CPU backend only (they tune XLA:CPU), and only if this jaxlib knows them
    (else a warning, and the defaults). ``None``: XLA's defaults."""
    opts = tuple(getattr(model, "compiler_options", ()) or ())
    if not opts or jax.default_backend() != "cpu":
        return None
    try:
        jax.jit(lambda x: x + 1).lower(jnp.zeros((), jnp.float32)).compile(compiler_options=dict(opts))
    except jax.errors.JaxRuntimeError as e:
        warnings.warn(f"{type(model).__name__}.compiler_options {dict(opts)} refused by this jaxlib ({e}); "
                      f"planning with XLA's defaults", RuntimeWarning, stacklevel=2)
        return None
    return dict(opts)


class _Program:
    """A stage of the planner (``config`` and ``model`` its first two arguments, static),
    jitted once per distinct :func:`compiler_options`: ``jax.jit`` takes compiler options
    per function, not per static argument. Call it (or :meth:`lower` it) as the jitted
    function itself."""

    def __init__(self, fun, static_argnames: tuple[str, ...]):
        self._fun, self._static, self._jits = fun, static_argnames, {}
        functools.update_wrapper(self, fun)

    def _jit(self, model):
        opts = compiler_options(model)
        key = tuple(sorted(opts.items())) if opts else ()
        j = self._jits.get(key)
        if j is None:
            j = self._jits.setdefault(key, jax.jit(self._fun, static_argnames=self._static, compiler_options=opts))
        return j

    def __call__(self, config, model, *args, **kwargs):
        return self._jit(model)(config, model, *args, **kwargs)

    def lower(self, config, model, *args, **kwargs):
        return self._jit(model).lower(config, model, *args, **kwargs)

    def _cache_size(self) -> int:
        """Compiled programs held, over all options (``jax.jit``'s count: recompile checks)."""
        return sum(j._cache_size() for j in list(self._jits.values()))


def _program(static_argnames: tuple[str, ...]):
    return lambda fun: _Program(fun, static_argnames)


def _shape(x) -> tuple:
    return tuple(np.shape(x))      # a tracer's too: .shape, no value


def _has_failure_head(model) -> bool:
    return bool(getattr(getattr(model, "config", None), "failure_hidden", 0)) and hasattr(model, "failure_batch")


def _check_inputs(config: MPPIConfig, model, state: MPPIState | None, obs: Observation, lead: tuple = ()) -> None:
    """Raise ``ValueError`` naming the argument if ``plan``'s inputs are bad (see the module
    docstring). Shapes always; values only of concrete arrays (not of a caller's tracers).
    ``lead``: leading batch axes every input has (:func:`plan_batch`); ``state`` None: the
    observation alone (:func:`guide_field`)."""
    _validated(config)
    if config.failure_weight and not _has_failure_head(model):
        raise ValueError(f"MPPIConfig.failure_weight is {config.failure_weight:g} but the "
                         f"{getattr(model, 'name', model)} model has no failure head (a TAL checkpoint from "
                         f"taljax train failure has one)")
    hs = _shape(obs.heights)
    cells = getattr(getattr(model, "config", None), "map_cells", None)
    shown = "[" + ", ".join(str(n) for n in lead) + ", " if lead else "["
    if hs[:len(lead)] != lead:
        raise ValueError(f"obs.heights must have the leading batch axes {list(lead)}, got {hs}")
    ms = hs[len(lead):]
    if cells is not None and ms != (cells, cells):
        raise ValueError(f"obs.heights must be {shown}{cells}, {cells}] (the model's map_cells), got {hs}")
    if len(ms) != 2 or ms[0] != ms[1]:
        raise ValueError(f"obs.heights must be a square 2-D map {shown}n, n], got {hs}")
    for name, x, want, what in (
            ("obs.center", obs.center, (2,), "world x, y of the map centre"),
            ("obs.state", obs.state, (12,), "pose [6] and last increment [6]; mppi.observation builds it from a pose"),
            ("obs.goal", obs.goal, (2,), "world x, y"),
            ("state.nominal", None if state is None else state.nominal, (config.horizon, 2),
             "config.horizon x (throttle, steering)")):
        if x is not None and _shape(x) != lead + want:
            raise ValueError(f"{name} must be {list(lead + want)} ({what}), got {_shape(x)}")
    if obs.guide is not None:
        g = config.guide_cells
        if not g:
            raise ValueError("obs.guide is given but MPPIConfig.guide_cells is 0: the goal terms would read a "
                             "field the config says is off (pass None, or set guide_cells)")
        if _shape(obs.guide) != lead + (g, g):
            raise ValueError(f"obs.guide must be {shown}{g}, {g}] (guide_cells; mppi.guide_field makes it), got "
                             f"{_shape(obs.guide)}")
    if not isinstance(obs.heights, jax.core.Tracer):
        known = np.isfinite(np.asarray(obs.heights)).any(axis=(-2, -1))
        if not known.all():
            which = f" (map {np.argwhere(~known)[0].tolist()})" if lead else ""
            raise ValueError(f"obs.heights has no known (finite) cell{which}: nothing to plan on")
    for name, x, what in (("obs.state", obs.state, "the robot's pose and last increment"),
                          ("obs.goal", obs.goal, "the goal"), ("obs.center", obs.center, "the map centre"),
                          ("state.nominal", None if state is None else state.nominal,
                           "the warm start; mppi.init_state gives a zero one"),
                          ("obs.guide", obs.guide, "the guide's cost-to-go; mppi.guide_field makes it")):
        if x is not None and not isinstance(x, jax.core.Tracer):
            a = np.asarray(x)
            bad = ~np.isfinite(a)
            if bad.any():
                where = (a.tolist() if a.size <= 12 else
                         f"{bad.sum()} of {a.size} values, the first at {np.argwhere(bad)[0].tolist()}")
                raise ValueError(f"{name} ({what}) is not finite: {where}")


def plan(config: MPPIConfig, model, variables: Any, state: MPPIState, obs: Observation):
    """One planning cycle. Returns ``(control [2], new MPPIState, PlanInfo)``.

    Checks the inputs (:func:`_check_inputs`: ``ValueError`` naming the bad one), then runs
    the jitted program ``_plan`` (``config``, ``model`` static)."""
    _check_inputs(config, model, state, obs)
    return _plan(config, model, variables, state, obs)


def plan_batch(config: MPPIConfig, model, variables: Any, states: MPPIState, obs: Observation):
    """``N`` planning cycles in one XLA program: ``states`` and ``obs`` hold ``N`` of each
    (a leading axis on every array: ``heights [N, n, n]``, ``state [N, 12]``, ``nominal
    [N, H, 2]``, keys ``[N, 2]``), one per robot or trial, with one model and config.
    Returns ``(controls [N, 2], new MPPIState batch, PlanInfo batch)``, each entry what
    :func:`plan` gives for that observation and state (to float32 round-off: compiled
    inside a loop, XLA may fuse and order the reductions differently). Checked as
    :func:`plan`. One dispatch for all N; inside, the N plans run one after the other
    (``lax.map``): ``vmap`` made every per-map product a batched one, which ran slower on
    a 2-core CPU (142 plans/s at N = 4 against 197, and 200 for single plans)."""
    _check_batch(config, model, states, obs)
    return _plan_batch(config, model, variables, states, obs)


def _check_batch(config: MPPIConfig, model, states: MPPIState, obs: Observation) -> int:
    """:func:`_check_inputs` for ``N`` of each (a leading axis on every array); returns ``N``."""
    if len(_shape(states.key)) != 2:
        raise ValueError(f"states.key must be [N, 2] (jax.random.split(key, N)), got {_shape(states.key)}")
    n = _shape(states.key)[:1]
    _check_inputs(config, model, states, obs, lead=n)
    check_budget(config, plans=n[0])      # the N plans' results are held together
    return n[0]


@_program(("config", "model"))
def _plan_batch(config: MPPIConfig, model, variables: Any, states: MPPIState, obs: Observation):
    return jax.lax.map(lambda so: _plan_one(config, model, variables, *so), (states, obs))


@_program(("config", "model"))
def _plan(config: MPPIConfig, model, variables: Any, state: MPPIState, obs: Observation):
    """:func:`plan` without the checks: the jit boundary."""
    return _plan_one(config, model, variables, state, obs)


def _prepare(config: MPPIConfig, model, variables: Any, state: MPPIState, obs: Observation):
    """Once per plan: the map filled and embedded, the guide's cost-to-go where
    ``config.guide_cells`` and none is passed in (``obs.guide``), the goal normaliser
    ``d0``, the clipped warm start. Returns ``(obs, ctx, d0, nominal [H, 2])``."""
    obs = obs._replace(heights=_fill_if_unknown(jnp.asarray(obs.heights, jnp.float32)))
    lo, hi = _bounds(config)
    ctx = model.embed_map(variables, obs.heights, obs.center)
    if config.guide_cells and obs.guide is None:
        obs = obs._replace(guide=_guide(config, model, variables, ctx, obs))
    d0 = jnp.maximum(goal_distance(config, obs.state, obs), config.goal_scale)
    return obs, ctx, d0, jnp.clip(state.nominal.astype(jnp.float32), lo, hi)


def _guide(config: MPPIConfig, model, variables, ctx, obs: Observation):
    terrain = guide.terrain_config(config)
    return guide.guide(config, model, variables, ctx, obs, lambda x: default_running_cost(terrain, x, None, obs, 1.0))


def guide_field(config: MPPIConfig, model, variables: Any, obs: Observation) -> jax.Array:
    """The guide's cost-to-go ``[G, G]`` (m; :mod:`taljax.mppi.guide`) on ``obs``'s map
    to its goal, what :func:`plan` computes itself where ``obs.guide`` is None. It depends
    on the map, its centre and the goal only (the probes start on the cells, not at the
    robot), so a caller that plans several times on one map (navigation: maps at 5 Hz,
    plans at 10) computes it once and passes it in as ``obs.guide``. Checked as
    :func:`plan`; ``ValueError`` where ``config.guide_cells`` is 0."""
    if not config.guide_cells:
        raise ValueError("guide_field needs MPPIConfig.guide_cells > 0 (the guide is off)")
    _check_inputs(config, model, None, obs._replace(guide=None))
    return _guide_field(config, model, variables, obs._replace(guide=None))


@_program(("config", "model"))
def _guide_field(config: MPPIConfig, model, variables: Any, obs: Observation):
    obs = obs._replace(heights=_fill_if_unknown(jnp.asarray(obs.heights, jnp.float32)))
    return _guide(config, model, variables, model.embed_map(variables, obs.heights, obs.center), obs)


def _bounds(config: MPPIConfig):
    return jnp.asarray(config.u_min, jnp.float32), jnp.asarray(config.u_max, jnp.float32)


def _sample(config: MPPIConfig, nominal, key):
    """One iteration's clipped control sequences ``[K, H, 2]`` around ``nominal`` (sample 0
    the nominal itself, the last ``pure_noise`` share around zero) and the next key."""
    k_, h = config.samples, config.horizon
    lo, hi = _bounds(config)
    sigma = jnp.asarray(config.noise_sigma, jnp.float32)
    n_pure = int(round(config.pure_noise * k_)) if k_ > 2 else 0
    is_pure = (jnp.arange(k_) >= k_ - n_pure)[:, None, None]
    key, sub = jax.random.split(key)
    eps = jax.random.normal(sub, (k_, h, 2)) * sigma
    # Sample 0: the nominal itself. A select (fused into the draw) where ``.at[0].set``
    # was a scatter over the whole [K, H, 2] array (~0.1 ms a plan); the same values.
    eps = jnp.where(jnp.arange(k_)[:, None, None] == 0, 0.0, eps)
    base = jnp.where(is_pure, 0.0, nominal[None])
    return _shard_samples(jnp.clip(base + eps, lo, hi)), key


def _update(config: MPPIConfig, nominal, v, costs):
    """Costs ``[K]`` of the sequences ``v [K, H, 2]`` -> ``(new nominal [H, 2], costs [K]
    with the control cost, weights [K], finite count)``: the softmax over finite costs,
    the weighted mean, smoothing and clipping (the module docstring)."""
    lo, hi = _bounds(config)
    sigma = jnp.asarray(config.noise_sigma, jnp.float32)
    if config.control_cost:
        pert = (v - nominal[None]) / jnp.square(jnp.maximum(sigma, 1e-6))
        costs = costs + config.control_cost * config.temperature * jnp.sum(nominal[None] * pert, axis=(1, 2))
    finite = jnp.isfinite(costs)
    s_min = jnp.min(jnp.where(finite, costs, jnp.inf))
    s_min = jnp.where(jnp.isfinite(s_min), s_min, 0.0)
    w = jnp.where(finite, jnp.exp(-(jnp.where(finite, costs, s_min) - s_min) / config.temperature), 0.0)
    total = jnp.sum(w)
    w = jnp.where(total > 0, w / jnp.where(total > 0, total, 1.0), jax.nn.one_hot(0, config.samples))
    new = _smooth(jnp.einsum("k,khc->hc", w, v), config.smoothing)
    return jnp.clip(new, lo, hi), costs, w, jnp.sum(finite, dtype=jnp.int32)


def _finish(config: MPPIConfig, model, variables, ctx, obs, new, key, xs, v, costs, w, n_finite):
    """The control to apply, the shifted warm start and the :class:`PlanInfo` of the last
    iteration (``xs`` the rollouts ``[K, H, 6]``, or ``None`` without ``config.trajectories``)."""
    chosen = (batched_rollout(model, variables, ctx, obs.state, new[None])[0, :, POSE]
              if config.trajectories else None)
    fill = new[-1:] if config.tail == "repeat" else jnp.zeros((1, 2), new.dtype)
    shifted = jnp.concatenate([new[1:], fill])
    info = PlanInfo(rollouts=xs, controls=v, costs=costs, weights=w, nominal=None if xs is None else xs[0],
                    chosen=chosen, sequence=new, finite=n_finite)
    return new[0], MPPIState(shifted, key), info


def _plan_one(config: MPPIConfig, model, variables: Any, state: MPPIState, obs: Observation):
    obs, ctx, d0, nominal = _prepare(config, model, variables, state, obs)

    def iteration(carry, _):
        nominal, key = carry
        v, key = _sample(config, nominal, key)
        xs, costs = _rollout_costs(config, model, variables, ctx, obs, v, d0)
        new, costs, w, n_finite = _update(config, nominal, v, costs)
        return (new, key), (xs, v, costs, w, n_finite)

    (new, key), (xs, v, costs, w, n_finite) = jax.lax.scan(iteration, (nominal, state.key), None,
                                                           length=config.iterations)
    return _finish(config, model, variables, ctx, obs, new, key, None if xs is None else xs[-1], v[-1], costs[-1],
                   w[-1], n_finite[-1])
