"""Behaviour cloning that drives (:mod:`taljax.models.bc`): the bins head's arithmetic,
a policy that commits to one of two demonstrated modes where the mean head averages them,
a policy that runs from what the robot observes alone, the teacher's labels recorded in
trial bags and read back as demonstrations (DAgger), and bad data refused in one line."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from taljax import dataset as D
from taljax import navigate, planners, terrain, train
from taljax.dataset.trials import trial_events
from taljax.models import bc
from taljax.planners import NavObservation
from taljax.train import batches as B
from taljax.train import config as tc
from taljax.train import losses
from taljax.trial_outputs import TrialOutputs

from _experiments import load

# float32 products of bin values and weights that sum to one.
BIN_TOL = 1e-6
# The two demonstrated steering modes of the bimodal set, and how close a committed command
# must come to one of them: 0.1 of the 0.8 between either and their mean.
MODE = 0.7
COMMIT_TOL = 0.1
SEED = 1000
LABEL_SEED = 7000      # the labelled trials' layouts: training layouts, outside every declared test range
CFG = navigate.TrialConfig(time_limit_s=4.0)        # short, rule-based teacher: seconds a trial


def test_bc_heads_are_the_train_configs():
    assert bc.HEADS == tc.BC_HEADS


def test_two_hot_targets_expect_the_command_and_decoding_picks_one_mode():
    n = 21
    u = jnp.array([-1.0, -0.93, -0.5, 0.0, 0.3333, 0.97, 1.0])
    t = bc.two_hot(u, n)
    np.testing.assert_allclose(t.sum(-1), 1.0, atol=BIN_TOL)
    np.testing.assert_allclose(t @ bc.bin_values(n), u, atol=BIN_TOL)
    assert int(jnp.max(jnp.sum(t > 0, -1))) <= 2
    # A one-hot distribution decodes to its bin, even at the edges (a bin counted once).
    for k in (0, 7, n - 1):
        logits = jnp.full(n, -30.0).at[k].set(0.0)
        assert float(bc.decode_bins(logits)) == pytest.approx(float(bc.bin_values(n)[k]), abs=BIN_TOL)
    # Two equal modes at +-0.7: one of them, never their mean 0 (the mean head's answer).
    v = bc.bin_values(n)
    logits = jnp.where(jnp.isclose(jnp.abs(v), MODE, atol=1e-4), 0.0, -30.0)
    assert abs(abs(float(bc.decode_bins(logits))) - MODE) < BIN_TOL
    # Neighbours refine within a bin: weights 0.5 / 0.5 on bins 10 and 11 decode to their midpoint.
    two = jnp.full(n, -30.0).at[10].set(0.0).at[11].set(0.0)
    assert float(bc.decode_bins(two)) == pytest.approx(float(0.5 * (v[10] + v[11])), abs=BIN_TOL)


def _rock_ahead_features(model, n: int, rng) -> np.ndarray:
    """``n`` policy inputs of a robot facing a 0.25 m rock 0.6 m ahead on its line, goal 2 m
    beyond it, with small jitter of pose and motion (the same situation each time)."""
    c = model.config
    xs = (np.arange(c.map_cells) - (c.map_cells - 1) / 2) * c.resolution
    gx, gy = np.meshgrid(xs, xs, indexing="ij")
    heights = 0.25 * np.exp(-((gx - 0.6) ** 2 + gy ** 2) / (2 * 0.12 ** 2))
    pose = np.zeros((n, 6))
    pose[:, :2] = rng.normal(0, 0.01, (n, 2))
    pose[:, 5] = rng.normal(0, 0.02, n)
    prev = np.zeros((n, 6))
    prev[:, 0] = 0.04 + rng.normal(0, 0.003, n)
    goal = np.tile([2.6, 0.0], (n, 1))
    f = jax.vmap(model.features, in_axes=(None, None, 0, 0, 0))
    return np.asarray(f(jnp.asarray(heights, jnp.float32), jnp.zeros(2), jnp.asarray(pose, jnp.float32),
                        jnp.asarray(prev, jnp.float32), jnp.asarray(goal, jnp.float32)))


def _fit(model, features, controls, steps: int = 400):
    """Train on the examples with the library's own step (Adam, full batch)."""
    from taljax.train import loop

    state, _ = loop.start_state(model.init(jax.random.PRNGKey(0))["params"], {})
    cfg = tc.BaselineConfig(lr=3e-3, warmup_steps=10, epochs=1)
    batch = {"features": jnp.asarray(features), "control": jnp.asarray(controls)}
    for _ in range(steps):
        state, m = losses.baseline_step(state, {}, batch, None, model, cfg, steps, loss=losses.bc_loss)
    assert np.isfinite(float(m["loss"]))
    return {"params": state.params}


