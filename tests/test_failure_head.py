"""TAL's failure head (issue 37, part 3): the labels and examples from trial events, by
hand; the AUC against a pairwise count; the head's batched, unbatched, folded and unfolded
forms as one function; the planner's term as exactly the head's probabilities; a head that
says the same everywhere changes no plan; checkpoints with and without a head; bad input
refused in one line."""

from __future__ import annotations

import dataclasses
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from taljax import checkpoint as ckpt
from taljax import mppi
from taljax.dataset.trials import TrialEvents
from taljax.models import tal as T
from taljax.planners import NAV_MPPI
from taljax.train import failure
from taljax.train.config import FailureConfig, TrainError

from _variables import drawn as _drawn

# float32 network arithmetic: the batched head regroups the same products.
F32_TOL = 1e-5
# A sample's total cost summed over 20 steps in float32, with and without the term: each
# addition rounds to half an ulp of the running sum, so the two totals' difference is the
# term's to within 20 ulps of the larger total, plus the head's own round-off (F32_TOL a
# probability) times the weight and the 20 steps.
COST_ULPS = 20
# The drawn head's second layer rescaled so that its logits over the plan's poses have
# this standard deviation about 0: probabilities spread over (0, 1), so that charging a
# step's old state instead of its new one would show.
SPREAD = 3.0
# The head's width in these tests (small: the wiring, not the capacity, is tested).
HIDDEN = 8


@pytest.fixture(scope="module")
def headed():
    m = T.TAL(dataclasses.replace(T.preset("fast"), failure_hidden=HIDDEN))
    return m, _drawn(m, seed=3)


def _map(seed=0):
    rng = np.random.default_rng(seed)
    return jnp.asarray(0.08 * rng.standard_normal((64, 64)), jnp.float32)


def test_auc_is_the_pairwise_count_with_ties_half():
    rng = np.random.default_rng(0)
    score = rng.integers(0, 6, 300).astype(float)         # many ties
    label = rng.random(300) < 0.3
    pairs = score[label][:, None] - score[~label][None, :]
    want = (np.sum(pairs > 0) + 0.5 * np.sum(pairs == 0)) / pairs.size
    assert failure.auc(score, label) == pytest.approx(want, abs=1e-12)
    assert failure.auc(score, np.zeros(300, bool)) is None           # one class: undefined


def _fake_ds():
    """Four bags of ticks at 10 Hz: stuck at 1.9 s, reached the goal, no outcome, rolled
    over at 0.9 s; one map per bag, centred at the bag's first pose."""
    n = [20, 10, 5, 10]
    bag = np.concatenate([np.full(k, i) for i, k in enumerate(n)])
    t = np.concatenate([0.1 * np.arange(k) for k in n])
    pose = np.zeros((len(bag), 6))
    pose[:, 0] = 0.1 * np.arange(len(bag))                 # 0.1 m a tick along x
    pose[:, 5] = 0.01 * np.arange(len(bag))
    first = np.r_[0, np.cumsum(n)[:-1]]
    arrays = {"tick_bag": bag, "tick_time": t, "tick_segment": np.zeros(len(bag), int),
              "tick_map": bag.copy(), "tick_split": np.zeros(len(bag), int), "tick_pose": pose,
              "map_center": pose[first, :2]}
    arrays["tick_split"][-1] = -1                          # a guard tick anchors nothing
    ds = types.SimpleNamespace(arrays=arrays, config=types.SimpleNamespace(map_length=2.88))
    empty = np.zeros(0)
    events = [TrialEvents(np.zeros(2), "stuck", empty, empty.reshape(0, 2), 1.9),
              TrialEvents(np.zeros(2), "success", empty, empty.reshape(0, 2), 0.9),
              TrialEvents(np.zeros(2), None, empty, empty.reshape(0, 2), None),
              TrialEvents(np.zeros(2), "rollover", empty, empty.reshape(0, 2), 0.9)]
    return ds, events


