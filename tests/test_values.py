"""Values that pass a type's shape but are wrong (issue 40, "Nothing lost, part two"): MPPI
configs with NaN, zero or non-integer fields, a plan too large for the machine, a map
grid too fine to allocate, a checkpoint of NaN weights, a plan with no finite sample in a
trial, and an export onto its own input. Each is refused before any work, in one line
naming the value (or, for the plan without a finite sample, ends the trial by name)."""

import dataclasses
import math
import os
import re
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from taljax import checkpoint as ckpt
from taljax import models, mppi, navigate, planners
from taljax import terrain as T
from taljax.mppi import config as mconfig
from taljax.mppi import core
from taljax.sim.perception import MAX_MAP_CELLS, ElevationMapper, MapConfig
from test_mppi import Integrator, _obs

# A small problem: the checks run before anything is traced, whatever the size.
SMALL = mppi.MPPIConfig(samples=16, horizon=4)
NAN, INF = float("nan"), float("inf")
# A CLI refusal is an import of taljax and one line (about 3 s on the 2-core development
# machine); past 60 s it started planning (the issue: minutes, or a deadlock): a hang guard.
CLI_REFUSAL_S = 60.0


# ---------------------------------------------------------------------------------------
# MPPIConfig: types, finite numbers, ranges

BAD_CONFIG = {
    "noise_sigma NaN": (dict(noise_sigma=(NAN, 0.1)), r"MPPIConfig.noise_sigma must be 2 finite numbers"),
    "goal_weight NaN": (dict(goal_weight=NAN), r"MPPIConfig.goal_weight must be a finite number, got nan"),
    "dt 0": (dict(dt=0.0), r"MPPIConfig.dt must be > 0, got 0.0"),
    "dt < 0": (dict(dt=-0.1), r"MPPIConfig.dt must be > 0, got -0.1"),
    "dt inf": (dict(dt=INF), r"MPPIConfig.dt must be a finite number, got inf"),
    "map_length 0": (dict(map_length=0.0), r"MPPIConfig.map_length must be > 0, got 0.0"),
    "map_length < 0": (dict(map_length=-2.88), r"MPPIConfig.map_length must be > 0, got -2.88"),
    "horizon -1": (dict(horizon=-1), r"MPPIConfig.horizon must be >= 1, got -1"),
    "samples 2.5": (dict(samples=2.5), r"MPPIConfig.samples must be an integer, got 2.5"),
    "horizon 3.0": (dict(horizon=3.0), r"MPPIConfig.horizon must be an integer, got 3.0"),
    "smoothing 5.0": (dict(smoothing=5.0), r"MPPIConfig.smoothing must be an integer, got 5.0"),
    "iterations True": (dict(iterations=True), r"MPPIConfig.iterations must be an integer, got True"),
    "unroll 0": (dict(unroll=0), r"MPPIConfig.unroll must be an integer >= 1 or a bool, got 0"),
    "roll_weight < 0": (dict(roll_weight=-1.0), r"MPPIConfig.roll_weight must be >= 0 \(a penalty's weight"),
    "temperature inf": (dict(temperature=INF), r"MPPIConfig.temperature must be a finite number, got inf"),
    "u_max inf": (dict(u_max=(1.0, INF)), r"MPPIConfig.u_max must be 2 finite numbers"),
    "goal_scale 0": (dict(goal_scale=0.0), r"MPPIConfig.goal_scale must be > 0, got 0.0"),
    "track 0": (dict(track=0.0), r"MPPIConfig.track must be > 0, got 0.0"),
    "map_margin half": (dict(map_length=1.0, map_margin=0.5), r"MPPIConfig.map_margin must be < map_length / 2"),
    "weight a string": (dict(map_weight="100"), r"MPPIConfig.map_weight must be a finite number, got '100'"),
    "map_tilt 1": (dict(map_tilt=1), r"MPPIConfig.map_tilt must be True or False, got 1"),
    "stall_weight < 0": (dict(stall_weight=-5.0), r"MPPIConfig.stall_weight must be >= 0 \(a penalty's weight"),
    "stall_progress < 0": (dict(stall_progress=-0.1), r"MPPIConfig.stall_progress must be >= 0 \(a distance"),
}


