"""Recording: 10 minutes of driving on rocks (two 5-minute bags; no NaN, tyres on the surface, events present),
determinism, orientation of recorded maps, interruption safety, resumption, and the CLI."""

import dataclasses
import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest
from mcap.reader import make_reader

from taljax import bag, cli, record
from taljax import terrain as T
from taljax.sim.perception import MapConfig

from _signals import sigint_not_ignored

# The bound on tyres below the surface.
MAX_PENETRATION_M = 0.01
# Recorded map cells are the terrain plus the configured per-observation noise;
# 5 sigma bounds every one of the thousands of cells compared.
MAP_NOISE_SIGMAS = 5.0


@pytest.fixture(scope="module")
def ten_minutes_on_rocks(tmp_path_factory):
    """10 minutes of driving on rocks as two 5-minute bags (two layouts), recorded side by
    side on the two cores: ``[(spec, path, stats, bag data)]``."""
    specs = record.plan("rocks", 10.0, seed=11, bag_minutes=5.0)
    out = tmp_path_factory.mktemp("rocks")
    manifest = record.record(specs, str(out), jobs=2, show_progress=False)
    stats = {e["spec"]["name"]: e["stats"] for e in manifest["bags"]}
    return [(s, str(out / f"{s.name}.mcap"), stats[s.name], bag.read_bag(str(out / f"{s.name}.mcap")))
            for s in specs]


def test_ten_minutes_random_driving_on_rocks_is_sound(ten_minutes_on_rocks):
    assert sum(spec.duration_s for spec, *_ in ten_minutes_on_rocks) == 600.0
    for _spec, _path, stats, d in ten_minutes_on_rocks:
        assert stats["numerical"] == 0
        assert np.isfinite(d.odom_position).all() and np.isfinite(d.odom_quat).all()
        assert np.isfinite(d.odom_linear).all() and np.isfinite(d.odom_angular).all()
        assert stats["max_penetration_m"] < MAX_PENETRATION_M
    assert sum(stats["distance_m"] for _, _, stats, _ in ten_minutes_on_rocks) > 60  # it drove, not parked


def test_data_contains_rollovers_and_stuck_events(ten_minutes_on_rocks):
    total = {"rollover": 0, "stuck": 0}
    for _, _, stats, d in ten_minutes_on_rocks:
        kinds = [e["event"] for _, e in d.events]
        assert kinds.count("rollover") == stats["rollover"]
        assert kinds.count("stuck") == stats["stuck"]
        assert kinds.count("reset") == stats["resets"]
        total = {k: n + stats[k] for k, n in total.items()}
    assert total["rollover"] > 0 and total["stuck"] > 0, total


def test_topic_rates(ten_minutes_on_rocks):
    for spec, _path, _, d in ten_minutes_on_rocks:
        assert len(d.cmd_t) == spec.duration_s * 10                 # 10 Hz control
        assert len(d.map_t) == spec.duration_s * spec.map.rate_hz   # 5 Hz maps
        dt = np.diff(d.odom_t)
        assert np.median(dt) == pytest.approx(1 / spec.odom_rate_hz)  # 50 Hz >= 20 Hz
        assert (dt >= 0).all()                                       # time never goes back


def test_recorded_terrain_and_maps_match_the_ground_truth(ten_minutes_on_rocks):
    for spec, _, _, d in ten_minutes_on_rocks:
        truth = record.make_terrain(spec)
        assert np.array_equal(d.terrain.heights, truth.heights)      # exact round trip
        assert d.terrain.origin == pytest.approx(truth.origin)
        # Every known map cell is the true terrain at that cell, within sensor noise:
        # this pins the map's orientation and placement on an asymmetric rock field.
        n = d.maps.shape[1]
        offs = (np.arange(n) - (n - 1) / 2) * d.map_resolution
        for k in range(0, len(d.maps), 97):
            X = d.map_center[k, 0] + offs[:, None]
            Y = d.map_center[k, 1] + offs[None, :]
            known = np.isfinite(d.maps[k])
            err = np.abs(d.maps[k] - truth.height_at(X, Y))[known]
            assert known.sum() > 50 and err.max() < MAP_NOISE_SIGMAS * spec.map.noise_std


