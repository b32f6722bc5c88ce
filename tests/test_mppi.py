"""MPPI: the known optimum of a quadratic problem, bounds, determinism, no recompiles, NaN
guards and the finite-sample count, warm-start shift, one XLA program, and samples sharded
over two devices. Unknown map cells and input checks: tests/test_mppi_inputs.py."""

import dataclasses
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from taljax import checkpoint as ckpt
from taljax import mppi

H = 8
DT = 0.1
R = 0.1          # control weight of the quadratic problem
GOAL = np.array([0.3, -0.2])
# MPPI's estimate is a softmax average over random samples: after 40 iterations of 2000
# samples at a small temperature it lies within a few hundredths of the optimum.
OPT_TOL = 0.04
# Two devices reduce the sample axis in another order: float32 round-off only.
DEVICE_TOL = 1e-5
# TAL fast's batched rollout regroups its products: costs of order 100 agree to float32
# round-off (relative 1e-6), compounded over 20 steps.
BATCHED_COST_RTOL = 1e-5


@dataclasses.dataclass(frozen=True)
class Integrator:
    """A 2-D single integrator in the model protocol: ``xy += u * dt``."""

    name = "integrator"
    nan_above: float | None = None   # return NaN when u[0] exceeds this (for the guard test)

    def init(self, key=None):
        return {}

    def embed_map(self, variables, heights, center):
        return {"center": center}

    def step(self, variables, ctx, x, u):
        xn = x.at[:2].add(u * DT)
        if self.nan_above is not None:
            xn = jnp.where(u[0] > self.nan_above, jnp.nan, xn)
        return xn


def quad_cost(config, x, u, obs):
    return jnp.sum(jnp.square(x[:2] - obs.goal)) + R * jnp.sum(jnp.square(u))


def no_terminal(config, x, obs):
    return 0.0


def analytic_optimum(x0, goal):
    """argmin_U sum_t |p_t - g|^2 + R |u_t|^2 with p_t = x0 + dt sum_{s<t} u_s (per axis)."""
    L = np.tril(np.ones((H, H))) * DT            # p_{t+1} = x0 + L[t] @ u
    A = L.T @ L + R * np.eye(H)
    return np.stack([np.linalg.solve(A, L.T @ np.full(H, goal[i] - x0[i])) for i in range(2)], -1)


def _obs(xy=(0.0, 0.0), goal=GOAL, n=8):
    return mppi.observation(np.zeros((n, n)), [0.0, 0.0], [xy[0], xy[1], 0, 0, 0, 0], goal)


QCFG = mppi.MPPIConfig(samples=2000, horizon=H, noise_sigma=(0.3, 0.3), temperature=0.02, iterations=40,
                       running_cost=quad_cost, terminal_cost=no_terminal)


def test_converges_to_the_analytic_optimum_of_a_quadratic_problem():
    want = analytic_optimum(np.zeros(2), GOAL)
    assert np.abs(want).max() < 1.0  # inside the bounds: the unconstrained optimum is the answer
    _, _, info = mppi.plan(QCFG, Integrator(), {}, mppi.init_state(QCFG, jax.random.PRNGKey(0)), _obs())
    assert np.abs(np.asarray(info.sequence) - want).max() < OPT_TOL


def test_bounds_hold_with_huge_noise():
    cfg = dataclasses.replace(QCFG, noise_sigma=(50.0, 50.0), iterations=2, samples=64,
                              u_min=(-0.3, -0.5), u_max=(0.2, 0.4))
    state = mppi.MPPIState(jnp.full((H, 2), 7.0), jax.random.PRNGKey(1))   # out-of-bounds warm start
    u, new, info = mppi.plan(cfg, Integrator(), {}, state, _obs(goal=np.array([5.0, -5.0])))
    for a in (np.asarray(u)[None], np.asarray(new.nominal), np.asarray(info.controls).reshape(-1, 2)):
        assert np.all(a >= np.float32(cfg.u_min)) and np.all(a <= np.float32(cfg.u_max))  # float32 bounds


def test_deterministic_for_a_key_and_different_for_another():
    cfg = dataclasses.replace(QCFG, iterations=1, samples=64)
    a = mppi.plan(cfg, Integrator(), {}, mppi.init_state(cfg, jax.random.PRNGKey(3)), _obs())
    b = mppi.plan(cfg, Integrator(), {}, mppi.init_state(cfg, jax.random.PRNGKey(3)), _obs())
    c = mppi.plan(cfg, Integrator(), {}, mppi.init_state(cfg, jax.random.PRNGKey(4)), _obs())
    assert np.array_equal(np.asarray(a[0]), np.asarray(b[0]))
    assert not np.array_equal(np.asarray(a[0]), np.asarray(c[0]))


