"""Navigation: every planner reaches a goal on flat ground; success, rollover, stuck and
timeout are told apart on scripted cases; trials repeat exactly by seed; realtime mode
delays commands by the (scaled) planning time; bad input gives a one-line reason."""

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from taljax import mppi, navigate, planners
from taljax import terrain as T

from _experiments import load

# Small MPPI problems: the behaviour under test does not need 400 x 20.
SMALL = mppi.MPPIConfig(samples=64, horizon=10)
FLAT = T.planar(size=(6.0, 3.0))
FLAT_CFG = navigate.TrialConfig(time_limit_s=12.0)
GOAL = (1.2, 0.4)


class ManualTimer:
    """A compute clock that only moves when a planner says it computed (seconds)."""

    def __init__(self):
        self.now = 0.0

    def __call__(self):
        return self.now


class Scripted:
    """A planner that plays a fixed command; with a ``timer``, each plan takes exactly
    ``compute_s`` of it (for realtime mode, without depending on this machine's speed)."""

    name = "scripted"
    last_plan = None

    def __init__(self, u, timer: ManualTimer | None = None, compute_s: float = 0.0):
        self.u, self.timer, self.compute_s, self.calls = np.asarray(u, float), timer, compute_s, 0

    def reset(self, goal, seed=0):
        pass

    def act(self, obs):
        self.calls += 1
        if self.timer is not None:
            self.timer.now += self.compute_s
        return self.u


@pytest.mark.parametrize("name", ["ol", "rb", "bc", "wmvct", "tal", "mppi_kinematic"])
def test_each_planner_reaches_a_goal_on_flat_ground(name):
    p = planners.make(name, mppi_config=SMALL)
    r = navigate.run_trial(p, FLAT, seed=0, cfg=FLAT_CFG, goal=GOAL)
    assert r["outcome"] == "success", (name, r["outcome"], r["final_goal_distance_m"])
    assert r["final_goal_distance_m"] <= FLAT_CFG.goal_tolerance
    assert r["path_length_m"] >= math.hypot(GOAL[0] - (-2.0), GOAL[1]) - FLAT_CFG.goal_tolerance - 1e-6
    assert r["roll_max"] < 0.1 and r["pitch_max"] < 0.1    # flat ground: nothing tilts the robot


def test_outcomes_of_scripted_cases():
    wall = T.step(0.3, x_step=0.0)
    r = navigate.run_trial(Scripted([0.6, 0.0]), wall, seed=0, cfg=navigate.TrialConfig(time_limit_s=20), goal=(2.0, 0))
    assert r["outcome"] == "stuck" and r["time_s"] < 12.0
    side = T.slope(math.radians(50), axis="y", size=(6.0, 8.0))
    r = navigate.run_trial(Scripted([0.0, 0.0]), side, seed=0, cfg=navigate.TrialConfig(time_limit_s=10), goal=(2.0, 0))
    assert r["outcome"] == "rollover"
    # Circles forever on flat ground: never stuck, never there: a timeout, on time.
    r = navigate.run_trial(Scripted([0.5, 1.0]), T.planar(size=(8.0, 8.0)), seed=0,
                           cfg=navigate.TrialConfig(time_limit_s=6), goal=(2.5, -1.0))
    assert r["outcome"] == "timeout" and abs(r["time_s"] - 6.0) < 0.11


def test_trials_repeat_exactly_by_seed():
    p = planners.make("tal", mppi_config=SMALL)
    cfg = navigate.TrialConfig(time_limit_s=3.0)
    a = navigate.run_trial(p, T.course(3), seed=3, cfg=cfg)
    b = navigate.run_trial(p, T.course(3), seed=3, cfg=cfg)
    c = navigate.run_trial(p, T.course(3), seed=4, cfg=cfg)
    assert a["path"] == b["path"] and a["outcome"] == b["outcome"]
    assert a["path"] != c["path"]