def test_ramp_map_orientation_through_a_bag(tmp_path):
    """An asymmetric terrain (ramp along +x) comes back from the bag the right way round."""
    ramp = T.slope(math.radians(8), axis="x")
    spec = dataclasses.replace(record.plan("planar", 0.05, 0)[0], map=MapConfig(noise_std=0.0, occlusion=False))
    record.make_terrain, orig = (lambda s: ramp), record.make_terrain
    try:
        record.record_bag(spec, str(tmp_path / "ramp.mcap"))
    finally:
        record.make_terrain = orig
    d = bag.read_bag(tmp_path / "ramp.mcap")
    n = d.maps.shape[1]
    offs = (np.arange(n) - (n - 1) / 2) * d.map_resolution
    X, Y = d.map_center[0, 0] + offs[:, None], d.map_center[0, 1] + offs[None, :]
    assert np.allclose(d.maps[0], ramp.height_at(X, Y), atol=1e-5)
    # Rising along the first index (+x); flat where the map reaches past the grid's edge.
    assert np.all(np.diff(d.maps[0], axis=0) >= 0)
    assert d.maps[0][-1].mean() - d.maps[0][0].mean() > 0.1


def _messages(path):
    with open(path, "rb") as f:
        return [(c.topic, m.log_time, m.data) for _s, c, m in make_reader(f).iter_messages(log_time_order=True)]


def test_same_seed_same_messages(tmp_path):
    spec = record.plan("rocks", 0.5, seed=4)[0]
    record.record_bag(spec, str(tmp_path / "a.mcap"))
    record.record_bag(spec, str(tmp_path / "b.mcap"))
    a, b = _messages(tmp_path / "a.mcap"), _messages(tmp_path / "b.mcap")
    assert len(a) > 1000 and a == b
    other = record.plan("rocks", 0.5, seed=5)[0]
    record.record_bag(other, str(tmp_path / "c.mcap"))
    assert _messages(tmp_path / "c.mcap") != a


def test_plan_splits_and_reshuffles():
    specs = record.plan("rocks", 12.0, seed=0, bag_minutes=5.0)
    assert [s.duration_s for s in specs] == [300.0, 300.0, 120.0]
    assert len({s.terrain_seed for s in specs}) == 3          # a new layout per bag
    paper = record.preset("paper", 0)
    assert sum(s.duration_s for s in paper if s.terrain == "rocks") == 1800
    assert sum(s.duration_s for s in paper if s.terrain == "planar") == 1800
    assert len({s.terrain_seed for s in paper if s.terrain == "rocks"}) == 6
    # The shipped checkpoints were trained on exactly these layouts: adding kinds to
    # terrain.KINDS must not reshuffle them.
    assert paper[0].terrain_seed == 1610069009 and paper[0].name == "paper_rocks_s0_000"
    courses = record.preset("courses", 0)
    for level in T.COURSES:
        mine = [s for s in courses if s.terrain == level]
        assert sum(s.duration_s for s in mine) == 1800 and len({s.terrain_seed for s in mine}) == 6
    # No recorded course is a navigation trial's layout (validation 1..40, test from 1000).
    assert all(s.terrain_seed >= T.NAV_SEEDS for s in courses + record.plan("hard", 60.0, seed=3))
    with pytest.raises(ValueError, match="positive"):
        record.plan("rocks", -1.0, 0)
    with pytest.raises(ValueError, match="unknown terrain"):
        record.plan("moon", 1.0, 0)


def test_walled_preset_records_other_layouts_walled_in(tmp_path):
    courses, walled = record.preset("courses", 0), record.preset("walled", 0)
    # The unwalled recording is the shipped models' data: the walled one must not reshuffle it.
    assert (courses[0].terrain_seed, courses[6].terrain_seed) == (1706525667, 1467336133)
    assert not any(s.walls for s in courses) and all(s.walls for s in walled)
    assert [s.terrain for s in walled] == [s.terrain for s in courses]
    assert sum(s.duration_s for s in walled) == 3600
    assert not {s.terrain_seed for s in walled} & {s.terrain_seed for s in courses}
    assert all(s.terrain_seed >= T.NAV_SEEDS for s in walled)
    spec = dataclasses.replace(walled[-1], duration_s=6.0)
    ter = record.make_terrain(spec)
    ref = T.course(spec.terrain_seed, "hard", walls=True)
    np.testing.assert_array_equal(ter.heights, ref.heights)
    ys = ter.origin[1] + ter.resolution * np.arange(ter.heights.shape[1])
    assert (ter.heights[:, np.abs(ys) >= ref.params["walls"][1]] == T.COURSE_WALL_HEIGHT).all()
    # The bag carries the walled ground truth and says so in its metadata.
    path = tmp_path / "walled.mcap"
    record.record_bag(spec, str(path))
    d = bag.read_bag(path)
    np.testing.assert_array_equal(d.terrain.heights, ref.heights)  # float32 both ways
    assert d.metadata["spec"]["walls"] is True
    assert d.metadata["terrain_params"]["walls"] == ref.params["walls"]
    with pytest.raises(ValueError, match="walls are for course terrains"):
        record.plan("rocks", 1.0, 0, walls=True)


