"""The ROS 1 nodes: the drive node's safety rules (no ROS needed), GridMap messages through
genpy and the project's decoder, and, through a real roscore, the closed loop with the
simulator, bad input and shutdown. The ROS tests skip where ROS 1 is not installed and
are required in CI (TALJAX_REQUIRE_ROS=1, set by .ci/run, which installs Debian's ros-core)."""

import functools
import json
import math
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from taljax.ros1 import state
from taljax.terrain import ElevationMap

REQUIRE_ROS = os.environ.get("TALJAX_REQUIRE_ROS") == "1"
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# Phase transitions: a reason shows from the first tick after the data turned bad, at
# most one map period (0.2 s) plus the stale limit (0.5 s) plus a tick (0.1 s) later.
SETTLE_S = 0.9
FLOAT32_ATOL = 1e-6  # m: heights of about 1 m averaged in float64, stored as float32 (6e-8 relative)
MAX_RATE_HZ = 10.5   # the node's 10 Hz; a tick's sleep ending a few ms early is jitter


@functools.lru_cache(maxsize=None)
def _ros_missing():
    """Why ROS 1 is not usable here (None when it is): checked in a child process, so this
    process's sys.path stays the virtual environment's."""
    r = subprocess.run([sys.executable, "-c", "from taljax import ros1; print(ros1.available() or '')"],
                       capture_output=True, text=True, timeout=120, env=_env())
    return (r.stdout.strip() or None) if r.returncode == 0 else f"ROS check failed: {r.stderr.strip()[-300:]}"


def _env(**kw):
    return dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""), **kw)


def needs_ros(f):
    @functools.wraps(f)
    def wrapped(*a, **kw):
        why = _ros_missing()
        if why is not None:
            assert not REQUIRE_ROS, f"CI must install ROS 1 (TALJAX_REQUIRE_ROS=1): {why}"
            pytest.skip(f"ROS 1 not available: {why}")
        return f(*a, **kw)
    return wrapped


def _snap(**kw):
    base = dict(odometry_t=10.0, pose=np.zeros(6), prev_delta=np.zeros(6), map_t=10.0,
                emap=ElevationMap(np.zeros((4, 4), np.float32), 0.045, (0.0, 0.0)), map_error=None,
                goal=np.array([2.0, 0.0]))
    base.update(kw)
    return state.Snapshot(**base)


def test_check_names_every_bad_input_and_passes_good_data():
    cfg = state.SafetyConfig(odometry_timeout_s=0.5, map_timeout_s=1.5)
    topics = {"odometry": "/odom", "elevation_map": "/map"}
    nan_map = ElevationMap(np.full((4, 4), np.nan, np.float32), 0.045, (0.0, 0.0))
    cases = [
        (_snap(), 10.2, None),
        (_snap(odometry_t=None, pose=None, prev_delta=None), 10.2, "no odometry yet on /odom"),
        (_snap(), 10.51, "odometry on /odom is stale (0.5 s old, limit 0.5 s)"),
        (_snap(pose=np.array([0, 0, 0, np.nan, 0, 0])), 10.2, "odometry pose is not finite"),
        (_snap(map_t=None, emap=None), 10.2, "no map yet on /map"),
        (_snap(emap=None, map_error="unknown definition"), 10.2, "map on /map unusable: unknown definition"),
        (_snap(odometry_t=11.5), 11.6, "map on /map is stale (1.6 s old, limit 1.5 s)"),
        (_snap(emap=nan_map), 10.2, "map on /map has no known cell"),
        (_snap(goal=None), 10.2, "no goal yet"),
    ]
    for snap, now, want in cases:
        got = state.check(now, snap, cfg, topics)
        assert (got is None) if want is None else got.startswith(want), (want, got)


def test_drive_config_refuses_bad_workers_before_building_a_planner():
    from taljax.ros1 import drive

    drive.DriveConfig(workers=2).validate()
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="workers must be an integer >= 1"):
            drive.DriveConfig(workers=bad).validate()


