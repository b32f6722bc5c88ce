"""Data sets from bags: exact transitions on known motion, alignment, split hygiene, bad input."""

import dataclasses
import json
import math
import os
import sys

import numpy as np
import pytest

from taljax import bag, dataset as D, geometry, record
from taljax import terrain as T
from taljax.patches import footprint_points
from taljax.sim.perception import ElevationMapper, MapConfig
from taljax.sim.world import VehicleState

from _files import tree

# Circle motion, 10 degree ramp along +x.
R, V, RAMP = 0.5, 0.3, math.radians(10)
OMEGA = V / R
ODOM_DT, ODOM_T0 = 0.02, 0.013          # odometry off the tick grid on purpose
# Linear interpolation of a circle between 50 Hz samples deviates by the chord sagitta.
CHORD_TOL = R * (1 - math.cos(OMEGA * ODOM_DT / 2)) + 1e-9
# float32 storage of heights / controls / patch poses.
F32_TOL = 1e-5
# OpenCV's area interpolation at a non-integer ratio (360 / 64) weights the source cells to
# ~1e-4 relative: 5e-5 m over a 0.4 m ramp.
RESAMPLE_TOL = 5e-5


def _circle(t):
    th = OMEGA * t
    x, y = R * math.cos(th), R * math.sin(th)
    return x, y, th + math.pi / 2


def _write_synthetic(path, duration=12.0, odom_times=None, maps="ramp", cmd_period=0.1, topics=bag.SIM_TOPICS,
                     odom_dt=ODOM_DT, map_period=0.2, map_resolution=0.045, metadata=None):
    ramp = T.slope(RAMP, axis="x")
    mapper = ElevationMapper(ramp, MapConfig(noise_std=0.0, occlusion=False, resolution=map_resolution),
                             np.random.default_rng(0))
    times = odom_times if odom_times is not None else ODOM_T0 + odom_dt * np.arange(int(duration / odom_dt))
    # Odometry is logged in arrival order (log time increasing) whatever its stamps say.
    events = [("odom", t, ODOM_T0 + odom_dt * k) for k, t in enumerate(times)]
    events += [("cmd", 0.05 + cmd_period * k, 0.05 + cmd_period * k) for k in range(int(duration / cmd_period))]
    events += [("map", 0.07 + map_period * k, 0.07 + map_period * k) for k in range(int(duration / map_period))]
    events.sort(key=lambda e: (e[2], e[0]))
    with bag.BagWriter(path, topics, metadata=metadata) as w:
        for kind, t, log_t in events:
            x, y, yaw = _circle(t)
            pose = np.array([x, y, float(ramp.height_at(x, y)) + 0.06, 0.0, 0.0, yaw])
            if kind == "odom":
                w.odometry(t, VehicleState(t, pose, geometry.quat_from_euler(0, 0, yaw),
                                           np.array([V, 0, 0]), np.array([0, 0, OMEGA])), log_t=log_t)
            elif kind == "cmd":
                k = round((t - 0.05) / cmd_period)
                w.command(t, 0.001 * k, -0.5)
            else:
                m = mapper.observe(pose, t)
                if maps == "nan":
                    m = dataclasses.replace(m, heights=np.full_like(m.heights, np.nan))
                w.elevation_map(m)
    return ramp


@pytest.fixture(scope="module")
def circle_ds(tmp_path_factory):
    d = tmp_path_factory.mktemp("circle")
    ramp = _write_synthetic(str(d / "circle.mcap"))
    D.build([str(d / "circle.mcap")], str(d / "ds"), show_progress=False, jobs=1)
    return ramp, D.Dataset.load(str(d / "ds"))


