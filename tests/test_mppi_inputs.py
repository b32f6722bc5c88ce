"""MPPI's inputs: unknown (NaN) map cells filled by the nearest known cell inside the plan
(against a NumPy brute force, and against navigation's OpenCV fill for every model that
plans), and every bad input a ValueError naming the argument."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from taljax import checkpoint as ckpt
from taljax import models, mppi, planners
from taljax.terrain import ElevationMap
from test_mppi import QCFG, Integrator, _obs

N = 64
MAP_LENGTH = 2.88
RES = MAP_LENGTH / N
# OpenCV's 5 x 5 distance transform is within 2% of Euclidean, so where known cells are
# (nearly) equally near, the two fills may pick different ones: on the test terrain (slopes
# under 0.012 at the holes, so under 0.8 mm between diagonal neighbours) they differ by
# under a millimetre (measured: 0.2 mm, in 5 cells).
FILL_TOL = 1e-3      # m
# Such sub-millimetre differences move the sampled costs by under 1e-2 (measured 8e-3,
# against a spread of ~20 at temperature 0.1) and the control by 2e-5 at most (the explicit
# patch model, the most sensitive to its footprint's heights); 1e-3 leaves a factor 50.
CONTROL_TOL = 1e-3


def brute_fill(h):
    """Each unknown cell takes the value of the known cell at the least squared distance;
    np.argmin's first occurrence over row-major known cells is the (row, col) tie-break."""
    h = np.asarray(h)
    known = np.isfinite(h)
    ki, kj = np.nonzero(known)                       # row-major order
    out = h.copy()
    for i, j in zip(*np.nonzero(~known)):
        a = np.argmin((ki - i) ** 2 + (kj - j) ** 2)
        out[i, j] = h[ki[a], kj[a]]
    return out


def _cells():
    c = (np.arange(N) - (N - 1) / 2) * RES
    return np.meshgrid(c, c, indexing="ij")


def _terrain():
    """A gentle ramp and a low, wide bump off the robot's way (slopes under 0.012 where the
    holes are): smooth but not flat."""
    X, Y = _cells()
    return (0.008 * X + 0.004 * Y + 0.02 * np.exp(-((X + 0.6) ** 2 + (Y + 0.7) ** 2) / (2 * 0.35 ** 2))).astype(np.float32)


# Row, col, side (cells): under the robot (TAL's reference cell 32, 32 too), along the way to
# the goal (rows 37-52 are x = 0.25-0.9 m, columns 33-36 y = 0.07-0.2 m), and off it.
HOLES = ((31, 31, 2), (37, 33, 1), (42, 33, 2), (47, 34, 1), (52, 35, 2), (20, 40, 3), (45, 45, 3), (12, 50, 1))


def _unknown_rim_and_holes(h, rim=3):
    h = h.copy()
    h[:rim] = h[-rim:] = np.nan
    h[:, :rim] = h[:, -rim:] = np.nan
    for i, j, s in HOLES:
        h[i:i + s, j:j + s] = np.nan
    return h


@pytest.mark.parametrize("unknown", [0.3, 0.9, 0.999])
def test_fill_unknown_is_the_nearest_known_cell(unknown):
    rng = np.random.default_rng(int(unknown * 1000))
    h = rng.normal(size=(N, N)).astype(np.float32)
    h[rng.random((N, N)) < unknown] = np.nan
    if not np.isfinite(h).any():
        h[17, 5] = 1.0
    want = brute_fill(h)
    assert np.array_equal(np.asarray(mppi.fill_unknown(h)), want)
    assert np.array_equal(np.asarray(jax.jit(mppi.fill_unknown)(jnp.asarray(h))), want)