def test_interrupted_recording_leaves_no_partial_bag(tmp_path):
    spec = record.plan("planar", 0.5, seed=0)[0]

    def interrupt(_seconds):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        record.record_bag(spec, str(tmp_path / "x.mcap"), progress=interrupt)
    assert os.listdir(tmp_path) == []


def test_record_runs_in_parallel_and_resumes(tmp_path):
    specs = record.plan("planar", 0.2, seed=1, bag_minutes=0.1)
    m1 = record.record(specs, str(tmp_path), jobs=2, show_progress=False)
    files = sorted(f for f in os.listdir(tmp_path) if f.endswith(".mcap"))
    assert files == [s.name + ".mcap" for s in specs]
    assert not [f for f in os.listdir(tmp_path) if f.startswith(".")]
    assert m1["last_run"]["recorded_sim_s"] == pytest.approx(12.0)
    # A worker process records exactly what the same spec records in this process.
    record.record_bag(specs[0], str(tmp_path.parent / "inproc.mcap"))
    assert _messages(tmp_path / files[0]) == _messages(tmp_path.parent / "inproc.mcap")
    mtimes = [os.path.getmtime(tmp_path / f) for f in files]
    # A half-written leftover of an earlier crash is replaced, finished bags are kept.
    (tmp_path / ".junk.mcap.partial").write_bytes(b"x")
    m2 = record.record(specs, str(tmp_path), jobs=2, show_progress=False)
    assert m2["last_run"]["recorded_sim_s"] == 0
    assert [os.path.getmtime(tmp_path / f) for f in files] == mtimes
    assert all("stats" in b for b in m2["bags"])
    with open(tmp_path / "manifest.json") as f:
        assert json.load(f)["bags"][0]["file"] == files[0]


@pytest.fixture(scope="module")
def three_seconds(tmp_path_factory):
    """A recording of one 3 s planar bag (seed 1): ``DIR/bags``; tests copy it."""
    d = tmp_path_factory.mktemp("three")
    specs = record.plan("planar", 0.05, seed=1)
    record.record(specs, str(d / "bags"), jobs=1, show_progress=False)
    return specs, d / "bags"


def _files(d):
    return {f: (d / f).read_bytes() for f in sorted(os.listdir(d))}


def test_simulate_into_a_data_set_or_other_files_is_refused(three_seconds, tmp_path, capsys):
    import shutil

    from taljax import dataset as D

    specs, bags = three_seconds
    D.build([str(bags)], str(tmp_path / "ds"), cfg=D.DatasetConfig(block_s=1.0), show_progress=False, jobs=1)
    (tmp_path / "home").mkdir()
    (tmp_path / "home" / "precious.txt").write_text("keep me")
    shutil.copytree(bags, tmp_path / "bags")
    (tmp_path / "bags" / "notes.txt").write_text("mine")
    for out, reason in [("ds", "is a taljax data set, not a recording: record into another --out"),
                        ("home", "holds precious.txt, which is not part of a taljax recording"),
                        ("bags", "holds notes.txt, which is not part of a taljax recording")]:
        before = _files(tmp_path / out)
        assert cli.main(["simulate", "--terrain", "planar", "--minutes", "0.05", "--seed", "1", "--out",
                         str(tmp_path / out), "--no-progress"]) == 2
        err = capsys.readouterr().err.strip()
        assert f"--out {tmp_path / out} {reason}" in err and "\n" not in err
        with pytest.raises(ValueError, match=reason.split(":")[0]):
            record.record(specs, str(tmp_path / out), jobs=1, show_progress=False)
        assert _files(tmp_path / out) == before                 # manifest bytes and all unchanged
    D.Dataset.load(str(tmp_path / "ds"))                         # still loads