def test_circle_on_ramp_gives_the_exact_transitions(circle_ds):
    ramp, ds = circle_ds
    a = ds.arrays
    t = np.asarray(a["tick_time"])
    # Ticks on the 10 Hz grid from the first tick with a command and a map (0.1 s) to the last odometry.
    assert np.allclose(t, np.arange(1, len(t) + 1) / 10, atol=1e-9)
    assert t[-1] == pytest.approx(math.floor((ODOM_T0 + ODOM_DT * (600 - 1)) * 10) / 10)
    for k in range(0, len(t), 7):
        x, y, yaw = _circle(t[k])
        p = a["tick_pose"][k]
        assert np.hypot(p[0] - x, p[1] - y) <= CHORD_TOL
        assert geometry.wrap_angle(p[5] - yaw) == pytest.approx(0.0, abs=1e-9)   # slerp is exact about z
        assert p[2] == pytest.approx(ramp.height_at(p[0], p[1]) + 0.06, abs=2 * CHORD_TOL * math.tan(RAMP) + 1e-6)
        # Command in force: published at 0.05 + 0.1 j <= t, value 0.001 j.
        j = math.floor((t[k] - 0.05) / 0.1 + 1e-9)
        assert a["tick_control"][k] == pytest.approx([0.001 * j, -0.5], abs=F32_TOL)
        # Newest map at or before the tick (maps at 0.07 + 0.2 m).
        m = math.floor((t[k] - 0.07) / 0.2 + 1e-9)
        assert a["map_time"][a["tick_map"][k]] == pytest.approx(0.07 + 0.2 * m, abs=1e-9)
        # Pose in the map frame.
        c = a["map_center"][a["tick_map"][k]]
        assert np.allclose(a["tick_pose_map"][k][:2], p[:2] - c)
    # Every consecutive pair is a transition; one segment, one block, no guard.
    assert np.array_equal(a["trans_tick"], np.arange(len(t) - 1))
    assert len(np.unique(a["tick_segment"])) == 1
    # The heading-frame increments of a circle: constant forward step and yaw change.
    d = geometry.heading_delta(a["tick_pose"][:-1], a["tick_pose"][1:])
    chord = 2 * R * math.sin(OMEGA * 0.1 / 2)
    assert np.allclose(np.hypot(d[:, 0], d[:, 1]), chord, atol=2 * CHORD_TOL)
    assert np.allclose(d[:, 5], OMEGA * 0.1, atol=1e-9)


def test_patches_match_the_terrain(circle_ds):
    ramp, ds = circle_ds
    a = ds.arrays
    geom = ds.config.patch_geometry
    assert a["patch_patch"].shape[1:] == geom.shape == (13, 9)
    assert len(a["patch_pose"]) == ds.config.patches_per_map * len(a["map_center"])
    assert a["patch_from_path"].mean() == pytest.approx(ds.config.path_fraction, abs=0.01)
    lim = ds.config.map_length / 2
    for k in range(0, len(a["patch_pose"]), 37):
        x, y, yaw = a["patch_pose"][k]
        X, Y = footprint_points(geom, x, y, yaw)
        assert np.abs(X).max() < lim and np.abs(Y).max() < lim       # the footprint lies in the map
        c = a["map_center"][a["patch_map"][k]]
        expected = ramp.height_at(X + c[0], Y + c[1])               # the terrain sampled directly
        assert np.allclose(a["patch_patch"][k], expected, atol=F32_TOL)


def test_slerp_numerics():
    qa = geometry.quat_from_euler(0, 0, 0.2)
    qb = geometry.quat_from_euler(0, 0, 1.4)
    for t in (0.0, 0.25, 0.5, 1.0):
        q = geometry.slerp(qa, qb, t)
        assert geometry.euler_from_quat(q)[2] == pytest.approx(0.2 + 1.2 * t, abs=1e-12)
    # A general rotation: the angle from qa grows linearly along the great circle.
    q0 = geometry.quat_from_euler(0.3, -0.2, 0.1)
    q1 = geometry.quat_from_euler(-0.5, 0.4, 1.9)
    full = 2 * math.acos(abs(float(np.dot(q0, q1))))
    for t in (0.1, 0.5, 0.9):
        q = geometry.slerp(q0, q1, t)
        assert 2 * math.acos(min(1.0, abs(float(np.dot(q0, q)))) ) == pytest.approx(t * full, abs=1e-9)
    # Shortest path: -q1 is the same rotation.
    assert np.allclose(np.abs(geometry.slerp(q0, -q1, 0.5)), np.abs(geometry.slerp(q0, q1, 0.5)), atol=1e-12)


def test_heading_delta_round_trip():
    rng = np.random.default_rng(0)
    a = rng.uniform(-1, 1, (100, 6)) * [3, 3, 0.5, 0.5, 0.5, math.pi]
    b = rng.uniform(-1, 1, (100, 6)) * [3, 3, 0.5, 0.5, 0.5, math.pi]
    assert np.allclose(geometry.apply_heading_delta(a, geometry.heading_delta(a, b)), b, atol=1e-12)


