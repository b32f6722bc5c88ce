"""experiments/stuck_diagnosis.py: a stuck trial replayed as it was driven (the same path),
the terrain under it and the forced commands' progress reported; bad input refused in one
line before anything is driven."""

from __future__ import annotations

import json

import numpy as np
import pytest

from taljax import navigate
from taljax.robot import VehicleParams

from _experiments import load

# Backing out for the forced time goes at most the reverse top speed's distance; 10% over
# it for the suspension's settling and the wheels' slip on the rock.
REVERSE_SLACK = 1.1


def test_a_stuck_trial_is_replayed_as_recorded(tmp_path):
    """The rule-based planner on tricky layout 1000 ends stuck (at 11.7 s, as
    test_on_policy's stall study uses it): the replay drives the recorded path, the terrain
    terms are numbers, each forced command's progress is a distance, and the report's two
    files are written."""
    r = navigate.run_trials("rb", 1, 1000, navigate.TrialConfig(time_limit_s=15.0), jobs=1, show_progress=False)
    assert r["trials"][0]["outcome"] == "stuck"
    run = tmp_path / "run.json"
    run.write_text(json.dumps(r))
    mod = load("stuck_diagnosis")
    out = tmp_path / "out"
    assert mod.main(["--run", str(run), "--out", str(out), "--no-progress"]) == 0
    res = json.loads((out / "stuck_diagnosis.json").read_text())
    assert res["stuck_trials"] == 1 and res["same_drive"] == 1
    row = res["rows"][0]
    assert row["seed"] == 1000 and np.isfinite(row["belly_rise_m"]) and len(row["pose"]) == 6
    assert set(row["forced_moved_m"]) == {f"{u[0]:g},{u[1]:g}" for u in mod.FORCED}
    most = VehicleParams().max_speed_reverse * mod.FORCE_FOR_S * REVERSE_SLACK
    assert all(0.0 <= v <= most for v in row["forced_moved_m"].values())
    assert (out / "stuck_diagnosis.md").read_text().count("\n| 1000 |") == 1


@pytest.mark.parametrize("content, extra, message", [
    (None, [], "cannot read it"),
    ({"trials": 3}, [], "not a taljax navigate --json run"),
    ({"planner": "rb", "mode": "realtime", "trials": []}, [], "a realtime run"),
    ({"planner": "rb", "level": "tricky", "trials": [{"seed": 1, "outcome": "success"}]}, [], "no trial ended stuck"),
    ({"planner": "nope", "level": "tricky", "trials": [{"seed": 1, "outcome": "stuck", "time_s": 9.0}]}, [],
     "is no taljax planner"),
    ({"planner": "rb", "trials": []}, ["--limit", "0"], "--limit must be >= 1"),
    ({"planner": "rb", "trials": [{"seed": 1, "outcome": "stuck", "time_s": 9.0}]}, [],
     "names neither a course level nor a terrain file"),
    ({"planner": "rb", "level": "tricky", "trials": [{"seed": 1, "outcome": "stuck"}]}, [],
     "a stuck trial without its seed and time_s"),
])
def test_bad_input_is_refused_in_one_line(tmp_path, capsys, content, extra, message):
    run = tmp_path / "run.json"
    if content is not None:
        run.write_text(json.dumps(content))
    out = tmp_path / "out"
    assert load("stuck_diagnosis").main(["--run", str(run), "--out", str(out), "--no-progress"] + extra) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("stuck_diagnosis: error: ") and message in err[0], err
    assert not out.exists()
