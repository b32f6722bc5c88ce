"""Nothing lost, nothing silent: training refuses to replace a run unless asked, never writes
where its inputs are, resumes only what it was asked to resume, and checkpoints inside an
epoch so an interrupt loses at most ``checkpoint_every`` steps and resumes exactly."""

import contextlib
import dataclasses
import json
import os
import shutil

import jax
import numpy as np
import pytest

from taljax import checkpoint as ckpt
from taljax import train

SMALL1 = train.TrainConfig(stage="tal", epochs=1, max_steps=6, maps_per_batch=4, warmup_steps=2, lr=2e-3)
SMALL2 = train.TrainConfig(stage="kd", epochs=1, max_steps=6, batch_size=32, warmup_steps=2, lr=2e-3)
# Saves this often inside the interrupted runs: two checkpoints before the interrupt.
EVERY = 2


@pytest.fixture(scope="module")
def data(small_data):
    return str(small_data / "data")


@pytest.fixture(scope="module")
def run1(small_data, data):
    """An uninterrupted 6-step stage-1 run (default checkpoint_every: no save inside it)."""
    out = str(small_data / "safety_run1")
    train.train(data, out, "tal", cfg=SMALL1, show_progress=False)
    return out


def _bytes(run):
    return {f: open(os.path.join(run, f), "rb").read() for f in sorted(os.listdir(run))}


def _copy(run, dst):
    shutil.copytree(run, dst)
    return str(dst)


def _interrupt_at(m, call):
    """Make the ``call``-th train_step of the next run raise KeyboardInterrupt (Ctrl-C in a step)."""
    real, n = train.train_step, [0]

    def step(*a):
        n[0] += 1
        if n[0] == call:
            raise KeyboardInterrupt
        return real(*a)

    m.setattr(train, "train_step", step)


def test_a_run_is_not_replaced_without_asking(data, run1, tmp_path):
    before = _bytes(run1)
    with pytest.raises(train.TrainError) as e:
        train.train(data, run1, "tal", cfg=SMALL1, show_progress=False)
    assert str(e.value) == (f"{run1} already holds a run (checkpoint.msgpack, metrics.json, 6 steps); "
                            f"use --resume to continue it or --overwrite to replace it")
    with pytest.raises(train.TrainError, match=r"already holds a run \(checkpoint.msgpack, metrics.json, 6 steps\); "
                                               r"use --overwrite to replace it$"):
        train.train_baseline("wmvct", data, run1, show_progress=False)
    only_metrics = tmp_path / "m"
    only_metrics.mkdir()
    shutil.copy(os.path.join(run1, "metrics.json"), only_metrics)
    with pytest.raises(train.TrainError, match=r"already holds a run \(metrics.json, 6 steps\)"):
        train.train(data, str(only_metrics), "tal", cfg=SMALL1, show_progress=False)
    assert _bytes(run1) == before


def test_overwrite_keeps_the_old_run_until_the_first_checkpoint_and_leaves_no_stale_metrics(data, run1, tmp_path,
                                                                                          monkeypatch):
    old = _copy(run1, tmp_path / "old")
    (tmp_path / "old" / ".checkpoint.msgpack.x1.partial").write_bytes(b"left by a killed writer")
    before = _bytes(old)
    cfg = dataclasses.replace(SMALL1, max_steps=3, checkpoint_every=1)
    with monkeypatch.context() as m:                       # Ctrl-C in the first step: old run as it was
        _interrupt_at(m, 1)
        with pytest.raises(KeyboardInterrupt):
            train.train(data, old, "tal", cfg=cfg, overwrite=True, show_progress=False)
    assert _bytes(old) == before
    with monkeypatch.context() as m:                       # Ctrl-C in step 3, after checkpoints at 1 and 2
        _interrupt_at(m, 3)
        with pytest.raises(KeyboardInterrupt):
            train.train(data, old, "tal", cfg=cfg, overwrite=True, show_progress=False)
    assert sorted(os.listdir(old)) == ["checkpoint.msgpack"]     # no old metrics, no temporary files
    assert ckpt.load(old).meta["steps"] == 2 and ckpt.load(old).meta["history"] == []
    # Ctrl-C right after the first checkpoint is renamed into place: the old metrics go all the same.
    old = _copy(run1, tmp_path / "old2")
    real = ckpt.atomic_file

    @contextlib.contextmanager
    def commit_then_interrupt(path, mode="wb"):
        with real(path, mode) as f:
            yield f
        raise KeyboardInterrupt

    with monkeypatch.context() as m:
        m.setattr(ckpt, "atomic_file", commit_then_interrupt)
        with pytest.raises(KeyboardInterrupt):
            train.train(data, old, "tal", cfg=cfg, overwrite=True, show_progress=False)
    assert sorted(os.listdir(old)) == ["checkpoint.msgpack"] and ckpt.load(old).meta["steps"] == 1