def test_warm_start_shift_and_the_noise_free_sample():
    cfg = dataclasses.replace(QCFG, iterations=1, samples=64)
    nominal = jnp.linspace(-0.5, 0.5, 2 * H).reshape(H, 2)
    u, new, info = mppi.plan(cfg, Integrator(), {}, mppi.MPPIState(nominal, jax.random.PRNGKey(0)), _obs())
    seq = np.asarray(info.sequence)
    assert np.array_equal(np.asarray(u), seq[0])
    assert np.array_equal(np.asarray(new.nominal)[:-1], seq[1:])
    assert np.array_equal(np.asarray(new.nominal)[-1], seq[-1])                  # tail repeats
    assert np.array_equal(np.asarray(info.controls[0]), np.asarray(nominal))      # sample 0 = nominal
    zero = dataclasses.replace(cfg, tail="zero")
    _, new, _ = mppi.plan(zero, Integrator(), {}, mppi.MPPIState(nominal, jax.random.PRNGKey(0)), _obs())
    assert np.array_equal(np.asarray(new.nominal)[-1], [0.0, 0.0])
    assert not np.array_equal(np.asarray(new.key), np.asarray(jax.random.PRNGKey(0)))


def test_weights_are_a_max_subtracted_softmax():
    cfg = dataclasses.replace(QCFG, iterations=1, samples=64)
    _, _, info = mppi.plan(cfg, Integrator(), {}, mppi.init_state(cfg, jax.random.PRNGKey(0)), _obs())
    s = np.asarray(info.costs, np.float64)
    w = np.exp(-(s - s.min()) / cfg.temperature)
    assert np.allclose(np.asarray(info.weights), w / w.sum(), atol=1e-6)
    assert np.isclose(np.asarray(info.weights).sum(), 1.0, atol=1e-6)


def test_nan_samples_do_not_poison_the_control():
    cfg = dataclasses.replace(QCFG, iterations=3, samples=256, noise_sigma=(0.5, 0.5))
    u, new, info = mppi.plan(cfg, Integrator(nan_above=0.3), {}, mppi.init_state(cfg, jax.random.PRNGKey(0)), _obs())
    assert np.any(~np.isfinite(np.asarray(info.costs)))
    assert np.all(np.isfinite(np.asarray(u))) and np.all(np.isfinite(np.asarray(new.nominal)))
    assert np.asarray(info.weights)[~np.isfinite(np.asarray(info.costs))].max() == 0.0
    # PlanInfo.finite counts the finite costs; independently, a sample diverges exactly when
    # its throttle ever exceeds nan_above (the model's NaN then carries through the scan).
    diverged = (np.asarray(info.controls)[:, :, 0] > 0.3).any(axis=1)
    assert 0 < int(info.finite) < cfg.samples and info.finite.dtype == jnp.int32
    assert int(info.finite) == np.isfinite(np.asarray(info.costs)).sum() == cfg.samples - diverged.sum()
    # Every sample NaN: the nominal is kept, and the count says so.
    u, _, info = mppi.plan(cfg, Integrator(nan_above=-2.0), {}, mppi.MPPIState(jnp.full((H, 2), 0.25),
                                                                             jax.random.PRNGKey(0)), _obs())
    assert np.allclose(np.asarray(u), 0.25) and int(info.finite) == 0


def _tal():
    c = ckpt.load_default()
    return c.model, jax.tree_util.tree_map(jnp.asarray, c.variables)


SMALL_TAL = mppi.MPPIConfig(samples=32, horizon=6)


def test_new_maps_states_and_goals_do_not_recompile():
    """Nor do unknown (NaN) cells: the fill is inside the one program, whatever the map."""
    model, v = _tal()
    state = mppi.init_state(SMALL_TAL, jax.random.PRNGKey(0))
    rng = np.random.default_rng(0)
    before = None
    for i in range(6):
        heights = rng.normal(0, 0.05, (64, 64))
        if i % 2:
            heights[rng.random((64, 64)) < 0.3 * i / 5] = np.nan
        obs = mppi.observation(heights, rng.uniform(-1, 1, 2),
                               [*rng.uniform(-1, 1, 2), 0.06, 0.0, 0.0, rng.uniform(-3, 3)], rng.uniform(-1, 1, 2))
        u, state, info = mppi.plan(SMALL_TAL, model, v, state, obs)
        if before is None:
            before = mppi.core._plan._cache_size()
        assert np.all(np.isfinite(np.asarray(u))) and int(info.finite) == SMALL_TAL.samples
    assert mppi.core._plan._cache_size() == before
    assert info.rollouts.shape == (32, 6, 6) and info.chosen.shape == (6, 6)


