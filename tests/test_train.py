"""Two-stage training: it runs and learns on small data, resumes exactly, is the same on two
devices as on one, stops on a NaN loss, and checkpoints reject what they cannot serve."""

import dataclasses
import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

from taljax import checkpoint as ckpt
from taljax import dataset as D
from taljax import train
from taljax.models import tal

# Cross-device reductions sum in another order: float32 round-off only.
DEVICE_TOL = 1e-5
# The least that the two-device test's four steps must move some weight from where
# they started, so that agreeing runs are runs that trained (they move one by 3.5e-3).
TRAINED_MIN = 1e-4
# The batched unfolded rollout (training) and the folded per-sample step (planning) compute
# one function in two orders of float32 arithmetic, compounded over a few steps.
ROLLOUT_TOL = 1e-4
# Data set poses are float64, rollout batches float32.
F32_TOL = 1e-5
# Adam's epsilon and float32 round-off let a first step exceed the learning rate by a hair.
ADAM_STEP_SLACK = 1e-3
# Shift of the weights a stage-1 run is initialised from: 20 of its first steps (so a run
# that ignored them would be caught), small enough to keep the loss finite.
INIT_SHIFT = 0.02
SMALL1 = train.TrainConfig(stage="tal", epochs=1, max_steps=6, maps_per_batch=4, warmup_steps=2, lr=2e-3)
SMALL2 = train.TrainConfig(stage="kd", epochs=1, max_steps=6, batch_size=32, warmup_steps=2, lr=2e-3)


@pytest.fixture(scope="module")
def data(small_data):
    return small_data


@pytest.fixture(scope="module")
def stage1(data):
    out = str(data / "run1")
    r = train.train(str(data / "data"), out, "tal", cfg=SMALL1, show_progress=False)
    return out, r


def _params(path):
    return jax.tree_util.tree_leaves(ckpt.load(path).variables["params"])


def test_stage1_runs_and_checkpoints(stage1):
    out, r = stage1
    assert r["steps"] == 6 and os.path.exists(r["checkpoint"])
    s1 = r["test"]["stage1"]
    assert np.isfinite(s1["patch_rmse_m"]) and s1["patches"] > 0
    c = ckpt.load(r["checkpoint"], preset="fast")
    assert c.meta["stage"] == "tal" and c.meta["provenance"]["patches_train"] > 0
    with open(os.path.join(out, "metrics.json")) as f:
        assert json.load(f)["steps"] == 6


def test_stage2_trains_only_the_heads(data, stage1):
    out1, _ = stage1
    r = train.train(str(data / "data"), str(data / "run2"), "kd", tal_run=out1, cfg=SMALL2, show_progress=False)
    a, b = ckpt.load(os.path.join(out1, "checkpoint.msgpack")), ckpt.load(r["checkpoint"])
    for name in a.variables["params"]:
        same = all(np.array_equal(x, y) for x, y in zip(jax.tree_util.tree_leaves(a.variables["params"][name]),
                                                         jax.tree_util.tree_leaves(b.variables["params"][name])))
        assert same == (name not in tal.STAGE2), name                 # frozen exactly / trained
    s2 = r["test"]["stage2"]
    assert set(s2["mae"]) == set(train.DOFS) and s2["transitions"] > 0


