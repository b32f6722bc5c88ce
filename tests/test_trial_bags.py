"""Navigation trials recorded as ROS 2 bags (``taljax navigate --bags``): what the robot saw
and did, in the messages ``taljax simulate`` writes, so that ``taljax dataset build`` reads
a planner's driving as it reads a recording. The reference is a recording of the same
drive: the trial's commands replayed through :func:`taljax.record.record_bag`, the
recorder's own loop, on the same layout from the same start; both bags must give the
same data set, array for array."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from taljax import cli, navigate, record
from taljax import dataset as D
from taljax.bag import read_bag
from taljax.sim.perception import MapConfig
from taljax.trial_outputs import FORMAT, TrialOutputs, file_name

SEED = 1000
# No sensor noise: the recorder's mapper and the trial's draw their noise from different
# seeds (the recorder's from the bag spec, the trial's from the layout), so only a
# noise-free map is the same in both; everything else is as navigate drives.
QUIET = MapConfig(noise_std=0.0)
# 6 s of the rule-based planner: it drives onto the rocks without getting stuck (the
# monitor's 5 s window would end the trial and make the recorder reset the robot).
CFG = navigate.TrialConfig(time_limit_s=6.0, map=QUIET)


class _Replay:
    """A driver for :func:`record.record_bag` that sends a trial's commands, one a tick,
    from the trial's start."""

    def __init__(self, start, commands):
        self.start, self.commands, self.i = start, commands, 0

    def start_pose(self):
        return tuple(self.start)

    def reset(self, t):
        pass

    def act(self, t, pose, dt):
        u = self.commands[self.i]
        self.i += 1
        return float(u[0]), float(u[1])


@pytest.fixture(scope="module")
def trial(tmp_path_factory):
    """One rule-based trial on tricky layout SEED with its bag; ``(record, bag path)``."""
    d = tmp_path_factory.mktemp("trial")
    r = navigate.run_trials("rb", 1, SEED, CFG, jobs=1, show_progress=False,
                            outputs=TrialOutputs(bags=str(d / "bags")))
    return r["trials"][0], d / "bags" / file_name("rb", SEED, "bags")


def test_the_trial_bag_holds_what_the_robot_saw_and_did(trial):
    """Odometry at 50 Hz over the whole trial, its last pose the record's; a command a
    tick; a map every 0.2 s that the planner was given; the ground truth; the events
    start, goal and the outcome at the trial's end; the trial's settings in the metadata."""
    rec, path = trial
    b = read_bag(str(path))
    t_end = rec["time_s"]
    assert rec["outcome"] == "timeout" and t_end == pytest.approx(CFG.time_limit_s)
    np.testing.assert_allclose(b.odom_t - b.odom_t[0], np.arange(len(b.odom_t)) / navigate.ODOM_RATE_HZ, atol=1e-6)
    assert len(b.odom_t) == round(t_end * navigate.ODOM_RATE_HZ) + 1
    np.testing.assert_allclose(b.odom_position[-1], rec["path"][-1], atol=1e-4)   # the record rounds to 0.1 mm
    assert len(b.cmd_t) == rec["plans"] == round(t_end / navigate.TICK)
    assert len(b.map_t) == round(t_end * CFG.map.rate_hz)                         # none after the end
    assert b.terrain is not None
    events = [(round(t - b.odom_t[0], 6), e["event"]) for t, e in b.events]
    assert events == [(0.0, "start"), (0.0, "goal"), (round(t_end, 6), "timeout")]
    assert b.events[1][1]["xy"] == pytest.approx(rec["goal"]) and b.events[2][1]["reason"] == "time limit"
    meta = b.metadata
    assert meta["format"] == FORMAT and meta["trial"]["planner"] == "rb" and meta["trial"]["seed"] == SEED
    assert meta["trial"]["kind"] == "tricky_trials" and meta["trial"]["config"]["time_limit_s"] == CFG.time_limit_s