def test_labels_by_hand():
    ds, events = _fake_ds()
    y = failure.tick_labels(ds, events, within_s=0.3, stuck_window_s=1.0)
    # Stuck at 1.9 s after a 1.0 s window: stalled from 0.9 s, a failure within 0.3 s from 0.6 s.
    assert y[:20].tolist() == [0] * 6 + [1] * 14
    assert y[20:30].tolist() == [0] * 10                   # reached the goal
    assert y[30:35].tolist() == [-1] * 5                   # no outcome: left out
    assert y[35:45].tolist() == [0] * 6 + [1] * 4          # rolled over at 0.9 s: from 0.6 s
    # The approach alone: from each failure's start (stalled at 0.9 s, rolled at 0.9 s) left out.
    a = failure.tick_labels(ds, events, within_s=0.3, stuck_window_s=1.0, stalled=False)
    assert a[:20].tolist() == [0] * 6 + [1] * 3 + [-1] * 11
    assert a[35:45].tolist() == [0] * 6 + [1] * 3 + [-1]
    np.testing.assert_array_equal(a[20:35], y[20:35])
    # A bag that records its monitor's window (its start event) is labelled by it, not by the default.
    own = [dataclasses.replace(events[0], stuck_window_s=0.5)] + events[1:]
    z = failure.tick_labels(ds, own, within_s=0.3, stuck_window_s=1.0)
    assert z[:20].tolist() == [0] * 11 + [1] * 9               # stalled from 1.4 s: failing from 1.1 s
    np.testing.assert_array_equal(z[20:], y[20:])


@pytest.mark.parametrize("stalled", [True, False])
def test_examples_by_hand(stalled):
    ds, events = _fake_ds()
    a = ds.arrays
    a["tick_segment"][25:30] = 1                           # the goal bag's last ticks: a second segment
    a["tick_split"][40:44] = 1                             # the rollover bag's last ticks (but the guard) test
    y = failure.tick_labels(ds, events, within_s=0.3, stuck_window_s=1.0, stalled=stalled)
    cfg = FailureConfig(offsets=(0, 3), margin=0.15)
    ex = failure.examples(ds, y, cfg)
    # Each offset: the labelled anchors (not the guard) with a labelled tick that many later
    # in the same bag, whose pose lies within 1.44 - 0.15 m of the anchor map's centre (the
    # bags' poses run along x at 0.1 m a tick, so the later ticks of the 20-tick bag leave it).
    def want(k):
        return [i for i in range(45) if y[i] >= 0 and i != 44 and i + k < 45 and y[i + k] >= 0
                and a["tick_bag"][i + k] == a["tick_bag"][i] and a["tick_segment"][i + k] == a["tick_segment"][i]
                and a["tick_split"][i + k] == a["tick_split"][i]
                and abs(a["tick_pose"][i + k, 0] - a["map_center"][a["tick_map"][i], 0]) <= 1.44 - 0.15]

    for k in (0, 3):
        assert ex["anchor"][ex["offset"] == k].tolist() == want(k)
    if stalled:                                           # 1.3 m out is outside, 1.2 m inside
        assert 13 not in want(0) and 12 in want(0)
    assert 21 in want(3) and 22 not in want(3)            # 22 + 3 lies in the next segment
    assert 36 in want(3) and 37 not in want(3)            # 37 + 3 lies in the test split
    if not stalled:                                       # 6 + 3 is stalled (left out), in the same bag
        assert 5 in want(3) and 6 not in want(3)
    j = ex["anchor"] + ex["offset"]
    np.testing.assert_array_equal(ex["label"], y[j])
    np.testing.assert_array_equal(ex["map"], a["tick_map"][ex["anchor"]])
    np.testing.assert_allclose(ex["pose_map"][:, 0], a["tick_pose"][j, 0] - a["map_center"][ex["map"], 0], atol=1e-6)
    np.testing.assert_allclose(ex["pose_map"][:, 2], a["tick_pose"][j, 5], atol=1e-7)


def test_a_head_leaves_every_other_components_draw_and_adds_its_parameters():
    key = jax.random.PRNGKey(7)
    plain = T.TAL(T.preset("fast")).init(key)
    m = T.TAL(dataclasses.replace(T.preset("fast"), failure_hidden=HIDDEN))
    with_head = m.init(key)
    for name in plain["params"]:
        same = jax.tree_util.tree_map(lambda a, b: bool(jnp.array_equal(a, b)), plain["params"][name],
                                      with_head["params"][name])
        assert all(jax.tree_util.tree_leaves(same)), name
    counts, base = T.param_counts(with_head), T.param_counts(plain)
    assert counts["failure"] == 128 * HIDDEN + HIDDEN + HIDDEN + 1
    assert counts["total"] == base["total"] + counts["failure"] and "failure" not in base