def test_stale_commands_and_maps_end_segments(tmp_path):
    # Commands every 0.8 s: older than the 0.5 s timeout for part of each period.
    _write_synthetic(str(tmp_path / "s.mcap"), duration=8.0, cmd_period=0.8)
    D.build([str(tmp_path / "s.mcap")], str(tmp_path / "ds"), show_progress=False, jobs=1)
    a = D.Dataset.load(str(tmp_path / "ds")).arrays
    t, seg = np.asarray(a["tick_time"]), np.asarray(a["tick_segment"])
    assert len(np.unique(seg)) > 5
    cmd_t = 0.05 + 0.8 * np.arange(10)
    age = t - cmd_t[np.searchsorted(cmd_t, t + 1e-6) - 1]
    assert age.max() <= 0.5 + 1e-6
    i = np.asarray(a["trans_tick"])
    assert np.all(seg[i] == seg[i + 1])                        # no transition spans two segments


def test_backwards_and_duplicate_stamps_split_without_mixing(tmp_path):
    times = list(ODOM_T0 + ODOM_DT * np.arange(300))            # 0 .. 6 s
    times += [times[-1]] * 3                                    # duplicates
    times += list(2.0 + ODOM_DT * np.arange(200))               # the clock jumps back to 2 s
    _write_synthetic(str(tmp_path / "b.mcap"), duration=10.0, odom_times=np.array(times))
    m = D.build([str(tmp_path / "b.mcap")], str(tmp_path / "ds"), show_progress=False, jobs=1)
    c = m["sources"][0]["counts"]
    assert c["duplicate_stamps"] == 3 and c["backward_stamps"] == 1
    a = D.Dataset.load(str(tmp_path / "ds")).arrays
    i = np.asarray(a["trans_tick"])
    t = np.asarray(a["tick_time"])
    assert np.allclose(t[i + 1] - t[i], 0.1)                    # every transition is one tick forward
    seg = np.asarray(a["tick_segment"])
    assert np.all(seg[i] == seg[i + 1])
    # The first clock run survives whole (ticks 0.1 .. 5.9 s; last odometry at 5.993 s).
    # After the jump the odometry runs on the old clock (2 .. 6 s) while commands and maps
    # are stamped 6 s on: no tick there has both, so nothing of it is mixed in.
    assert np.allclose(t, np.arange(1, 60) / 10)


def test_real_robot_maps_are_resampled_in_place():
    # A 360 x 360 map at 0.008 m (the real robot's) of a ramp, with a hole: area-resampled
    # to 64 x 64, a linear surface keeps its value at every target cell centre.
    n, res = 360, 0.008
    i = np.arange(n)[:, None]
    j = np.arange(n)[None, :]
    h = (0.1 * (i - (n - 1) / 2) * res + 0.03 * (j - (n - 1) / 2) * res + 0.2).astype(np.float32)
    h = np.broadcast_to(h, (n, n)).copy()
    holey = h.copy()
    holey[100:140, 200:260] = np.nan
    cfg = D.DatasetConfig()
    from taljax.terrain import ElevationMap

    out, known = D.resample_map(ElevationMap(h, res, (1.0, 2.0)), cfg)
    assert out.shape == (64, 64) and known.all()
    k = (np.arange(64) - 31.5) * cfg.map_resolution
    expected = 0.1 * k[:, None] + 0.03 * k[None, :] + 0.2
    assert np.allclose(out, expected, atol=RESAMPLE_TOL)
    out2, known2 = D.resample_map(ElevationMap(holey, res, (1.0, 2.0)), cfg)
    assert not known2.all() and known2.mean() > 0.9
    assert np.allclose(out2[known2], expected[known2], atol=2e-3)  # cells at the hole's rim mix in fill values


