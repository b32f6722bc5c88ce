"""taljax tune: the search finds a known optimum, resumes after an interrupt without
repeating finished work, refuses bad input in one line before any work; MPPI configs as
JSON (what tune writes, what --mppi-config reads) round-trip and are what the trials use.

The Ray half of "the same on a local pool and on Ray" is in tests/test_cluster.py (its
module's Ray instance)."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import subprocess
import sys

import pytest

from taljax import mppi, planners
from taljax import tune as tn
from taljax.cli import main

# The toy problem: three fields of the default space's kinds (log, linear, odd integer).
SPACE = (tn.Param("goal_weight", 1.0, 40.0, log=True), tn.Param("u_min[0]", 0.2, 0.6),
         tn.Param("smoothing", 1, 9, kind="odd"))
OPTIMUM = {"goal_weight": 12.0, "u_min[0]": 0.3, "smoothing": 3}
LAYOUTS = range(0, 40)
# Budget 40, the issue's, 10 of them random: over sampler seeds 0-5 the best lay 0.023-0.073
# (fractions of each range, the search's scale) from the optimum; at 0.1 the toy succeeds
# on 95% of layouts (its width 0.3), two layouts short of the best possible.
BUDGET = 40
KNOWN_ANSWER_DISTANCE = 0.1


def _distance(params: dict) -> float:
    by = {p.name: p for p in SPACE}
    return math.sqrt(sum((tn._unit(by[k], params[k]) - tn._unit(by[k], v)) ** 2 for k, v in OPTIMUM.items()))


def _objective(**kw):
    return tn.SyntheticObjective(SPACE, OPTIMUM, LAYOUTS, jobs=1, **kw)


def _key(summary):
    """What makes two studies the same: each evaluation's values and score."""
    return [(e["params"], e["score"], e["layouts"]) for e in summary["evaluations"]]


def test_search_finds_the_known_optimum_within_the_budget(tmp_path):
    s = tn.tune(_objective(), str(tmp_path / "s"), BUDGET, seed=0, space=SPACE, show_progress=False)
    assert s["evaluations_done"] == BUDGET
    assert _distance(s["best"]["params"]) <= KNOWN_ANSWER_DISTANCE, s["best"]["params"]
    # Evaluation 0 is the base config (NAV_MPPI: goal 5, floor 0.4, smoothing 5), measured as any other.
    base = s["evaluations"][0]
    assert base["baseline"] and base["params"] == {"goal_weight": 5.0, "u_min[0]": 0.4, "smoothing": 5}
    assert s["best"]["score"] > base["score"]
    # The outputs: the best config as a loadable JSON config, the study, the report.
    best = mppi.load_config(str(tmp_path / "s" / "best_config.json"), planners.NAV_MPPI)
    assert best == tn.apply(planners.NAV_MPPI, s["best"]["params"], SPACE)
    assert best.smoothing == s["best"]["params"]["smoothing"] and best.u_min[0] == s["best"]["params"]["u_min[0]"]
    for f in ("study.db", "tune.json", "tune.md", "tune.png"):
        assert (tmp_path / "s" / f).stat().st_size > 0
    import optuna

    study = optuna.load_study(study_name=tn.STUDY_NAME, storage=f"sqlite:///{tmp_path / 's' / tn.STUDY_FILE}")
    assert len(study.trials) == BUDGET and study.best_value == s["best"]["score"]


def test_score_ranks_successes_first_then_time():
    assert tn.score(0, None, 60.0) == 0.0
    assert tn.score(10, 59.9, 60.0) > tn.score(9, 0.1, 60.0)      # one more success beats any speed
    assert tn.score(10, 10.0, 60.0) > tn.score(10, 20.0, 60.0)
    assert tn.score(10, 30.0, 60.0) == pytest.approx(10.5)


