"""Experiment scripts run on small data and produce what they promise."""

import json
import pathlib
import subprocess
import sys

from taljax import record

from _experiments import load

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_plot_recording_makes_a_png(tmp_path):
    spec = record.plan("rocks", 0.2, seed=3)[0]
    record.record_bag(spec, str(tmp_path / "r.mcap"))
    out = tmp_path / "rec.png"
    r = subprocess.run([sys.executable, str(ROOT / "experiments" / "plot_recording.py"), str(tmp_path / "r.mcap"),
                        "--out", str(out)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    import cv2

    img = cv2.imread(str(out))
    assert img is not None and img.shape[0] > 400 and img.shape[1] > 800
    assert img.std() > 20  # a drawn figure, not a blank canvas


def test_plot_recording_rejects_a_non_bag(tmp_path):
    (tmp_path / "x.mcap").write_text("nope")
    r = subprocess.run([sys.executable, str(ROOT / "experiments" / "plot_recording.py"), str(tmp_path / "x.mcap"),
                        "--out", str(tmp_path / "o.png")], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "not an MCAP file" in r.stderr
    assert not (tmp_path / "o.png").exists()


def _run(path, outcomes, seed0=41):
    trials = [{"seed": seed0 + i, "outcome": o, "time_s": 8.0} for i, o in enumerate(outcomes)]
    run = {"planner": "tal", "level": "hard", "seed": seed0, "n_trials": len(trials),
           "successes": outcomes.count("success"), "time_s_mean": 8.0, "trials": trials,
           "outcomes": {o: outcomes.count(o) for o in set(outcomes)}}
    path.write_text(json.dumps(run))
    return str(path)


def test_compare_runs_pairs_by_layout_with_the_exact_sign_test_and_holm(tmp_path, capsys):
    """Base 5 of 10; run A reaches those 5 and 3 more (only A: 3, only base: 0: p = 2 / 2^3
    = 0.25); run B swaps one for another (1 / 1: p = 1). Holm over two: 0.5 and 1. Runs on
    other layouts and files that are no run are refused in one line."""
    s, f = "success", "stuck"
    base = _run(tmp_path / "base.json", [s] * 5 + [f] * 5)
    a = _run(tmp_path / "a.json", [s] * 8 + [f] * 2)
    b = _run(tmp_path / "b.json", [s] * 4 + [f, s] + [f] * 4)
    mod = load("compare_runs")
    out = tmp_path / "out"
    assert mod.main(["--base", f"nav={base}", "--run", f"a={a}", "--run", f"b={b}", "--out", str(out)]) == 0
    res = json.loads((out / "compare.json").read_text())
    ra, rb = res["runs"]["a"], res["runs"]["b"]
    assert (ra["only_a"], ra["only_b"], ra["p_value"], ra["p_holm"]) == (3, 0, 0.25, 0.5)
    assert (rb["only_a"], rb["only_b"], rb["p_value"], rb["p_holm"]) == (1, 1, 1.0, 1.0)
    assert "| a | 8 |" in (out / "compare.md").read_text()
    other = _run(tmp_path / "o.json", [s] * 10, seed0=100)
    (tmp_path / "x.json").write_text("[]")
    for run, msg in ((f"o={other}", "same layouts"), (f"x={tmp_path / 'x.json'}", "is not a taljax navigate"),
                     ("nameless", "give NAME=RUN.json")):
        capsys.readouterr()
        assert mod.main(["--base", f"nav={base}", "--run", run, "--out", str(tmp_path / "o2")]) == 2
        err = capsys.readouterr().err
        assert msg in err and len(err.strip().splitlines()) == 1