def test_realtime_mode_delays_commands_by_the_scaled_compute_time():
    cfg = navigate.TrialConfig(time_limit_s=4.0, mode="realtime", compute_scale=10.0)
    timer = ManualTimer()
    slow = Scripted([0.6, 0.0], timer, compute_s=0.03)   # 0.3 s of simulated compute per plan
    r = navigate.run_trial(slow, FLAT, seed=0, cfg=cfg, goal=GOAL, timer=timer)
    # The planning period is the measured compute time times the scale.
    assert 1.0 / r["planning_hz"] == pytest.approx(10.0 * r["compute_ms_median"] / 1e3, rel=1e-9)
    assert r["compute_ms_median"] == pytest.approx(30.0, rel=1e-9)
    assert slow.calls - 2 <= 4.0 / 0.3 + 1                # about one plan per 0.3 s (+ warm-up)
    # The first command only acts after the first plan's delay: the robot has barely moved.
    path = np.asarray(r["path"])
    assert np.hypot(*(path[2, :2] - path[0, :2])) < 0.02
    lock = navigate.run_trial(Scripted([0.6, 0.0]), FLAT, seed=0, cfg=navigate.TrialConfig(time_limit_s=4.0), goal=GOAL)
    assert lock["path_length_m"] > r["path_length_m"]


def test_an_mppi_planner_with_two_workers_drives_as_with_one():
    """The trial's planner shares each plan's rollouts over two host threads
    (mppi.Planner): the same samples and costs to round-off, so on flat ground the same
    controls to round-off and the same outcome; one worker is mppi.plan itself."""
    one, two = planners.make("tal", mppi_config=SMALL), planners.make("tal", mppi_config=SMALL, workers=2)
    assert one.planner.workers == 1 and two.planner.workers == 2
    a = navigate.run_trial(one, FLAT, seed=0, cfg=FLAT_CFG, goal=GOAL)
    b = navigate.run_trial(two, FLAT, seed=0, cfg=FLAT_CFG, goal=GOAL)
    two.planner.close()
    assert a["outcome"] == b["outcome"] == "success"
    assert abs(a["time_s"] - b["time_s"]) <= 0.1 + 1e-9     # one tick at most
    f = planners.PlannerFactory("tal", mppi_kw=(("samples", 32),), workers=2)
    assert f == planners.PlannerFactory("tal", mppi_kw=(("samples", 32),), workers=2) and f != planners.PlannerFactory(
        "tal", mppi_kw=(("samples", 32),))


def test_bad_input():
    with pytest.raises(ValueError, match="workers=2: rb is not an MPPI planner"):
        planners.make("rb", workers=2)
    with pytest.raises(ValueError, match="workers must be an integer >= 1, got 0"):
        planners.PlannerFactory("tal", workers=0)
    with pytest.raises(navigate.NavigationError, match="workers=2: ol is not an MPPI planner"):
        navigate.run_trials("ol", 1, workers=2, show_progress=False)
    with pytest.raises(navigate.NavigationError, match="401 MPPI samples do not split into workers=2"):
        navigate.run_trials("tal", 1, mppi_kw={"samples": 401}, workers=2, show_progress=False)
    with pytest.raises(navigate.NavigationError, match="record_plans keeps each plan's chosen trajectory"):
        navigate.run_trials("tal", 1, cfg=navigate.TrialConfig(record_plans=True), mppi_kw={"trajectories": False},
                            show_progress=False)
    with pytest.raises(navigate.NavigationError, match="outside the terrain"):
        navigate.run_trial(Scripted([0, 0]), FLAT, 0, goal=(40.0, 0.0))
    with pytest.raises(navigate.NavigationError, match="unknown mode"):
        navigate.TrialConfig(mode="fast").validate()
    with pytest.raises(ValueError, match="unknown planner"):
        planners.make("nope")