def test_fill_unknown_rim_holes_ties_and_a_known_map():
    fill = jax.jit(mppi.fill_unknown)                  # once per shape, not op by op
    h = _unknown_rim_and_holes(np.random.default_rng(1).normal(size=(N, N)).astype(np.float32))
    assert np.array_equal(np.asarray(fill(h)), brute_fill(h))
    # Ties by hand: a hole's four neighbours are equally near (the upper one, the smallest
    # row, wins); equally near left and right in the same row: the left.
    t = np.arange(25, dtype=np.float32).reshape(5, 5)
    t[2, 2] = np.nan
    assert float(fill(t)[2, 2]) == t[1, 2]
    r = np.array([[1.0, np.nan, 2.0], [np.nan, np.nan, np.nan], [np.nan, np.nan, np.nan]], np.float32)
    assert np.array_equal(np.asarray(fill(r)), [[1, 1, 2], [1, 1, 2], [1, 1, 2]])
    # Non-square maps and inf (never a height) are handled as well.
    w = np.random.default_rng(2).normal(size=(7, 11)).astype(np.float32)
    w[np.random.default_rng(3).random((7, 11)) < 0.6] = np.inf
    assert np.array_equal(np.asarray(fill(w)), brute_fill(np.where(np.isinf(w), np.nan, w)))
    # Fully known: unchanged, bitwise; nothing known: nothing to fill from.
    k = np.random.default_rng(4).normal(size=(N, N)).astype(np.float32)
    assert np.array_equal(np.asarray(fill(k)).view(np.uint32), k.view(np.uint32))
    assert np.isnan(np.asarray(fill(np.full((4, 4), np.nan, np.float32)))).all()


def _planning_models():
    """TAL fast and every other model the MPPI planners use (taljax.planners.make)."""
    c = ckpt.load_default()
    out = {"tal": (c.model, c.variables)}
    for name in ("wmvct", "explicit"):
        c = ckpt.load(ckpt.default_path(name))
        out[name] = (c.model, c.variables)
    k = models.kinematic()
    out["kinematic"] = (k, k.init())
    return {n: (m, jax.tree_util.tree_map(jnp.asarray, v)) for n, (m, v) in out.items()}


@pytest.fixture(scope="module")
def planning_models():
    return _planning_models()


@pytest.mark.parametrize("name", ["tal", "wmvct", "explicit", "kinematic"])
def test_unknown_cells_plan_as_navigation_fills_them(name, planning_models):
    """plan on a map with a NaN rim and holes = plan on navigation's filled map (to the
    near-tie tolerance) = plan on fill_unknown's (bitwise: the same program, same heights)."""
    model, v = planning_models[name]
    cfg = mppi.MPPIConfig()
    nan_map = _unknown_rim_and_holes(_terrain())
    pose = np.array([0.0, 0.0, 0.06, 0.0, 0.0, 0.1])
    opencv = planners.filled_map(ElevationMap(nan_map, RES, (0.0, 0.0)), pose)
    exact = np.asarray(mppi.fill_unknown(nan_map))
    assert np.abs(opencv - exact).max() < FILL_TOL
    state = mppi.init_state(cfg, jax.random.PRNGKey(3))
    for _ in range(2):                                       # a fresh and a warm start
        got = {}
        for kind, h in (("nan", nan_map), ("opencv", opencv), ("exact", exact)):
            got[kind] = mppi.plan(cfg, model, v, state, mppi.observation(h, [0.0, 0.0], pose, [2.0, 0.4]))
        u, new_state, info = got["nan"]
        assert int(info.finite) == cfg.samples and np.all(np.isfinite(np.asarray(u)))
        np.testing.assert_allclose(np.asarray(u), np.asarray(got["opencv"][0]), rtol=0, atol=CONTROL_TOL)
        assert np.array_equal(np.asarray(u), np.asarray(got["exact"][0]))
        for field in ("sequence", "costs", "rollouts"):
            assert np.array_equal(np.asarray(getattr(info, field)), np.asarray(getattr(got["exact"][2], field)))
        state = new_state


CFG = dataclasses.replace(QCFG, iterations=1, samples=16)
STATE = mppi.init_state(CFG, jax.random.PRNGKey(0))


def _tal_obs(**change):
    o = mppi.observation(np.zeros((N, N)), [0.0, 0.0], [0, 0, 0.06, 0, 0, 0], [1.0, 0.0])
    return o._replace(**{k: jnp.asarray(x, jnp.float32) for k, x in change.items()})