def test_the_node_plans_the_trajectories_only_when_it_publishes_them():
    """Without --publish-plan the node's planner skips PlanInfo's trajectories (nothing
    reads them); with it, the chosen plan [H, 6] and every rollout [K, H, 6] are there."""
    from taljax.ros1 import drive

    for publish in (False, True):
        p, res, cells = drive.build_planner(drive.DriveConfig(samples=32, horizon=6, publish_plan=publish))
        assert p.config.trajectories is publish and (res, cells) == (2.88 / 64, 64)
        info = p.last_plan                  # of the warm-up plan build_planner runs
        if publish:
            assert info.chosen.shape == (6, 6) and info.rollouts.shape == (32, 6, 6)
        else:
            assert info.chosen is None and info.rollouts is None and info.costs.shape == (32,)


def test_reasons_log_a_new_reason_at_once_the_same_one_per_period_and_the_recovery_once():
    r = state.Reasons(period=2.0)
    stale = "odometry on /odom is stale ({:.1f} s old, limit 0.5 s)"
    log = [(t, r.update(t, stale.format(t - 9.4))) for t in np.round(np.arange(10.0, 14.05, 0.1), 1)]
    warned = [t for t, entry in log if entry is not None]
    # A stale age growing each tick is one reason: logged at 10.0, 12.0, 14.0 only.
    assert np.allclose(warned, [10.0, 12.0, 14.0]) and all(e[0] == "warn" for _, e in log if e)
    assert r.update(14.1, "no map yet on /map")[1] == "zero command: no map yet on /map"   # a new one: at once
    assert r.update(14.2, None) == ("info", "recovered, planning again (was: no map yet on /map)")
    assert r.update(14.3, None) is None
    assert r.counts == {"odometry on /odom is stale": 41, "no map yet on /map": 1}


def test_increment_spans_the_models_step_from_the_odometry_history():
    # 50 Hz odometry driving along +x at 0.5 m/s with a constant yaw rate.
    hist = [(t, np.array([0.5 * t, 0.0, 0.0, 0.0, 0.0, 0.2 * t])) for t in np.arange(0, 0.5, 0.02)]
    d = state.increment(hist, 0.1)
    a, b = hist[-6][1], hist[-1][1]                              # 0.10 s apart
    c, s = math.cos(a[5]), math.sin(a[5])
    want = [c * (b[0] - a[0]) + s * (b[1] - a[1]), -s * (b[0] - a[0]) + c * (b[1] - a[1]), 0, 0, 0, b[5] - a[5]]
    assert np.allclose(d, want, atol=1e-12)
    inputs = state.Inputs()
    for t, p in hist:
        inputs.odometry(100.0 + t, t, p)
    inputs.odometry(101.0, 0.0, np.ones(6))                       # time went back: history restarts
    snap = inputs.snapshot()
    assert np.array_equal(snap.pose, np.ones(6)) and np.allclose(snap.prev_delta[[0, 1, 2, 5]], 0)


def test_resample_averages_a_finer_map_onto_the_models_grid():
    """A 0.007 m map (412 cells: 2.884 m, its cell centres never on a 0.045 m cell's edge)
    onto 64 x 64 cells of 0.045 m about the same centre, against a direct loop over the
    target cells: each the mean of the known source cells whose centres lie inside it."""
    n, r, cells, res, c = 412, 0.007, 64, 0.045, (1.3, -0.4)
    src = c[0] + (np.arange(n) - (n - 1) / 2) * r, c[1] + (np.arange(n) - (n - 1) / 2) * r
    h = (0.3 * src[0][:, None] - 0.1 * src[1][None, :] + 0.02 * np.sin(40 * src[0][:, None])).astype(np.float32)
    h[100:180, 50:90] = np.nan                                  # unknown source cells
    h[:, :4] = np.nan                                           # edge cells partly unknown
    out = state.resample(ElevationMap(h, r, c, 7.0, "odom"), res, cells)
    want = np.full((cells, cells), np.nan)
    for i in range(cells):
        lo_x = c[0] - cells * res / 2 + i * res
        ii = (src[0] >= lo_x) & (src[0] < lo_x + res)
        for j in range(cells):
            lo_y = c[1] - cells * res / 2 + j * res
            block = h[np.ix_(ii, (src[1] >= lo_y) & (src[1] < lo_y + res))]
            if np.isfinite(block).any():
                want[i, j] = np.nanmean(block.astype(np.float64))
    assert out.heights.shape == (cells, cells) and out.resolution == res and out.center == c and out.time == 7.0
    assert np.array_equal(np.isnan(out.heights), np.isnan(want)) and np.isnan(want).any()
    assert np.allclose(out.heights, want, atol=FLOAT32_ATOL, equal_nan=True)


