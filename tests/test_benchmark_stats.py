"""The planning benchmark's statistics: the per-round paired ratios against the peers and
the host's stolen CPU share (``benchmarks/planning_frequency.py``, ``benchmarks/_util.py``)."""

import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "benchmarks"))
import _util  # noqa: E402
import planning_frequency as pf  # noqa: E402


def test_paired_ratios_round_by_round():
    # Round medians (s) in a run whose machine slowed down 2x after two rounds: within
    # every round taljax's plan took 0.9x jax_mppi's time.
    peer = [0.010, 0.010, 0.020, 0.020, 0.020]
    ours = [0.009, 0.009, 0.018, 0.018, 0.018]
    torch = [0.030, 0.024, 0.060, 0.060, 0.060]
    rows = pf.paired_ratios({"jax_mppi command": peer, "taljax plan": ours, "pytorch_mppi command": torch})
    by = {(r["peer"], r["planner"]): r for r in rows}
    assert set(by) == {("jax_mppi command", "taljax plan"), ("pytorch_mppi command", "taljax plan")}
    jm = by["jax_mppi command", "taljax plan"]
    assert jm["rounds"] == 5 and jm["target"] == 1.0
    np.testing.assert_allclose([jm["median"], jm["p25"], jm["p75"]], 1 / 0.9)
    assert jm["share_at_target"] == 1.0
    pt = by["pytorch_mppi command", "taljax plan"]
    # ratios 30/9, 24/9, 60/18 x 3: four of five at least 3x, the median 10/3
    np.testing.assert_allclose(pt["median"], 10 / 3)
    assert pt["share_at_target"] == pytest.approx(4 / 5)


def test_paired_ratios_skip_planners_not_measured():
    assert pf.paired_ratios({"taljax plan": [0.01]}) == []


def test_steal_share():
    assert _util.steal_share((10, 1000), (60, 2000)) == pytest.approx(0.05)
    # no time passed, or no /proc/stat: no share
    assert _util.steal_share((10, 1000), (10, 1000)) is None
    assert _util.steal_share(None, (10, 1000)) is None
    now = _util.cpu_times()
    if now is not None:       # Linux: cumulative ticks, steal a part of the total
        assert 0 <= now[0] <= now[1]


def test_benchmarks_write_by_default_only_where_git_ignores(tmp_path):
    """A benchmark run without --json/--out leaves the checkout as it was: its default
    output is under a folder git ignores, and every script's default is that folder."""
    import glob
    import re
    import subprocess

    root = os.path.join(os.path.dirname(__file__), "..")
    probe = os.path.relpath(_util.default_out("planning_frequency.json"), root)
    if subprocess.run(["git", "-C", root, "rev-parse"], capture_output=True).returncode != 0:
        pytest.skip("not a git checkout")
    assert subprocess.run(["git", "-C", root, "check-ignore", "-q", probe]).returncode == 0, probe
    for script in glob.glob(os.path.join(root, "benchmarks", "*.py")):
        text = open(script).read()
        assert not re.search(r'default=os\.path\.join\([^)]*"results"', text), script   # the committed folder
