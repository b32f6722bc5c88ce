"""Baseline models (WMVCT, kinematic, explicit-patch, constant velocity), the evaluation code
and the prediction-accuracy experiment: known gains recovered, exact rollouts for known
dynamics, metrics against hand-computed values, shipped checkpoints, bad input."""

import dataclasses
import json
import math
import os
import pathlib
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from taljax import checkpoint as ckpt
from taljax import evaluation as E
from taljax import geometry, models, patches, train
from taljax.dataset import Dataset
from taljax.models import wmvct

from _experiments import load

ROOT = pathlib.Path(__file__).resolve().parents[1]
# float64 synthetic data fitted in float64: only round-off separates fit and truth.
FIT_TOL = 1e-9
# float32 model steps against float64 reference poses over tens of steps.
ROLLOUT_TOL = 2e-5
# float32 trigonometry of the plane fit.
ANGLE_TOL = 1e-5
GAINS = {"v_fwd": 0.83, "v_rev": 0.51, "k_left": 1.7, "k_right": 2.3, "ride": 0.061}


def _arc_np(gains, u):
    dx, dy, dyaw = wmvct.arc_increment(gains, u, xp=np)
    return np.stack([dx, dy, dyaw], -1)


def _drive(gains, controls, pose0):
    """Float64 reference of the planar Ackermann model: poses ``[H + 1, 6]`` on flat ground."""
    poses = [np.asarray(pose0, np.float64)]
    for u in controls:
        dx, dy, dyaw = _arc_np(gains, u)
        p = poses[-1]
        c, s = math.cos(p[5]), math.sin(p[5])
        poses.append(np.array([p[0] + c * dx - s * dy, p[1] + s * dx + c * dy, gains["ride"], 0.0, 0.0,
                               geometry.wrap_angle(p[5] + dyaw)]))
    return np.stack(poses)


def test_ackermann_fit_recovers_known_gains():
    rng = np.random.default_rng(0)
    n = 2000
    pose = np.zeros((n, 6))
    pose[:, :2] = rng.uniform(-2, 2, (n, 2))
    pose[:, 5] = rng.uniform(-np.pi, np.pi, n)
    u = rng.uniform(-1, 1, (n, 2))
    d = _arc_np(GAINS, u)
    nxt = geometry.apply_heading_delta(pose, np.stack([d[:, 0], d[:, 1], np.zeros(n), np.zeros(n), np.zeros(n),
                                                       d[:, 2]], -1))
    fit = wmvct.fit_ackermann(pose, nxt, u)
    for k in ("v_fwd", "v_rev", "k_left", "k_right"):
        assert abs(fit[k] - GAINS[k]) < FIT_TOL, (k, fit[k])


def test_ackermann_fit_needs_both_signs():
    pose = np.zeros((10, 6))
    u = np.tile([0.5, 0.5], (10, 1))
    with pytest.raises(ValueError, match="cannot fit v_rev"):
        wmvct.fit_ackermann(pose, pose, u)


def test_kinematic_rollout_is_exact_on_flat_ground():
    model = models.kinematic()
    v = model.init()
    v["gains"] = {k: jnp.float32(x) for k, x in GAINS.items()}
    rng = np.random.default_rng(1)
    controls = rng.uniform(-1, 1, (40, 2))
    ref = _drive(GAINS, controls, [0.1, -0.2, GAINS["ride"], 0, 0, 0.3])
    ctx = model.embed_map(v, jnp.zeros((64, 64)), jnp.array([0.1, -0.2]))
    x0 = models.initial_state(ref[0])
    out = np.asarray(jax.jit(models.rollout, static_argnums=0)(model, v, ctx, x0, jnp.asarray(controls, jnp.float32)))
    err = out[:, :6] - ref[1:]
    err[:, 5] = geometry.wrap_angle(err[:, 5])
    assert np.abs(err).max() < ROLLOUT_TOL
    # A constant command drives a circle of radius 1 / kappa.
    const = np.tile([0.6, 0.5], (30, 1)).astype(np.float32)
    out = np.asarray(models.rollout(model, v, ctx, models.initial_state([0, 0, 0, 0, 0, 0]), const))
    r = 1 / (GAINS["k_left"] * 0.5)
    dist = np.hypot(out[:, 0], out[:, 1] - r)
    assert np.abs(dist - r).max() < ROLLOUT_TOL