def test_bins_policy_commits_to_one_side_where_the_mean_head_averages_them():
    """Half the demonstrations steer left round the rock, half right, at throttle 0.6: on
    fresh states of the same situation the bins policy steers to one side or the other
    (every command near +-0.7), the mean head steers at the rock (nearer the modes' mean 0
    than either mode: the failure the bins remedy)."""
    rng = np.random.default_rng(3)
    n = 256
    steer = np.where(np.arange(n) % 2 == 0, MODE, -MODE)
    controls = np.stack([np.full(n, 0.6), steer], -1).astype(np.float32)
    for head in ("bins", "mean"):
        model = bc.BCPolicy(bc.BCConfig(head=head))
        v = _fit(model, _rock_ahead_features(model, n, rng), controls)
        u = np.asarray(model.apply(v, jnp.asarray(_rock_ahead_features(model, 64, rng))))
        if head == "bins":
            assert np.all(np.abs(np.abs(u[:, 1]) - MODE) < COMMIT_TOL), u[:, 1]
        else:     # nearer the modes' mean than either mode, on every state
            assert np.all(np.abs(u[:, 1]) < MODE / 2), u[:, 1]
        np.testing.assert_allclose(u[:, 0], 0.6, atol=COMMIT_TOL)


def test_the_policy_runs_from_a_navigation_observation_alone():
    """``BehaviourCloning.act`` needs only a ``NavObservation`` (the map with unknown cells,
    odometry pose and increment, the goal): its command is ``bc_control`` of those."""
    model = bc.BCPolicy(bc.BCConfig(head="bins"))
    v = model.init(jax.random.PRNGKey(5))
    ter = terrain.course(SEED, "tricky")
    start, goal = navigate.start_and_goal(ter)
    heights = np.full((64, 64), np.nan, np.float32)
    heights[16:48, 16:48] = 0.05
    emap = terrain.ElevationMap(heights, 2.88 / 64, start[:2].copy(), 0.0)
    pose = np.array([start[0], start[1], 0.1, 0.02, -0.01, start[2]])
    obs = NavObservation(0.0, pose, np.array([0.03, 0, 0, 0, 0, 0.01]), emap, np.asarray(goal))
    p = planners.BehaviourCloning(model, v)
    p.reset(goal)
    u = p.act(obs)
    assert u.shape == (2,) and np.all(np.abs(u) <= 1.0)
    ref = planners.bc_control(model, v, jnp.asarray(planners.filled_map(emap, pose)), jnp.asarray(emap.center),
                              jnp.asarray(pose, jnp.float32), jnp.asarray(obs.prev_delta, jnp.float32),
                              jnp.asarray(goal, jnp.float32))
    np.testing.assert_allclose(u, np.asarray(ref), atol=BIN_TOL)


@pytest.fixture(scope="module")
def labelled(tmp_path_factory):
    """Open loop driving, the rule-based planner asked beside it and sending its command on
    half the ticks (beta 0.5): two trials' bags and their data set."""
    d = tmp_path_factory.mktemp("dagger")
    r = navigate.run_trials("ol", 2, LABEL_SEED, CFG, jobs=1, show_progress=False, teacher="rb", beta=0.5,
                            outputs=TrialOutputs(bags=str(d / "bags")))
    D.build([str(d / "bags")], str(d / "data"), cfg=D.DatasetConfig(block_s=2.0), show_progress=False)
    return d, r