def test_overwrite_replaces_only_a_run_directory(data, run1, tmp_path):
    d = tmp_path / "home"
    d.mkdir()
    (d / "precious.txt").write_text("keep me")
    for with_run in (False, True):
        if with_run:
            shutil.copy(os.path.join(run1, "checkpoint.msgpack"), d)
        for call in (lambda: train.train(str(data), str(d), "tal", cfg=SMALL1, overwrite=True, show_progress=False),
                     lambda: train.train_baseline("wmvct", data, str(d), overwrite=True, show_progress=False)):
            with pytest.raises(train.TrainError) as e:
                call()
            assert str(e.value) == (f"--overwrite: {d} holds other files than a run's (precious.txt); "
                                    f"only a run directory is replaced")
    assert (d / "precious.txt").read_text() == "keep me"
    assert sorted(os.listdir(d)) == ["checkpoint.msgpack", "precious.txt"]


def test_an_output_that_is_an_input_is_refused(data, run1, small_data, tmp_path):
    before = _bytes(run1)
    ck = os.path.join(run1, "checkpoint.msgpack")
    for kw, msg in ((dict(stage="kd", tal_run=run1, cfg=SMALL2),
                     f"--out {run1} is the stage-1 run --tal {run1}; write stage 2 elsewhere"),
                    (dict(stage="kd", tal_run=ck, cfg=SMALL2),
                     f"--out {run1} contains the stage-1 run --tal {ck}; write stage 2 elsewhere"),
                    (dict(stage="tal", init=run1, cfg=SMALL1),
                     f"--out {run1} is the run --init {run1}; write the new run elsewhere")):
        for overwrite in (False, True):
            with pytest.raises(train.TrainError) as e:
                train.train(data, run1, overwrite=overwrite, show_progress=False, **kw)
            assert str(e.value) == msg
    with pytest.raises(train.TrainError, match="is the stage-1 run --tal"):   # a resume too
        train.train(data, run1, "kd", tal_run=run1, cfg=SMALL2, resume=True, show_progress=False)
    assert _bytes(run1) == before
    # The data set: out that contains it or is it.
    parent = str(small_data)
    for out, how in ((parent, "contains"), (data, "is")):
        msg = f"--out {out} {how} the data set --data {data}; write the run elsewhere"
        with pytest.raises(train.TrainError) as e:
            train.train(data, out, "tal", cfg=SMALL1, overwrite=True, show_progress=False)
        assert str(e.value) == msg
        with pytest.raises(train.TrainError) as e:
            train.train_baseline("wmvct", data, out, overwrite=True, show_progress=False)
        assert str(e.value) == msg
    assert not os.path.exists(os.path.join(parent, "checkpoint.msgpack"))
    assert not os.path.exists(os.path.join(data, "checkpoint.msgpack"))
    # A link to the run is the run.
    os.symlink(run1, tmp_path / "link")
    with pytest.raises(train.TrainError, match="is the stage-1 run"):
        train.train(data, str(tmp_path / "link"), "kd", tal_run=run1, cfg=SMALL2, overwrite=True,
                    show_progress=False)