# The 95% Wilson interval of 5 / 10 as textbooks quote it (4 decimals).
WILSON_QUOTED = 1e-4
# Root of a quadratic from the closed form, in double precision.
ROOT_TOL = 1e-12


def test_wilson_interval_solves_the_score_equation_and_the_ends_are_exact():
    z = 1.959963984540054
    for k, n in ((1, 10), (5, 10), (19, 40), (39, 40), (0, 40)):
        lo, hi = navigate.wilson_interval(k, n)
        p_hat = k / n
        assert lo <= p_hat <= hi
        for p in (lo, hi):   # the interval's ends are where the score test is exactly at z
            assert n * (p_hat - p) ** 2 == pytest.approx(z * z * p * (1 - p), abs=ROOT_TOL)
    lo, hi = navigate.wilson_interval(5, 10)
    assert lo == pytest.approx(0.2366, abs=WILSON_QUOTED) and hi == pytest.approx(0.7634, abs=WILSON_QUOTED)
    assert navigate.wilson_interval(0, 10)[0] == 0.0 and navigate.wilson_interval(10, 10)[1] == 1.0
    for bad in ((3, 0), (-1, 10), (11, 10)):
        with pytest.raises(ValueError, match="successes <= trials"):
            navigate.wilson_interval(*bad)


def _outcomes(successes):
    return {"trials": [{"seed": 100 + i, "outcome": "success" if ok else "stuck"} for i, ok in enumerate(successes)]}


def test_paired_comparison_counts_layouts_and_is_the_exact_sign_test():
    a = _outcomes([1, 1, 1, 1, 1, 1, 1, 1, 0, 0])
    b = _outcomes([1, 0, 0, 0, 0, 0, 0, 0, 1, 0])
    c = navigate.paired_comparison(a, b)
    # 7 layouts only a, 1 only b: p = 2 * (C(8,0) + C(8,1)) / 2^8 = 18 / 256.
    assert (c["both"], c["only_a"], c["only_b"], c["neither"]) == (1, 7, 1, 1)
    assert c["p_value"] == 18 / 256
    assert navigate.paired_comparison(b, a)["p_value"] == 18 / 256           # symmetric
    assert navigate.paired_comparison(a, a)["p_value"] == 1.0                # nothing discordant
    even = navigate.paired_comparison(_outcomes([1, 0]), _outcomes([0, 1]))
    assert even["p_value"] == 1.0                                            # 1 vs 1: capped at 1
    with pytest.raises(navigate.NavigationError, match="same layouts"):
        navigate.paired_comparison(a, _outcomes([1] * 9))


def _holm_rejects(p, alpha):
    """Holm's procedure as textbooks state it, independently of the adjusted p-values."""
    order = sorted(range(len(p)), key=lambda i: p[i])
    rejected = set()
    for rank, i in enumerate(order):
        if p[i] > alpha / (len(p) - rank):
            break
        rejected.add(i)
    return rejected


def test_holm_adjust_matches_the_step_down_procedure():
    # By hand: sorted 0.005, 0.01, 0.03, 0.04 times 4, 3, 2, 1 = 0.02, 0.03, 0.06, 0.04 -> 0.06.
    adj = navigate.holm_adjust([0.01, 0.04, 0.03, 0.005])
    assert adj == pytest.approx([0.03, 0.06, 0.06, 0.02], abs=ROOT_TOL)
    assert navigate.holm_adjust([0.5, 0.9]) == [1.0, 1.0]                      # capped at 1
    assert navigate.holm_adjust([0.2]) == [0.2] and navigate.holm_adjust([]) == []
    rng = np.random.default_rng(0)
    for _ in range(200):
        p = list(rng.uniform(0, 0.2, rng.integers(1, 9)) ** 2)
        adj = navigate.holm_adjust(p)
        assert all(a >= q for a, q in zip(adj, p))
        for alpha in (0.01, 0.05, 0.1):
            assert {i for i, a in enumerate(adj) if a <= alpha} == _holm_rejects(p, alpha)
    for bad in ([0.1, 1.5], [float("nan")], [-0.1]):
        with pytest.raises(ValueError, match=r"in \[0, 1\]"):
            navigate.holm_adjust(bad)