def test_the_trial_bag_is_the_data_set_a_recording_of_the_same_drive_gives(trial, tmp_path):
    """The trial's commands driven again by the recorder's loop into a simulate bag: both
    bags build the same arrays, every one of them (transitions, poses, twists, controls,
    maps, patches, splits), and the same terrain kind."""
    rec, path = trial
    b = read_bag(str(path))
    spec = record.BagSpec(name="replay", terrain="tricky", terrain_seed=SEED, seed=0, duration_s=rec["time_s"],
                          map=QUIET, walls=True)
    ref = tmp_path / "ref"
    ref.mkdir()
    stats = record.record_bag(spec, str(ref / "replay.mcap"), driver=_Replay(rec["start"], b.cmd))
    assert stats["resets"] == 0
    r = read_bag(str(ref / "replay.mcap"))
    np.testing.assert_array_equal(r.cmd, b.cmd)
    np.testing.assert_array_equal(r.odom_position, b.odom_position)   # the same physics, step for step
    data = {"trial": tmp_path / "data_trial", "ref": tmp_path / "data_ref"}
    for name, src in (("trial", path.parent), ("ref", ref)):      # the split is drawn per kind: one for both
        D.build([str(src)], str(data[name]), kind="tricky", show_progress=False)
    files = sorted(f for f in os.listdir(data["ref"]) if f.endswith(".npy"))
    assert files == sorted(f for f in os.listdir(data["trial"]) if f.endswith(".npy")) and len(files) > 20
    for f in files:
        np.testing.assert_array_equal(np.load(data["trial"] / f), np.load(data["ref"] / f), err_msg=f)
    # Without --kind, trials are a kind of their own: added to a recording, they leave its
    # split as it was.
    both = tmp_path / "data_both"
    D.build([str(ref), str(path.parent)], str(both), show_progress=False)
    m = json.loads((both / "manifest.json").read_text())
    assert m["kinds"] == ["tricky", "tricky_trials"]
    alone = np.load(data["ref"] / "tick_split.npy")
    mine = np.load(both / "tick_bag.npy") == [s["path"] for s in m["sources"]].index(str(ref / "replay.mcap"))
    np.testing.assert_array_equal(np.load(both / "tick_split.npy")[mine], alone)


def test_a_trial_is_the_same_with_its_bag_and_with_its_replay(tmp_path):
    """Recording changes nothing of the drive: the records with and without outputs are
    equal (the measured compute times aside; the replay adds the view's own numbers)."""
    def simulated(r):
        return [{k: t[k] for k in plain["trials"][0] if k not in navigate.MEASURED} for t in r["trials"]]

    plain = navigate.run_trials("rb", 1, SEED + 1, CFG, jobs=1, show_progress=False)
    both = navigate.run_trials("rb", 1, SEED + 1, CFG, jobs=1, show_progress=False,
                               outputs=TrialOutputs(replays=str(tmp_path), bags=str(tmp_path)))
    assert sorted(os.listdir(tmp_path)) == sorted(file_name("rb", SEED + 1, k) for k in ("bags", "replays"))
    assert simulated(both) == simulated(plain)


def test_navigate_bags_cli_and_its_refusals(tmp_path, capsys):
    """``--bags DIR`` makes its folder and says where the bags went; before any trial it
    refuses a folder that is a file, a bag that exists (without --overwrite), a file that
    is no bag (even with --overwrite) and a --json that is one of the bags, in one line."""
    out = tmp_path / "new" / "bags"
    argv = ["navigate", "--planner", "rb", "--trials", "1", "--seed", str(SEED), "--time-limit", "1",
            "--no-progress", "--bags", str(out)]
    assert cli.main(argv) == 0
    assert f"bags: 1 trial bag(s) in {out}" in capsys.readouterr().out
    assert os.listdir(out) == [file_name("rb", SEED, "bags")]
    (tmp_path / "file").write_text("x")
    (tmp_path / "notbag").mkdir()
    (tmp_path / "notbag" / file_name("rb", SEED, "bags")).write_text("not a bag")
    cases = [(argv, "already exists (use --overwrite"),
             (argv[:-1] + [str(tmp_path / "file")], "is not a folder"),
             (argv[:-1] + [str(tmp_path / "notbag"), "--overwrite"], "an MCAP bag"),
             (argv + ["--overwrite", "--json", str(out / file_name("rb", SEED, "bags"))], "is one of --bags's bags")]
    for a, message in cases:
        assert cli.main(a) == 2, a
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and message in err[0], (a, err)
    assert (tmp_path / "notbag" / file_name("rb", SEED, "bags")).read_text() == "not a bag"   # nothing lost


def test_the_driving_code_imports_neither_the_view_nor_the_bag_writer():
    """``taljax.navigate`` runs trials with the log and callback it is given: importing it
    (and running a trial) loads no module of taljax.viewer, taljax.bag or taljax.trial_outputs."""
    code = ("import sys; from taljax import navigate, terrain as T; "
            "navigate.run_trials('rb', 1, 1000, navigate.TrialConfig(time_limit_s=0.5), jobs=1, show_progress=False); "
            "print(sorted(m for m in sys.modules if m.split('.')[:2] in "
            "(['taljax', 'viewer'], ['taljax', 'bag'], ['taljax', 'trial_outputs'])))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.strip().splitlines()[-1] == "[]"