def test_interrupted_study_resumes_without_repeating_finished_work(tmp_path, monkeypatch):
    budget, startup = 10, 4
    whole = tn.tune(_objective(), str(tmp_path / "a"), budget, seed=3, space=SPACE, startup=startup,
                    show_progress=False)
    calls = []
    real = tn.synthetic_trial

    def counted(*a):
        calls.append(a[-1])
        if len(calls) == 3 * len(LAYOUTS) + 15:      # in the middle of the fourth evaluation
            raise KeyboardInterrupt
        return real(*a)

    monkeypatch.setattr(tn.objectives, "synthetic_trial", counted)   # where SyntheticObjective finds it
    out = str(tmp_path / "b")
    with pytest.raises(KeyboardInterrupt):
        tn.tune(_objective(), out, budget, seed=3, space=SPACE, startup=startup, show_progress=False)

    def stop_after_sixth(rec):
        if rec["evaluation"] == 5:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):       # between evaluations, this time
        tn.tune(_objective(), out, budget, seed=3, space=SPACE, startup=startup, show_progress=False,
                on_evaluation=stop_after_sixth)
    assert json.load(open(os.path.join(out, "tune.json")))["evaluations_done"] == 6
    resumed = tn.tune(_objective(), out, budget, seed=3, space=SPACE, startup=startup, show_progress=False)
    # The same study as the uninterrupted one, and no layout of any candidate run twice
    # (the interrupted one's 14 finished layouts came from its journal).
    assert _key(resumed) == _key(whole)
    assert len(calls) == budget * len(LAYOUTS) + 1     # + the one call that raised
    # A larger budget continues the study: its first evaluations are the finished ones.
    more = tn.tune(_objective(), out, budget + 2, seed=3, space=SPACE, startup=startup, show_progress=False)
    assert _key(more)[:budget] == _key(whole) and more["evaluations_done"] == budget + 2


def test_a_study_of_other_settings_is_refused(tmp_path):
    out = str(tmp_path / "s")
    tn.tune(_objective(), out, 1, seed=0, space=SPACE, show_progress=False)
    with pytest.raises(tn.TuneError, match=r"holds a study of other settings \(seed differ\)"):
        tn.tune(_objective(), out, 2, seed=1, space=SPACE, show_progress=False)
    with pytest.raises(tn.TuneError, match=r"\(objective differ\)"):
        tn.tune(tn.SyntheticObjective(SPACE, OPTIMUM, range(0, 5), jobs=1), out, 2, space=SPACE, show_progress=False)


BAD_SPACES = [
    ((), "empty"),
    ((tn.Param("goal_wieght", 1, 2),), "unknown field 'goal_wieght'"),
    ((tn.Param("goal_weight", 2.0, 2.0),), r"empty range \[2, 2\]"),
    ((tn.Param("goal_weight", 3.0, 2.0),), r"inverted range \[3, 2\]"),
    ((tn.Param("goal_weight", 0.0, 2.0, log=True),), "a log range must start above 0"),
    ((tn.Param("goal_weight", 1.0, math.inf),), "finite numbers"),
    ((tn.Param("goal_weight", -1.0, 2.0),), "every low end together is no valid config: MPPIConfig.goal_weight must be >= 0"),
    ((tn.Param("u_min[0]", 0.2, 1.5),), "every high end together is no valid config: .*u_min < u_max"),
    ((tn.Param("noise_sigma", 0.1, 0.5),), r"is a pair \(throttle, steering\): name noise_sigma\[0\]"),
    ((tn.Param("goal_weight[1]", 1, 2),), "one number, not a pair"),
    ((tn.Param("dt", 0.05, 0.2),), "the models' tick"),
    ((tn.Param("tail", 0, 1),), "not a number"),
    ((tn.Param("smoothing", 1.0, 9.0),), "an integer field: kind 'int' or 'odd'"),
    ((tn.Param("smoothing", 2, 8, kind="odd"),), "needs odd ends"),
    ((tn.Param("goal_weight", 1, 5, kind="int"),), "a real field"),
    ((tn.Param("goal_weight", 1, 5), tn.Param("goal_weight", 1, 6)), "appears twice"),
    ((tn.Param("goal_weight", 1, 5, kind="cubic"),), "kind 'cubic'"),
]


@pytest.mark.parametrize("space, message", BAD_SPACES, ids=[m[:24] for _, m in BAD_SPACES])
def test_bad_space_refused_before_any_work(tmp_path, space, message):
    with pytest.raises(tn.TuneError, match=message) as e:
        tn.tune(_objective(), str(tmp_path / "s"), 2, space=space, show_progress=False)
    assert "\n" not in str(e.value)
    assert not (tmp_path / "s").exists()