@pytest.mark.parametrize("name", ["tal_fast", "kinematic"])
def test_rollout_costs_are_those_of_each_sample_rolled_out_alone(name):
    """The planner's rollout (one scan over steps of all samples, through the model's
    batched step where it has one) gives, per sample, the states and the summed default
    cost of the per-sample formulation: a scan of ``model.step`` and the running cost, and
    the terminal cost on the last state. Bitwise for a model without a batched step.
    TAL's batched step runs the samples as the last axis (states ``[12, K]``), the
    ``vmap`` of a step as the first (``[K, 12]``)."""
    from taljax import models
    from taljax.models import base

    if name == "kinematic":
        model = models.kinematic()
        variables = model.init()
    else:
        c = ckpt.load(ckpt.default_path("tal_fast"))
        model, variables = c.model, c.variables
    assert base.samples_axis(model) == (0 if name == "kinematic" else 1)
    cfg = mppi.MPPIConfig(samples=64)
    rng = np.random.default_rng(3)
    obs = mppi.observation(rng.normal(0, 0.05, (64, 64)), [0.1, -0.1], [0.1, 0.0, 0.05, 0.0, 0.0, 0.5], [1.2, 0.4])
    controls = jnp.asarray(rng.uniform(-1, 1, (64, cfg.horizon, 2)), jnp.float32)
    d0 = jnp.float32(1.2)

    def each(variables, obs, controls):
        ctx = model.embed_map(variables, obs.heights, obs.center)

        def one(seq):
            def f(x, u):
                xn = model.step(variables, ctx, x, u)
                return xn, (xn, mppi.default_running_cost(cfg, xn, u, obs, d0))

            x_last, (xs, cs) = jax.lax.scan(f, obs.state, seq)
            return xs, jnp.sum(cs) + mppi.default_terminal_cost(cfg, x_last, obs, d0)

        return jax.vmap(one)(controls)

    def planner(variables, obs, controls):
        ctx = model.embed_map(variables, obs.heights, obs.center)
        return mppi.core._rollout_costs(cfg, model, variables, ctx, obs, controls, d0)

    (xs0, c0), (xs1, c1) = jax.jit(each)(variables, obs, controls), jax.jit(planner)(variables, obs, controls)
    assert xs1.shape == (64, cfg.horizon, 6) and c1.shape == (64,)    # the poses
    xs0 = xs0[..., :6]
    if name == "kinematic":
        np.testing.assert_array_equal(np.asarray(xs1), np.asarray(xs0))
        np.testing.assert_array_equal(np.asarray(c1), np.asarray(c0))
    else:
        np.testing.assert_allclose(np.asarray(c1), np.asarray(c0), rtol=BATCHED_COST_RTOL)
        assert np.abs(np.asarray(xs1) - np.asarray(xs0)).max() < DEVICE_TOL


def test_the_plan_is_one_xla_program():
    model, v = _tal()
    state = mppi.init_state(SMALL_TAL, jax.random.PRNGKey(0))
    obs = mppi.observation(np.zeros((64, 64)), [0, 0], [0, 0, 0.06, 0, 0, 0], [1, 0])
    text = mppi.core._plan.lower(SMALL_TAL, model, v, state, obs).as_text()
    assert text.count("func.func public @main") == 1
    assert "while" in text                                     # lax.scan over steps
    assert "callback" not in text                              # no host round trips


# TAL and the kinematic model plan in the navigation tests (tests/test_navigate.py).
@pytest.mark.parametrize("name", ["wmvct", "explicit"])
def test_every_model_plugs_in(name):
    c = ckpt.load(ckpt.default_path(name))
    model, v = c.model, c.variables
    obs = mppi.observation(np.zeros((64, 64)), [0, 0], [0, 0, 0.06, 0, 0, 0], [1.0, 0.0])
    state = mppi.init_state(SMALL_TAL, jax.random.PRNGKey(0))
    for _ in range(3):
        u, state, info = mppi.plan(SMALL_TAL, model, v, state, obs)
    # Goal straight ahead on flat ground: drive forward.
    assert float(u[0]) > 0.2 and np.all(np.isfinite(np.asarray(info.chosen)))


# float32 bilinear interpolation of exact cell values.
HEIGHT_TOL = 1e-6
# rad: float32 heights (~1e-7 m relative on 0.4 m) over a 0.2 m track, through arctan.
ANGLE_TOL = 1e-5
MAP_LENGTH = 2.88


def _map_cells(n: int = 64):
    """Map-frame x, y ``[n, n]`` of the cell centres of an ``n``-cell, MAP_LENGTH map."""
    c = (np.arange(n) - (n - 1) / 2) * (MAP_LENGTH / n)
    return np.meshgrid(c, c, indexing="ij")