def test_teacher_labels_round_trip_through_bags_and_the_data_set(labelled):
    """Every command has a label at its stamp: the rule-based planner's command on that
    observation. Each sent command is the label (the teacher drove) or open loop's constant
    command, about half each; the demonstrations read back are the labels, every tick of
    both trials however they ended."""
    d, r = labelled
    ds = D.Dataset.load(str(d / "data"))
    ev = trial_events(ds)
    assert len(ev) == 2 and all(e is not None and e.label_t.size for e in ev)
    for e, rec in zip(ev, r["trials"]):
        np.testing.assert_allclose(e.goal, rec["goal"], atol=1e-6)
        assert e.outcome == rec["outcome"]
        assert len(e.label_t) == rec["plans"]
    model = bc.BCPolicy(bc.BCConfig(head="bins"))
    ticks, goals, u = B.bc_demonstrations(model, ds.view("all"), "trials", ev)
    sent = np.asarray(ds.arrays["tick_control"])[ticks]
    assert len(ticks) == len(ds.view("all"))
    ol = planners.OpenLoop()
    taught = np.all(np.abs(sent - u) < 1e-5, axis=1)
    assert 0.25 < taught.mean() < 0.75
    own = sent[~taught]
    np.testing.assert_allclose(own, np.broadcast_to(own[0], own.shape), atol=1e-9)     # open loop's one command
    assert own[0][0] == pytest.approx(ol.throttle)
    np.testing.assert_allclose(goals, np.asarray(r["trials"][0]["goal"])[None].repeat(len(goals), 0), atol=1e-6)


def test_demonstrations_refused_in_one_line(small_data, labelled, tmp_path):
    """A recording has no goal-directed segments to learn ``trials`` from; trials that all
    failed without labels leave the filter empty; both refused in one line, naming why."""
    model = bc.BCPolicy(bc.BCConfig())
    rec = D.Dataset.load(str(small_data / "data"))
    with pytest.raises(train.TrainError, match="none of its .* source bags is a navigation trial") as e:
        B.bc_demonstrations(model, rec.train, "trials")
    assert "\n" not in str(e.value)
    d, _ = labelled
    ds = D.Dataset.load(str(d / "data"))
    unlabelled = [dataclasses_replace_labels(x) for x in trial_events(ds)]
    with pytest.raises(train.TrainError, match="of its 2 trial bags 0 reached the goal and none carries") as e:
        B.bc_demonstrations(model, ds.view("all"), "trials", unlabelled)
    assert "\n" not in str(e.value)
    with pytest.raises(train.TrainError, match="unknown demonstrations"):
        B.bc_demonstrations(model, ds.view("all"), "nope")
    with pytest.raises(train.TrainError, match="unknown policy head"):
        tc.BaselineConfig(bc_head="mixture").validate()


def dataclasses_replace_labels(e):
    import dataclasses

    return dataclasses.replace(e, label_t=np.zeros(0), label_u=np.zeros((0, 2)))


def test_train_bc_on_trials_and_its_refusals_from_the_command_line(small_data, labelled, tmp_path):
    """``taljax train bc --head bins --demos trials`` trains on the labels; ``--demos trials``
    on a recording, ``navigate --teacher`` without ``--bags``, a teacher that needs a
    checkpoint and ``--beta`` without a teacher exit 2 with one line."""
    d, _ = labelled
    run = [sys.executable, "-m", "taljax"]
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    out = tmp_path / "bc"
    p = subprocess.run(run + ["train", "bc", "--data", str(d / "data"), "--out", str(out), "--head", "bins",
                              "--demos", "trials", "--epochs", "2", "--batch", "32", "--no-progress"],
                       capture_output=True, text=True, env=env)
    assert p.returncode == 0, p.stderr
    meta = json.loads((out / "metrics.json").read_text())
    assert meta["test"]["examples"] > 0
    from taljax import checkpoint as ckpt

    c = ckpt.load(str(out / "checkpoint.msgpack"), model="bc")
    assert c.config.head == "bins" and c.meta["train_config"]["bc_demos"] == "trials"
    bad = [(["train", "bc", "--data", str(small_data / "data"), "--out", str(tmp_path / "x"), "--demos", "trials"],
            "is a navigation trial"),
           (["navigate", "--planner", "ol", "--teacher", "rb", "--trials", "1"], "give --bags"),
           (["navigate", "--planner", "ol", "--teacher", "tal_reference", "--bags", str(tmp_path / "b")],
            "runs without a checkpoint"),
           (["navigate", "--planner", "ol", "--beta", "0.5", "--trials", "1"], "needs a teacher"),
           (["navigate", "--planner", "bc", "--teacher", "tal", "--samples", "100", "--bags", str(tmp_path / "b")],
            "would reach neither bc"),
           (["navigate", "--planner", "ol", "--teacher", "rb", "--mode", "realtime", "--bags", str(tmp_path / "b")],
            "labels lockstep trials only")]
    for args, msg in bad:
        p = subprocess.run(run + args, capture_output=True, text=True, env=env)
        assert p.returncode == 2 and msg in p.stderr and len(p.stderr.strip().splitlines()) == 1, (args, p.stderr)
    assert not (tmp_path / "x").exists() and not (tmp_path / "b").exists()