def test_fill_nearest_matches_brute_force():
    rng = np.random.default_rng(3)
    h = rng.uniform(0, 1, (30, 40)).astype(np.float32)
    h[rng.uniform(size=h.shape) < 0.7] = np.nan
    filled, known = D.fill_nearest(h)
    assert np.array_equal(filled[known], h[known])
    ki, kj = np.nonzero(known)
    for i, j in zip(*np.nonzero(~known)):
        d = np.hypot(ki - i, kj - j)
        # OpenCV's 5x5 distance mask is within 2% of Euclidean; the value taken is that of
        # a known cell at (near) the smallest distance.
        near = d <= d.min() * 1.02 + 1e-9
        assert filled[i, j] in set(h[ki[near], kj[near]].tolist())


@pytest.fixture(scope="module")
def small_recording(tmp_path_factory):
    d = tmp_path_factory.mktemp("rec")
    specs = record.plan("rocks", 2.0, seed=0, bag_minutes=1.0) + record.plan("planar", 2.0, seed=0, bag_minutes=1.0)
    record.record(specs, str(d / "bags"), jobs=2, show_progress=False)
    return d


@pytest.fixture(scope="module")
def small_split(small_recording, tmp_path_factory):
    """The recording built once with 10 s blocks (the split the tests below inspect)."""
    out = tmp_path_factory.mktemp("split") / "a"
    D.build([str(small_recording / "bags")], str(out), cfg=D.DatasetConfig(block_s=10.0), show_progress=False)
    return out


def test_split_has_no_leakage_and_is_seeded(small_recording, small_split, tmp_path):
    cfg = D.DatasetConfig(block_s=10.0)
    ds = D.Dataset.load(str(small_split))
    a = ds.arrays
    tr_t = np.asarray(a["trans_tick"])[ds.train.transitions]
    te_t = np.asarray(a["trans_tick"])[ds.test.transitions]
    train_ticks = set(tr_t) | set(tr_t + 1)
    test_ticks = set(te_t) | set(te_t + 1)
    assert train_ticks.isdisjoint(test_ticks)
    # Neighbouring transitions never land on both sides.
    assert not (set(tr_t + 1) & set(te_t)) and not (set(te_t + 1) & set(tr_t))
    assert set(np.asarray(a["tick_map"])[list(train_ticks)]).isdisjoint(np.asarray(a["tick_map"])[list(test_ticks)])
    # Patches follow their maps; about 10% test, per kind.
    assert set(np.asarray(a["patch_map"])[ds.train.patches]).isdisjoint(np.asarray(a["patch_map"])[ds.test.patches])
    for kind in ("rocks", "planar"):
        n_tr, n_te = len(ds.view("train", kind)), len(ds.view("test", kind))
        assert n_te > 0 and 0.04 < n_te / (n_tr + n_te) < 0.25
    # Deterministic by seed.
    D.build([str(small_recording / "bags")], str(tmp_path / "b"), cfg=cfg, show_progress=False)
    b = D.Dataset.load(str(tmp_path / "b"))
    for name in ("trans_split", "tick_pose", "patch_pose", "patch_patch", "map_heights"):
        assert np.array_equal(a[name], b.arrays[name])
    D.build([str(small_recording / "bags")], str(tmp_path / "c"), cfg=dataclasses.replace(cfg, seed=1),
            show_progress=False)
    assert not np.array_equal(a["trans_split"], D.Dataset.load(str(tmp_path / "c")).arrays["trans_split"])
    # Normalisation statistics come from the train split only.
    d = geometry.heading_delta(ds.train.transition_arrays(ds.train.transitions)["pose"],
                               ds.train.transition_arrays(ds.train.transitions)["pose_next"])
    assert np.allclose(ds.stats["delta"]["mean"], d.mean(axis=0), atol=1e-9)


def test_new_terrain_kinds_leave_the_others_split_alone(small_recording, small_split, tmp_path):
    """Adding course bags to a data set (``paper`` + ``courses``) keeps every rock and
    planar transition on its side of the split, so test errors stay comparable."""
    cfg = D.DatasetConfig(block_s=10.0)
    specs = record.plan("tricky", 1.0, seed=0, bag_minutes=1.0)
    record.record(specs, str(tmp_path / "courses"), jobs=1, show_progress=False)
    D.build([str(small_recording / "bags"), str(tmp_path / "courses")], str(tmp_path / "b"), cfg=cfg,
            show_progress=False)
    a, b = D.Dataset.load(str(small_split)), D.Dataset.load(str(tmp_path / "b"))
    assert b.manifest["kinds"] == ["planar", "rocks", "tricky"]
    for split in ("train", "test"):
        for kind in ("rocks", "planar"):
            va, vb = a.view(split, kind), b.view(split, kind)
            pa = va.transition_arrays(va.transitions)["pose"]
            pb = vb.transition_arrays(vb.transitions)["pose"]
            assert pa.shape == pb.shape and np.array_equal(pa, pb), (split, kind)
    n_tr, n_te = len(b.view("train", "tricky")), len(b.view("test", "tricky"))
    assert n_te > 0 and 0.04 < n_te / (n_tr + n_te) < 0.25