@pytest.mark.parametrize("budget", [0, -1, True, 2.5])
def test_bad_budget_refused(tmp_path, budget):
    with pytest.raises(tn.TuneError, match="budget must be an integer >= 1"):
        tn.tune(_objective(), str(tmp_path / "s"), budget, space=SPACE, show_progress=False)
    assert not (tmp_path / "s").exists()


def test_seeds_parse_and_overlap_with_test_seeds():
    assert tn.parse_seeds("1:40") == range(1, 41)
    with pytest.raises(tn.TuneError, match="the last seed is before the first"):
        tn.parse_seeds("40:1")
    with pytest.raises(tn.TuneError, match="give FIRST:LAST"):
        tn.parse_seeds("1-40")
    tn.check_seeds(range(1, 41))
    tn.check_seeds(range(1040, 2000))                   # between the held-out ranges
    with pytest.raises(tn.TuneError, match=r"overlap the declared test seeds 2000:2199 \(at 2000\)"):
        tn.check_seeds(range(1990, 2001))
    with pytest.raises(tn.TuneError, match=r"overlap the declared test seeds 5:9 \(at 5..9\)"):
        tn.check_seeds(range(1, 41), [(5, 9)])


def test_space_file_formats_and_errors(tmp_path):
    f = tmp_path / "space.json"
    f.write_text(json.dumps({"goal_weight": {"low": 1, "high": 40, "log": True}, "u_min[0]": [0.2, 0.6],
                             "smoothing": [1, 7], "samples": [100, 800]}))
    space = tn.load_space(str(f))
    assert space == (tn.Param("goal_weight", 1, 40, True), tn.Param("u_min[0]", 0.2, 0.6),
                     tn.Param("smoothing", 1, 7, kind="odd"), tn.Param("samples", 100, 800, kind="int"))
    tn.check_space(space, planners.NAV_MPPI)
    for text, message in (("[1, 2]", "a JSON object"), ("{nope", "not JSON"),
                          ('{"goal_weight": [1]}', r"give \[low, high\]"),
                          ('{"goal_weight": {"low": 1, "high": 2, "log": "yes"}}', "log must be true or false")):
        f.write_text(text)
        with pytest.raises(tn.TuneError, match=message):
            tn.load_space(str(f))
    with pytest.raises(tn.TuneError, match="cannot read it"):
        tn.load_space(str(tmp_path / "missing.json"))


def test_every_default_space_field_holds_nav_mppi_and_its_ends_are_valid():
    tn.check_space(tn.SPACE, planners.NAV_MPPI)
    assert tn.base_params(planners.NAV_MPPI, tn.SPACE) is not None     # evaluation 0 is NAV_MPPI itself
    assert tn.apply(planners.NAV_MPPI, tn.base_params(planners.NAV_MPPI, tn.SPACE), tn.SPACE) == planners.NAV_MPPI


# -- MPPI configs as JSON ------------------------------------------------------------------

def test_config_json_round_trip_and_overrides():
    cfg = dataclasses.replace(planners.NAV_MPPI, goal_weight=7.5, u_min=(0.3, -1.0), smoothing=3, samples=200)
    assert mppi.config_from_dict(json.loads(json.dumps(mppi.config_dict(cfg))), mppi.MPPIConfig()) == cfg
    kw = planners.overrides(cfg)
    assert kw == {"samples": 200, "u_min": (0.3, -1.0), "smoothing": 3, "goal_weight": 7.5}
    assert dataclasses.replace(planners.NAV_MPPI, **kw) == cfg
    assert mppi.config_from_dict({"horizon": 10.0}, cfg).horizon == 10      # JSON's 10.0 is the integer 10
    with pytest.raises(ValueError, match="custom running_cost"):
        mppi.config_dict(dataclasses.replace(cfg, running_cost=lambda *a: 0.0))


@pytest.mark.parametrize("text, message", [
    ('{"goal_wieght": 3}', "'goal_wieght' is no MPPIConfig field"),
    ('{"running_cost": null}', "is a function"),
    ('{"goal_weight": -3}', "MPPIConfig.goal_weight must be >= 0"),
    ('{"samples": 2.5}', "MPPIConfig.samples must be an integer"),
    ('{"smoothing": 4}', "odd width"),
    ("[1, 2]", "a JSON object of MPPIConfig fields"),
    ("{not json", "not a JSON MPPI config"),
])
def test_bad_mppi_config_file_is_one_line(tmp_path, text, message):
    f = tmp_path / "c.json"
    f.write_text(text)
    with pytest.raises(ValueError, match=message) as e:
        mppi.load_config(str(f), planners.NAV_MPPI)
    assert str(e.value).startswith(str(f)) and "\n" not in str(e.value)