def test_an_output_that_is_a_file_is_refused(data, tmp_path):
    f = tmp_path / "notes.txt"
    f.write_text("x")
    for call in (lambda o: train.train(data, o, "tal", cfg=SMALL1, show_progress=False),
                 lambda o: train.train(data, o, "tal", cfg=SMALL1, overwrite=True, show_progress=False),
                 lambda o: train.train_baseline("bc", data, o, show_progress=False)):
        with pytest.raises(train.TrainError) as e:
            call(str(f))
        assert str(e.value) == f"--out {f} exists and is not a directory"
    assert f.read_text() == "x"
    with pytest.raises(train.TrainError, match=f"cannot create --out {f}/run: {f} is not a directory$"):
        train.train(data, str(f / "run"), "tal", cfg=SMALL1, show_progress=False)


def test_resume_refuses_other_settings_or_data(data, run1, tmp_path):
    before = _bytes(run1)
    with pytest.raises(train.TrainError) as e:
        train.train(data, run1, "tal", cfg=dataclasses.replace(SMALL1, epochs=2), resume=True, show_progress=False)
    assert str(e.value) == f"--resume: {run1} was trained with epochs=1; this call asks epochs=2"
    with pytest.raises(train.TrainError) as e:
        train.train(data, run1, "tal", cfg=dataclasses.replace(SMALL1, lr=1e-3, seed=3), resume=True,
                    show_progress=False)
    assert str(e.value) == f"--resume: {run1} was trained with lr=0.002, seed=0; this call asks lr=0.001, seed=3"
    with pytest.raises(train.TrainError, match="was trained with preset='fast'; this call asks preset='reference'$"):
        train.train(data, run1, "tal", preset="reference", cfg=SMALL1, resume=True, show_progress=False)
    # Other data: another path (a copy), or other sources under the same path.
    copy = _copy(data, tmp_path / "data_copy")
    with pytest.raises(train.TrainError) as e:
        train.train(copy, run1, "tal", cfg=SMALL1, resume=True, show_progress=False)
    assert str(e.value) == (f"--resume: {run1} was trained with data={os.path.abspath(data)}; "
                            f"this call asks data={os.path.abspath(copy)}")
    c = ckpt.load(run1)
    other = str(tmp_path / "other_sources")
    ckpt.save(os.path.join(other, "checkpoint.msgpack"), c.config, c.variables,
              {**c.meta, "provenance": {**c.meta["provenance"], "sources": ["ab" * 32]}}, c.train_state)
    with open(os.path.join(data, "manifest.json")) as f:
        asked = ", ".join(s["sha256"][:8] for s in json.load(f)["sources"][:3])
    with pytest.raises(train.TrainError) as e:
        train.train(data, other, "tal", cfg=SMALL1, resume=True, show_progress=False)
    assert str(e.value).endswith(f"was trained with data sources=[abababab]; this call asks data sources=[{asked}]")
    # Stage 2: another stage-1 run than the one it was trained from.
    kd = str(tmp_path / "kd")
    ckpt.save(os.path.join(kd, "checkpoint.msgpack"), c.config, c.variables,
              {**c.meta, "stage": "kd", "train_config": dataclasses.asdict(SMALL2),
               "tal_run": "/elsewhere/checkpoint.msgpack"}, c.train_state)
    ck = os.path.realpath(os.path.join(run1, "checkpoint.msgpack"))
    with pytest.raises(train.TrainError) as e:
        train.train(data, kd, "kd", tal_run=run1, cfg=SMALL2, resume=True, show_progress=False)
    assert str(e.value) == f"--resume: {kd} was trained with tal=/elsewhere/checkpoint.msgpack; this call asks tal={ck}"
    # Stopping before where the run already is; resume and overwrite at once; no run to resume.
    with pytest.raises(train.TrainError) as e:
        train.train(data, run1, "tal", cfg=dataclasses.replace(SMALL1, max_steps=3), resume=True,
                    show_progress=False)
    assert str(e.value) == f"--resume: {run1} is at step 6, past this call's last step 3 (--max-steps 3)"
    with pytest.raises(train.TrainError, match="--resume continues the run in --out and --overwrite replaces it; "
                                               "choose one"):
        train.train(data, run1, "tal", cfg=SMALL1, resume=True, overwrite=True, show_progress=False)
    with pytest.raises(train.TrainError, match=f"--resume: no checkpoint in {tmp_path}/none$"):
        train.train(data, str(tmp_path / "none"), "tal", cfg=SMALL1, resume=True, show_progress=False)
    assert _bytes(run1) == before