def test_recording_into_a_folder_with_other_bags_adds_to_it(three_seconds, tmp_path):
    import shutil

    specs1, bags = three_seconds
    shutil.copytree(bags, tmp_path / "b")
    with open(tmp_path / "b" / "manifest.json") as f:
        m1 = json.load(f)
    specs2 = record.plan("rocks", 0.1, seed=2)
    m2 = record.record(specs2, str(tmp_path / "b"), jobs=1, show_progress=False)
    with open(tmp_path / "b" / "manifest.json") as f:
        assert json.load(f) == m2
    assert [b["file"] for b in m2["bags"]] == ["planar_s1_000.mcap", "rocks_s2_000.mcap"]
    assert m2["bags"][0] == m1["bags"][0]                        # spec and statistics kept
    assert m2["bags"][1]["spec"] == json.loads(json.dumps(specs2[0].to_json()))
    assert m2["bags"][1]["stats"]["duration_s"] == 6.0
    assert m2["total_sim_s"] == 9.0 and m1["total_sim_s"] == 3.0
    run = m2["last_run"]
    assert (run["planned"], run["recorded"], run["recorded_sim_s"], run["already_present"], run["complete"]) == \
        (1, ["rocks_s2_000.mcap"], 6.0, 0, True)
    # Both runs again: nothing recorded, everything listed.
    m3 = record.record(specs1 + specs2, str(tmp_path / "b"), jobs=1, show_progress=False)
    assert m3["bags"] == m2["bags"] and m3["total_sim_s"] == 9.0
    assert (m3["last_run"]["recorded"], m3["last_run"]["recorded_sim_s"], m3["last_run"]["already_present"]) == \
        ([], 0, 2)


def test_same_bag_name_with_another_spec_is_refused(three_seconds, tmp_path):
    import shutil

    specs, bags = three_seconds
    shutil.copytree(bags, tmp_path / "b")
    before = _files(tmp_path / "b")
    path = tmp_path / "b" / "planar_s1_000.mcap"
    longer = record.plan("planar", 0.1, seed=1)                  # same name, 6 s instead of 3
    reseeded = [dataclasses.replace(specs[0], seed=specs[0].seed + 1)]
    finer = [dataclasses.replace(specs[0], map=MapConfig(resolution=0.03))]
    for other, was, now in [(longer, "duration_s 3.0", "duration_s 6.0"),
                            (reseeded, f"seed {specs[0].seed}", f"seed {specs[0].seed + 1}"),
                            (finer, "map.resolution 0.045", "map.resolution 0.03")]:
        message = f"^{path} was recorded with {was}; this run's planar_s1_000 has {now}: record into another --out$"
        with pytest.raises(ValueError, match=message):
            record.record(other, str(tmp_path / "b"), jobs=1, show_progress=False)
        assert _files(tmp_path / "b") == before
    # Without the manifest (a run killed before writing it), the spec stored in the bag decides.
    os.unlink(tmp_path / "b" / "manifest.json")
    with pytest.raises(ValueError, match=f"^{path} was recorded with seed"):
        record.record(reseeded, str(tmp_path / "b"), jobs=1, show_progress=False)
    m = record.record(specs, str(tmp_path / "b"), jobs=1, show_progress=False)
    assert m["last_run"]["recorded"] == [] and [b["file"] for b in m["bags"]] == ["planar_s1_000.mcap"]
    assert _files(tmp_path / "b")["planar_s1_000.mcap"] == before["planar_s1_000.mcap"]


