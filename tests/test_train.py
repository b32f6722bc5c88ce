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
runs = [train.train(sys.argv[1], f"{sys.argv[2]}/dev{n}", "tal", cfg=cfg, show_progress=False, devices=n)
        for n in (1, 2)]
print(json.dumps({"devices": [r["devices"] for r in runs]}))
"""


# Stage 1: both stages go through the same sharded train_step, and stage 1 is the one with
# BatchNorm statistics that must be reduced across devices. One process with two simulated
# devices trains on one and then on both, so the model is initialised (slow, op by op) in
# one process only.
def test_two_devices_match_one(data, tmp_path):
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
    p = subprocess.run([sys.executable, "-c", _DEVICE_SCRIPT, str(data / "data"), str(tmp_path)],
                       capture_output=True, text=True, env=env, timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    assert json.loads(p.stdout.strip().splitlines()[-1])["devices"] == [1, 2]
    one, two = (_params(str(tmp_path / f"dev{n}" / "checkpoint.msgpack")) for n in (1, 2))
    for x, y in zip(one, two):
        assert np.allclose(x, y, rtol=DEVICE_TOL, atol=DEVICE_TOL)


def test_device_count_is_checked(data, tmp_path):
    n = len(jax.devices()) + 2
    with pytest.raises(train.TrainError, match=f"cannot train on {n} device"):
        train.train(str(data / "data"), str(tmp_path / "x"), "tal", cfg=SMALL1, show_progress=False, devices=n)
    assert not (tmp_path / "x").exists()                        # nothing written


def test_nan_loss_stops_and_keeps_the_last_good_checkpoint(data, stage1, tmp_path):
    out = str(tmp_path / "nan")
    train.train(str(data / "data"), out, "tal", cfg=dataclasses.replace(SMALL1, max_steps=2), show_progress=False)
    before = open(os.path.join(out, "checkpoint.msgpack"), "rb").read()
    explode = dataclasses.replace(SMALL1, lr=1e30, clip_norm=1e30, warmup_steps=0)
    with pytest.raises(train.TrainError, match="loss became .* the last good checkpoint is kept"):
        train.train(str(data / "data"), out, "tal", cfg=explode, show_progress=False)
    assert open(os.path.join(out, "checkpoint.msgpack"), "rb").read() == before


def test_checkpoint_validation(stage1, tmp_path):
    path = stage1[1]["checkpoint"]
    c = ckpt.load(path)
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