@needs_ros
def test_grid_map_messages_round_trip_in_both_layouts_through_genpy_and_the_decoder():
    """Simulator side (genpy-generated class, the real package's md5sum) to the drive side
    (raw bytes decoded with the connection's definition): exact, for an asymmetric map in
    both layouts with a circular-buffer offset; other types and definitions refused. The
    plan's Path and the best rollouts' markers carry the poses given, best first."""
    code = r"""
import io, numpy as np
from taljax.ros1 import import_rospy; rospy = import_rospy()
from taljax.ros1 import messages as M
from taljax.terrain import ElevationMap
assert M.grid_map_class()._md5sum == "95681e052b1f73bf87b7eb984382b401"   # grid_map_msgs/GridMap (ROS 1)
h = (np.arange(6)[:, None] * 10 + np.arange(5)[None, :]).astype(np.float32); h[1, 3] = np.nan
e = ElevationMap(h, 0.045, (1.5, -0.3))
for row_major, start in ((False, (0, 0)), (True, (2, 3)), (False, (4, 1))):
    b = io.BytesIO(); M.grid_map(e, rospy.Time(12, 5), 3, row_major=row_major, start_index=start).serialize(b)
    d = M.decode_grid_map(b.getvalue(), "grid_map_msgs/GridMap", M.GRID_MAP_DEFINITION, topic="/map")
    assert np.array_equal(d.heights, h, equal_nan=True) and d.center == (1.5, -0.3) and d.resolution == 0.045
    assert abs(d.time - 12.000000005) < 1e-9
poses = np.array([[0.1 * i, 0.0, 0.05, 0.0, 0.0, 0.3] for i in range(4)])
pm = M.path(poses, rospy.Time(1, 0))
q = pm.poses[2].pose.orientation
assert len(pm.poses) == 4 and pm.poses[3].pose.position.x == poses[3, 0] and abs(q.z - np.sin(0.15)) < 1e-12
roll = np.random.default_rng(0).normal(size=(30, 5, 6)); w = np.random.default_rng(1).random(30)
ma = M.rollout_markers(roll, w, rospy.Time(1, 0), n=10)
order = np.argsort(-w)[:10]
assert [m.id for m in ma.markers] == list(range(10)) and ma.markers[0].color.a == 1.0
assert all(m.points[4].x == roll[k, 4, 0] and m.points[4].z == roll[k, 4, 2] for m, k in zip(ma.markers, order))
for args in (("std_msgs/String", "string data"), ("grid_map_msgs/GridMap", "float64 resolution\nstring[] layers"),
             ("grid_map_msgs/GridMap", "")):
    try:
        M.decode_grid_map(b.getvalue(), *args, topic="/map"); raise SystemExit("accepted " + args[0])
    except M.MessageError as err:
        print(err)
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=_env())
    assert r.returncode == 0, r.stderr[-2000:]
    lines = r.stdout.strip().splitlines()
    assert lines[0] == "/map carries std_msgs/String, not grid_map_msgs/GridMap"
    assert "unknown grid_map_msgs" in lines[1] and "/map" in lines[1]
    assert lines[2] == "/map: the connection sent no message definition"


def _taljax(*args, **kw):
    return subprocess.Popen([sys.executable, "-m", "taljax", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, **kw)


@needs_ros
def test_unreachable_master_is_one_clear_line(tmp_path):
    from taljax.ros1._node import free_port

    uri = f"http://127.0.0.1:{free_port()}"
    # ros1 sim checks the master with the same function, first thing as well.
    env = _env(ROS_MASTER_URI=uri, ROS_HOME=str(tmp_path))
    p = _taljax("ros1", "drive", "--goal", "1", "0", "--master-wait", "0", env=env)
    out, _ = p.communicate(timeout=120)
    assert p.returncode == 1, out
    why = "(ConnectionRefusedError: [Errno 111] Connection refused)"
    assert out.strip().splitlines() == [f"taljax: error: ROS master at {uri} is not reachable {why}; "
                                        "start roscore or set ROS_MASTER_URI"]
    # The default waits for a master still starting, saying so once.
    p = _taljax("ros1", "sim", "--master-wait", str(MASTER_WAIT_TEST_S), env=env)
    out, _ = p.communicate(timeout=120)
    assert p.returncode == 1, out
    assert out.strip().splitlines() == [
        f"taljax: waiting up to {MASTER_WAIT_TEST_S:g} s for the ROS master at {uri}",
        f"taljax: error: ROS master at {uri} is not reachable {why} after {MASTER_WAIT_TEST_S:g} s of waiting; "
        "start roscore or set ROS_MASTER_URI (--master-wait S waits longer)"]


# A wait long enough for a few looks at the master, short for a test.
MASTER_WAIT_TEST_S = 1.5


@needs_ros
def test_a_node_waits_for_a_master_that_starts_after_it(tmp_path):
    """``roscore & taljax ros1 drive``: the master answers seconds after the node first
    looked; the node waits for it, saying so once, and goes on."""
    import threading

    from taljax.ros1._node import Roscore, free_port, wait_for_master

    port = free_port()
    cores = []

    def later():
        time.sleep(MASTER_WAIT_TEST_S)
        cores.append(Roscore(str(tmp_path), port=port))

    th = threading.Thread(target=later)
    th.start()
    said = []
    try:
        wait_for_master(60.0, f"http://127.0.0.1:{port}", say=said.append)
    finally:
        th.join()
        for core in cores:
            core.close()
    assert said == [f"taljax: waiting up to 60 s for the ROS master at http://127.0.0.1:{port}"]


@pytest.fixture(scope="module")
def core(tmp_path_factory):
    """One private roscore for the module's tests (each starts in 1-3 s)."""
    if _ros_missing() is not None:
        yield None                       # the test's needs_ros skips (or fails in CI)
        return
    from taljax.ros1._node import Roscore

    with Roscore(str(tmp_path_factory.mktemp("ros_home"))) as c:
        yield c