def test_stage2_with_a_narrower_map_branch(data, stage1, tmp_path, capsys):
    """``map_branch``: fresh stage-2 layers of that width on the frozen stage 1, a checkpoint
    that loads with the narrower config and plans; refused for stage 1 and with resume."""
    out1, _ = stage1
    r = train.train(str(data / "data"), str(tmp_path / "lean"), "kd", tal_run=out1, cfg=SMALL2, show_progress=False,
                    map_branch=24)
    a, b = ckpt.load(os.path.join(out1, "checkpoint.msgpack")), ckpt.load(r["checkpoint"])
    assert b.config.map_branch == (24, a.config.map_branch[1]) and b.meta["map_branch"] == 24
    assert b.variables["params"]["map_dense1"]["kernel"].shape == (int(np.prod(tal.TERRAIN)), 24)
    assert b.variables["params"]["map_branch"]["dense2"]["kernel"].shape == (24, a.config.map_branch[1])
    for name in tal.STAGE1:
        for x, y in zip(jax.tree_util.tree_leaves(a.variables["params"][name]),
                        jax.tree_util.tree_leaves(b.variables["params"][name])):
            np.testing.assert_array_equal(x, y)
    assert b.model.embed_map(b.variables, np.zeros((64, 64), np.float32), np.zeros(2))["M"].shape == (64, 24)
    with pytest.raises(train.TrainError, match="stage kd only"):
        train.train(str(data / "data"), str(tmp_path / "s1"), "tal", cfg=SMALL1, show_progress=False, map_branch=24)
    with pytest.raises(train.TrainError, match="not with --resume"):
        train.train(str(data / "data"), str(tmp_path / "lean"), "kd", tal_run=out1, cfg=SMALL2, resume=True,
                    show_progress=False, map_branch=24)
    from taljax import cli

    with pytest.raises(SystemExit) as e:       # the CLI's bound, before any work
        cli.main(["train", "kd", "--data", str(data / "data"), "--tal", out1, "--out", str(tmp_path / "z"),
                  "--map-branch", "0"])
    assert e.value.code == 2 and "--map-branch: must be in [1, 4096]" in capsys.readouterr().err
    assert not (tmp_path / "z").exists()


def test_pruned_map_branch_keeps_the_strongest_units(data, stage1, tmp_path):
    """``prune``: the map branch cut to the units with the largest input-column x output-row
    norms, their weights exactly, the heads and stage 1 untouched; full width is the identity."""
    from taljax.train import tal as TT

    c = ckpt.load(os.path.join(stage1[0], "checkpoint.msgpack"))
    p = c.variables["params"]
    n0 = c.config.map_branch[0]
    w1, w2 = np.asarray(p["map_dense1"]["kernel"]), np.asarray(p["map_branch"]["dense2"]["kernel"])
    score = np.linalg.norm(w1, axis=0) * np.linalg.norm(w2, axis=1)
    cfg, v = TT._pruned_stage2(c.config, c.variables, 5)
    keep = np.flatnonzero(score >= np.sort(score)[-5])
    assert cfg.map_branch == (5, c.config.map_branch[1]) and len(keep) == 5
    np.testing.assert_array_equal(v["params"]["map_dense1"]["kernel"], w1[:, keep])
    np.testing.assert_array_equal(v["params"]["map_dense1"]["bias"], np.asarray(p["map_dense1"]["bias"])[keep])
    np.testing.assert_array_equal(v["params"]["map_branch"]["dense2"]["kernel"], w2[keep])
    assert v["params"]["heads"] is p["heads"] and v["params"]["e_m"] is p["e_m"]
    _, full = TT._pruned_stage2(c.config, c.variables, n0)
    for x, y in zip(jax.tree_util.tree_leaves(full["params"]), jax.tree_util.tree_leaves(p)):
        np.testing.assert_array_equal(x, y)
    with pytest.raises(train.TrainError, match=f"must be 1 to {n0}"):
        TT._pruned_stage2(c.config, c.variables, n0 + 1)
    with pytest.raises(train.TrainError, match="give --map-branch"):
        train.train(str(data / "data"), str(tmp_path / "p"), "kd", tal_run=stage1[0], cfg=SMALL2,
                    show_progress=False, prune=True)
    r = train.train(str(data / "data"), str(tmp_path / "p"), "kd", tal_run=stage1[0], cfg=SMALL2,
                    show_progress=False, map_branch=5, prune=True)
    b = ckpt.load(r["checkpoint"])
    assert b.meta["map_branch_init"] == "pruned" and b.config.map_branch[0] == 5


def test_resume_continues_exactly(data, tmp_path):
    straight = str(tmp_path / "straight")
    train.train(str(data / "data"), straight, "tal", cfg=SMALL1, show_progress=False)
    cut = str(tmp_path / "cut")
    train.train(str(data / "data"), cut, "tal", cfg=dataclasses.replace(SMALL1, max_steps=3), show_progress=False)
    r = train.train(str(data / "data"), cut, "tal", cfg=SMALL1, resume=True, show_progress=False)
    assert r["steps"] == 6
    for x, y in zip(_params(os.path.join(straight, "checkpoint.msgpack")), _params(r["checkpoint"])):
        assert np.array_equal(x, y)
    with pytest.raises(train.TrainError, match="no checkpoint"):
        train.train(str(data / "data"), str(tmp_path / "none"), "tal", cfg=SMALL1, resume=True, show_progress=False)