def test_ros1_drive_config_takes_the_file_with_sizes_over_it(tmp_path):
    from taljax.ros1 import drive

    f = tmp_path / "c.json"
    f.write_text(json.dumps({"goal_weight": 9.0, "samples": 800}))
    assert drive.DriveConfig(mppi_config=str(f)).mppi() == dataclasses.replace(planners.NAV_MPPI, goal_weight=9.0,
                                                                                samples=800)
    assert drive.DriveConfig(mppi_config=str(f), samples=100).mppi().samples == 100
    assert drive.DriveConfig().mppi() == planners.NAV_MPPI
    f.write_text('{"goal_weight": -1}')
    with pytest.raises(ValueError, match="goal_weight must be >= 0"):
        drive.DriveConfig(mppi_config=str(f)).validate()


# -- the command ---------------------------------------------------------------------------

def test_cli_names_the_registry_mppi_planners():
    from taljax.cli import tune as cli_tune

    assert cli_tune.MPPI_PLANNERS == tuple(n for n, s in planners.REGISTRY.items() if s.mppi)


@pytest.mark.parametrize("extra, message", [
    (["--planner", "rb"], "rb is not an MPPI planner"),
    (["--planner", "nope"], "unknown planner 'nope'"),
    (["--planner", "tal", "--seeds", "2100:2150"], "overlap the declared test seeds 2000:2199"),
    (["--planner", "tal", "--seeds", "1:40", "--test-seeds", "30:50"], "overlap the declared test seeds 30:50"),
    (["--planner", "tal", "--seeds", "9:1"], "the last seed is before the first"),
    (["--planner", "tal_reference"], "tal_reference needs --checkpoint"),
    (["--planner", "tal", "--space", "SPACE"], "unknown field 'belly'"),
    (["--planner", "tal", "--mppi-config", "SPACE"], "'belly' is no MPPIConfig field"),
])
def test_cli_bad_input_is_one_line_and_writes_nothing(tmp_path, capsys, extra, message):
    space = tmp_path / "space.json"
    space.write_text('{"belly": [1, 2]}')
    out = tmp_path / "study"
    code = main(["tune", *[str(space) if a == "SPACE" else a for a in extra], "--out", str(out), "--no-progress"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and re.search(message, err), err
    assert not out.exists()


def test_cli_bad_budget_exits_2_before_anything(tmp_path):
    p = subprocess.run([sys.executable, "-m", "taljax", "tune", "--planner", "tal", "--budget", "0", "--out",
                        str(tmp_path / "s")], capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1 and "--budget" in p.stderr
    assert not (tmp_path / "s").exists()


def test_tune_then_navigate_with_its_best_config_drives_the_same_trial(tmp_path):
    """End to end with a real planner: a two-evaluation study on one layout, then
    ``navigate --mppi-config best_config.json`` on that layout gives the study's record."""
    out = tmp_path / "study"
    cmd = [sys.executable, "-m", "taljax"]
    p = subprocess.run([*cmd, "tune", "--planner", "mppi_kinematic", "--seeds", "3:3", "--budget", "2",
                        "--startup", "1", "--time-limit", "4", "--jobs", "1", "--out", str(out), "--no-progress"],
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr
    s = json.loads((out / "tune.json").read_text())
    assert s["evaluations_done"] == 2 and s["evaluations"][0]["baseline"]
    assert s["evaluations"][1]["config"] != s["evaluations"][0]["config"]    # the sampler's own candidate
    j = tmp_path / "nav.json"
    p = subprocess.run([*cmd, "navigate", "--planner", "mppi_kinematic", "--course", "hard", "--seed", "3",
                        "--trials", "1", "--time-limit", "4", "--jobs", "1", "--mppi-config",
                        str(out / "best_config.json"), "--json", str(j), "--no-progress"],
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr
    t = json.loads(j.read_text())["trials"][0]
    assert [t["seed"], t["outcome"], round(t["time_s"], 2)] == s["best"]["layouts"][0]