def _experiment():
    return load("navigation")


def _summary(name, successes):
    """A run_trials-shaped result with the given per-layout successes."""
    r = _outcomes(successes)
    for t in r["trials"]:
        t.update(time_s=5.0, roll_mean=0.1, roll_max=0.2, pitch_mean=0.05, pitch_max=0.1, compute_ms_median=20.0)
    n, k = len(successes), sum(successes)
    return {**r, "planner": name, "successes": k, "n_trials": n, "time_s_mean": 5.0 if k else None,
            "time_s_std": 0.0 if k else None, "roll_mean": 0.1, "roll_max": 0.2, "pitch_mean": 0.05, "pitch_max": 0.1,
            "planning_hz_median": 50.0, "outcomes": {"success": k, "rollover": 0, "stuck": n - k, "timeout": 0}}


def _result():
    tal, kin = _summary("tal", [1, 1, 1, 1, 1, 1, 1, 1, 0, 0]), _summary("mppi_kinematic", [1, 0, 0, 0, 0, 0, 0, 0, 1, 0])
    arcs = _summary("wmvct", [1, 1, 1, 1, 1, 1, 1, 1, 0, 0])
    return {"command": "python experiments/navigation.py", "machine": "2 CPU cores", "trials": 10, "seed": 1000,
            "hard_trials": 10, "hard_seed": 100, "table1": {}, "hard": {"tal": tal, "mppi_kinematic": kin, "wmvct": arcs},
            "hard_paired": {"mppi_kinematic": navigate.paired_comparison(tal, kin),
                            "wmvct": navigate.paired_comparison(tal, arcs)}, "wall_s": 60.0}


def test_navigation_markdown_gives_the_harder_sets_intervals_and_pairing():
    mod = _experiment()
    md = mod.markdown(_result())
    assert "## Harder set: 10 layouts (seeds 100..109)" in md
    lo, hi = navigate.wilson_interval(8, 10)
    assert "| tal | 8/10 |" in md and f" {100 * lo:.0f}-{100 * hi:.0f}% |" in md
    # both, only TAL, only other, neither, p, Holm's p of two: 2 x 18/256 (the smaller) and 1.
    assert "| mppi_kinematic | 1 | 7 | 1 | 1 | 0.070 | 0.141 |" in md
    assert "| wmvct | 8 | 0 | 0 | 2 | 1.000 | 1.000 |" in md


def test_navigation_markdown_marks_a_planner_with_a_note_in_every_table():
    """A planner whose model changed since the run (``notes``): its rows marked, the note
    under the tables; the others as they were."""
    mod = _experiment()
    res = {**_result(), "notes": {"wmvct": "an older model"}}
    md = mod.markdown(res)
    assert md.count("| wmvct * |") == 2 and "\\* wmvct: an older model" in md    # the harder set and the pairing
    assert md.count("| tal |") == 1 and "| mppi_kinematic | 1 | 7 |" in md
    assert mod.markdown(_result()).count("*") == 0


def test_navigation_report_rerenders_the_markdown_from_its_json(tmp_path, capsys):
    mod = _experiment()
    src, out = tmp_path / "navigation.json", tmp_path / "o"
    src.write_text(json.dumps(_result()))
    assert mod.main(["--report", str(src), "--out", str(out)]) == 0
    md = (out / "navigation.md").read_text()
    assert md == mod.markdown(_result(), f"python experiments/navigation.py --report {src} --out {out}")
    assert "Made by `python experiments/navigation.py` (2 CPU cores). Rendered from its JSON by `" in md
    capsys.readouterr()
    bad = tmp_path / "bad.json"
    for content, reason in (("{}", "missing 'command'"), ("[1, 2", "Expecting")):
        bad.write_text(content)
        assert mod.main(["--report", str(bad), "--out", str(tmp_path / "p")]) == 2
        err = capsys.readouterr().err.strip()
        assert "not a navigation.json" in err and reason in err and "\n" not in err, err
    assert mod.main(["--report", str(tmp_path / "none.json"), "--out", str(tmp_path / "p")]) == 2
    err = capsys.readouterr().err.strip()
    assert "cannot read" in err and "No such file" in err and "\n" not in err
    assert not (tmp_path / "p").exists()                     # nothing written


