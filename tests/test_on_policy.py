"""experiments/on_policy.py, the loop in which TAL learns from its own driving, on a small
scale: a round drives TAL-MPPI on training layouts into bags, builds one data set of the
original recording and every round's bags, fine-tunes stage 2 from the current checkpoint
and validates it; an interrupted loop goes on without redoing finished work; bad settings
are refused in one line before any."""

from __future__ import annotations

import json
import os

import pytest

from taljax import navigate, train
from taljax.trial_outputs import file_name

from _experiments import load

def _loop():
    return load("on_policy")


def _argv(small_data, out, *more):
    # One 2 s trial a round on the tricky course, one validation layout, two training steps.
    return ["--bags", str(small_data / "bags"), "--train-seeds", "3000:3009", "--trials", "1", "--val-seeds", "1:1",
            "--course", "tricky", "--time-limit", "2", "--epochs", "1", "--max-steps", "2", "--jobs", "1",
            "--out", str(out), "--no-progress", *more]


def test_rounds_aggregate_their_bags_and_an_interrupted_loop_redoes_no_finished_work(small_data, tmp_path,
                                                                                    monkeypatch, capsys):
    """Two rounds, the second's training interrupted: the rule and the baseline's and first
    round's figures are in the JSON; the rerun trains and validates round 1 only (its drive
    is kept), round 1's data set holds the recording and both rounds' bags, and the best
    checkpoint is chosen by the rule."""
    mod = _loop()
    out = tmp_path / "loop"
    real_train, trials_run, trained = train.train, [], []

    def run_trial(*a, **k):
        trials_run.append(a[2])
        return real_run_trial(*a, **k)

    real_run_trial = navigate.run_trial
    monkeypatch.setattr(navigate, "run_trial", run_trial)

    def interrupted(data, run, **kw):
        if "round_1" in run:
            raise KeyboardInterrupt
        trained.append(run)
        return real_train(data, run, **kw)

    monkeypatch.setattr(train, "train", interrupted)
    assert mod.main(_argv(small_data, out, "--rounds", "2")) == 130
    assert "finished work kept in" in capsys.readouterr().err
    res = json.loads((out / "on_policy.json").read_text())
    assert res["rule"] == mod.RULE and res["baseline"]["n_trials"] == 1 and len(res["rounds"]) == 1
    r0 = res["rounds"][0]
    assert r0["drive"]["seeds"] == [3000, 3000] and r0["start"] == res["settings"]["checkpoint"]
    assert r0["data"]["sources"] == len(list((small_data / "bags").glob("*.mcap"))) + 1   # the recording + a trial bag
    assert r0["train"]["steps"] == 2 and r0["validation"]["n_trials"] == 1
    assert trials_run == [1, 3000, 1, 3001]        # baseline, round 0's drive and validation, round 1's drive
    assert (out / "round_1" / "bags" / file_name("tal", 3001, "bags")).is_file()

    trials_run.clear()
    monkeypatch.setattr(train, "train", lambda data, run, **kw: trained.append(run) or real_train(data, run, **kw))
    assert mod.main(_argv(small_data, out, "--rounds", "2")) == 0
    again = json.loads((out / "on_policy.json").read_text())
    assert again["baseline"] == res["baseline"] and again["rounds"][0] == r0
    assert trials_run == [1]                        # round 1's validation only: its drive was kept
    assert [os.path.basename(os.path.dirname(t)) for t in trained] == ["round_0", "round_1"]
    r1 = again["rounds"][1]
    assert r1["data"]["sources"] == r0["data"]["sources"] + 1
    best = max([again["baseline"]] + [r["validation"] for r in again["rounds"]],
               key=lambda v: (v["successes"], -(v["time_s_mean"] or 0.0)))
    assert again["best"]["successes"] == best["successes"]
    assert r1["start"] == (r0["validation"]["checkpoint"] if r0["kept"] else again["baseline"]["checkpoint"])
    # No round beat the start on validation (2 s trials reach no goal): nothing to test.
    assert again["best"]["checkpoint"] == again["baseline"]["checkpoint"]
    tuning = tmp_path / "tuning.json"
    tuning.write_text("{}")
    assert mod.main(_argv(small_data, out, "--test", "--against", str(tuning))) == 2
    assert "the loop's best is the starting checkpoint" in capsys.readouterr().err
    # Other settings onto the same loop: refused, naming them.
    assert mod.main(_argv(small_data, out, "--rounds", "2", "--lr", "1e-4")) == 2
    assert "lr differ" in capsys.readouterr().err