def _core_env(core):
    return _env(**{k: core.env[k] for k in ("ROS_MASTER_URI", "ROS_HOME", "ROS_IP")})


# Guards against a hang only: after the signal a node publishes its zero command, writes
# its stats and leaves rospy, seconds on an idle machine (22 s for the whole closed-loop
# test alone). The hangs CI saw were a SIGINT the node never received (conftest's
# _signal_handlers_as_found says why), not a slow stop.
STOP_GUARD_S = 180


def _stop(p, sig=signal.SIGINT, timeout=STOP_GUARD_S):
    if p.poll() is None:
        p.send_signal(sig)
    out, _ = p.communicate(timeout=timeout)
    return out


# Guards against a hang only: refused, the node exits in the seconds its imports take; a
# node that ran instead would compile its planner first (tens of seconds) and drive on.
PARAM_CHECK_GUARD_S = 240


@needs_ros
def test_a_parameter_servers_topic_is_checked_before_the_planner_compiles(core):
    """A launch file's ``<param>`` (set here through the master) that puts the command onto
    the odometry topic: one line naming the parameter, exit 2, before the planner
    compiles and before any node starts (nothing published)."""
    env = _core_env(core)
    node = "/checked_drive"              # __name:= below: the module's other tests keep their node's parameters
    setter = ("import sys; from taljax.ros1 import import_rospy; import_rospy(); import rosgraph; "
              "m = rosgraph.Master('/test'); "
              "m.setParam(sys.argv[1], sys.argv[2]) if len(sys.argv) > 2 else m.deleteParam(sys.argv[1])")
    r = subprocess.run([sys.executable, "-c", setter, f"{node}/cmd_topic", "odom"], capture_output=True, text=True,
                       timeout=60, env=env)
    assert r.returncode == 0, r.stderr[-2000:]
    try:
        p = _taljax("ros1", "drive", "--topics", "sim", "--duration", "1", "__name:=checked_drive", env=env)
        out, _ = p.communicate(timeout=PARAM_CHECK_GUARD_S)
    finally:
        subprocess.run([sys.executable, "-c", setter, f"{node}/cmd_topic"], timeout=60, env=env)
    assert p.returncode == 2, out[-3000:]
    assert out.strip().splitlines() == [
        "taljax: error: the sim robot's odometry topic /odom and ~cmd_topic (the parameter server's 'odom') are the "
        "same topic, /odom: the odometry (nav_msgs/Odometry) and the command (geometry_msgs/Twist) need a topic each"]