_DEVICE_SCRIPT = """
import json, sys
from taljax import train
cfg = train.TrainConfig(stage="tal", epochs=1, max_steps=4, maps_per_batch=4, warmup_steps=2)
runs = [train.train(sys.argv[1], f"{sys.argv[2]}/dev{n}", "tal", cfg=cfg, show_progress=False, devices=n,
                    init=sys.argv[3]) for n in (1, 2)]
print(json.dumps({"devices": [r["devices"] for r in runs]}))
"""


# Stage 1: both stages go through the same sharded train_step, and stage 1 is the one with
# BatchNorm statistics that must be reduced across devices. One process with two simulated
# devices trains on one and then on both, both from the stage-1 run's weights (``init``): a
# fresh TAL initialisation would compile for 15 s in that process, whose XLA flags no
# other process shares (so none of the test session's compiles is reused).
def test_two_devices_match_one(data, stage1, tmp_path):
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
    p = subprocess.run([sys.executable, "-c", _DEVICE_SCRIPT, str(data / "data"), str(tmp_path), stage1[0]],
                       capture_output=True, text=True, env=env, timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    assert json.loads(p.stdout.strip().splitlines()[-1])["devices"] == [1, 2]
    one, two = (_params(str(tmp_path / f"dev{n}" / "checkpoint.msgpack")) for n in (1, 2))
    for x, y in zip(one, two):
        assert np.allclose(x, y, rtol=DEVICE_TOL, atol=DEVICE_TOL)
    start = _params(os.path.join(stage1[0], "checkpoint.msgpack"))
    assert max(float(np.abs(x - x0).max()) for x, x0 in zip(one, start)) > TRAINED_MIN


def test_device_count_is_checked(data, tmp_path):
    n = len(jax.devices()) + 2
    with pytest.raises(train.TrainError, match=f"cannot train on {n} device"):
        train.train(str(data / "data"), str(tmp_path / "x"), "tal", cfg=SMALL1, show_progress=False, devices=n)
    assert not (tmp_path / "x").exists()                        # nothing written


def test_nan_loss_stops_and_keeps_the_last_good_checkpoint(data, stage1, tmp_path, monkeypatch):
    out = str(tmp_path / "nan")
    train.train(str(data / "data"), out, "tal", cfg=dataclasses.replace(SMALL1, max_steps=2), show_progress=False)
    before = {f: open(os.path.join(out, f), "rb").read() for f in ("checkpoint.msgpack", "metrics.json")}
    # The loss of the step from optimiser count k becomes NaN (the loop's check, without
    # compiling an exploding configuration).
    real, nan_at = train.train_step, []

    def step(state, *a):
        new, m = real(state, *a)
        return new, ({**m, "loss": jax.numpy.nan} if int(state.opt.count) in nan_at else m)

    monkeypatch.setattr(train, "train_step", step)
    # Overwriting it: NaN in step 1, before the new run's first checkpoint; the old run stays.
    nan_at[:] = [0]
    with pytest.raises(train.NonFiniteLoss, match=f"loss became nan at step 1; stopped before any checkpoint, "
                                                  f"{out} still holds the old run"):
        train.train(str(data / "data"), out, "tal", cfg=SMALL1, overwrite=True, show_progress=False)
    assert {f: open(os.path.join(out, f), "rb").read() for f in before} == before
    # Resuming it with a checkpoint every step: NaN in step 4 keeps the checkpoint of step 3.
    nan_at[:] = [3]
    with pytest.raises(train.NonFiniteLoss, match="loss became nan at step 4; stopped, the last good checkpoint is kept"):
        train.train(str(data / "data"), out, "tal", cfg=dataclasses.replace(SMALL1, checkpoint_every=1), resume=True,
                    show_progress=False)
    assert ckpt.load(out).meta["steps"] == 3 and sorted(os.listdir(out)) == ["checkpoint.msgpack"]
    # A fresh run: nothing to keep.
    nan_at[:] = [0]
    with pytest.raises(train.NonFiniteLoss, match="loss became nan at step 1; stopped before any checkpoint$"):
        train.train(str(data / "data"), str(tmp_path / "fresh"), "tal", cfg=SMALL1, show_progress=False)


def test_checkpoint_validation(stage1, tmp_path):
    path = stage1[1]["checkpoint"]
    c = ckpt.load(path)
    run_dir = ckpt.load(os.path.dirname(path))                   # a run directory reads its checkpoint
    assert all(np.array_equal(x, y) for x, y in zip(jax.tree_util.tree_leaves(c.variables),
                                                     jax.tree_util.tree_leaves(run_dir.variables)))
    with pytest.raises(ckpt.CheckpointError, match="preset 'fast', expected 'reference'"):
        ckpt.load(path, preset="reference")
    # Another format version.
    from flax import serialization

    blob = serialization.msgpack_restore(open(path, "rb").read())
    blob["format_version"] = 99
    (tmp_path / "v99.msgpack").write_bytes(serialization.msgpack_serialize(blob))
    with pytest.raises(ckpt.CheckpointError, match="format version 99"):
        ckpt.load(tmp_path / "v99.msgpack")
    # Variables of another preset under this config.
    blob["format_version"] = ckpt.FORMAT_VERSION
    blob["config"] = json.dumps({**json.loads(blob["config"]), "preset": "reference"})
    (tmp_path / "mixed.msgpack").write_bytes(serialization.msgpack_serialize(blob))
    with pytest.raises(ckpt.CheckpointError, match="do not match preset 'reference'"):
        ckpt.load(tmp_path / "mixed.msgpack")
    (tmp_path / "junk.msgpack").write_bytes(b"\x00junk")
    with pytest.raises(ckpt.CheckpointError, match="not a taljax checkpoint"):
        ckpt.load(tmp_path / "junk.msgpack")
    # Round trip, with normal file permissions (not tempfile's 0600).
    import stat

    ckpt.save(tmp_path / "copy.msgpack", c.config, c.variables, c.meta)
    mask = os.umask(0)
    os.umask(mask)
    assert stat.S_IMODE(os.stat(tmp_path / "copy.msgpack").st_mode) == 0o666 & ~mask
    d = ckpt.load(tmp_path / "copy.msgpack")
    assert all(np.array_equal(x, y) for x, y in zip(jax.tree_util.tree_leaves(c.variables),
                                                     jax.tree_util.tree_leaves(d.variables)))


def test_dataset_geometry_must_match_the_model(data, stage1, tmp_path):
    D.build([str(data / "bags")], str(tmp_path / "d48"), cfg=D.DatasetConfig(map_cells=48), show_progress=False)
    with pytest.raises(train.TrainError, match="data set maps are 48 cells over 2.88 m; the model expects 64"):
        train.train(str(tmp_path / "d48"), str(tmp_path / "r"), "kd", tal_run=stage1[0], cfg=SMALL2,
                    show_progress=False)


# In-process: the stage-1 model's op-by-op initialisation is then already compiled.
def test_cli_train_both_stages_and_model_info(data, stage1, tmp_path, capsys):
    from taljax import cli

    assert cli.main(["train", "tal", "--data", str(data / "data"), "--out", str(tmp_path / "a"),
                     "--max-steps", "2", "--batch", "4", "--no-progress", "--devices", "1"]) == 0
    out = capsys.readouterr().out
    assert "checkpoint:" in out and "on 1 device(s)" in out and "test patch RMSE" in out
    assert cli.main(["train", "kd", "--tal", str(tmp_path / "a"), "--data", str(data / "data"),
                     "--out", str(tmp_path / "b"), "--max-steps", "2", "--batch", "32", "--no-progress"]) == 0
    assert "constant velocity" in capsys.readouterr().out
    assert cli.main(["train", "kd", "--tal", str(tmp_path / "b"), "--data", str(data / "data"), "--rollout-steps", "2",
                     "--out", str(tmp_path / "r"), "--max-steps", "2", "--batch", "32", "--no-progress"]) == 0
    assert "test 2-step open-loop MAE after the last step: x " in capsys.readouterr().out
    assert cli.main(["model", "info", str(tmp_path / "b"), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["stage"] == "kd" and info["params"]["total"] == 987_945 and "mae" in info["stage2"]
    assert cli.main(["train", "kd", "--data", str(data / "data"), "--out", str(tmp_path / "c"),
                     "--tal", str(tmp_path / "missing")]) == 2
    assert "no such checkpoint" in capsys.readouterr().err
    assert cli.main(["train", "tal", "--data", str(data / "data"), "--out", str(tmp_path / "d"),
                     "--devices", "99"]) == 2
    err = capsys.readouterr().err.strip()
    assert "cannot train on 99 device(s)" in err and "\n" not in err


def _split_variables(variables):
    v = jax.tree_util.tree_map(jax.numpy.asarray, variables)
    frozen = {"params": {k: x for k, x in v["params"].items() if k not in tal.STAGE2},
              "batch_stats": v["batch_stats"], "norm": v["norm"]}
    return v, frozen, {k: v["params"][k] for k in tal.STAGE2}


def test_rollout_batches_follow_the_data_and_the_planners_step(data, stage1):
    from taljax import evaluation
    from taljax.models import base

    ds = D.Dataset.load(str(data / "data"))
    k = 4
    starts = ds.train.sequence_starts(k)[::7][:16]
    b = train.rollout_batch(ds, starts, k)
    a = ds.arrays
    for j in range(k):                                       # read independently from the arrays
        assert np.allclose(b["poses"][:, j], a["tick_pose"][starts + j + 1], atol=F32_TOL)
        assert np.array_equal(b["controls"][:, j], a["tick_control"][starts + j])
    assert np.allclose(b["x0"], evaluation._start_state(ds.previous_pose(starts), a["tick_pose"][starts]),
                       atol=F32_TOL)
    assert np.array_equal(b["map_index"], a["tick_map"][starts])
    # The training rollout is the planner's: model.step over embed_map's folded context.
    c = ckpt.load(stage1[1]["checkpoint"])
    model = tal.TAL(c.config)
    v, _, _ = _split_variables(c.variables)
    heights = jax.numpy.asarray(ds.maps_at(b["map_index"]))
    z = train.embed_maps(model, v, heights)
    xs = train.rollout_states(model, v, z, b["center"], b["x0"], b["controls"])
    ctx = jax.vmap(model.embed_map, in_axes=(None, 0, 0))(v, heights, b["center"])
    ref = jax.vmap(base.rollout, in_axes=(None, None, 0, 0, 0))(model, v, ctx, b["x0"], b["controls"])
    assert xs.shape == (len(starts), k, 12)
    assert np.allclose(xs, ref, atol=ROLLOUT_TOL)


def test_rollout_loss_scales_and_wraps(data, stage1):
    ds = D.Dataset.load(str(data / "data"))
    k = 3
    b = train.rollout_batch(ds, ds.train.sequence_starts(k)[:8], k)
    c = ckpt.load(stage1[1]["checkpoint"])
    model = tal.TAL(c.config)
    v, frozen, params = _split_variables(c.variables)
    z_all = train.embed_maps(model, v, jax.numpy.asarray(ds.maps_at(b["map_index"])))
    b = {**b, "map_index": np.arange(len(b["map_index"]), dtype=np.int32)}
    own = np.asarray(train.rollout_states(model, v, z_all, b["center"], b["x0"], b["controls"]))[..., :6]
    # Targets one scale unit off in x and a full turn off in yaw: the yaw error wraps to 0,
    # x contributes huber(1) = 1/2 in one of six DoFs.
    off = own + np.array([train.ROLLOUT_SCALE[0], 0, 0, 0, 0, 2 * np.pi], np.float32)
    assert float(train.rollout_loss(model, frozen, params, z_all, {**b, "poses": own})) < F32_TOL
    assert abs(float(train.rollout_loss(model, frozen, params, z_all, {**b, "poses": off})) - 0.5 / 6) < F32_TOL


def test_rollout_training_trains_only_the_heads_and_reports_k_step_errors(data, stage1, tmp_path):
    cfg = dataclasses.replace(SMALL2, rollout_steps=3)
    r = train.train(str(data / "data"), str(tmp_path / "roll"), "kd", tal_run=stage1[0], cfg=cfg, show_progress=False)
    a, b = ckpt.load(stage1[1]["checkpoint"]), ckpt.load(r["checkpoint"])
    for name in a.variables["params"]:
        same = all(np.array_equal(x, y) for x, y in zip(jax.tree_util.tree_leaves(a.variables["params"][name]),
                                                         jax.tree_util.tree_leaves(b.variables["params"][name])))
        assert same == (name not in tal.STAGE2), name
    ev = r["test"]["stage2"]["rollout"]
    assert ev["steps"] == 3 and ev["rollouts"] > 0 and set(ev["mae_last"]) == set(train.DOFS)
    assert b.meta["train_config"]["rollout_steps"] == 3
    # Bad settings: a clear error, nothing written.
    for bad, msg in ((dataclasses.replace(SMALL2, rollout_steps=0), "rollout steps must be >= 1"),
                     (dataclasses.replace(SMALL1, rollout_steps=2), "rollout steps are a stage-2")):
        with pytest.raises(train.TrainError, match=msg):
            train.train(str(data / "data"), str(tmp_path / "bad"), bad.stage, tal_run=stage1[0], cfg=bad,
                        show_progress=False)
        assert not (tmp_path / "bad").exists()


def test_stage1_init_continues_from_a_checkpoint(data, stage1, tmp_path):
    # Start from the stage-1 checkpoint with every stage-1 weight shifted by INIT_SHIFT (20
    # first steps away from where it was). Adam's first update moves each weight by at most the step's
    # learning rate (|m / sqrt(v)| = 1 after bias correction), so one step later each weight
    # is within that of the shifted one; everything else stays exactly as it was.
    c = ckpt.load(stage1[1]["checkpoint"])
    shifted = {**c.variables, "params": {k: jax.tree_util.tree_map(lambda x: np.asarray(x) + INIT_SHIFT, v)
                                         if k in tal.STAGE1 else v for k, v in c.variables["params"].items()}}
    ckpt.save(tmp_path / "shifted.msgpack", c.config, shifted, c.meta)
    cfg = dataclasses.replace(SMALL1, max_steps=1)
    r = train.train(str(data / "data"), str(tmp_path / "more"), "tal", cfg=cfg, show_progress=False,
                    init=str(tmp_path / "shifted.msgpack"))
    b = ckpt.load(r["checkpoint"])
    lr0 = cfg.lr / cfg.warmup_steps                              # optim.warmup_cosine at step 0
    for name in shifted["params"]:
        for x, y in zip(jax.tree_util.tree_leaves(shifted["params"][name]),
                        jax.tree_util.tree_leaves(b.variables["params"][name])):
            if name in tal.STAGE1:
                assert np.max(np.abs(np.asarray(y) - np.asarray(x))) <= lr0 * (1 + ADAM_STEP_SLACK), name
            else:
                assert np.array_equal(x, y), name
    assert b.meta["init"]["checkpoint"] == str(tmp_path / "shifted.msgpack")
    for kw, msg in (({"stage": "kd", "tal_run": stage1[0]}, "init starts a new stage-1 run"),
                    ({"stage": "tal", "resume": True}, "init starts a new stage-1 run")):
        with pytest.raises(train.TrainError, match=msg):
            train.train(str(data / "data"), str(tmp_path / "bad"), cfg=cfg if kw["stage"] == "tal" else SMALL2,
                        show_progress=False, init=stage1[1]["checkpoint"], **kw)
        assert not (tmp_path / "bad").exists()


def test_huber_matches_its_definition():
    e = np.linspace(-3, 3, 61)
    ref = np.where(np.abs(e) <= 1.0, 0.5 * e ** 2, np.abs(e) - 0.5)
    assert np.allclose(np.asarray(train.huber(e)), ref, atol=1e-6)
    g = np.asarray(jax.vmap(jax.grad(train.huber))(jax.numpy.asarray(e)))
    assert np.allclose(g, np.clip(e, -1, 1), atol=1e-6)   # slope capped at delta: robust to outliers


def test_cli_export_rejects_a_non_checkpoint(tmp_path, capsys):
    from taljax import cli

    (tmp_path / "junk.msgpack").write_bytes(b"\x00junk")
    assert cli.main(["model", "export", str(tmp_path / "junk.msgpack"), str(tmp_path / "out.msgpack")]) == 2
    err = capsys.readouterr().err.strip()
    assert "not a taljax checkpoint" in err and "\n" not in err
    assert not (tmp_path / "out.msgpack").exists()               # nothing half-written