def test_belly_rise_on_a_plane_and_a_rock_under_the_chassis():
    """The high-centring probe: on a plane it is the belly points' reach up the slope
    (0.08 m times the slope along the heading: the wheels' mean is the plane under the
    centre), and a 0.1 m rock under the middle between level wheels rises 0.1 m and costs
    exactly ``belly_weight``; off the rock, nothing."""
    X, Y = _map_cells()
    cfg = mppi.MPPIConfig(map_length=MAP_LENGTH)
    for slope_x, slope_y, yaw in ((0.2, 0.0, 0.0), (0.1, -0.3, 0.7), (0.0, 0.25, -2.0)):
        h = (slope_x * X + slope_y * Y).astype(np.float32)
        o = mppi.observation(h, [1.0, 2.0], [1.0 + 0.1, 2.0 - 0.2, 0, 0, 0, yaw], [0.0, 0.0])
        along = slope_x * np.cos(yaw) + slope_y * np.sin(yaw)
        got = float(mppi.belly_rise(cfg, o.state, o))
        assert abs(got - 0.08 * abs(along)) < HEIGHT_TOL, (slope_x, slope_y, yaw, got)
    # A flat-topped rock |x| < 0.13, |y| < 0.05: the belly points (x = 0, +-0.08) and their
    # neighbouring cells lie on it; the wheels (+-0.156, +-0.102) rest on the ground.
    h = np.where((np.abs(X) < 0.13) & (np.abs(Y) < 0.05), 0.1, 0.0).astype(np.float32)
    on = mppi.observation(h, [0.0, 0.0], [0.0, 0.0, 0.05, 0, 0, 0.0], [2.0, 0.0])
    off = mppi.observation(h, [0.0, 0.0], [-0.9, 0.0, 0.05, 0, 0, 0.0], [2.0, 0.0])
    assert abs(float(mppi.belly_rise(cfg, on.state, on)) - 0.1) < HEIGHT_TOL
    assert abs(float(mppi.belly_rise(cfg, off.state, off))) < HEIGHT_TOL
    from taljax.sim.vehicle import VehicleParams

    v = VehicleParams()                                   # the probe's wheels are the robot's
    assert (cfg.wheelbase, cfg.track) == pytest.approx((v.wheelbase, v.track))
    with_belly = dataclasses.replace(cfg, belly_weight=20.0, belly_clearance=0.045)
    u = jnp.zeros(2)
    for o, extra in ((on, 20.0), (off, 0.0)):
        base = mppi.default_running_cost(cfg, o.state, u, o, 1.0)
        assert float(mppi.default_running_cost(with_belly, o.state, u, o, 1.0) - base) == pytest.approx(extra)


def test_map_tilt_is_the_slope_under_the_wheels_and_only_raises_the_tilt_cost():
    """The ground attitude probe: on planes, |roll| and |pitch| are the arctangents of the
    slopes across and along the heading (the wheel contacts' height differences over track
    and wheelbase; bilinear map heights are exact on a plane). With ``map_tilt`` the tilt
    terms count the larger of the model's and the ground's angle: a level model pose on a
    cross slope pays for the slope, a model roll above the ground's keeps its own cost."""
    X, Y = _map_cells()
    cfg = mppi.MPPIConfig(map_length=MAP_LENGTH)
    for slope_x, slope_y, yaw in ((0.3, 0.0, 0.0), (0.0, 0.3, 0.0), (0.1, -0.3, 0.7), (0.2, 0.25, -2.0)):
        h = (slope_x * X + slope_y * Y).astype(np.float32)
        o = mppi.observation(h, [1.0, 2.0], [1.0 + 0.1, 2.0 - 0.2, 0, 0, 0, yaw], [0.0, 0.0])
        along = slope_x * np.cos(yaw) + slope_y * np.sin(yaw)
        across = -slope_x * np.sin(yaw) + slope_y * np.cos(yaw)
        got = np.asarray(mppi.map_tilt(cfg, o.state, o))
        np.testing.assert_allclose(got, np.abs(np.arctan([across, along])), atol=ANGLE_TOL)
    # Cross slope 0.3 (16.7 deg) at yaw 0: the ground's roll, not the model's 0, is costed.
    h = (0.3 * Y).astype(np.float32)
    o = mppi.observation(h, [0.0, 0.0], [0.0, 0.0, 0.05, 0, 0, 0.0], [2.0, 0.0])
    cfg = dataclasses.replace(cfg, roll_weight=40.0, pitch_weight=20.0, tilt_threshold=0.05)
    on = dataclasses.replace(cfg, map_tilt=True)
    u = jnp.zeros(2)
    extra = float(mppi.default_running_cost(on, o.state, u, o, 1.0) - mppi.default_running_cost(cfg, o.state, u, o, 1.0))
    assert extra == pytest.approx(40.0 * np.arctan(0.3), abs=40.0 * ANGLE_TOL)
    rolled = o.state.at[3].set(0.5)                       # the model predicts more roll than the ground
    assert float(mppi.default_running_cost(on, rolled, u, o, 1.0)) == pytest.approx(
        float(mppi.default_running_cost(cfg, rolled, u, o, 1.0)), rel=1e-6)


