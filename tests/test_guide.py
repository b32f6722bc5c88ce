"""The guide (taljax.mppi.guide): the cost-to-go against an independent NumPy Dijkstra,
flat ground (every edge its length), a model that stalls at a wall (the way through the
gap), the planner drawn to the gap by it, the bilinear read-out, bad configs, and the
multi-threaded planner's plan."""

import dataclasses
import heapq

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from taljax import models, mppi, planners
from taljax.interfaces import POSE, XY, YAW
from taljax.models.base import advance
from taljax.mppi import guide
from taljax.patches import map_height
from taljax.terrain import ElevationMap

MAP_LENGTH = 2.88
N = 64                       # map cells, as the shipped models'
RES = MAP_LENGTH / N
# Bellman-Ford and Dijkstra add the same float32 edge lengths in other orders: paths of up
# to ~G^2 edges of ~0.2-2 m agree to float32 round-off, relative.
CTG_RTOL = 1e-5
# A probe's progress over the kinematic model's on flat ground: both move the same
# increments, so the ratio is 1 to float32 round-off of ~1 m positions.
FLAT_TOL = 1e-5
WALL_X = (0.45, 0.65)        # m: the wall's extent along x
GAP_Y = (0.55, 1.15)         # m: the gap in it, on the +y side
WALL_HEIGHT = 0.3            # m: no wheel climbs it
STOP_HEIGHT = 0.1            # m: WallStopper does not move onto ground this high
V_FWD = float(models.wmvct.nominal_gains()["v_fwd"])    # m/s per unit throttle


def dijkstra(factors, centres, goal, s):
    """Independent reference: heapq Dijkstra over the 8-neighbour grid from the exits
    (border cells and cells within s sqrt 2 of the goal, at their straight distance),
    edge (c, k) of length |offset_k| s times factors[c, k], walked backwards from the exits."""
    g = factors.shape[0]
    straight = np.linalg.norm(centres - goal, axis=-1)
    best = np.full((g, g), np.inf)
    heap = []
    for i in range(g):
        for j in range(g):
            if i in (0, g - 1) or j in (0, g - 1) or straight[i, j] <= s * np.sqrt(2):
                best[i, j] = straight[i, j]
                heap.append((best[i, j], i, j))
    heapq.heapify(heap)
    while heap:
        d, i, j = heapq.heappop(heap)
        if d > best[i, j]:
            continue
        # predecessors: cells c with c + offset_k == (i, j)
        for k, (di, dj) in enumerate(guide.OFFSETS):
            pi, pj = i - di, j - dj
            if 0 <= pi < g and 0 <= pj < g:
                nd = d + s * np.hypot(di, dj) * factors[pi, pj, k]
                if nd < best[pi, pj]:
                    best[pi, pj] = nd
                    heapq.heappush(heap, (nd, pi, pj))
    return best


def _cfg(cells, **kw):
    return dataclasses.replace(planners.NAV_MPPI, guide_cells=cells, **kw)


@pytest.mark.parametrize("cells, kind", [(8, "random"), (12, "random"), (12, "maze")])
def test_cost_to_go_is_dijkstras(cells, kind):
    """Random factors, and a serpentine maze (walls of factor 50 with alternating gaps:
    shortest paths far longer than 2 G edges, so the rounds must run to convergence)."""
    rng = np.random.default_rng(cells)
    cfg = _cfg(cells)
    if kind == "random":
        factors = rng.uniform(1.0, 4.0, (cells, cells, 8))
    else:
        factors = np.ones((cells, cells, 8))
        for row in range(2, cells - 2, 2):
            blocked = np.ones(cells, bool)
            blocked[1 if row % 4 else cells - 2] = False
            factors[row - 1, blocked] = 50.0     # leaving the row below into the wall row is long
            factors[row + 1, blocked] = 50.0
            factors[row, blocked] = 50.0
    center, goal = np.array([0.2, -0.1]), np.array([0.3, 0.2])
    got = np.asarray(guide.cost_to_go(cfg, jnp.asarray(factors, jnp.float32), jnp.asarray(center, jnp.float32),
                                      jnp.asarray(goal, jnp.float32)))
    centres = np.asarray(guide.cell_centres(cfg, jnp.asarray(center, jnp.float32)), np.float64)
    want = dijkstra(factors, centres, goal, MAP_LENGTH / cells)
    np.testing.assert_allclose(got, want, rtol=CTG_RTOL)
    if kind == "maze":   # the reference's paths do wind: far above the straight line
        assert (want - np.linalg.norm(centres - goal, axis=-1)).max() > 3 * MAP_LENGTH