@needs_ros
def test_closed_loop_through_roscore_reaches_the_goal(tmp_path, core):
    """``taljax ros1 sim`` on a tricky layout and ``taljax ros1 drive`` with the shipped TAL,
    through a real roscore: the robot reaches the goal within the time limit, commands
    came at the node's 10 Hz, and the stats say how fast it planned. A Ctrl-C then stops
    the node with a final zero command (the simulator has ended: its odometry went stale
    first, and the node said so)."""
    sim_json, drive_json = tmp_path / "trial.json", tmp_path / "drive.json"
    env = _core_env(core)
    sim = _taljax("ros1", "sim", "--seed", "1001", "--time-limit", "30", "--wait", "240", "--json",
                  str(sim_json), env=env)
    drive = _taljax("ros1", "drive", "--topics", "sim", "--publish-plan", "--json", str(drive_json), env=env)
    try:
        sim_out, _ = sim.communicate(timeout=300)
        time.sleep(1.0)                                   # long enough for the odometry to go stale
        drive_out = _stop(drive)
    finally:
        for p in (sim, drive):
            if p.poll() is None:
                p.kill()
    assert sim.returncode == 0, sim_out[-3000:]
    assert drive.returncode == 0, drive_out[-3000:]
    rec, rep = json.loads(sim_json.read_text()), json.loads(drive_json.read_text())
    assert rec["outcome"] == "success" and rec["time_s"] < 30.0, rec["reason"]
    assert rec["final_goal_distance_m"] <= 0.3
    keys = {"seed", "outcome", "reason", "time_s", "path_length_m", "roll_mean", "pitch_max", "plans", "control_hz",
            "planning_hz", "start", "goal", "path"}
    assert keys <= set(rec), "not navigate's trial format"
    # Rates are recorded on both sides. Never above the node's fixed 10 Hz (plus the
    # scheduler's jitter); how far below depends on the machine's load, which a test
    # does not judge (benchmarks/ros1_latency.py measures it).
    assert 0 < rec["ros"]["command_hz"] <= MAX_RATE_HZ and 0 < rep["planning_hz"] <= MAX_RATE_HZ, (rec["ros"], rep)
    assert rec["control_hz"] == rec["ros"]["command_hz"] and rec["plans"] == rec["ros"]["commands"]
    assert rep["commands"] >= rec["ros"]["commands"] > 0 and rep["plans"] > 0 and rep["map_to_command_s"]["n"] > 0
    assert "odometry on /odom is stale" in rep["stopped_ticks"]
    assert "zero command: odometry on /odom is stale" in drive_out
    assert rep["ended"] == "interrupted (SIGINT)"
    assert "stopped (interrupted (SIGINT)): zero command published" in drive_out


# The drive node in-process, its publisher made to swallow a SIGINT the way rospy's own
# bare ``except:`` clauses do (topics.py, closing a dead connection inside publish): the
# signal lands inside a try whose except takes everything.
_SWALLOWING_NODE = r"""
import json, os, signal, time
from taljax import _interrupt
from taljax.ros1 import drive, import_rospy
rospy = import_rospy()
real, calls = rospy.Publisher.publish, []

def publish(self, *a, **kw):
    calls.append(time.monotonic())
    if len(calls) == 5:
        try:
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.5)                  # the handler raises here...
        except:                              # noqa: E722 ...and this takes it, as rospy's do
            pass
    return real(self, *a, **kw)

rospy.Publisher.publish = publish
with _interrupt.handling():
    rep = drive.run(drive.DriveConfig(planner="rb", topics="sim", goal=(3.0, 0.0)), argv=["taljax"], duration_s=30.0)
print(json.dumps({"ended": rep["ended"], "after_s": calls[-1] - calls[4], "publishes": len(calls)}))
"""