def test_navigation_experiment_rejects_bad_input(tmp_path, capsys):
    mod = _experiment()
    out = str(tmp_path / "o")
    for argv, reason in ((["--scales", "1,fast"], "bad --scales"), (["--floors", "0.2,low"], "bad --floors"),
                         (["--floors", "1.5"], "must lie in [-1, 1)"), (["--val-trials", "0"], "must be >= 1"),
                         (["--hard-trials", "0"], "must be >= 1"), (["--hard-seed", "-5"], "must be >= 0"),
                         (["--sweep-workers", "0"], "--sweep-workers must be >= 1"),
                         (["--floors", "0.3", "--val-seed", "995"], "validation seeds overlap the test seeds"),
                         (["--floors", "0.3", "--val-seed", "1030"], "validation seeds overlap the test seeds")):
        assert mod.main(argv + ["--out", out]) == 2, argv
        err = capsys.readouterr().err.strip()
        assert reason in err and "\n" not in err, (argv, err)
    assert not (tmp_path / "o").exists()                     # nothing written


def test_cli(tmp_path, capsys):
    exe = [sys.executable, "-m", "taljax", "navigate"]
    out = tmp_path / "nav.json"
    r = subprocess.run(exe + ["--planner", "rb", "--trials", "2", "--time-limit", "5", "--jobs", "1", "--no-progress",
                              "--json", str(out)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    res = json.loads(out.read_text())
    assert res["planner"] == "rb" and len(res["trials"]) == 2
    assert {t["seed"] for t in res["trials"]} == {1000, 1001}
    assert all(t["outcome"] in navigate.OUTCOMES for t in res["trials"])
    bad = tmp_path / "bad.npz"
    bad.write_text("not a terrain")
    # Bad input in this process: the command's own checks, before any trial.
    from taljax.cli import main

    for args, msg in ((["--terrain", str(bad)], "cannot load the terrain"), (["--goal", "99", "0"], "outside the terrain")):
        code = main(["navigate", "--planner", "rb", "--trials", "1"] + args)
        err = capsys.readouterr().err
        assert code == 2 and msg in err and len(err.strip().splitlines()) == 1, err


def test_cli_navigate_resumes_from_the_trials_kept_beside_json(tmp_path, capsys):
    """`navigate --json F` keeps each finished trial in .F.trials.jsonl: a rerun takes the
    trials found there (their records as they were, timings included) and runs the rest;
    once F is written the journal goes."""
    from taljax.cli import main

    out = tmp_path / "trials.json"
    journal = tmp_path / ".trials.json.trials.jsonl"
    argv = ["navigate", "--planner", "rb", "--time-limit", "3", "--jobs", "1", "--no-progress", "--json", str(out)]
    cfg = navigate.TrialConfig(time_limit_s=3.0)
    first = navigate.run_trials("rb", 1, 1000, cfg, mppi_kw={"samples": 400, "horizon": 20}, jobs=1,
                                show_progress=False, journal=str(journal))   # as an interrupted run leaves it
    assert main(argv + ["--trials", "2"]) == 0
    capsys.readouterr()
    with open(out) as f:
        r = json.load(f)
    assert [t["seed"] for t in r["trials"]] == [1000, 1001]
    assert r["trials"][0] == first["trials"][0]          # taken from the journal, not run again
    assert not journal.exists()