def test_a_teacher_needs_bags_and_its_model_file_is_part_of_the_journal_key(tmp_path):
    """Labels live only in bags: ``run_trials`` with a teacher and no bags folder is refused;
    the journal key counts the teacher, its beta and its shipped checkpoint's bytes."""
    from taljax import checkpoint as ckpt
    from taljax.journal import run_key

    with pytest.raises(navigate.NavigationError, match="kept in the trial bags"):
        navigate.run_trials("ol", 1, LABEL_SEED, CFG, jobs=1, show_progress=False, teacher="rb")
    assert planners.shipped_checkpoint("tal") == ckpt.default_path("tal_fast")
    assert planners.shipped_checkpoint("rb") is None and planners.shipped_checkpoint("tal_reference") is None
    other = tmp_path / "other.msgpack"
    other.write_bytes(b"not the shipped model")
    keys = {run_key("bc", CFG, teacher=t) for t in (None, ("tal", 0.0, planners.shipped_checkpoint("tal")),
                                                    ("tal", 0.5, planners.shipped_checkpoint("tal")),
                                                    ("tal", 0.0, str(other)))}
    assert len(keys) == 4


def test_relabel_drives_the_actor_or_the_teacher_and_labels_every_tick():
    """beta 0: the actor's command every tick; beta 1: the teacher's; the label is always
    the teacher's; a bad beta is refused."""
    ter = terrain.course(SEED, "tricky")
    start, goal = navigate.start_and_goal(ter)
    emap = terrain.ElevationMap(np.zeros((64, 64), np.float32), 2.88 / 64, start[:2].copy(), 0.0)
    obs = NavObservation(0.0, np.array([*start[:2], 0.06, 0.3, 0.0, start[2]]), np.zeros(6), emap, goal)
    rb = planners.RuleBased()
    rb.reset(goal)
    want = rb.act(obs)
    for beta, expect in ((0.0, "actor"), (1.0, "teacher")):
        p = planners.Relabel(planners.OpenLoop(), planners.RuleBased(), beta)
        p.reset(goal, 0)
        u = p.act(obs)
        np.testing.assert_allclose(p.last_label, want)
        ol = planners.OpenLoop()
        ol.reset(goal, 0)
        np.testing.assert_allclose(u, want if expect == "teacher" else ol.act(obs))
    with pytest.raises(ValueError, match="probability"):
        planners.Relabel(planners.OpenLoop(), planners.RuleBased(), 1.5)


@pytest.mark.parametrize("extra, msg", [
    (["--rounds", "0"], "--rounds must be at least 1"),
    (["--teacher", "bc"], "choose a shipped MPPI planner"),
    (["--train-seeds", "1:100"], "overlap: validate on layouts no round drove"),
    (["--train-seeds", "990:1200"], "overlap the declared test layouts 1000:1039"),
    (["--val-seeds", "2100:2110"], "overlap the declared test layouts 2000:2199"),
    (["--rounds", "30", "--trials", "40"], "training layouts; --train-seeds 6000:6999 holds 1000"),
    (["--courses", "tricky,muddy"], "--courses tricky,muddy"),
    (["--beta", "2"], "--beta in [0, 1]"),
    (["--time-limit", "0"], "--time-limit positive"),
    (["--batch", "0"], "--batch and --max-steps must be at least 1"),
])
def test_dagger_loop_refuses_bad_settings_in_one_line_before_any_work(tmp_path, capsys, extra, msg):
    demos = tmp_path / "demos"
    demos.mkdir()
    out = tmp_path / "out"
    rc = load("bc_dagger").main(["--demos", str(demos), "--out", str(out), *extra])
    err = capsys.readouterr().err
    assert rc == 2 and msg in err and len(err.strip().splitlines()) == 1, err
    assert not out.exists()