@needs_ros
def test_an_interrupt_a_bare_except_swallowed_still_ends_the_node(core):
    """A SIGINT that lands inside a bare ``except:`` (rospy has them in its publish path)
    is swallowed there; the node still ends on it at its next tick (``_interrupt.check``),
    with the final zero command, instead of driving on to ``--duration``. Before the check
    the loop ran on: CI's closed-loop test hung after its Ctrl-C, twice in four runs."""
    r = subprocess.run([sys.executable, "-c", _SWALLOWING_NODE], capture_output=True, text=True,
                       timeout=STOP_GUARD_S, env=_core_env(core))
    assert r.returncode == 0, (r.stdout + r.stderr)[-3000:]
    rep = json.loads(r.stdout.strip().splitlines()[-1])
    assert rep["ended"] == "interrupted (SIGINT)", rep
    assert rep["after_s"] < 2.0, rep           # the next tick or two (10 Hz), not the 30 s duration


@needs_ros
def test_bad_input_gives_zero_commands_with_reasons_and_recovers(tmp_path, core):
    """A scripted robot (tests/_ros1_robot.py) feeds the node no map, good data, a GridMap of an
    unknown definition, good data, no odometry, a NaN pose; the node commands zero
    whenever the data is bad (never the last plan), says why, rate-limited, plans again
    when data returns, and ``rosnode kill`` ends it with a final zero command."""
    phase_s = 1.6
    out_json, drive_json = tmp_path / "robot.json", tmp_path / "drive.json"
    env = _core_env(core)
    # The rule-based planner: the rules under test are the node's, whatever plans.
    drive = _taljax("ros1", "drive", "--topics", "sim", "--planner", "rb", "_goal:=[3.0, 0.0]", "--json",
                    str(drive_json), env=env)
    robot = subprocess.Popen([sys.executable, os.path.join(ROOT, "tests", "_ros1_robot.py"), str(out_json),
                              str(phase_s)], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        robot_out, _ = robot.communicate(timeout=240)
        drive_out, _ = drive.communicate(timeout=STOP_GUARD_S)
    finally:
        for p in (robot, drive):
            if p.poll() is None:
                p.kill()
    assert robot.returncode == 0, robot_out[-3000:]
    assert drive.returncode == 0, drive_out[-3000:]
    rec, rep = json.loads(out_json.read_text()), json.loads(drive_json.read_text())
    assert rec["killed"] == ["/taljax_drive"] and rep["ended"] == "ROS shutdown (e.g. rosnode kill)"
    by_phase = {}
    starts = {}
    for t, phase, u, s in rec["commands"]:
        starts.setdefault(phase, t)
        if t - starts[phase] > SETTLE_S:                       # past the transition
            by_phase.setdefault(phase, []).append((u, s))
    for phase in ("good", "good_again"):                      # the rule-based planner's cruise throttle
        assert by_phase[phase] and all(u == 0.5 for u, _ in by_phase[phase]), phase
    for phase in ("no_map", "unknown_map", "odometry_stopped", "nan_pose"):
        assert by_phase[phase] and all(u == 0.0 and s == 0.0 for u, s in by_phase[phase]), phase
    killed = [c for c in rec["commands"] if c[1] == "killed"]
    assert killed and killed[-1][2:] == [0.0, 0.0]            # the last word is a zero command
    for reason in ("no map yet on /elevation_map",
                   "map on /elevation_map unusable: /elevation_map: unknown grid_map_msgs/msg/GridMap definition",
                   "odometry on /odom is stale", "odometry pose is not finite"):
        assert f"zero command: {reason}" in drive_out, reason
    # Rate-limited: one line per reason per 2 s period (plus the first) in a phase.
    assert drive_out.count("zero command: map on /elevation_map unusable") <= math.ceil(phase_s / 2.0) + 1
    assert drive_out.count("recovered, planning again") >= 2
    assert rep["stopped_ticks"]["odometry pose is not finite"] >= 10