def test_constant_velocity_repeats_the_increment():
    model = models.ConstantVelocity()
    x0 = models.initial_state([1, 2, 0.1, 0.05, -0.02, 0.5], [0.04, 0.01, 0.002, 0.05, -0.02, 0.03])
    out = np.asarray(models.rollout(model, {}, model.embed_map({}, None, jnp.zeros(2)), x0, jnp.zeros((5, 2))))
    pose = np.asarray(x0[:6], np.float64)
    for k in range(5):
        pose = geometry.apply_heading_delta(pose, np.asarray(x0[6:], np.float64))
        assert np.abs(out[k, :6] - pose).max() < ROLLOUT_TOL
    assert np.allclose(out[:, 3:5], [0.05, -0.02])


@pytest.mark.parametrize("yaw", [0.0, 0.7, -2.5])
def test_plane_attitude_matches_the_slope(yaw):
    # A plane z = gx x + gy y: the body z-axis of the fitted attitude must be its normal.
    gx, gy = 0.3, -0.2
    n = 64
    res = 0.045
    c = (np.arange(n) - (n - 1) / 2) * res
    heights = gx * c[:, None] + gy * c[None, :]
    geom = patches.PatchGeometry(res)
    patch = patches.extract_patch(jnp.asarray(heights, jnp.float32), geom, jnp.array([0.1, 0.0, yaw]))
    roll, pitch = wmvct.plane_attitude(patch, res)
    r = geometry.matrix_from_euler(float(roll), float(pitch), yaw)
    normal = np.array([-gx, -gy, 1.0]) / np.linalg.norm([-gx, -gy, 1.0])
    assert np.abs(r[:, 2] - normal).max() < ANGLE_TOL


def test_map_height_is_bilinear_and_matches_the_grid():
    n, res = 16, 0.1
    c = (np.arange(n) - (n - 1) / 2) * res
    heights = 0.5 * c[:, None] - 0.25 * c[None, :] + 0.1   # linear: bilinear is exact
    xy = jnp.array([[0.03, -0.41], [c[3], c[9]], [-0.7, 0.66]])
    got = np.asarray(patches.map_height(jnp.asarray(heights, jnp.float32), res, xy))
    want = 0.5 * np.asarray(xy[:, 0]) - 0.25 * np.asarray(xy[:, 1]) + 0.1
    assert np.abs(got - want).max() < 1e-6


def test_metrics_against_a_hand_computed_example():
    pred = np.array([[0.1, 0.0, 0.0, 0.0, 0.0, 3.1], [0.4, 0.0, 0.0, 0.0, 0.0, 0.0]])
    true = np.array([[0.0, 0.0, 0.0, 0.0, 0.0, -3.1], [0.1, 0.0, 0.0, 0.0, 0.0, 0.1]])
    err = E.pose_errors(pred, true)
    assert np.allclose(err[:, 0], [0.1, 0.3])
    assert np.allclose(err[:, 5], [2 * np.pi - 6.2, 0.1])        # yaw wrapped the short way
    st = E.error_stats(err)
    assert np.isclose(st["x"]["mean"], 0.2) and np.isclose(st["x"]["std"], 0.1)
    base = {d: {"mean": 2.0, "std": 4.0} for d in E.DOFS}
    model = {d: {"mean": 1.0, "std": 1.0} for d in E.DOFS}
    model["z"] = {"mean": 2.0, "std": 4.0}                        # no gain on one DoF
    r = E.reduction(model, base)
    assert np.isclose(r["mean"], 5 / 6 * 0.5) and np.isclose(r["std"], 5 / 6 * 0.75)