@pytest.mark.parametrize("case", list(BAD_CONFIG))
def test_a_bad_config_is_one_value_error_naming_the_field_everywhere(case):
    """validate, init_state, plan, plan_batch and Planner each refuse it before tracing
    (where today some planned NaN or zeros, and others raised jax TypeErrors)."""
    change, message = BAD_CONFIG[case]
    cfg = dataclasses.replace(SMALL, **change)
    model = Integrator()
    good = mppi.init_state(SMALL, jax.random.PRNGKey(0))
    states = jax.tree_util.tree_map(lambda a: jnp.stack([a, a]), good)
    obs = _obs()
    batch = jax.tree_util.tree_map(lambda a: jnp.stack([a, a]), obs)
    before = core._plan._cache_size(), core._plan_batch._cache_size()
    for call in (cfg.validate, lambda: mppi.init_state(cfg, jax.random.PRNGKey(0)),
                 lambda: mppi.plan(cfg, model, {}, good, obs), lambda: mppi.plan_batch(cfg, model, {}, states, batch),
                 lambda: mppi.Planner(cfg, model, {})):
        with pytest.raises(ValueError, match=message) as e:
            call()
        assert "\n" not in str(e.value)
    assert (core._plan._cache_size(), core._plan_batch._cache_size()) == before     # nothing traced


def test_good_configs_still_pass_and_numpy_numbers_count():
    for cfg in (mppi.MPPIConfig(), planners.NAV_MPPI, SMALL, mppi.MPPIConfig(samples=np.int64(64), dt=np.float32(0.1)),
                mppi.MPPIConfig(unroll=True), mppi.MPPIConfig(goal_weight=0, control_cost=0.5)):
        cfg.validate()
        assert mppi.init_state(cfg, jax.random.PRNGKey(0)).nominal.shape == (int(cfg.horizon), 2)


# ---------------------------------------------------------------------------------------
# The size budget

def test_the_memory_estimate_and_refusal_say_the_numbers():
    cfg = dataclasses.replace(SMALL, samples=10 ** 9, horizon=20)
    want = 10 ** 9 * (mconfig.PLAN_BYTES_PER_SAMPLE + 20 * mconfig.PLAN_BYTES_PER_SAMPLE_STEP)
    assert mppi.plan_bytes(cfg) == want
    with pytest.raises(ValueError) as e:       # refused from the formula: nothing allocated or traced
        mppi.init_state(cfg, jax.random.PRNGKey(0))
    msg = str(e.value)
    assert f"an estimated {want / 2 ** 30:.3g} GiB" in msg
    assert f"limit of {mppi.PLAN_MEMORY_LIMIT / 2 ** 30:.3g} GiB" in msg
    assert "lower samples or horizon" in msg and "\n" not in msg
    # Each extra iteration holds another [K, H] of controls and rollouts.
    i3 = dataclasses.replace(cfg, iterations=3)
    assert mppi.plan_bytes(i3) - mppi.plan_bytes(cfg) == 10 ** 9 * 20 * 2 * mconfig.PLAN_BYTES_PER_SAMPLE_STEP_ITERATION
    # N plans' results together (plan_batch): one plan fits, the batch does not.
    one = mppi.MPPIConfig(samples=1000, horizon=20)
    n = mppi.PLAN_MEMORY_LIMIT // (1000 * 20 * 32) + 2
    mconfig.check_budget(one)
    with pytest.raises(ValueError, match=rf"{n} plans of an estimated .* lower samples, horizon or the batch"):
        mconfig.check_budget(one, plans=n)


def test_the_compute_bound_refuses_what_memory_allows_and_realistic_configs_pass():
    for k, h, i in ((400, 20, 1), (4000, 100, 1), (4000, 100, 3), (1000, 1000, 2)):
        mppi.MPPIConfig(samples=k, horizon=h, iterations=i).validate()
    cfg = mppi.MPPIConfig(samples=10_000, horizon=1000, iterations=3)     # 7 GiB estimated, 3e7 model steps
    assert mppi.plan_bytes(cfg) <= mppi.PLAN_MEMORY_LIMIT or pytest.skip("a machine under 14 GiB: memory refuses first")
    with pytest.raises(ValueError, match=r"10000 x 1000 x 3 = 3e\+07 model steps a plan, above the limit of 2\.5e\+07 "
                                         r".*lower samples, horizon or iterations"):
        cfg.validate()