def test_flat_ground_makes_every_edge_its_length():
    """The kinematic model on flat ground: every probe moves as the kinematic model (ratio
    1) and pays no terrain term, so every factor is 1 and the cost-to-go is the 8-neighbour
    path length to the exits: at the goal's own cell its straight distance, elsewhere at
    least the straight line and at most 8.2% over it (octile / Euclidean <= 1.0824)."""
    cfg = _cfg(12)
    k = models.kinematic()
    v = k.init()
    obs = mppi.observation(np.zeros((N, N)), [0.0, 0.0], [0.0] * 6, [0.6, -0.3])
    ctx = k.embed_map(v, obs.heights, obs.center)
    terrain = guide.terrain_config(cfg)
    f = guide.edge_factors(cfg, k, v, ctx, obs, lambda x: mppi.default_running_cost(terrain, x, None, obs, 1.0))
    np.testing.assert_allclose(np.asarray(f), 1.0, atol=FLAT_TOL)
    ctg = np.asarray(guide.cost_to_go(cfg, f, obs.center, obs.goal))
    straight = np.linalg.norm(np.asarray(guide.cell_centres(cfg, obs.center)) - np.asarray(obs.goal), axis=-1)
    assert np.all(ctg >= straight - 1e-5) and np.all(ctg <= straight * 1.0824 + 1e-5)


@dataclasses.dataclass(frozen=True)
class WallStopper:
    """A model that drives straight ahead at the kinematic model's nominal speed (steering
    turns it at 1 rad/s per unit) and does not move where its next position's map height
    is above 0.1 m: it sees a wall it cannot climb, as TAL sees a rock it stalls on."""

    name = "wall_stopper"

    def init(self, key=None):
        return {}

    def embed_map(self, variables, heights, center):
        return {"heights": jnp.asarray(heights, jnp.float32), "center": jnp.asarray(center, jnp.float32)}

    def step(self, variables, ctx, x, u):
        pose = x[POSE]
        ds = V_FWD * 0.1 * u[0]
        nxt = pose[XY] + ds * jnp.stack([jnp.cos(pose[YAW]), jnp.sin(pose[YAW])])
        free = map_height(ctx["heights"], RES, nxt - ctx["center"]) < STOP_HEIGHT
        ds = jnp.where(free, ds, 0.0)
        return advance(pose, jnp.stack([ds, 0.0, 0.0, 0.0, 0.0, 0.1 * u[1]]))


def _wall_map():
    xs = (np.arange(N) - (N - 1) / 2) * RES
    x, y = np.meshgrid(xs, xs, indexing="ij")
    h = np.zeros((N, N), np.float32)
    wall = (x > WALL_X[0]) & (x < WALL_X[1]) & ~((y > GAP_Y[0]) & (y < GAP_Y[1]))
    h[wall] = WALL_HEIGHT
    return h