def test_the_stall_term_is_paid_once_by_each_sample_predicted_to_stall_under_forward_throttle():
    """The integrator's progress over the horizon is ``|dt * sum(u)|``: each sample whose
    mean throttle is forward and whose progress is under ``stall_progress`` pays
    ``stall_weight`` once more than without the term (NumPy indicator), every other sample
    the same; under a throttle floor a model that always moves (kinematic) never pays."""
    from taljax import models, planners

    model = Integrator()
    cfg = dataclasses.replace(QCFG, samples=256, iterations=1)
    on = dataclasses.replace(cfg, stall_weight=7.0, stall_progress=0.05)
    rng = np.random.default_rng(5)
    controls = np.asarray(rng.uniform(-0.2, 0.2, (256, H, 2)), np.float32)
    controls[:, :, 0] += rng.choice([-0.15, 0.0, 0.15], (256, 1))
    obs = _obs((0.3, -0.1))
    run = jax.jit(lambda c, o: mppi.core._rollout_costs(c, model, {}, model.embed_map({}, o.heights, o.center), o,
                                                        jnp.asarray(controls), jnp.float32(1.0))[1],
                  static_argnums=0)
    extra = np.asarray(run(on, obs)) - np.asarray(run(cfg, obs))
    progress = np.linalg.norm(DT * controls.sum(axis=1), axis=1)
    want = 7.0 * ((controls[:, :, 0].mean(axis=1) > 0) & (progress < 0.05))
    assert 0 < want.astype(bool).sum() < 256
    np.testing.assert_allclose(extra, want, atol=1e-5)
    k = models.kinematic()
    o = mppi.observation(np.zeros((64, 64)), [0.0, 0.0], [0.0] * 6, [2.0, 0.0])
    st = mppi.init_state(planners.NAV_MPPI, jax.random.PRNGKey(0))
    plain = mppi.plan(planners.NAV_MPPI, k, k.init(), st, o)[2].costs
    stall = mppi.plan(dataclasses.replace(planners.NAV_MPPI, stall_weight=100.0), k, k.init(), st, o)[2].costs
    np.testing.assert_array_equal(np.asarray(plain), np.asarray(stall))


def test_bad_config():
    with pytest.raises(ValueError, match="u_min < u_max"):
        mppi.MPPIConfig(u_min=(1.0, -1.0)).validate()
    with pytest.raises(ValueError, match="odd width"):
        mppi.MPPIConfig(smoothing=2).validate()
    with pytest.raises(ValueError, match="MPPIConfig.u_min needs 2 values"):
        mppi.MPPIConfig(u_min=(0.0, 0.0, 0.0)).validate()
    # Lists (from JSON or a command line) become tuples: the config stays a valid static argument.
    c = mppi.MPPIConfig(u_min=[0.2, -1], noise_sigma=[0.1, 0.3])
    assert c == mppi.MPPIConfig(u_min=(0.2, -1.0), noise_sigma=(0.1, 0.3)) and hash(c) is not None


_DEVICE_SCRIPT = """
import sys, jax, jax.numpy as jnp, numpy as np
sys.path.insert(0, sys.argv[1])
from test_mppi import Integrator, QCFG, _obs
import dataclasses
from taljax import mppi
cfg = dataclasses.replace(QCFG, iterations=3, samples=256)
u, st, info = mppi.plan(cfg, Integrator(), {}, mppi.init_state(cfg, jax.random.PRNGKey(5)), _obs())
print(len(jax.devices()), *np.asarray(info.sequence).ravel().tolist())
"""


def test_two_devices_give_the_same_plan():
    out, procs = [], []
    for n in (1, 2):  # both at once: independent processes
        env = {**os.environ, "XLA_FLAGS": f"--xla_force_host_platform_device_count={n}", "JAX_PLATFORMS": "cpu"}
        procs.append((n, subprocess.Popen([sys.executable, "-c", _DEVICE_SCRIPT, os.path.dirname(__file__)], env=env,
                                          stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)))
    for n, p in procs:
        stdout, stderr = p.communicate(timeout=300)
        assert p.returncode == 0, stderr[-2000:]
        vals = stdout.split()
        assert int(vals[0]) == n
        out.append(np.array(vals[1:], float))
    assert np.abs(out[0] - out[1]).max() < DEVICE_TOL


# A batched plan sums the same numbers as N single plans, in an order XLA may choose
# differently: round-off in the costs (~1e-5 relative), which the softmax at lambda = 0.1
# passes on to the control at about this size.
BATCH_TOL = 1e-4