def _synthetic_dataset(gains, n=120, seed=0):
    """An in-memory data set driven by the planar model itself on flat ground (one block)."""
    rng = np.random.default_rng(seed)
    controls = rng.uniform(-1, 1, (n, 2))
    poses = _drive(gains, controls[:-1], [0, 0, gains["ride"], 0, 0, 0.2])
    pose_map = poses.copy()  # the one map is centred on the origin
    arrays = {"tick_pose": poses, "tick_pose_map": pose_map, "tick_control": controls, "tick_map": np.zeros(n, np.int64),
              "tick_block": np.zeros(n, np.int32), "tick_bag": np.zeros(n, np.int64),
              "trans_tick": np.arange(n - 1), "trans_has_prev": np.arange(n - 1) > 0,
              "trans_split": np.ones(n - 1, np.int8), "patch_split": np.zeros(0, np.int8),
              "map_heights": np.zeros((1, 64, 64), np.float32), "map_center": np.zeros((1, 2))}
    return Dataset("memory", arrays, {"sources": [{"kind": "planar"}]}, {})


def test_evaluation_is_exact_for_a_model_with_known_dynamics():
    ds = _synthetic_dataset(GAINS)
    model = models.kinematic()
    v = model.init()
    v["gains"] = {k: jnp.float32(x) for k, x in GAINS.items()}
    pred, true = E.one_step(model, v, ds.test, batch=32)
    assert pred.shape == (119, 6) and E.pose_errors(pred, true).max() < ROLLOUT_TOL
    starts = ds.test.sequence_starts(30)
    ol_pred, ol_true = E.open_loop(model, v, ds.test, starts, 30, batch=16)
    assert ol_pred.shape == (len(starts), 30, 6)
    assert E.pose_errors(ol_pred, ol_true).max() < ROLLOUT_TOL
    # The wrong gains are not exact: the check can fail.
    v["gains"]["k_left"] = jnp.float32(1.0)
    ol_pred, _ = E.open_loop(model, v, ds.test, starts, 30, batch=16)
    assert E.pose_errors(ol_pred, ol_true).max() > 0.01


def test_shipped_baselines_load_and_say_how_they_were_made():
    for name, kind in (("wmvct", "wmvct"), ("explicit", "explicit")):
        path = ckpt.default_path(name)
        assert os.path.getsize(path) < 10 * 2**20
        c = ckpt.load(path, model=kind)
        assert c.kind == kind
        with open(path.replace(".msgpack", ".json")) as f:
            info = json.load(f)
        assert any(f"taljax train {kind}" in cmd for cmd in info["command"])
        assert info["test"]["mae"] == pytest.approx(c.meta["test"]["mae"])
    with pytest.raises(ckpt.CheckpointError, match="a 'wmvct' checkpoint, expected 'tal'"):
        ckpt.load(ckpt.default_path("wmvct"), model="tal")
    with pytest.raises(ckpt.CheckpointError, match="expected 'tal' \\(preset 'fast'\\)"):
        ckpt.load(ckpt.default_path("explicit"), preset="fast")
    with pytest.raises(ckpt.CheckpointError, match="no shipped checkpoint"):
        ckpt.default_path("nope")


SMALL = train.BaselineConfig(epochs=2, batch_size=64, warmup_steps=2)


@pytest.fixture(scope="module")
def baselines(small_data):
    out = {}
    for kind in train.BASELINES:
        out[kind] = train.train_baseline(kind, str(small_data / "data"), str(small_data / f"bl_{kind}"), SMALL,
                                         show_progress=False)
    return out


def test_baseline_training_writes_loadable_checkpoints(baselines, small_data):
    for kind, r in baselines.items():
        c = ckpt.load(r["checkpoint"], model=kind)
        assert all(np.isfinite(v) for v in r["test"]["mae"].values())
        assert c.meta["provenance"]["transitions_train"] > 0
    g = ckpt.load(baselines["wmvct"]["checkpoint"]).meta["gains"]
    # Fitted on the simulator: forward gain within the nominal 1 m/s, curvature of the right sign.
    assert 0.2 < g["v_fwd"] <= 1.1 and g["k_left"] > 0 and g["k_right"] > 0 and 0.0 < g["ride"] < 0.15