BAD = {
    "samples=1": (dict(config=dataclasses.replace(CFG, samples=1)), "MPPIConfig.samples must be >= 2, got 1"),
    "temperature=0": (dict(config=dataclasses.replace(CFG, temperature=0.0)), "MPPIConfig.temperature must be > 0"),
    "u_min>u_max": (dict(config=dataclasses.replace(CFG, u_min=(0.5, -1.0), u_max=(0.2, 1.0))),
                    r"u_min < u_max, got u_min=\(0.5, -1.0\), u_max=\(0.2, 1.0\)"),
    "map 32x32": (dict(obs=_tal_obs(heights=np.zeros((32, 32)))),
                  r"obs.heights must be \[64, 64\] \(the model's map_cells\), got \(32, 32\)"),
    "map 64x65": (dict(obs=_tal_obs(heights=np.zeros((64, 65)))),
                  r"obs.heights must be \[64, 64\] \(the model's map_cells\), got \(64, 65\)"),
    "map 8x9, no map_cells": (dict(model=Integrator(), obs=_tal_obs(heights=np.zeros((8, 9)))),
                              r"obs.heights must be a square 2-D map \[n, n\], got \(8, 9\)"),
    "map 1-D, no map_cells": (dict(model=Integrator(), obs=_tal_obs(heights=np.zeros(64))),
                              r"obs.heights must be a square 2-D map"),
    "state of 3": (dict(obs=_tal_obs(state=np.zeros(3))), r"obs.state must be \[12\] .*got \(3,\)"),
    "center of 3": (dict(obs=_tal_obs(center=np.zeros(3))), r"obs.center must be \[2\] .*got \(3,\)"),
    "goal [1, 2]": (dict(obs=_tal_obs(goal=np.zeros((1, 2)))), r"obs.goal must be \[2\] .*got \(1, 2\)"),
    "nominal": (dict(state=STATE._replace(nominal=jnp.zeros((CFG.horizon + 1, 2)))),
                rf"state.nominal must be \[{CFG.horizon}, 2\] .*got \({CFG.horizon + 1}, 2\)"),
    "all-NaN map": (dict(obs=_tal_obs(heights=np.full((N, N), np.nan))),
                    r"obs.heights has no known \(finite\) cell: nothing to plan on"),
    "NaN pose": (dict(obs=_tal_obs(state=mppi.initial_state(np.array([0, np.nan, 0.06, 0, 0, 0]), None))),
                 r"obs.state \(the robot's pose and last increment\) is not finite"),
    "inf goal": (dict(obs=_tal_obs(goal=[np.inf, 0.0])), r"obs.goal \(the goal\) is not finite: \[inf, 0.0\]"),
    "NaN center": (dict(obs=_tal_obs(center=[0.0, np.nan])), r"obs.center \(the map centre\) is not finite"),
    "NaN nominal": (dict(state=STATE._replace(nominal=jnp.full((CFG.horizon, 2), np.nan))),
                    r"state.nominal \(the warm start.*\) is not finite: 16 of 16 values, the first at \[0, 0\]"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_input_is_a_value_error_naming_it(case, planning_models):
    change, message = BAD[case]
    model, v = planning_models["tal"]
    args = dict(config=CFG, model=model, variables=v, state=STATE, obs=_tal_obs())
    args.update(change)
    before = mppi.core._plan._cache_size()
    with pytest.raises(ValueError, match=message):
        mppi.plan(args["config"], args["model"], args["variables"], args["state"], args["obs"])
    assert mppi.core._plan._cache_size() == before                   # raised before tracing


def test_good_input_still_plans_and_shapes_are_checked_under_jit():
    """Inside a caller's jit or vmap the shapes are checked, the values cannot be (and a
    NaN goal there gives no finite sample, which PlanInfo.finite reports)."""
    model = Integrator()

    def control(goal, state=STATE):
        obs = _obs()._replace(goal=goal)
        u, _, info = mppi.plan(CFG, model, {}, state, obs)
        return u, info.finite

    goals = jnp.array([[0.3, -0.2], [-0.1, 0.4], [jnp.nan, 0.0]])
    us, finite = jax.jit(jax.vmap(control))(goals)
    for g, u, f in zip(goals[:2], us[:2], finite[:2]):
        want = mppi.plan(CFG, model, {}, STATE, _obs(goal=np.asarray(g)))[0]
        np.testing.assert_allclose(np.asarray(u), np.asarray(want), atol=1e-6)   # float32 reorderings
        assert int(f) == CFG.samples
    assert int(finite[2]) == 0 and np.all(np.isfinite(np.asarray(us[2])))
    bad_state = STATE._replace(nominal=jnp.zeros((3, 2)))
    with pytest.raises(ValueError, match=r"state.nominal must be \[8, 2\]"):
        jax.jit(lambda g: control(g, bad_state))(goals[0])