def _stack(items):
    return jax.tree_util.tree_map(lambda *a: jnp.stack(a), *items)


def _three():
    """Three different observations (one map with unknown cells) and states, as lists."""
    rng = np.random.default_rng(4)
    obs, states = [], []
    for i, key in enumerate(jax.random.split(jax.random.PRNGKey(3), 3)):
        heights = rng.normal(0, 0.05, (64, 64))
        if i == 1:
            heights[:3] = np.nan          # one map with unknown cells: filled per map
        obs.append(mppi.observation(heights, rng.uniform(-0.5, 0.5, 2), [0.2 * i, -0.1, 0.06, 0.0, 0.0, 0.5 * i],
                                    [1.5 - 0.5 * i, 0.3 + 0.2 * i]))
        states.append(mppi.init_state(SMALL_TAL, key)._replace(nominal=jnp.full((6, 2), 0.1 * i, jnp.float32)))
    return obs, states


def test_plan_batch_is_each_plan_in_one_program():
    model, v = _tal()
    obs, states = _three()
    singles = [mppi.plan(SMALL_TAL, model, v, s, o) for s, o in zip(states, obs)]
    u, new, info = mppi.plan_batch(SMALL_TAL, model, v, _stack(states), _stack(obs))
    assert u.shape == (3, 2) and info.rollouts.shape == (3, 32, 6, 6) and new.nominal.shape == (3, 6, 2)
    for i, (u1, s1, i1) in enumerate(singles):
        assert np.abs(np.asarray(u[i]) - np.asarray(u1)).max() < BATCH_TOL
        assert np.abs(np.asarray(new.nominal[i]) - np.asarray(s1.nominal)).max() < BATCH_TOL
        assert np.array_equal(np.asarray(new.key[i]), np.asarray(s1.key))     # keys split alike, exactly
        assert int(info.finite[i]) == int(i1.finite) == 32
    before = mppi.core._plan_batch._cache_size()
    obs2 = _stack([o._replace(goal=o.goal + 0.1) for o in obs])
    mppi.plan_batch(SMALL_TAL, model, v, new, obs2)
    assert mppi.core._plan_batch._cache_size() == before


def test_plan_batch_names_the_bad_input():
    model, v = _tal()
    states = _stack([mppi.init_state(SMALL_TAL, k) for k in jax.random.split(jax.random.PRNGKey(0), 2)])
    heights = np.zeros((2, 64, 64))
    heights[1] = np.nan
    obs = _stack([mppi.observation(np.zeros((64, 64)), [0, 0], [0, 0, 0.06, 0, 0, 0], [1, 0])] * 2)
    with pytest.raises(ValueError, match=r"obs.heights has no known \(finite\) cell \(map \[1\]\)"):
        mppi.plan_batch(SMALL_TAL, model, v, states, obs._replace(heights=jnp.asarray(heights, jnp.float32)))
    with pytest.raises(ValueError, match=r"states.key must be \[N, 2\]"):
        mppi.plan_batch(SMALL_TAL, model, v, states._replace(key=states.key[0]), obs)
    with pytest.raises(ValueError, match=r"obs.goal must be \[2, 2\]"):
        mppi.plan_batch(SMALL_TAL, model, v, states, obs._replace(goal=obs.goal[:1]))


# Planner(workers=W) rolls out W blocks of the samples in W programs: the same samples,
# each block's products possibly summed in another order than the whole batch's, so the
# costs agree to float32 round-off, which the softmax passes on as BATCH_TOL says.
@pytest.mark.parametrize("iterations", [1, 3])
def test_planner_is_plan_with_one_worker_and_to_round_off_with_several(iterations):
    model, v = _tal()
    cfg = dataclasses.replace(SMALL_TAL, iterations=iterations, control_cost=0.5 if iterations > 1 else 0.0)
    rng = np.random.default_rng(7)
    obs = mppi.observation(rng.normal(0, 0.05, (64, 64)), [0.1, 0.0], [0.0, 0.1, 0.06, 0.0, 0.0, 0.3], [1.5, 0.3])
    state = mppi.init_state(cfg, jax.random.PRNGKey(2))._replace(nominal=jnp.full((cfg.horizon, 2), 0.2))
    want = jax.tree_util.tree_leaves(mppi.plan(cfg, model, v, state, obs))
    with mppi.Planner(cfg, model, v) as one:
        for a, b in zip(jax.tree_util.tree_leaves(one(state, obs)), want):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    for workers in (2, 4):
        with mppi.Planner(cfg, model, v, workers=workers) as p:
            u, new, info = p(state, obs)
        u0, new0, info0 = mppi.plan(cfg, model, v, state, obs)
        assert info.rollouts.shape == info0.rollouts.shape and info.costs.shape == (cfg.samples,)
        # The same samples: the same draw, compiled in another program (its rounding may differ).
        assert np.abs(np.asarray(info.controls) - np.asarray(info0.controls)).max() < DEVICE_TOL
        np.testing.assert_array_equal(np.asarray(new.key), np.asarray(new0.key))
        assert np.abs(np.asarray(info.rollouts) - np.asarray(info0.rollouts)).max() < DEVICE_TOL
        np.testing.assert_allclose(np.asarray(info.costs), np.asarray(info0.costs), rtol=BATCHED_COST_RTOL)
        assert np.abs(np.asarray(u) - np.asarray(u0)).max() < BATCH_TOL
        assert np.abs(np.asarray(new.nominal) - np.asarray(new0.nominal)).max() < BATCH_TOL
        assert int(info.finite) == int(info0.finite) == cfg.samples