def test_a_model_that_stalls_at_a_wall_makes_the_way_through_the_gap():
    """Probes of a model that stops at the wall, the terrain terms off: one heading into it
    makes the share of its 5 steps before the wall (walked here; the factor 1 / that share,
    at most 1 / guide_min_ratio), one heading away drives as the kinematic model on the
    flat floor (factor 1); the terrain terms on (NAV_MPPI's) lengthen the edge into the
    wall further (its tilt and obstacle terms). So from the middle of the wall's near side the cost-to-go to
    a goal beyond it is the way through the gap: at least 0.3 m over the straight line
    and within 10% of the detour's octile length; the kinematic model on the same map
    drives over the wall in its predictions, and its cost-to-go there is lower."""
    cfg = _cfg(16, roll_weight=0.0, pitch_weight=0.0, obstacle_weight=0.0, belly_weight=0.0)
    h = _wall_map()
    goal = np.array([1.2, 0.0])
    obs = mppi.observation(h, [0.0, 0.0], [0.0] * 6, goal)
    stopper = WallStopper()
    terrain = guide.terrain_config(cfg)
    cost = lambda x: mppi.default_running_cost(terrain, x, None, obs, 1.0)  # noqa: E731
    ctx = stopper.embed_map({}, obs.heights, obs.center)
    f = np.asarray(guide.edge_factors(cfg, stopper, {}, ctx, obs, cost))
    centres = np.asarray(guide.cell_centres(cfg, obs.center))
    i_near = np.argmax(np.where(centres[:, 0, 0] < WALL_X[0], centres[:, 0, 0], -np.inf))  # the last row before it
    j_mid = np.argmin(np.abs(centres[0, :, 1]))
    here = centres[i_near, j_mid]
    ds = V_FWD * 0.1 * cfg.guide_throttle
    free = 0
    while free < cfg.guide_steps and float(map_height(h, RES, jnp.asarray(here + [(free + 1) * ds, 0.0]))) < STOP_HEIGHT:
        free += 1
    assert free < cfg.guide_steps       # the probe does meet the wall
    assert f[i_near, j_mid, 0] == pytest.approx(1.0 / max(free / cfg.guide_steps, cfg.guide_min_ratio), rel=FLAT_TOL)
    assert f[i_near, j_mid, 4] == pytest.approx(1.0, abs=FLAT_TOL)            # heading -x: free floor
    nav = _cfg(16)
    nav_terrain = guide.terrain_config(nav)
    f_nav = np.asarray(guide.edge_factors(nav, stopper, {}, ctx, obs,
                                          lambda x: mppi.default_running_cost(nav_terrain, x, None, obs, 1.0)))
    assert f_nav[i_near, j_mid, 0] > 1.5 * f[i_near, j_mid, 0]
    ctg = np.asarray(guide.cost_to_go(cfg, jnp.asarray(f), obs.center, obs.goal))
    straight = np.linalg.norm(here - goal)
    gap = np.array([np.mean(WALL_X), np.mean(GAP_Y)])
    detour = np.linalg.norm(gap - here) + np.linalg.norm(goal - gap)
    assert ctg[i_near, j_mid] > straight + 0.3
    assert ctg[i_near, j_mid] < 1.1 * 1.0824 * detour
    k = models.kinematic()
    kv = k.init()
    fk = guide.edge_factors(cfg, k, kv, k.embed_map(kv, obs.heights, obs.center), obs, cost)
    assert np.asarray(guide.cost_to_go(cfg, fk, obs.center, obs.goal))[i_near, j_mid] < ctg[i_near, j_mid] - 0.2


def test_the_guide_draws_the_plan_to_the_gap():
    """The stopping model before the wall's middle, the goal straight behind it, the
    planner's terrain terms off (only the goal terms decide): with the guide the planned
    path turns towards the gap (+y); without it the straight line's distance keeps it
    pushing at the wall."""
    h = _wall_map()
    obs = mppi.observation(h, [0.0, 0.0], [0.0, 0.0, 0.0, 0.0, 0.0, 0.0], [1.2, 0.0])
    stopper = WallStopper()

    def end_y(cfg):
        st = mppi.init_state(cfg, jax.random.PRNGKey(3))
        for _ in range(5):     # a few warm-started plans from the same place, as a robot's first ticks
            _, st, info = mppi.plan(cfg, stopper, {}, st, obs)
        return float(info.chosen[-1, 1])

    off = dict(roll_weight=0.0, pitch_weight=0.0, obstacle_weight=0.0, belly_weight=0.0)
    with_guide = end_y(_cfg(16, **off))
    without = end_y(_cfg(0, **off))
    assert with_guide > 0.2 and abs(without) < 0.05


def test_goal_distance_reads_the_field_bilinearly():
    """At a cell centre the field's value; between four centres the bilinear mix (NumPy);
    beyond the centres' span the nearest edge value plus the straight way out to it; and
    without a field, the straight line."""
    cfg = _cfg(6)
    rng = np.random.default_rng(2)
    field = jnp.asarray(rng.uniform(0.5, 3.0, (6, 6)), jnp.float32)
    obs = mppi.observation(np.zeros((N, N)), [0.1, -0.2], [0.0] * 6, [2.0, 0.5])._replace(guide=field)
    centres = np.asarray(guide.cell_centres(cfg, obs.center))
    gd = lambda xy: float(mppi.goal_distance(cfg, jnp.asarray([xy[0], xy[1]] + [0.0] * 10), obs))  # noqa: E731
    assert gd(centres[2, 3]) == pytest.approx(float(field[2, 3]), rel=1e-6)
    a, b = 0.3, 0.8
    p = (1 - a) * (1 - b) * centres[1, 4] + a * (1 - b) * centres[2, 4] + (1 - a) * b * centres[1, 5] + a * b * centres[2, 5]
    f = np.asarray(field)
    want = (1 - a) * (1 - b) * f[1, 4] + a * (1 - b) * f[2, 4] + (1 - a) * b * f[1, 5] + a * b * f[2, 5]
    assert gd(p) == pytest.approx(want, rel=1e-5)
    out = centres[5, 2] + np.array([0.4, 0.0])
    assert gd(out) == pytest.approx(f[5, 2] + 0.4, rel=1e-5)
    plain = obs._replace(guide=None)
    x = jnp.asarray([0.3, 0.1] + [0.0] * 10)
    assert float(mppi.goal_distance(cfg, x, plain)) == pytest.approx(np.hypot(1.7, 0.4), rel=1e-6)