def test_the_heads_forms_are_one_function(headed):
    """Batched on the folded map (the planner's), unbatched folded and unfolded, and the
    training form (features of the embedding, then the head) agree."""
    m, v = headed
    h, center = _map(1), jnp.array([0.3, -0.2])
    folded = m.embed_map(v, h, center)
    z_m = m.map_embedding(v, h[None])[0]
    unfolded = m.context(z_m[0], center)
    rng = np.random.default_rng(1)
    x = np.zeros((12, 7), np.float32)
    x[0], x[1], x[5] = center[0] + rng.uniform(-1, 1, 7), center[1] + rng.uniform(-1, 1, 7), rng.uniform(-3, 3, 7)
    x = jnp.asarray(x)
    aux, _ = m.rollout_inputs(v, folded, jnp.zeros((7, 4, 2)))
    batched = np.asarray(m.failure_batch(aux, x))
    one = np.asarray([m.failure(v, folded, x[:, k]) for k in range(7)])
    plain = np.asarray([m.failure(v, unfolded, x[:, k]) for k in range(7)])
    pm = jnp.stack([x[0] - center[0], x[1] - center[1], x[5]], axis=1)
    trained = np.asarray(jax.nn.sigmoid(m.failure_logit(v, m.failure_features(v, jnp.repeat(z_m, 7, 0), pm))))
    assert 0.0 < batched.min() and batched.max() < 1.0
    for other in (one, plain, trained):
        np.testing.assert_allclose(batched, other, atol=F32_TOL)


def _plan(m, v, weight, seed=0):
    cfg = dataclasses.replace(NAV_MPPI, failure_weight=weight)
    obs = mppi.observation(_map(2), np.zeros(2), np.array([0.0, 0.0, 0.05, 0.0, 0.0, 0.3]), np.array([3.0, 1.0]))
    return cfg, obs, mppi.plan(cfg, m, v, mppi.init_state(cfg, jax.random.PRNGKey(seed)), obs)


def test_the_planners_term_is_the_heads_probability_at_every_step(headed):
    """Same key, same samples: the costs with the term less those without are ``weight``
    times the head's probability summed over each sample's 20 predicted poses."""
    m, v0 = headed
    _, obs, (_, _, drawn_off) = _plan(m, v0, 0.0)
    pm = np.asarray(drawn_off.rollouts).reshape(-1, 6)[:, [0, 1, 5]] - np.r_[np.asarray(obs.center), 0.0]
    z_m = m.map_embedding(v0, obs.heights[None])[0]
    feat = m.failure_features(v0, jnp.repeat(z_m, len(pm), 0), jnp.asarray(pm, jnp.float32))
    f = v0["params"]["failure"]
    z = np.asarray(m.failure_logit(v0, feat)) - float(f["dense2"]["bias"][0])
    scale = SPREAD / z.std()
    v = {**v0, "params": {**v0["params"], "failure": {**f, "dense2": {
        "kernel": scale * f["dense2"]["kernel"], "bias": jnp.asarray([-scale * z.mean()], jnp.float32)}}}}
    _, obs, (_, _, off) = _plan(m, v, 0.0)
    _, _, (_, _, on) = _plan(m, v, 25.0)
    np.testing.assert_array_equal(np.asarray(off.controls), np.asarray(on.controls))
    ctx = m.embed_map(v, obs.heights, obs.center)
    poses = np.asarray(on.rollouts).reshape(-1, 6)                     # [K * H, 6]
    x = jnp.concatenate([jnp.asarray(poses), jnp.zeros_like(jnp.asarray(poses))], axis=1)
    p = np.asarray(jax.vmap(lambda s: m.failure(v, ctx, s))(x)).reshape(on.rollouts.shape[:2])
    assert p.min() < 0.2 and p.max() > 0.8                            # the head tells poses apart
    on_c, off_c = np.asarray(on.costs), np.asarray(off.costs)
    tol = COST_ULPS * np.spacing(np.maximum(np.abs(on_c), np.abs(off_c))) + 25.0 * 20 * F32_TOL
    err = np.abs((on_c - off_c) - 25.0 * p.sum(axis=1))
    assert np.all(err <= tol), float((err - tol).max())