def test_planner_does_not_recompile_and_checks_its_inputs():
    model, v = _tal()
    rng = np.random.default_rng(1)
    with mppi.Planner(SMALL_TAL, model, v, workers=2) as p:
        state = mppi.init_state(SMALL_TAL, jax.random.PRNGKey(0))
        sizes = None
        for i in range(4):
            heights = rng.normal(0, 0.05, (64, 64))
            heights[: i * 3] = np.nan
            obs = mppi.observation(heights, rng.uniform(-1, 1, 2), [*rng.uniform(-1, 1, 2), 0.06, 0, 0, 0.5 * i],
                                   rng.uniform(-1, 1, 2))
            u, state, info = p(state, obs)
            now = [f._cache_size() for f in (mppi.workers._first, mppi.workers._part, mppi.workers._last)]
            sizes = sizes or now
            assert now == sizes and np.all(np.isfinite(np.asarray(u)))
        with pytest.raises(ValueError, match=r"obs.goal must be \[2\]"):
            p(state, obs._replace(goal=obs.goal[:1]))
        with pytest.raises(ValueError, match=r"obs.heights has no known \(finite\) cell"):
            p(state, obs._replace(heights=jnp.full((64, 64), jnp.nan)))
        with pytest.raises(ValueError, match="inside jit or vmap, call mppi.plan"):
            jax.jit(lambda o: p(state, o)[0])(obs)
    with pytest.raises(ValueError, match="workers must be an integer >= 1, got 0"):
        mppi.Planner(SMALL_TAL, model, v, workers=0)
    with pytest.raises(ValueError, match=r"MPPIConfig.samples \(32\) must split into workers=3 equal blocks"):
        mppi.Planner(SMALL_TAL, model, v, workers=3)
    with pytest.raises(ValueError, match="MPPIConfig.samples must be >= 2"):
        mppi.Planner(dataclasses.replace(SMALL_TAL, samples=1), model, v)


@dataclasses.dataclass(frozen=True)
class WithOptions:
    """:class:`Integrator` with XLA options of its own (the model protocol's optional
    ``compiler_options``)."""

    compiler_options: tuple
    name = "integrator"

    def init(self, key=None):
        return {}

    def embed_map(self, variables, heights, center):
        return {"center": center}

    def step(self, variables, ctx, x, u):
        return Integrator().step(variables, ctx, x, u)


def test_the_plan_compiles_with_the_models_own_xla_options():
    """TAL fast's programs without YNNPACK's library fusions (its compiler_options),
    every other model's with XLA's defaults; plans the same to round-off either way, and an
    option this jaxlib does not know is dropped with a warning, not a failed plan."""
    from taljax.models import tal

    model, v = _tal()
    assert mppi.compiler_options(model) == {"xla_cpu_experimental_ynn_fusion_type": ""}
    assert mppi.compiler_options(tal.TAL(tal.preset("reference"))) is None
    assert mppi.compiler_options(Integrator()) is None
    state = mppi.init_state(SMALL_TAL, jax.random.PRNGKey(0))
    obs = mppi.observation(np.random.default_rng(2).normal(0, 0.05, (64, 64)), [0, 0], [0, 0, 0.06, 0, 0, 0], [1, 0.3])
    tuned = mppi.core._plan.lower(SMALL_TAL, model, v, state, obs).compile()
    plain = jax.jit(mppi.core._plan.__wrapped__, static_argnames=("config", "model")).lower(
        SMALL_TAL, model, v, state, obs).compile()
    if "ynn" in plain.as_text():                 # where this jaxlib uses YNNPACK at all
        assert "ynn" not in tuned.as_text()
    (u0, _, i0), (u1, _, i1) = plain(v, state, obs), tuned(v, state, obs)
    np.testing.assert_allclose(np.asarray(i1.costs), np.asarray(i0.costs), rtol=BATCHED_COST_RTOL)
    assert np.abs(np.asarray(u1) - np.asarray(u0)).max() < BATCH_TOL

    bogus = WithOptions((("xla_cpu_no_such_option", "1"),))
    with pytest.warns(RuntimeWarning, match="refused by this jaxlib"):
        assert mppi.compiler_options(bogus) is None
    u, _, info = mppi.plan(QCFG, bogus, {}, mppi.init_state(QCFG, jax.random.PRNGKey(0)), _obs())
    assert np.all(np.isfinite(np.asarray(u))) and int(info.finite) == QCFG.samples