@pytest.mark.parametrize("more, message", [
    (["--rounds", "0"], "--rounds must be at least 1"),
    (["--planner", "mppi_kinematic"], "this loop trains TAL-MPPI's model"),
    (["--train-seeds", "1:20"], "overlap (at 1..1): validate on layouts no round drove"),
    (["--train-seeds", "1990:2010"], "overlap the declared test seeds 2000:2199"),
    (["--val-seeds", "1000:1010"], "overlap the declared test seeds 1000:1039"),
    (["--rounds", "11"], "need 11 training layouts; --train-seeds 3000:3009 holds 10"),
    (["--train-seeds", "9:3"], "the last seed is before the first"),
    (["--trials", "0"], "--trials, --epochs and --max-steps must be at least 1"),
    (["--lr", "0"], "--lr positive"),
    (["--bags", "/nonexistent/bags"], "--bags /nonexistent/bags: not a folder of recorded bags"),
    (["--checkpoint", "/nonexistent/ck.msgpack"], "no checkpoint there"),
    (["--test"], "--test needs --against TUNING_JSON"),
    (["--test", "--against", "t.json"], "--test: no loop in"),
])
def test_bad_settings_are_refused_in_one_line_before_any_work(small_data, tmp_path, capsys, more, message):
    out = tmp_path / "loop"
    argv = _argv(small_data, out)
    for flag in more[::2]:                    # the later value wins in argparse: drop the default's
        if flag in argv and flag != "--test":
            i = argv.index(flag)
            del argv[i:i + 2]
    assert _loop().main(argv + more) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("on_policy: error: ") and message in err[0], err
    assert not out.exists()


def test_stalls_finds_the_stall_window_of_a_stuck_trial(tmp_path):
    """experiments/stalls.py on the bag of a rule-based trial that ends stuck (tricky layout
    1000, at 11.7 s): its stall starts are the ticks of the last 5 s with 2 s left before
    the event, along which the robot moved less than the monitor's 5 cm (what stuck means),
    its approach starts the horizon's ticks before them; every model gets a row, and the
    report's files are written."""
    from taljax import dataset as D
    from taljax.trial_outputs import TrialOutputs

    r = navigate.run_trials("rb", 1, 1000, navigate.TrialConfig(time_limit_s=15.0), jobs=1, show_progress=False,
                            outputs=TrialOutputs(bags=str(tmp_path / "bags")))
    assert r["trials"][0]["outcome"] == "stuck"
    D.build([str(tmp_path / "bags")], str(tmp_path / "data"), show_progress=False)
    mod = load("stalls")
    out = tmp_path / "out"
    assert mod.main(["--data", str(tmp_path / "data"), "--out", str(out)]) == 0
    res = json.loads((out / "stalls.json").read_text())
    assert res["trials"] == {"success": 0, "stuck": 1, "rollover": 0}
    n_window = round((mod.STALL_S - 0.1 * res["horizon"]) * 10) + 1          # 31 ticks, 0.1 s apart
    assert 0.8 * n_window <= res["starts"]["stall"] <= n_window and res["starts"]["driving"] == 0
    # The approach: the horizon's 20 ticks before the stall window (the trial is long enough).
    assert 0.8 * res["horizon"] <= res["starts"]["approach"] <= res["horizon"]
    for name in mod.MODELS:
        assert res["models"][name]["stall"]["true_m_mean"] < 0.05            # stuck: < 5 cm in 5 s
    assert (out / "stalls.png").stat().st_size > 0
    assert len([ln for ln in (out / "stalls.md").read_text().splitlines() if ln.startswith("| ")]) == 1 + len(mod.MODELS)


def test_stalls_refuses_a_zero_horizon_and_a_missing_data_set(tmp_path, capsys):
    mod = load("stalls")
    for argv, message in ((["--data", str(tmp_path), "--horizon", "0"], "--horizon and --stride must be >= 1"),
                          (["--data", str(tmp_path / "none")], "not a taljax data set")):
        assert mod.main(argv + ["--out", str(tmp_path / "out")]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("stalls: error: ") and message in err[0], err
    assert not (tmp_path / "out").exists()