def test_dagger_loop_refuses_a_missing_demonstrations_folder(tmp_path, capsys):
    rc = load("bc_dagger").main(["--demos", str(tmp_path / "nope"), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert rc == 2 and "not a folder of trial bags" in err and not (tmp_path / "out").exists()


def test_dagger_loop_refuses_demonstrations_driven_on_validation_or_test_layouts(labelled, tmp_path, capsys):
    """The trial bags name their layouts: demonstrations on the validation layouts (or a
    declared test range, as navigate's default seed 1000 would give) are refused in one line."""
    d, _ = labelled
    rc = load("bc_dagger").main(["--demos", str(d / "bags"), "--val-seeds", f"{LABEL_SEED}:{LABEL_SEED + 1}",
                                 "--train-seeds", "8000:8999", "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert rc == 2 and f"was driven on layout {LABEL_SEED}" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "out").exists()


def test_trial_events_refuse_a_source_bag_gone_or_changed(labelled, tmp_path):
    """The events come from the source bags: one changed since the build (a byte more) or
    gone is refused in one line, naming the bag."""
    import shutil

    d, _ = labelled
    shutil.copytree(d / "bags", tmp_path / "bags")
    D.build([str(tmp_path / "bags")], str(tmp_path / "data"), cfg=D.DatasetConfig(block_s=2.0), show_progress=False)
    ds = D.Dataset.load(str(tmp_path / "data"))
    first = ds.manifest["sources"][0]["path"]
    with open(first, "ab") as f:
        f.write(b"\0")
    with pytest.raises(D.DatasetError, match="not the bag .* was built from") as e:
        trial_events(ds)
    assert first in str(e.value) and "\n" not in str(e.value)
    os.remove(first)
    with pytest.raises(D.DatasetError, match="is gone"):
        trial_events(ds)


def test_diagnosis_compares_the_policy_with_the_teacher_on_the_same_states(labelled, tmp_path):
    """``experiments/bc_diagnosis.py`` on the labelled trials: the teacher's statistics are
    the labels' (read independently from the events), the policy's are its commands on the
    same features, and it writes its JSON, table and plot."""
    import dataclasses

    d, _ = labelled
    run = tmp_path / "bc"
    cfg = dataclasses.replace(tc.BaselineConfig(bc_head="bins", bc_demos="trials", batch_size=32), max_steps=3)
    train.train_baseline("bc", str(d / "data"), str(run), cfg, show_progress=False)
    out = tmp_path / "diag"
    mod = load("bc_diagnosis")
    ck = str(run / "checkpoint.msgpack")
    assert mod.main(["--data", str(d / "data"), "--recording", str(d / "data"), "--checkpoint", ck,
                     "--out", str(out)]) == 0
    res = json.loads((out / "diagnosis.json").read_text())["results"][0]
    ds = D.Dataset.load(str(d / "data"))
    ev = trial_events(ds)
    ticks = np.asarray(ds.arrays["trans_tick"])[ds.view("all").transitions]
    labels = np.concatenate([e.labels_at(np.asarray(ds.arrays["tick_time"])[ticks][np.asarray(ds.arrays["tick_bag"])
                                                                                   [ticks] == i], 0.5)[0]
                             for i, e in enumerate(ev)])
    assert res["ticks"] == len(labels)
    assert res["teacher"]["throttle"]["mean"] == pytest.approx(labels[:, 0].mean(), abs=BIN_TOL)
    assert 0.0 <= res["teacher_forward_policy_not"] <= 1.0 and set(res["input_use"]) == set(mod.GROUPS)
    assert res["demonstrations"]["kind"] == "trials" and res["outcomes"] == {"timeout": 2}
    assert (out / "diagnosis.png").stat().st_size > 0 and "| " in (out / "diagnosis.md").read_text()
    assert mod.main(["--data", str(d / "data"), "--recording", str(d / "data"), "--checkpoint", ck, ck,
                     "--out", str(out)]) == 2


def test_dagger_rounds_aggregate_labels_and_an_interrupted_loop_redoes_no_finished_work(labelled, tmp_path,
                                                                                       monkeypatch, capsys):
    """Two rounds from labelled demonstrations, round 1's training interrupted: the rule and
    round 0 are in the JSON, round 1's drive (the policy with TAL-MPPI asked, beta 0.5) is
    kept as bags with labels; the rerun trains and validates round 1 only, on the
    demonstrations plus round 1's bags; other settings are refused."""
    d, _ = labelled
    mod = load("bc_dagger")
    out = tmp_path / "loop"
    argv = ["--demos", str(d / "bags"), "--courses", "tricky", "--train-seeds", "6000:6009", "--trials", "1",
            "--val-seeds", "1:1", "--time-limit", "2", "--epochs", "1", "--max-steps", "2", "--batch", "8",
            "--jobs", "1", "--rounds", "2", "--out", str(out), "--no-progress"]
    real_train, real_run_trial, trained, trials_run = train.train_baseline, navigate.run_trial, [], []
    monkeypatch.setattr(navigate, "run_trial", lambda *a, **k: trials_run.append(a[2]) or real_run_trial(*a, **k))

    def interrupted(kind, data, run, *a, **k):
        if "round_1" in run:
            raise KeyboardInterrupt
        trained.append(run)
        return real_train(kind, data, run, *a, **k)

    monkeypatch.setattr(train, "train_baseline", interrupted)
    assert mod.main(argv) == 130
    assert "finished work kept in" in capsys.readouterr().err
    res = json.loads((out / "bc_dagger.json").read_text())
    assert res["rule"] == mod.RULE and len(res["rounds"]) == 1 and res["chosen"] == 0
    r0 = res["rounds"][0]
    assert r0["train"]["sources"] == 2 and r0["train"]["steps"] == 2 and r0["validation"]["n_trials"] == 1
    assert trials_run == [1, 6000]                  # round 0's validation, round 1's drive
    bag = out / "round_1" / "bags" / "tricky" / "bc_6000.mcap"
    assert bag.is_file()
    from taljax.bag import read_events

    assert sum(e["event"] == "label" for _, e in read_events(str(bag))) > 0

    trials_run.clear()
    monkeypatch.setattr(train, "train_baseline",
                        lambda kind, data, run, *a, **k: trained.append(run) or real_train(kind, data, run, *a, **k))
    assert mod.main(argv) == 0
    again = json.loads((out / "bc_dagger.json").read_text())
    assert again["rounds"][0] == r0 and trials_run == [1]       # round 1's validation only
    r1 = again["rounds"][1]
    assert r1["drive"]["beta"] == 0.5 and r1["drive"]["seeds"] == [6000, 6000]
    assert r1["train"]["sources"] == r0["train"]["sources"] + 1
    assert [os.path.basename(os.path.dirname(t)) for t in trained] == ["round_0", "round_1"]
    assert mod.main([*argv, "--beta", "0.3"]) == 2
    assert "beta differ" in capsys.readouterr().err


def test_dagger_table_refuses_without_a_loop_and_bad_variants_in_one_line(labelled, tmp_path, capsys):
    """``--table`` needs a finished loop; a ``--variant`` must be NAME=CHECKPOINT of an
    existing file and name a row the table does not have yet (the teacher's included)."""
    d, _ = labelled
    mod = load("bc_dagger")
    out = tmp_path / "loop"
    argv = ["--demos", str(d / "bags"), "--courses", "tricky", "--train-seeds", "6000:6999", "--val-seeds", "1:1",
            "--out", str(out), "--table"]
    assert mod.main(argv) == 2
    assert "no loop in" in capsys.readouterr().err
    out.mkdir()
    settings = mod.check(mod._parser().parse_args(argv))
    ck = tmp_path / "ck.msgpack"
    ck.write_bytes(b"x")
    mod._save(str(out / "bc_dagger.json"), {**mod._load(str(out / "bc_dagger.json"), settings),
                                             "rounds": [{"validation": {"checkpoint": str(ck)}}], "chosen": 0})
    for variant, msg in ((f"x{ck}", "give NAME=CHECKPOINT"), (f"v={tmp_path / 'none'}", "give NAME=CHECKPOINT"),
                         (f"tal={ck}", "has a row 'tal' already"), (f"bc (chosen)={ck}", "has a row")):
        assert mod.main([*argv, "--variant", variant]) == 2
        err = capsys.readouterr().err
        assert msg in err and len(err.strip().splitlines()) == 1, err
    assert not (out / "table").exists()