@pytest.mark.parametrize("field, value, match", [
    ("guide_cells", 1, "0 \\(off\\) or >= 2"), ("guide_cells", -4, "0 \\(off\\) or >= 2"),
    ("guide_cells", 16.0, "must be an integer"), ("guide_steps", 0, "guide_steps must be >= 1"),
    ("guide_throttle", 0.0, "guide_throttle must be in"), ("guide_throttle", 1.5, "guide_throttle must be in"),
    ("guide_min_ratio", 0.0, "guide_min_ratio must be in"), ("guide_min_ratio", 1.5, "guide_min_ratio must be in"),
    ("guide_scale", 0.0, "guide_scale must be > 0"), ("guide_scale", float("nan"), "finite"),
])
def test_bad_guide_configs_are_refused_in_one_line(field, value, match):
    with pytest.raises(ValueError, match=match) as e:
        _cfg(16, **{field: value}).validate() if field != "guide_cells" else _cfg(value).validate()
    assert "\n" not in str(e.value)
    if field == "guide_throttle":     # read only with the guide on
        _cfg(0, guide_throttle=value).validate()


def test_guide_fields_from_json_and_the_budget():
    """A JSON config's integer written as 16.0 is 16; the probes count in the size budget,
    and a grid too large to probe is refused naming guide_cells."""
    cfg = mppi.config_from_dict({"guide_cells": 16.0, "guide_steps": 4.0}, planners.NAV_MPPI)
    assert cfg.guide_cells == 16 and isinstance(cfg.guide_cells, int) and cfg.guide_steps == 4
    assert mppi.plan_bytes(cfg) > mppi.plan_bytes(planners.NAV_MPPI)
    with pytest.raises(ValueError, match="guide_cells") as e:
        dataclasses.replace(planners.NAV_MPPI, guide_cells=2000, guide_steps=10).validate()
    assert "\n" not in str(e.value)


def test_a_field_passed_in_is_used_and_workers_plan_the_same():
    """``mppi.guide_field`` gives the field the plan computes itself: passed in, the same
    plan (to the round-off of two programs); another field is used (other costs); one of
    the wrong shape, a non-finite one, or one without guide_cells, is refused. The multi-threaded planner (the guide in its first program) gives plan's plan to the
    round-off of its blocks (as test_mppi's BATCH_TOL)."""
    k = models.kinematic()
    v = k.init()
    cfg = _cfg(8, samples=64, horizon=8)
    rng = np.random.default_rng(4)
    obs = mppi.observation(rng.normal(0, 0.04, (N, N)), [0.0, 0.0], [0.0, 0.1, 0.0, 0.0, 0.0, 0.2], [1.5, 0.4])
    st = mppi.init_state(cfg, jax.random.PRNGKey(1))
    u0, _, info0 = mppi.plan(cfg, k, v, st, obs)
    field = mppi.guide_field(cfg, k, v, obs)
    assert field.shape == (8, 8)
    u1, _, info1 = mppi.plan(cfg, k, v, st, obs._replace(guide=field))
    np.testing.assert_allclose(np.asarray(info1.costs), np.asarray(info0.costs), rtol=1e-5)
    tilted = field + jnp.linspace(0.0, 1.0, 8)[None, :]         # a metre more towards +y
    _, _, info_t = mppi.plan(cfg, k, v, st, obs._replace(guide=tilted))
    assert not np.allclose(np.asarray(info_t.costs), np.asarray(info0.costs), rtol=1e-3)   # far over round-off
    with pytest.raises(ValueError, match=r"obs.guide must be \[8, 8\]"):
        mppi.plan(cfg, k, v, st, obs._replace(guide=jnp.zeros((4, 4))))
    with pytest.raises(ValueError, match=r"obs.guide \(the guide's cost-to-go.*\) is not finite"):
        mppi.plan(cfg, k, v, st, obs._replace(guide=field.at[3, 4].set(jnp.nan)))
    off = dataclasses.replace(cfg, guide_cells=0)
    with pytest.raises(ValueError, match="guide_cells is 0"):
        mppi.plan(off, k, v, mppi.init_state(off, jax.random.PRNGKey(1)), obs._replace(guide=field))
    with pytest.raises(ValueError, match="guide_field needs MPPIConfig.guide_cells > 0"):
        mppi.guide_field(off, k, v, obs)
    with mppi.Planner(cfg, k, v, workers=2) as p:
        u2, _, info2 = p(st, obs)
    np.testing.assert_allclose(np.asarray(info2.costs), np.asarray(info0.costs), rtol=1e-5)
    assert np.abs(np.asarray(u2) - np.asarray(u0)).max() < 1e-4