def test_a_head_that_says_the_same_everywhere_changes_no_plan(headed):
    """A constant probability adds one constant to every sample's cost: MPPI's weights, so
    its control, are unchanged (to round-off); a weight of 0 is the planner without it."""
    m, v = headed
    flat = jax.tree_util.tree_map(lambda a: a, v)
    flat["params"] = {**v["params"], "failure": {**v["params"]["failure"],
                                                 "dense2": {"kernel": jnp.zeros((HIDDEN, 1)), "bias": jnp.ones(1)}}}
    _, _, (u0, _, _) = _plan(m, flat, 0.0)
    _, _, (u1, _, info) = _plan(m, flat, 40.0)
    np.testing.assert_allclose(np.asarray(u1), np.asarray(u0), atol=F32_TOL)
    base = T.TAL(T.preset("fast"))
    vb = {**v, "params": {k: p for k, p in v["params"].items() if k != "failure"}}
    _, _, (ub, _, _) = _plan(base, vb, 0.0)
    np.testing.assert_array_equal(np.asarray(ub), np.asarray(u0))


def test_a_checkpoint_with_a_head_round_trips_and_the_shipped_one_has_none(headed, tmp_path):
    m, v = headed
    path = tmp_path / "head.msgpack"
    ckpt.save(path, m.config, v, {"stage": "failure"})
    c = ckpt.load(path, model="tal", preset="fast")
    assert c.config.failure_hidden == HIDDEN
    same = jax.tree_util.tree_map(lambda a, b: bool(np.array_equal(np.asarray(a), np.asarray(b))), c.variables, v)
    assert all(jax.tree_util.tree_leaves(same))
    assert ckpt.load_default().config.failure_hidden == 0


def test_bad_settings_are_refused_in_one_line(headed, small_data, tmp_path):
    m, v = headed
    base = T.TAL(T.preset("fast"))
    obs = mppi.observation(_map(), np.zeros(2), np.zeros(6), np.array([3.0, 0.0]))
    cfg = dataclasses.replace(NAV_MPPI, failure_weight=10.0)
    with pytest.raises(ValueError, match="failure_weight is 10 but the tal model has no failure head") as e:
        mppi.plan(cfg, base, _drawn(base), mppi.init_state(cfg, jax.random.PRNGKey(0)), obs)
    assert "\n" not in str(e.value)
    with pytest.raises(ValueError, match="failure_weight"):
        dataclasses.replace(NAV_MPPI, failure_weight=-1.0).validate()
    with pytest.raises(ValueError, match="no failure head"):
        base.failure_logit(v, jnp.zeros((1, 128)))
    # A config with a head, variables without one (a headless checkpoint's): one line, also in a plan.
    headless = {**v, "params": {k: p for k, p in v["params"].items() if k != "failure"}}
    with pytest.raises(ValueError, match="hold no failure head") as e:
        m.failure_logit(headless, jnp.zeros((1, 128)))
    assert "\n" not in str(e.value)
    with pytest.raises(ValueError, match="no failure head"):
        mppi.plan(cfg, m, headless, mppi.init_state(cfg, jax.random.PRNGKey(0)), obs)
    with pytest.raises(ValueError, match="failure_hidden must be an integer >= 0"):
        dataclasses.replace(T.preset("fast"), failure_hidden=-2).validate()
    for bad, msg in (({"within_s": float("nan")}, "within"), ({"stuck_window_s": -1.0}, "stuck window"),
                     ({"offsets": ()}, "offsets"), ({"offsets": (0, -1)}, "offsets"),
                     ({"offsets": (0, 5, 5)}, "distinct"),
                     ({"offsets": (0, True)}, "offsets"), ({"hidden": 0}, "width"), ({"margin": -0.1}, "margin"),
                     ({"batch_size": 0}, "batch size must be >= 1, got 0"), ({"stalled": 1}, "stalled")):
        with pytest.raises(TrainError, match=msg):
            FailureConfig(**bad).validate()
    # A recording is not driving with outcomes: refused before any file is written.
    with pytest.raises(TrainError, match="no trial bags with an outcome") as e:
        failure.train_failure(str(small_data / "data"), str(tmp_path / "out"), ckpt.default_path(),
                              show_progress=False)
    assert "\n" not in str(e.value) and not (tmp_path / "out").exists()


# Short open-loop trials on hard layouts with a 1.5 s stuck window: most end stuck within
# 5 s (layouts 1000-1003: three stuck, one timed out), seconds for all four.
OL_TRIALS = dict(planner="ol", trials=4, seed=1000)