@pytest.mark.parametrize("argv,message", [
    (["simulate", "--minutes", "-1"], "must be in (0, 6000.0]"),
    (["simulate", "--minutes", "abc"], "not a number"),
    (["simulate", "--terrain", "moon"], "invalid choice"),
    (["simulate", "--seed", "-3"], "must be in [0, 4294967295]"),
    (["simulate", "--jobs", "0", "--minutes", "0.1"], "argument --jobs: must be in [1, 1024]"),
    (["simulate", "--preset", "nope"], "invalid choice"),
])
def test_cli_rejects_bad_arguments(argv, message, capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert message in err and "\n" not in err


def test_cli_walls_only_on_courses(tmp_path, capsys):
    assert cli.main(["simulate", "--walls", "--minutes", "0.1", "--out", str(tmp_path / "b")]) == 2
    err = capsys.readouterr().err.strip()
    assert "walls are for course terrains" in err and "\n" not in err
    assert not (tmp_path / "b").exists()


def test_cli_unwritable_out(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert cli.main(["simulate", "--minutes", "0.1", "--out", str(blocker / "sub")]) == 2
    err = capsys.readouterr().err.strip()
    assert "cannot create --out" in err and "\n" not in err
    assert cli.main(["simulate", "--minutes", "0.1", "--out", str(blocker)]) == 2
    assert "not a directory" in capsys.readouterr().err


def test_cli_bag_info_bad_files(tmp_path, capsys):
    (tmp_path / "a.txt").write_text("hello")
    assert cli.main(["bag", "info", str(tmp_path / "a.txt")]) == 2
    assert "not an MCAP file" in capsys.readouterr().err
    good = tmp_path / "g.mcap"
    with bag.BagWriter(good) as w:
        for k in range(100):
            w.command(k * 0.1, 0.5, 0.0)
    (tmp_path / "cut.mcap").write_bytes(good.read_bytes()[:-40])
    assert cli.main(["bag", "info", str(tmp_path / "cut.mcap")]) == 2
    assert "truncated" in capsys.readouterr().err


def test_cli_end_to_end(tmp_path):
    """The installed console script: record, then `bag info` (as a user runs them)."""
    exe = [sys.executable, "-m", "taljax"]
    r = subprocess.run(exe + ["simulate", "--terrain", "planar", "--minutes", "0.2", "--seed", "2",
                              "--out", str(tmp_path), "--no-progress"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "1 bag(s)" in r.stdout
    r = subprocess.run(exe + ["bag", "info", str(tmp_path / "planar_s2_000.mcap"), "--json"],
                       capture_output=True, text=True, timeout=60)
    info = json.loads(r.stdout)
    counts = {t["topic"]: t["count"] for t in info["topics"]}
    assert counts["/cmd_vel"] == 120 and counts["/elevation_map"] == 60 and counts["/taljax/terrain"] == 1
    assert info["duration_s"] > 12.0


def test_cli_interrupted_keeps_finished_bags_and_nothing_partial(tmp_path):
    """Ctrl-C in a terminal (SIGINT to the whole process group) during `taljax simulate`:
    the workers ignore it, the parent stops them: exit 130 with one message and no worker
    traceback, every kept bag valid, no partial files."""
    import signal
    import time

    # 300 short bags: the first is done in about a second, and the whole recording would
    # take minutes, so the interrupt always lands mid-run (30 bags once finished before it).
    with sigint_not_ignored():
        proc = subprocess.Popen([sys.executable, "-m", "taljax", "simulate", "--terrain", "rocks", "--minutes", "30",
                                 "--bag-minutes", "0.1", "--jobs", "2", "--out", str(tmp_path), "--no-progress"],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not [f for f in os.listdir(tmp_path) if f.endswith(".mcap")
                                                and not f.startswith(".")]:
        time.sleep(0.2)
    os.killpg(proc.pid, signal.SIGINT)
    _out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "interrupted" in lines[0], err   # no worker's traceback
    names = os.listdir(tmp_path)
    bags = sorted(f for f in names if f.endswith(".mcap"))
    assert bags and len(bags) < 300                     # some finished, not all
    assert not [f for f in names if f.startswith(".")]  # no partial or temp file
    for f in bags:
        bag.bag_info(tmp_path / f)                       # each one a complete MCAP
    with open(tmp_path / "manifest.json") as f:
        m = json.load(f)
    assert [b["file"] for b in m["bags"]] == bags and m["last_run"]["complete"] is False


def test_pool_workers_leave_ctrl_c_to_the_parent():
    """The initializers of the recording's and the data-set build's worker pools make a
    worker ignore SIGINT (a terminal sends it to the whole process group)."""
    import signal

    from taljax import dataset as D

    from taljax import executor

    for init in (lambda: executor._init_local(None, None, ()), D._ignore_sigint):
        previous = signal.signal(signal.SIGINT, signal.default_int_handler)
        try:
            init()
            assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
        finally:
            signal.signal(signal.SIGINT, previous)
            executor._progress = None


def test_real_robot_map_resolution_through_a_bag(tmp_path):
    """The real robot's 0.008 m maps (360 x 360) record and read back."""
    spec = dataclasses.replace(record.plan("rocks", 0.02, 0)[0], map=MapConfig(resolution=0.008))
    record.record_bag(spec, str(tmp_path / "fine.mcap"))
    d = bag.read_bag(tmp_path / "fine.mcap")
    assert d.maps.shape[1:] == (360, 360) and d.map_resolution == 0.008
    assert np.isfinite(d.maps[-1]).sum() > 1000