@pytest.mark.parametrize("workers", [1, 2])
def test_planner_batch_is_each_plan_bitwise(workers):
    """Planner.batch runs plan's own program for each observation (one program for every
    N, so no recompiles), its shares on the workers' threads: every entry is plan's,
    bitwise, in the order given; bad input is refused as plan_batch refuses it."""
    model, v = _tal()
    obs, states = _three()
    singles = [mppi.plan(SMALL_TAL, model, v, s, o) for s, o in zip(states, obs)]
    with mppi.Planner(SMALL_TAL, model, v, workers=workers) as p:
        u, new, info = p.batch(_stack(states), _stack(obs))
        # Counted after the first batch: its host (NumPy) slices are a dispatch signature
        # of their own in jit's cache beside plan's device arrays, though not a compile.
        before = mppi.core._plan._cache_size()
        assert u.shape == (3, 2) and info.rollouts.shape == (3, 32, 6, 6) and new.key.shape == (3, 2)
        for i, single in enumerate(singles):
            got = jax.tree_util.tree_map(lambda a: a[i], (u, new, info))
            for a, b in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(single)):
                np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        p.batch(_stack(states[:2]), _stack([o._replace(goal=o.goal + 0.2) for o in obs[:2]]))
        assert mppi.core._plan._cache_size() == before
        dead = _stack(obs)._replace(heights=_stack(obs).heights.at[1].set(jnp.nan))
        with pytest.raises(ValueError, match=r"obs.heights has no known \(finite\) cell \(map \[1\]\)"):
            p.batch(_stack(states), dead)
        with pytest.raises(ValueError, match=r"states.key must be \[N, 2\]"):
            p.batch(states[0], obs[0])
        with pytest.raises(ValueError, match="inside jit or vmap, call mppi.plan_batch"):
            jax.jit(lambda o: p.batch(_stack(states), o)[0])(_stack(obs))
        none = jax.tree_util.tree_map(lambda a: a[:0], (_stack(states), _stack(obs)))
        u0, new0, info0 = p.batch(*none)                  # no observations: plan_batch's empty results
        assert u0.shape == (0, 2) and new0.key.shape == (0, 2) and info0.rollouts.shape == (0, 32, 6, 6)


def test_plan_without_trajectories_is_the_same_plan():
    """MPPIConfig(trajectories=False) leaves PlanInfo's rollouts, nominal and chosen None
    and everything else as the full plan has it, bitwise: the poses a rollout stores and
    the chosen sequence's rollout feed nothing else, so XLA drops them and the same
    operations compute the rest. For plan, Planner (blocks of samples on two threads) and
    plan_batch, with the other tests' config (its programs compiled once) and one map with
    unknown cells (Planner.batch runs plan's program: test_planner_batch_is_each_plan_bitwise)."""
    model, v = _tal()
    obs, states = _three()
    full = SMALL_TAL
    lean = dataclasses.replace(full, trajectories=False)
    gone = ("rollouts", "nominal", "chosen")

    def same(got, want, lead=()):
        u, new, info = got
        assert all(getattr(info, f) is None for f in gone)
        assert info.costs.shape == lead + (full.samples,)
        kept = (u, new, info._replace(**{f: None for f in gone}))
        want = (want[0], want[1], want[2]._replace(**{f: None for f in gone}))
        for a, b in zip(jax.tree_util.tree_leaves(kept), jax.tree_util.tree_leaves(want), strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))

    same(mppi.plan(lean, model, v, states[1], obs[1]), mppi.plan(full, model, v, states[1], obs[1]))
    with mppi.Planner(full, model, v, workers=2) as pf_, mppi.Planner(lean, model, v, workers=2) as pl:
        same(pl(states[1], obs[1]), pf_(states[1], obs[1]))
    same(mppi.plan_batch(lean, model, v, _stack(states), _stack(obs)),
         mppi.plan_batch(full, model, v, _stack(states), _stack(obs)), (3,))
    with pytest.raises(ValueError, match="MPPIConfig.trajectories must be True or False"):
        mppi.plan(dataclasses.replace(SMALL_TAL, trajectories="no"), model, v, states[0], obs[0])