@pytest.fixture(scope="module")
def ol_trials(tmp_path_factory):
    from taljax import dataset as D
    from taljax import navigate
    from taljax.sim.driver import MonitorConfig
    from taljax.trial_outputs import TrialOutputs

    d = tmp_path_factory.mktemp("ol_trials")
    cfg = navigate.TrialConfig(time_limit_s=5.0, level="hard", monitor=MonitorConfig(stuck_window_s=1.5))
    r = navigate.run_trials(OL_TRIALS["planner"], OL_TRIALS["trials"], OL_TRIALS["seed"], cfg, jobs=1,
                            show_progress=False, outputs=TrialOutputs(bags=str(d / "bags")))
    D.build([str(d / "bags")], str(d / "data"), cfg=D.DatasetConfig(block_s=1.0), show_progress=False)
    return d, r


@pytest.fixture(scope="module")
def trained(ol_trials, tmp_path_factory):
    """``taljax train failure`` on the open-loop trials: ``(return code, run directory)``."""
    from taljax import cli

    d, _ = ol_trials
    out = tmp_path_factory.mktemp("trained") / "head"
    rc = cli.main(["train", "failure", "--data", str(d / "data"), "--tal", ckpt.default_path(), "--out", str(out),
                   "--stuck-window", "1.5", "--epochs", "30", "--batch", "64", "--hidden", str(HIDDEN),
                   "--no-progress"])
    return rc, out


def test_train_failure_from_the_command_line_on_trial_bags(ol_trials, trained):
    """``taljax train failure`` on trial bags: a checkpoint of the shipped TAL with the head
    (every other variable as it was), whose training examples it ranks (a head that learned
    nothing sits at 0.5), and that the planner takes with the term on."""
    from taljax.dataset import Dataset
    from taljax.dataset.trials import trial_events

    d, r = ol_trials
    outcomes = [t["outcome"] for t in r["trials"]]
    assert "stuck" in outcomes and set(outcomes) - {"stuck"}, outcomes
    # The bags say which stuck window their trials ran with (1.5 s here, not navigate's 5).
    assert [e.stuck_window_s for e in trial_events(Dataset.load(d / "data"))] == [1.5] * OL_TRIALS["trials"]
    rc, out = trained
    assert rc == 0
    c = ckpt.load(out / "checkpoint.msgpack", model="tal")
    assert c.config.failure_hidden == HIDDEN and c.meta["stage"] == "failure"
    shipped = ckpt.load_default()
    for name, p in shipped.variables["params"].items():
        same = jax.tree_util.tree_map(lambda a, b: bool(np.array_equal(np.asarray(a), np.asarray(b))), p,
                                      c.variables["params"][name])
        assert all(jax.tree_util.tree_leaves(same)), name
    m = c.meta["failure"]["train"]
    assert 0 < m["failure_rate"] < 1 and m["auc"] > 0.7
    cfg = dataclasses.replace(NAV_MPPI, failure_weight=10.0, samples=64)
    obs = mppi.observation(_map(), np.zeros(2), np.zeros(6), np.array([3.0, 0.0]))
    u, _, info = mppi.plan(cfg, c.model, c.variables, mppi.init_state(cfg, jax.random.PRNGKey(0)), obs)
    assert np.isfinite(np.asarray(u)).all() and int(info.finite) == 64