def test_resume_of_a_complete_run_changes_nothing(data, run1, monkeypatch):
    before = _bytes(run1)
    stored = json.loads(before["metrics.json"])
    assert train.recorded_config(run1) == SMALL1
    for cfg in (SMALL1, dataclasses.replace(SMALL1, checkpoint_every=5)):   # how often to save may change
        r = train.train(data, run1, "tal", cfg=cfg, resume=True, show_progress=False)
        assert r == {**stored, "already_complete": True}
        assert r["test"]["stage1"]["patch_rmse_m"] > 0 and r["steps"] == 6
    assert _bytes(run1) == before
    # No cfg: the run's settings to the end of its schedule (123 steps), so it trains on.
    with monkeypatch.context() as m:
        _interrupt_at(m, 1)
        with pytest.raises(KeyboardInterrupt):
            train.train(data, run1, "tal", resume=True, show_progress=False)
    assert _bytes(run1) == before                               # interrupted before its first checkpoint


def test_checkpoints_inside_an_epoch_and_an_interrupted_run_resumes_exactly(data, run1, tmp_path, monkeypatch):
    cut = str(tmp_path / "cut")
    cfg = dataclasses.replace(SMALL1, checkpoint_every=EVERY)
    # Ctrl-C in step 6 of the 123-step epoch: checkpoints at steps 2 and 4, none evaluated.
    with monkeypatch.context() as m:
        _interrupt_at(m, 6)
        with pytest.raises(KeyboardInterrupt):
            train.train(data, cut, "tal", cfg=cfg, show_progress=False)
    assert sorted(os.listdir(cut)) == ["checkpoint.msgpack"]    # no temporary files, no metrics
    c = ckpt.load(cut)
    assert c.meta["steps"] == 4 and int(c.train_state["count"]) == 4
    assert c.meta["history"] == [] and "stage1" not in c.meta
    r = train.train(data, cut, "tal", cfg=cfg, resume=True, show_progress=False)
    assert r["steps"] == 6 and "already_complete" not in r
    a, b = ckpt.load(run1), ckpt.load(cut)
    leaves = [jax.tree_util.tree_leaves(x) for x in (a.variables, a.train_state, b.variables, b.train_state)]
    assert len(leaves[0]) == len(leaves[2]) and len(leaves[1]) == len(leaves[3])
    assert all(np.array_equal(x, y) for x, y in zip(leaves[0] + leaves[1], leaves[2] + leaves[3]))   # bitwise
    for m_ in (a.meta, b.meta):
        m_["train_config"].pop("checkpoint_every")
    assert a.meta == b.meta                                     # history, test metrics, provenance
    with open(os.path.join(cut, "metrics.json")) as f:
        got = json.load(f)
    with open(os.path.join(run1, "metrics.json")) as f:
        assert {**got, "checkpoint": None} == {**json.load(f), "checkpoint": None}


def test_checkpoint_every_must_be_positive(data, tmp_path):
    with pytest.raises(train.TrainError, match="checkpoint every must be >= 1 steps, got 0"):
        train.train(data, str(tmp_path / "x"), "tal", cfg=dataclasses.replace(SMALL1, checkpoint_every=0),
                    show_progress=False)
    assert not (tmp_path / "x").exists()


def test_a_baseline_overwrites_a_run_whole(data, run1, tmp_path):
    old = _copy(run1, tmp_path / "old")
    (tmp_path / "old" / ".metrics.json.x1.partial").write_text("left by a killed writer")
    cfg = train.BaselineConfig(epochs=1, batch_size=256, warmup_steps=2)
    r = train.train_baseline("bc", data, old, cfg, show_progress=False, overwrite=True)
    assert sorted(os.listdir(old)) == ["checkpoint.msgpack", "metrics.json"]
    assert ckpt.load(old).kind == "bc" and ckpt.load(old).meta["steps"] == r["steps"]
    with open(os.path.join(old, "metrics.json")) as f:
        assert json.load(f) == r and r["stage"] == "bc"