def test_batches_fixed_size_seeded_each_once(small_recording, tmp_path):
    D.build([str(small_recording / "bags")], str(tmp_path / "ds"), show_progress=False)
    v = D.Dataset.load(str(tmp_path / "ds")).train
    bs = 64
    batches = list(v.transition_batches(bs, seed=5))
    assert len(batches) == len(v) // bs
    assert all(b["pose"].shape == (bs, 6) and b["control"].shape == (bs, 2) for b in batches)
    ticks = np.concatenate([b["tick"] for b in batches])
    assert len(np.unique(ticks)) == len(ticks)                # each transition at most once per epoch
    again = list(v.transition_batches(bs, seed=5))
    assert all(np.array_equal(x["tick"], y["tick"]) for x, y in zip(batches, again))
    other = next(v.transition_batches(bs, seed=6))
    assert not np.array_equal(other["tick"], batches[0]["tick"])
    pb = next(v.patch_batches(32, seed=0))
    assert pb["patch"].shape == (32, 13, 9) and pb["pose"].shape == (32, 3)
    starts = v.sequence_starts(20)
    blk = np.asarray(v.ds.arrays["tick_block"])
    assert len(starts) > 0 and np.all(blk[starts + 20] == blk[starts])


def _bag_without(path, drop_role):
    """A small sim bag lacking one role's topic."""
    topics = dataclasses.replace(bag.SIM_TOPICS, **{drop_role: "/unused"})
    _write_synthetic(path, duration=2.0, topics=topics)


def test_missing_topic_names_it_and_lists_present(tmp_path):
    _bag_without(str(tmp_path / "x.mcap"), "command")
    with pytest.raises(D.DatasetError, match=r"missing topic /cmd_vel \(command\); topics present: .*/odom"):
        D.build([str(tmp_path / "x.mcap")], str(tmp_path / "ds"), show_progress=False, jobs=1)
    assert sorted(os.listdir(tmp_path)) == ["x.mcap"]       # nothing half-written


def test_wrong_message_type(tmp_path):
    # /cmd_vel carrying odometry messages.
    topics = dataclasses.replace(bag.SIM_TOPICS, odometry="/cmd_vel", command="/other")
    _write_synthetic(str(tmp_path / "w.mcap"), duration=2.0, topics=topics)
    with pytest.raises(D.DatasetError, match="has type nav_msgs/msg/Odometry, expected geometry_msgs/msg/Twist"):
        D.build([str(tmp_path / "w.mcap")], str(tmp_path / "ds"), show_progress=False, jobs=1,
                topics=dataclasses.replace(bag.SIM_TOPICS, odometry="/cmd_vel", command="/cmd_vel"))