def test_the_memory_estimate_bounds_xlas_count_for_the_largest_per_step_model():
    """TAL fast holds the most per sample-step (its control branch for every step); at a
    long horizon the per-step figure dominates the estimate, and it still bounds what
    XLA's compiled plan holds (temporaries and outputs)."""
    c = ckpt.load_default()
    cfg = mppi.MPPIConfig(samples=128, horizon=256, iterations=2)
    state = mppi.init_state(cfg, jax.random.PRNGKey(0))
    obs = mppi.observation(np.zeros((64, 64)), [0.0, 0.0], [0, 0, 0.06, 0, 0, 0], [1.0, 0.0])
    ma = core._plan.lower(cfg, c.model, c.variables, state, obs).compile().memory_analysis()
    if ma is None:
        pytest.skip("this backend gives no memory analysis")
    held = ma.temp_size_in_bytes + ma.output_size_in_bytes
    assert held <= mppi.plan_bytes(cfg), (held, mppi.plan_bytes(cfg))
    # And it is no empty bound: the per-step figure is within 2x of TAL fast's (a power of two above it).
    assert held > mppi.plan_bytes(cfg) / 4


def test_navigate_refuses_a_plan_too_large_before_any_trial():
    # The command first, in a process of its own with a timeout: a regression plans, and
    # would hang this one.
    r = subprocess.run([sys.executable, "-m", "taljax", "navigate", "--planner", "tal", "--samples", "1000000",
                        "--horizon", "10000", "--no-progress"], capture_output=True, text=True, timeout=CLI_REFUSAL_S)
    err = [line for line in r.stderr.splitlines() if "Warning" not in line and line.strip()]
    assert r.returncode == 2 and len(err) == 1, r.stderr
    assert "samples=1000000, horizon=10000" in err[0] and "above the limit of" in err[0] and "lower samples" in err[0]
    with pytest.raises(navigate.NavigationError, match="an estimated .* GiB of memory, above the limit"):
        navigate.run_trials("tal", 1, mppi_kw={"samples": 1_000_000, "horizon": 10_000}, show_progress=False)
    with pytest.raises(navigate.NavigationError, match="MPPIConfig.horizon must be an integer, got 2.5"):
        navigate.run_trials("mppi_kinematic", 1, mppi_kw={"horizon": 2.5}, show_progress=False)
    with pytest.raises(navigate.NavigationError, match="mppi_kw: .*nope"):
        navigate.run_trials("tal", 1, mppi_kw={"nope": 1}, show_progress=False)


# ---------------------------------------------------------------------------------------
# The elevation map's grid

def test_a_map_grid_above_the_cell_limit_is_refused_and_the_real_robots_passes(tmp_path):
    MapConfig(resolution=0.008).validate()                               # the real robot: 360 x 360
    MapConfig(resolution=2.88 / MAX_MAP_CELLS).validate()
    with pytest.raises(ValueError, match=r"2\.88e\+09 cells a side, above the limit of 2048"):
        MapConfig(resolution=1e-9).validate()
    with pytest.raises(ValueError, match=r"2049 cells a side"):
        MapConfig(resolution=2.88 / (MAX_MAP_CELLS + 1)).validate()
    with pytest.raises(ValueError, match="map noise_std must be a finite number, got nan"):
        MapConfig(noise_std=NAN).validate()
    # The mapper's world memory too: a map within the limit over a terrain far too large for its cells.
    with pytest.raises(ValueError, match="the map memory over this terrain .* above the limit"):
        ElevationMapper(T.planar(size=(400.0, 400.0)), MapConfig(length=0.5, resolution=0.001),
                        np.random.default_rng(0))
    r = subprocess.run([sys.executable, "-m", "taljax", "simulate", "--map-resolution", "1e-9", "--out",
                        str(tmp_path / "bags")], capture_output=True, text=True, timeout=CLI_REFUSAL_S)
    assert r.returncode == 2 and "cells a side, above the limit of 2048" in r.stderr, r.stderr
    assert not (tmp_path / "bags").exists()


# ---------------------------------------------------------------------------------------
# Checkpoints: non-finite weights, exporting onto the input