def test_navigation_computes_the_field_once_a_map(monkeypatch):
    """MPPIPlanner with the guide: one field per map by content (the same heights, centre
    and goal: a new map object of the same content, as a ROS node's resampled map, reuses
    it), a new one for other heights with the same time and centre, for another goal and
    after a reset; its commands those of plans that compute the field themselves (to the
    round-off of two programs)."""
    k = models.kinematic()
    cfg = _cfg(8, samples=64, horizon=8)
    p = planners.MPPIPlanner("k", k, k.init(), cfg)
    calls = []
    real = mppi.guide_field
    monkeypatch.setattr(mppi, "guide_field", lambda *a: calls.append(1) or real(*a))
    rng = np.random.default_rng(5)
    h0, h1 = (rng.normal(0, 0.03, (N, N)).astype(np.float32) for _ in range(2))
    m0 = ElevationMap(h0, RES, (0.0, 0.0), time=0.0)
    goal = np.array([1.5, 0.4])
    steps = [(m0, goal, 1), (m0, goal, 1), (ElevationMap(h0.copy(), RES, (0.0, 0.0), time=0.0), goal, 1),
             (ElevationMap(h1, RES, (0.0, 0.0), time=0.0), goal, 2), (ElevationMap(h1, RES, (0.0, 0.0), time=0.2),
                                                                     goal + [0.0, 0.3], 3)]
    p.reset(goal, seed=2)
    state = mppi.init_state(cfg, jax.random.PRNGKey(2))
    for i, (emap, g, n_calls) in enumerate(steps):
        pose = np.array([0.05 * i, 0.0, 0.0, 0.0, 0.0, 0.0])
        u = p.act(planners.NavObservation(0.1 * i, pose, np.zeros(6), emap, g))
        o = mppi.observation(planners.filled_map(emap, pose), emap.center, pose, g, np.zeros(6))
        want, state, _ = mppi.plan(cfg, k, p.variables, state, o)
        np.testing.assert_allclose(u, np.asarray(want), atol=1e-4)
        assert len(calls) == n_calls, i
    p.reset(goal, seed=2)
    p.act(planners.NavObservation(0.0, np.zeros(6), np.zeros(6), m0, goal))
    assert len(calls) == 4                      # a reset forgets the field


def test_the_field_figure_and_the_cost_benchmark_refuse_bad_input_in_one_line(capsys, tmp_path):
    """experiments/guide_field.py and benchmarks/guide_cost.py: exit 2 with one line for
    arguments out of range, before any model loads; the figure's numbers for a real run:
    the kinematic model never predicts a stall (no probe at the stall factor)."""
    import json
    import pathlib
    import sys

    from _experiments import load

    field = load("guide_field")
    for argv in (["--along", "1.5"], ["--cells", "1"]):
        assert field.main(argv + ["--out", str(tmp_path)]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("guide_field: error:") and "\n" not in err
    assert not any(tmp_path.iterdir())
    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "benchmarks"))
    try:
        import guide_cost
    finally:
        sys.path.pop(0)
    for argv in (["--cells", "a,b"], ["--cells", "1"], ["--calls", "0"]):
        assert guide_cost.main(argv + ["--json", str(tmp_path / "x.json")]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("guide_cost: error:") and "\n" not in err
    assert field.main(["--cells", "6", "--out", str(tmp_path)]) == 0
    rec = json.loads((tmp_path / "guide_field.json").read_text())
    assert rec["models"]["mppi_kinematic"]["stalled_share"] == 0.0
    assert (tmp_path / "guide_field.png").stat().st_size > 0