def test_train_failure_refuses_a_model_that_is_not_tal_in_one_line(ol_trials, tmp_path, capsys):
    from taljax import cli

    d, _ = ol_trials
    out = tmp_path / "head"
    rc = cli.main(["train", "failure", "--data", str(d / "data"), "--tal", ckpt.default_path("explicit"),
                   "--out", str(out), "--no-progress"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "expected 'tal'" in err and len(err.splitlines()) == 1 and not out.exists()


def test_train_failure_refuses_to_write_over_the_tal_it_extends(ol_trials, trained, capsys):
    """An --out that is the --tal run (a head retrained in place) is refused, even with
    --overwrite, in one line, and the run is left byte for byte as it was."""
    from taljax import cli

    d, _ = ol_trials
    _, run = trained
    before = {p.name: p.read_bytes() for p in run.iterdir()}
    capsys.readouterr()
    rc = cli.main(["train", "failure", "--data", str(d / "data"), "--tal", str(run), "--out", str(run),
                   "--overwrite", "--no-progress"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "is the TAL run --tal" in err and len(err.splitlines()) == 1, err
    assert {p.name: p.read_bytes() for p in run.iterdir()} == before


def test_the_held_out_study_and_the_cost_benchmark(ol_trials, trained, tmp_path, capsys):
    """experiments/failure_head.py on trial bags: every score's AUC over the same examples,
    fewer of them on the approach alone; it and benchmarks/failure_cost.py refuse a TAL
    without a head (and bad counts) in one line, writing nothing."""
    import json
    import pathlib
    import sys

    from _experiments import load

    d, _ = ol_trials
    _, out = trained
    study = load("failure_head")
    assert study.main(["--data", str(d / "data"), "--checkpoint", str(out), "--out", str(tmp_path / "s")]) == 0
    res = json.loads((tmp_path / "s" / "failure_head.json").read_text())
    assert set(res["auc"]) == set(study.SCORES) and all(0 <= a <= 1 for a in res["auc"].values() if a is not None)
    assert 0 < res["approach"]["examples"] < res["examples"]
    capsys.readouterr()
    assert study.main(["--data", str(d / "data"), "--checkpoint", ckpt.default_path(),
                       "--out", str(tmp_path / "none")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("failure_head: error:") and "no failure head" in err and "\n" not in err
    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "benchmarks"))
    try:
        import failure_cost
    finally:
        sys.path.pop(0)
    for argv in (["--calls", "0"], ["--checkpoint", ckpt.default_path()]):
        assert failure_cost.main(argv + ["--json", str(tmp_path / "x.json")]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("failure_cost: error:") and "\n" not in err
    assert not (tmp_path / "none").exists() and not (tmp_path / "x.json").exists()


@pytest.fixture(scope="module")
def ol_long(tmp_path_factory):
    """Open-loop trials on hard layouts 1000-1002 with navigate's own 5 s stuck window and a
    12 s limit (1001 and 1002 end stuck at 7.1 and 10.3 s): stalls with their approach in
    the bag. ``(data set directory, trial record)``."""
    from taljax import dataset as D
    from taljax import navigate
    from taljax.trial_outputs import TrialOutputs

    d = tmp_path_factory.mktemp("ol_long")
    r = navigate.run_trials("ol", 3, 1000, navigate.TrialConfig(time_limit_s=12.0, level="hard"), jobs=1,
                            show_progress=False, outputs=TrialOutputs(bags=str(d / "bags")))
    D.build([str(d / "bags")], str(d / "data"), show_progress=False)
    return d / "data", r


def test_approach_repeats_weight_the_two_seconds_before_each_stall(ol_long, small_data):
    """``TrainConfig.approach_repeats``: the rollout starts (or transitions) whose tick lies
    in the 2 s before a stall starts (5 s before the stuck event) come that many times,
    counted here from the bags' events by hand; 1 leaves the starts as they were; a data
    set without trial bags is refused in one line."""
    from taljax.dataset import Dataset
    from taljax.dataset.trials import trial_events
    from taljax.train import tal as TT
    from taljax.train.config import APPROACH_S, TrainConfig

    data, r = ol_long
    assert sum(t["outcome"] == "stuck" for t in r["trials"]) >= 1, [t["outcome"] for t in r["trials"]]
    ds = Dataset.load(data)
    ticks = ds.view("all").sequence_starts(5)       # a trial is one block: train or test
    bag, t = np.asarray(ds.arrays["tick_bag"]), np.asarray(ds.arrays["tick_time"])
    near = np.zeros(len(bag), bool)
    for i, e in enumerate(trial_events(ds)):
        if e.outcome == "stuck":
            start = e.outcome_t - 5.0
            near |= (bag == i) & (t >= start - APPROACH_S - 1e-6) & (t < start - 1e-6)
    n_near = int(near[ticks].sum())
    assert n_near > 0
    out = TT.approach_repeated(ds, ticks, 3)
    assert len(out) == len(ticks) + 2 * n_near
    np.testing.assert_array_equal(np.bincount(out, minlength=len(bag)),
                                  np.bincount(ticks, minlength=len(bag)) * np.where(near, 3, 1))
    np.testing.assert_array_equal(TT.approach_repeated(ds, ticks, 1), ticks)
    np.testing.assert_array_equal(ticks[TT.approach_repeated(ds, ticks, 3, index=True)], out)
    rec = Dataset.load(small_data / "data")
    with pytest.raises(TrainError, match="need trial bags with a stall or rollover") as e:
        TT.approach_repeated(rec, rec.train.sequence_starts(5), 2)
    assert "\n" not in str(e.value)
    for bad, msg in (({"approach_repeats": 0}, "integer >= 1"), ({"approach_repeats": True}, "integer >= 1"),
                     ({"stage": "tal", "approach_repeats": 2}, "stage-2")):
        with pytest.raises(TrainError, match=msg):
            TrainConfig(**{"stage": "kd", **bad}).validate(1)


def test_a_head_that_sees_the_motion_reads_the_last_increment_in_every_form():
    """``failure_motion``: the head's input is the terrain features and the state's last
    increment (normalised by the model's state statistics): the batched, unbatched and
    training forms agree, and the probability moves with the increment alone, where a
    terrain-only head's does not."""
    cfg = dataclasses.replace(T.preset("fast"), failure_hidden=HIDDEN, failure_motion=True)
    m = T.TAL(cfg)
    v = _drawn(m, seed=4)
    v["norm"] = {**v["norm"], "state_mean": jnp.full(6, 0.01), "state_std": jnp.full(6, 0.05)}
    assert v["params"]["failure"]["dense1"]["kernel"].shape == (128 + 6, HIDDEN)
    h, center = _map(3), jnp.array([0.1, 0.2])
    ctx = m.embed_map(v, h, center)
    rng = np.random.default_rng(4)
    x = np.zeros((12, 5), np.float32)
    x[0], x[1], x[5] = center[0] + rng.uniform(-1, 1, 5), center[1] + rng.uniform(-1, 1, 5), rng.uniform(-3, 3, 5)
    x[6:] = rng.normal(0.0, 0.1, (6, 5))
    x = jnp.asarray(x)
    aux, _ = m.rollout_inputs(v, ctx, jnp.zeros((5, 4, 2)))
    batched = np.asarray(m.failure_batch(aux, x))
    one = np.asarray([m.failure(v, ctx, x[:, k]) for k in range(5)])
    z_m = m.map_embedding(v, h[None])[0]
    pm = jnp.stack([x[0] - center[0], x[1] - center[1], x[5]], axis=1)
    feats = m.failure_features(v, jnp.repeat(z_m, 5, 0), pm, x[6:].T)
    trained = np.asarray(jax.nn.sigmoid(m.failure_logit(v, feats)))
    np.testing.assert_allclose(batched, one, atol=F32_TOL)
    np.testing.assert_allclose(batched, trained, atol=F32_TOL)
    still = x.at[6:].set(0.0)
    assert np.abs(np.asarray(m.failure_batch(aux, still)) - batched).max() > 100 * F32_TOL   # the motion counts
    plain = T.TAL(dataclasses.replace(cfg, failure_motion=False))
    vp = _drawn(plain, seed=4)
    aux_p, _ = plain.rollout_inputs(vp, plain.embed_map(vp, h, center), jnp.zeros((5, 4, 2)))
    np.testing.assert_array_equal(np.asarray(plain.failure_batch(aux_p, still)),
                                  np.asarray(plain.failure_batch(aux_p, x)))          # a terrain-only head: not
    with pytest.raises(ValueError, match="True only with a failure head"):
        dataclasses.replace(T.preset("fast"), failure_motion=True).validate()


def test_train_failure_refuses_trials_without_a_failure_in_one_line(ol_long, tmp_path):
    """Trial bags whose trials all ended otherwise (layout 1000 timed out) give the head
    nothing to learn: refused in one line, before any file is written."""
    import shutil

    from taljax import dataset as D

    data, r = ol_long
    assert r["trials"][0]["outcome"] == "timeout"
    (tmp_path / "bags").mkdir()
    shutil.copy(data.parent / "bags" / "ol_1000.mcap", tmp_path / "bags")
    D.build([str(tmp_path / "bags")], str(tmp_path / "data"), show_progress=False)
    with pytest.raises(TrainError, match="needs failures and non-failures alike") as e:
        failure.train_failure(str(tmp_path / "data"), str(tmp_path / "out"), ckpt.default_path(), show_progress=False)
    assert "\n" not in str(e.value) and not (tmp_path / "out").exists()