@pytest.fixture(scope="module")
def small_checkpoint(tmp_path_factory):
    """The shipped WMVCT checkpoint (small) copied into a run directory."""
    d = tmp_path_factory.mktemp("run")
    c = ckpt.load(ckpt.default_path("wmvct"))
    ckpt.save(d / "checkpoint.msgpack", c.config, c.variables, c.meta)
    return d, c


def test_a_checkpoint_with_non_finite_weights_is_refused(small_checkpoint, tmp_path):
    d, c = small_checkpoint
    for name in ckpt.SHIPPED:                                    # the shipped ones are finite
        ckpt.load(ckpt.default_path(name))
    leaves = jax.tree_util.tree_leaves_with_path(c.variables)
    first = jax.tree_util.keystr(leaves[0][0])
    nan = jax.tree_util.tree_map(lambda a: jnp.full_like(a, jnp.nan), c.variables)
    ckpt.save(tmp_path / "nan.msgpack", c.config, nan, c.meta)
    size = np.size(leaves[0][1])
    with pytest.raises(ckpt.CheckpointError, match=rf"variable {re.escape(first)} has {size} non-finite "
                                                   rf"values? of {size} \(and {len(leaves) - 1} more variables\)"):
        ckpt.load(tmp_path / "nan.msgpack")
    # One infinite value in the last variable: named, counted.
    last_path, last = leaves[-1]
    one = jax.tree_util.tree_map_with_path(
        lambda p, a: a.at[(0,) * a.ndim].set(jnp.inf) if p == last_path else a, c.variables)
    ckpt.save(tmp_path / "inf.msgpack", c.config, one, c.meta)
    with pytest.raises(ckpt.CheckpointError) as e:
        ckpt.load(tmp_path / "inf.msgpack")
    assert f"variable {jax.tree_util.keystr(last_path)} has 1 non-finite value of {np.size(last)}:" in str(e.value)


def test_export_refuses_its_own_input(small_checkpoint, tmp_path):
    d, _ = small_checkpoint
    src = d / "checkpoint.msgpack"
    before = src.read_bytes()
    link = tmp_path / "link.msgpack"
    link.symlink_to(src)
    hard = tmp_path / "hard.msgpack"
    os.link(src, hard)
    for s, dst in ((src, src), (d, src), (src, d), (d, d), (src, link), (link, src), (src, hard)):
        with pytest.raises(ckpt.CheckpointError, match="is the input checkpoint"):
            ckpt.export(s, dst)
    assert src.read_bytes() == before
    out = ckpt.export(d, tmp_path / "shipped.msgpack")                     # another file: exported
    assert out.train_state is None and (tmp_path / "shipped.msgpack").exists()


# ---------------------------------------------------------------------------------------
# A trial whose plans have no finite sample

def test_a_trial_whose_plan_has_no_finite_sample_ends_by_name():
    """A model with NaN weights (as a diverged run leaves it) gives every sample a NaN
    cost: PlanInfo.finite is 0 and the command only the kept warm start. The trial ends
    there as non_finite, with the reason, instead of a timeout after driving zeros."""
    k = models.kinematic()
    nan = jax.tree_util.tree_map(lambda a: jnp.full_like(jnp.asarray(a, jnp.float32), jnp.nan), k.init())
    small = mppi.MPPIConfig(samples=32, horizon=6)
    p = planners.MPPIPlanner("mppi_kinematic", k, nan, small)
    cfg = navigate.TrialConfig(time_limit_s=5.0)
    r = navigate.run_trial(p, T.planar(size=(6.0, 3.0)), seed=0, cfg=cfg, goal=(1.2, 0.4))
    assert int(p.last_plan.finite) == 0
    assert r["outcome"] == "non_finite" and r["plans"] == 1 and r["time_s"] == 0.0, (r["outcome"], r["time_s"])
    assert "no finite sample" in r["reason"] and "all 32 samples' costs" in r["reason"]
    s = navigate.summarize("mppi_kinematic", cfg, None, 0, [r], 1.0)
    assert s["outcomes"] == {"success": 0, "rollover": 0, "stuck": 0, "timeout": 0, "non_finite": 1}
    assert math.isfinite(s["planning_hz_median"])