def test_a_baseline_resumes_exactly(baselines, small_data, tmp_path):
    """Baselines run the one training loop: a run cut after 3 steps and resumed ends bitwise
    as the uninterrupted run of the fixture."""
    cut = str(tmp_path / "cut")
    train.train_baseline("bc", str(small_data / "data"), cut, dataclasses.replace(SMALL, max_steps=3),
                         show_progress=False)
    assert ckpt.load(cut).meta["steps"] == 3
    r = train.train_baseline("bc", str(small_data / "data"), cut, SMALL, show_progress=False, resume=True)
    a, b = ckpt.load(baselines["bc"]["checkpoint"]), ckpt.load(cut)
    assert r["steps"] == baselines["bc"]["steps"] == b.meta["steps"]
    for x, y in zip(jax.tree_util.tree_leaves((a.variables, a.train_state)),
                    jax.tree_util.tree_leaves((b.variables, b.train_state))):
        assert np.array_equal(np.asarray(x), np.asarray(y))


def test_compiled_init_is_the_op_by_op_init():
    """Training starts from ``loop.init_variables``: one compiled program whose values are
    bitwise those of the model's op-by-op ``init`` (here the behaviour-cloning policy, whose
    op-by-op init is quick; the same holds for every model and TAL preset)."""
    from taljax.models import bc
    from taljax.train import loop

    m = bc.BCPolicy(bc.BCConfig(64, 2.88))
    key = jax.random.PRNGKey(11)
    eager, compiled = m.init(key), loop.init_variables(m, key)
    assert jax.tree_util.tree_structure(eager) == jax.tree_util.tree_structure(compiled)
    for a, b in zip(jax.tree_util.tree_leaves(eager), jax.tree_util.tree_leaves(compiled)):
        assert a.dtype == b.dtype and np.array_equal(np.asarray(a), np.asarray(b))


def test_baseline_training_rejects_an_unknown_kind(small_data, tmp_path):
    with pytest.raises(train.TrainError, match="unknown baseline"):
        train.train_baseline("nope", str(small_data / "data"), str(tmp_path / "x"))


def _accuracy_main():
    return load("prediction_accuracy").main


def test_accuracy_experiment_end_to_end(baselines, small_data, tmp_path):
    # In this process: the models' jitted steps are already compiled by the fixtures.
    out = tmp_path / "acc"
    rc = _accuracy_main()(["--data", str(small_data / "data"), "--wmvct", baselines["wmvct"]["checkpoint"],
                           "--explicit", baselines["explicit"]["checkpoint"], "--horizon", "20", "--stride", "10",
                           "--out", str(out), "--no-progress"])
    assert rc == 0
    res = json.loads((out / "accuracy.json").read_text())
    assert set(res["models"]) == {"cv", "kinematic", "wmvct", "explicit", "tal_fast"}
    for m in res["models"].values():
        assert set(m["one_step"]) == set(E.DOFS) and len(m["multi_step"]["x"]["mean"]) == 20
    assert res["reduction_vs_wmvct"]["wmvct"] == {"mean": 0.0, "std": 0.0}
    assert "| tal_fast |" in (out / "accuracy.md").read_text()
    import cv2

    for png in ("accuracy_one_step.png", "accuracy_vs_step.png", "accuracy_trajectories.png"):
        img = cv2.imread(str(out / png))
        assert img is not None and img.std() > 20, png


def test_accuracy_experiment_rejects_a_horizon_longer_than_any_sequence(small_data, tmp_path):
    out = tmp_path / "o"
    assert _accuracy_main()(["--data", str(small_data / "data"), "--horizon", "100000", "--out", str(out)]) == 2
    assert not out.exists()


def test_accuracy_experiment_bad_input(tmp_path):
    r = subprocess.run([sys.executable, str(ROOT / "experiments" / "prediction_accuracy.py"),
                        "--data", str(tmp_path / "missing"), "--out", str(tmp_path / "o")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "not a taljax data set" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and not (tmp_path / "o").exists()