def test_truncated_bag_and_skip_bad(tmp_path):
    _write_synthetic(str(tmp_path / "good.mcap"), duration=4.0)
    data = (tmp_path / "good.mcap").read_bytes()
    (tmp_path / "bad.mcap").write_bytes(data[: len(data) // 2])
    with pytest.raises(D.DatasetError, match="bad.mcap: truncated"):
        D.build([str(tmp_path)], str(tmp_path / "ds"), show_progress=False, jobs=1)
    assert not (tmp_path / "ds").exists()
    m = D.build([str(tmp_path)], str(tmp_path / "ds"), show_progress=False, jobs=1, skip_bad=True)
    assert [os.path.basename(s["path"]) for s in m["skipped"]] == ["bad.mcap"]
    assert "truncated" in m["skipped"][0]["reason"]
    assert [os.path.basename(s["path"]) for s in m["sources"]] == ["good.mcap"]


def test_empty_bag_and_all_nan_maps(tmp_path):
    with bag.BagWriter(str(tmp_path / "empty.mcap")):
        pass
    with pytest.raises(D.DatasetError, match="empty.mcap: topic /odom \\(odometry\\) has no messages"):
        D.build([str(tmp_path / "empty.mcap")], str(tmp_path / "ds"), show_progress=False, jobs=1)
    _write_synthetic(str(tmp_path / "nan.mcap"), duration=2.0, maps="nan")
    with pytest.raises(D.DatasetError, match=r"all 10 elevation maps on /elevation_map are empty \(NaN\)"):
        D.build([str(tmp_path / "nan.mcap")], str(tmp_path / "ds"), show_progress=False, jobs=1)
    assert not (tmp_path / "ds").exists()
    assert not [f for f in os.listdir(tmp_path) if f.startswith(".")]


def test_dataset_directory_has_normal_permissions(circle_ds):
    import stat

    mask = os.umask(0)
    os.umask(mask)
    assert stat.S_IMODE(os.stat(circle_ds[1].path).st_mode) == 0o777 & ~mask  # not mkdtemp's 0700


def test_existing_output_and_unknown_inputs(tmp_path):
    _write_synthetic(str(tmp_path / "g.mcap"), duration=2.0)
    (tmp_path / "ds").mkdir()
    with pytest.raises(D.DatasetError, match="already exists"):
        D.build([str(tmp_path / "g.mcap")], str(tmp_path / "ds"), show_progress=False, jobs=1)
    with pytest.raises(D.DatasetError, match="no such file"):
        D.build([str(tmp_path / "nope.mcap")], str(tmp_path / "ds2"), show_progress=False, jobs=1)
    with pytest.raises(D.DatasetError, match="not a taljax data set"):
        D.Dataset.load(str(tmp_path / "ds"))


def test_topics_presets_and_files(tmp_path):
    assert D.load_topics("real").elevation_map == "/elevation_mapping/elevation_map_raw"
    (tmp_path / "t.json").write_text(json.dumps({"odometry": "/my/odom", "command": "/joy_cmd"}))
    t = D.load_topics(str(tmp_path / "t.json"))
    assert (t.odometry, t.command, t.elevation_map) == ("/my/odom", "/joy_cmd", "/elevation_map")
    with pytest.raises(D.DatasetError, match="not a preset"):
        D.load_topics("nonsense")


def test_cli_build_and_info(tmp_path, capsys):
    import subprocess
    import sys

    _write_synthetic(str(tmp_path / "c.mcap"), duration=6.0)
    r = subprocess.run([sys.executable, "-m", "taljax", "dataset", "build", str(tmp_path / "c.mcap"), "--out",
                        str(tmp_path / "ds"), "--no-progress", "--jobs", "1"], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    assert "train:" in r.stdout and "transitions" in r.stdout
    r = subprocess.run([sys.executable, "-m", "taljax", "dataset", "info", str(tmp_path / "ds"), "--json"],
                       capture_output=True, text=True, timeout=60)
    m = json.loads(r.stdout)
    assert m["format_version"] == D.FORMAT_VERSION and m["sources"][0]["rates_hz"]["odometry"] == 50.0
    from taljax import cli

    assert cli.main(["dataset", "build", str(tmp_path / "c.mcap"), "--out", str(tmp_path / "ds")]) == 2
    assert "already exists" in capsys.readouterr().err
    assert cli.main(["dataset", "build", str(tmp_path / "c.mcap"), "--out", str(tmp_path / "x"),
                     "--topics", "real"]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "missing topic /dlio/odom_node/odom" in err and "topics present" in err
    with pytest.raises(SystemExit) as e:
        cli.main(["dataset", "build", str(tmp_path / "c.mcap"), "--out", str(tmp_path / "y"), "--rate", "0"])
    assert e.value.code == 2


def test_real_robot_like_bag(tmp_path):
    """Real-stack topics, 360 x 360 maps at 0.008 m, other rates, no taljax metadata."""
    _write_synthetic(str(tmp_path / "robot.mcap"), duration=8.0, topics=bag.REAL_TOPICS, odom_dt=0.01,
                     cmd_period=0.05, map_period=0.25, map_resolution=0.008)
    m = D.build([str(tmp_path / "robot.mcap")], str(tmp_path / "ds"), topics=D.load_topics("real"), kind="rocks",
                show_progress=False, jobs=1)
    src = m["sources"][0]
    assert src["kind"] == "rocks" and not src["sim_metadata"]
    assert src["map_source"] == {"shape": [360, 360], "resolution": 0.008}
    assert src["rates_hz"] == {"odometry": 100.0, "commands": 20.0, "maps": 4.0}
    ds = D.Dataset.load(str(tmp_path / "ds"))
    a = ds.arrays
    assert a["map_heights"].shape[1:] == (64, 64)
    t = np.asarray(a["tick_time"])
    assert np.allclose(np.diff(t), 0.1)                       # 10 Hz model ticks from 100 Hz odometry
    for k in range(0, len(t), 11):
        x, y, _ = _circle(t[k])
        assert np.hypot(a["tick_pose"][k][0] - x, a["tick_pose"][k][1] - y) <= R * (1 - math.cos(OMEGA * 0.005)) + 1e-9
        j = math.floor((t[k] - 0.05) / 0.05 + 1e-9)           # 20 Hz commands: the one in force
        assert a["tick_control"][k][0] == pytest.approx(0.001 * j, abs=F32_TOL)
    # Area-resampled maps of the ramp keep the ramp's heights at the model's cells.
    ramp = T.slope(RAMP, axis="x")
    kk = (np.arange(64) - 31.5) * ds.config.map_resolution
    c = a["map_center"][0]
    expected = ramp.height_at(c[0] + kk[:, None], c[1] + kk[None, :])
    known = a["map_known"][0].astype(bool)
    assert np.allclose(a["map_heights"][0][known], expected[known], atol=RESAMPLE_TOL)


# ---------------------------------------------------------------------------------------
# Where a data set may be written; bags given twice; interrupts

def _no_strays(d):
    return not [f for f in os.listdir(d) if ".partial-" in f or ".old-" in f]


def test_out_that_is_or_holds_an_input_is_refused(tmp_path):
    bags = tmp_path / "bags"
    bags.mkdir()
    _write_synthetic(str(bags / "a.mcap"), duration=2.0)
    (tmp_path / "link").symlink_to(bags)
    before = tree(tmp_path)
    cases = [([bags], bags, "contains the input"),                  # out == the input folder
             ([bags / "a.mcap"], bags / "a.mcap", "is the input"),    # out == the input file
             ([bags], tmp_path, "contains the input"),                # out above the input
             ([tmp_path / "link"], bags, "contains the input"),       # through a link
             ([bags / "a.mcap"], tmp_path / "link", "contains the input")]
    for inputs, out, what in cases:
        with pytest.raises(D.DatasetError, match=f"^--out {out} {what} .*a.mcap; write the data set elsewhere$"):
            D.build([str(p) for p in inputs], str(out), overwrite=True, show_progress=False, jobs=1)
    assert tree(tmp_path) == before and _no_strays(tmp_path) and _no_strays(bags)


def test_overwrite_replaces_only_a_data_set(tmp_path):
    _write_synthetic(str(tmp_path / "a.mcap"), duration=2.0)
    _write_synthetic(str(tmp_path / "b.mcap"), duration=3.0)
    (tmp_path / "home").mkdir()
    (tmp_path / "home" / "precious.txt").write_text("keep me")
    (tmp_path / "file").write_text("keep me too")
    before = tree(tmp_path)
    for out, what in [("home", "is not a taljax data set"), ("file", "is a file, not a data set")]:
        with pytest.raises(D.DatasetError, match=f"^--out {tmp_path / out} {what}.*replaces only a data set"):
            D.build([str(tmp_path / "a.mcap")], str(tmp_path / out), overwrite=True, show_progress=False, jobs=1)
    assert tree(tmp_path) == before and _no_strays(tmp_path)
    # A data set is replaced, with nothing of the old one left.
    m1 = D.build([str(tmp_path / "a.mcap")], str(tmp_path / "ds"), show_progress=False, jobs=1)
    m2 = D.build([str(tmp_path / "b.mcap")], str(tmp_path / "ds"), overwrite=True, show_progress=False, jobs=1)
    assert D.Dataset.load(str(tmp_path / "ds")).manifest["sources"] == m2["sources"] != m1["sources"]
    assert m2["split"]["train"]["ticks"] + m2["split"]["test"]["ticks"] > \
        m1["split"]["train"]["ticks"] + m1["split"]["test"]["ticks"]
    assert _no_strays(tmp_path)


def test_interrupt_leaves_the_old_data_set_as_it_was(tmp_path, monkeypatch):
    """KeyboardInterrupt while assembling, while renaming the new data set into place, or a
    Ctrl-C (SIGINT) arriving during the renames: the old data set byte for byte, no temp dirs."""
    import signal

    _write_synthetic(str(tmp_path / "a.mcap"), duration=2.0)
    _write_synthetic(str(tmp_path / "b.mcap"), duration=3.0)
    D.build([str(tmp_path / "a.mcap")], str(tmp_path / "ds"), show_progress=False, jobs=1)
    before = tree(tmp_path)
    real_replace = os.replace

    def interrupt(*_a, **_k):
        raise KeyboardInterrupt

    def replace_interrupted(src, dst):  # the new data set's rename into place (from .ds.partial-*)
        if os.path.basename(src).startswith(".ds.partial-"):
            raise KeyboardInterrupt
        real_replace(src, dst)

    def replace_signalled(src, dst):    # a Ctrl-C arrives during the first rename
        signal.raise_signal(signal.SIGINT)
        real_replace(src, dst)

    builder = sys.modules["taljax.dataset.builder"]
    for target, fake in [(builder, ("_assemble", interrupt)), (os, ("replace", replace_interrupted)),
                         (os, ("replace", replace_signalled))]:
        with monkeypatch.context() as mp_:
            mp_.setattr(target, *fake)
            with pytest.raises(KeyboardInterrupt):
                D.build([str(tmp_path / "b.mcap")], str(tmp_path / "ds"), overwrite=True, show_progress=False,
                        jobs=1)
        assert tree(tmp_path) == before, fake[0]
        assert sorted(os.listdir(tmp_path)) == ["a.mcap", "b.mcap", "ds"]


def test_duplicate_bags_are_read_once(small_recording, tmp_path):
    """A folder and a file in it, two paths to one file, a copy: each bag read once, the data
    set exactly the one built from the unique bags, no tick on both sides of the split."""
    import shutil

    src = small_recording / "bags"
    bags, copy = tmp_path / "bags", tmp_path / "copy"
    bags.mkdir()
    copy.mkdir()
    for f in ("rocks_s0_000.mcap", "planar_s0_000.mcap"):
        shutil.copy(src / f, bags / f)
    shutil.copy(src / "rocks_s0_000.mcap", copy / "again.mcap")
    cfg = D.DatasetConfig(block_s=10.0)
    ref = D.build([str(bags)], str(tmp_path / "ref"), cfg=cfg, show_progress=False, jobs=1)
    m = D.build([str(bags), str(bags / "planar_s0_000.mcap"), str(tmp_path / "." / "bags" / "rocks_s0_000.mcap"),
                 str(copy)], str(tmp_path / "dup"), cfg=cfg, show_progress=False, jobs=1)
    kept = {f: str(bags / f) for f in ("rocks_s0_000.mcap", "planar_s0_000.mcap")}
    assert m["duplicates"] == [
        {"path": kept["planar_s0_000.mcap"], "same_as": kept["planar_s0_000.mcap"], "reason": "same file"},
        {"path": kept["rocks_s0_000.mcap"], "same_as": kept["rocks_s0_000.mcap"], "reason": "same file"},
        {"path": str(copy / "again.mcap"), "same_as": kept["rocks_s0_000.mcap"], "reason": "same content"}]
    assert ref["duplicates"] == [] and m["sources"] == ref["sources"] and m["split"] == ref["split"]
    a, b = D.Dataset.load(str(tmp_path / "ref")), D.Dataset.load(str(tmp_path / "dup"))
    assert a.arrays.keys() == b.arrays.keys()
    for name in a.arrays:
        assert np.array_equal(a.arrays[name], b.arrays[name]), name
    tt = np.asarray(b.arrays["trans_tick"])
    pose = np.asarray(b.arrays["tick_pose"])
    train = {tuple(p) for p in pose[np.concatenate([tt[b.train.transitions], tt[b.train.transitions] + 1])]}
    test = {tuple(p) for p in pose[np.concatenate([tt[b.test.transitions], tt[b.test.transitions] + 1])]}
    assert test and not train & test
