"""``taljax ros1 sim``: the simulated robot as a ROS 1 robot, in real time.

The MuJoCo robot (:class:`taljax.sim.world.Simulator`) on a course publishes what the real
one does: ``nav_msgs/Odometry`` at 50 Hz and robot-centric ``grid_map_msgs/GridMap``
elevation maps at 5 Hz (:class:`taljax.sim.perception.ElevationMapper`, the navigation
trials' sensor model and noise), and applies the latest ``geometry_msgs/Twist`` from
``/cmd_vel`` (``linear.x`` throttle, ``angular.z`` steering) at once. It also publishes the
course's goal, latched, on ``/move_base_simple/goal`` (as RViz would), so a planner node
needs no goal parameter.

The robot stands, publishing, until the first command arrives: the trial clock starts
then (a planner node's start-up and compile time are not the trial's). From then on the
simulation runs at the wall clock's pace and the trial is judged at 10 Hz as
``taljax navigate`` judges it (:func:`taljax.navigate.judge`: success, rollover, stuck,
timeout); the node ends with the trial and returns its record in ``navigate``'s format
(:func:`taljax.navigate.trial_record`), ``control_hz`` being the measured command rate,
plus a ``ros`` entry (commands, command rate, how far the simulation fell behind real time).
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import numpy as np

from taljax.ros1._node import RosError, init_node, publisher

ODOMETRY_HZ = 50.0
WAIT_COMMAND_S = 300.0   # s: how long the robot stands waiting for a planner's first command
GOAL_TOPIC = "/move_base_simple/goal"    # the course's goal, latched, as RViz would publish it


@dataclasses.dataclass(frozen=True)
class SimConfig:
    seed: int = 1000                    # course layout and sensor noise
    course: str = "tricky"
    terrain_path: str | None = None     # a terrain file instead of the generated course
    goal: tuple[float, float] | None = None
    time_limit_s: float = 60.0
    goal_tolerance: float = 0.3
    topics: str = "sim"                 # "sim" or "real": whose topic names to publish on
    odometry_hz: float = ODOMETRY_HZ
    wait_command_s: float = WAIT_COMMAND_S
    row_major: bool = False             # publish maps row-major (grid_map's other layout)
    node_name: str = "taljax_sim"


class _Commands:
    """The latest /cmd_vel (written by the subscriber thread) and when commands came."""

    def __init__(self):
        import threading

        self.lock = threading.Lock()
        self.u = (0.0, 0.0)
        self.times: list[float] = []

    def __call__(self, msg):
        from taljax.ros1.messages import command_from_twist

        with self.lock:
            self.u = command_from_twist(msg)
            self.times.append(time.monotonic())


def _setup(cfg: SimConfig):
    from taljax import navigate
    from taljax import terrain as T

    tc = navigate.TrialConfig(time_limit_s=cfg.time_limit_s, goal_tolerance=cfg.goal_tolerance, level=cfg.course)
    tc.validate()
    if cfg.terrain_path is not None:
        try:
            ter = T.Terrain.load(cfg.terrain_path)
        except (OSError, T.TerrainError, ValueError) as e:
            raise navigate.NavigationError(f"{cfg.terrain_path}: cannot load the terrain ({e})") from None
    else:
        ter = T.course(cfg.seed, cfg.course)
    start, goal = navigate.start_and_goal(ter, cfg.goal)
    return tc, ter, start, goal


class _Robot:
    """Simulator, mapper and publishers: one odometry or map message at a time."""

    def __init__(self, rospy, cfg: SimConfig, ter, start, tc):
        from nav_msgs.msg import Odometry

        from taljax.bag import REAL_TOPICS, SIM_TOPICS
        from taljax.ros1 import messages as M
        from taljax.sim.perception import ElevationMapper
        from taljax.sim.world import Simulator

        self.rospy, self.cfg, self.M = rospy, cfg, M
        self.topics = SIM_TOPICS if cfg.topics == "sim" else REAL_TOPICS
        self.sim = Simulator(ter)
        self.sim.reset(start[0], start[1], start[2])
        self.mapper = ElevationMapper(ter, tc.map, np.random.default_rng([cfg.seed, 17]))
        self.odom_pub = publisher(rospy, self.topics.odometry, Odometry, queue_size=10)
        self.map_pub = publisher(rospy, self.topics.elevation_map, M.grid_map_class(), queue_size=2)
        self.map_seq = 0

    def publish_odometry(self):
        s = self.sim.state()
        self.odom_pub.publish(self.M.odometry(self.rospy.Time.now(), s.pose, s.quat, s.linear_velocity,
                                              s.angular_velocity))

    def publish_map(self, t_trial: float):
        emap = self.mapper.observe(self.sim.state().pose, t_trial)
        self.map_seq += 1
        self.map_pub.publish(self.M.grid_map(emap, self.rospy.Time.now(), self.map_seq, row_major=self.cfg.row_major))


def _wait_for_command(rospy, robot: _Robot, commands: _Commands, cfg: SimConfig) -> None:
    """Publish odometry and maps with the robot at rest until the first command arrives."""
    from taljax import _interrupt

    period = 1.0 / cfg.odometry_hz
    t0 = time.monotonic()
    k = 0
    while not commands.times:
        _interrupt.check()          # an interrupt rospy's bare excepts swallowed (drive.run says more)
        if rospy.is_shutdown():
            raise RosError("shut down before any command arrived")
        if time.monotonic() - t0 > cfg.wait_command_s:
            raise RosError(f"no command on {robot.topics.command} within {cfg.wait_command_s:g} s")
        robot.publish_odometry()
        if k % round(cfg.odometry_hz / robot.mapper.config.rate_hz) == 0:
            robot.publish_map(0.0)
        k += 1
        time.sleep(max(0.0, t0 + k * period - time.monotonic()))


def _drive(rospy, robot: _Robot, commands: _Commands, cfg: SimConfig, tc, goal) -> dict[str, Any]:
    """The trial, in real time: physics in odometry periods, maps and judging on their ticks."""
    from taljax import _interrupt, navigate
    from taljax.sim.driver import Monitor

    sim = robot.sim
    monitor = Monitor(tc.monitor)
    monitor.reset(0.0)
    period = 1.0 / cfg.odometry_hz
    per_tick = round(navigate.TICK / period)
    per_map = round(1.0 / tc.map.rate_hz / period)
    t_sim0, t_wall0 = sim.time, time.monotonic()
    poses, times = [sim.state().pose.copy()], [0.0]
    outcome, reason, late, k = None, "", 0.0, 0
    while outcome is None:
        _interrupt.check()          # an interrupt rospy's bare excepts swallowed (drive.run says more)
        if rospy.is_shutdown():
            outcome, reason = "stopped", "ROS shut down"
            break
        with commands.lock:
            sim.set_control(*commands.u)
        k += 1
        sim.step_seconds(k * period - (sim.time - t_sim0))
        robot.publish_odometry()
        t = sim.time - t_sim0
        if k % per_map == 0:
            robot.publish_map(t)
        if k % per_tick == 0:
            p = sim.state().pose
            poses.append(p.copy())
            times.append(t)
            outcome, reason = navigate.judge(sim, monitor, t, p, goal, tc)
        behind = time.monotonic() - (t_wall0 + k * period)
        late = max(late, behind)
        if behind < 0:
            time.sleep(-behind)
    with commands.lock:
        cmd_t = [c for c in commands.times if c >= t_wall0]
    wall = time.monotonic() - t_wall0
    return {"outcome": outcome, "reason": reason, "times": times, "poses": poses, "commands": len(cmd_t),
            "command_hz": (len(cmd_t) - 1) / (cmd_t[-1] - cmd_t[0]) if len(cmd_t) > 1 and cmd_t[-1] > cmd_t[0]
            else None, "wall_s": wall, "max_behind_s": late,
            "realtime_factor": (times[-1] / wall) if wall > 0 else None}


def check_arguments(cfg: SimConfig, args=(), env=None) -> dict[str, str]:
    """The node's ROS arguments (``name:=value``; it reads no private parameters) and
    topics as rospy will resolve them: each legal, no two the same (the command it
    reads remapped onto the odometry it publishes, say). Returns role -> global name;
    raises :class:`~taljax.ros1.names.ArgumentError` naming the argument."""
    from taljax.bag import REAL_TOPICS, SIM_TOPICS
    from taljax.ros1 import names

    if cfg.topics not in ("sim", "real"):
        raise ValueError(f"unknown topic set {cfg.topics!r}; choose from real, sim")
    t = SIM_TOPICS if cfg.topics == "sim" else REAL_TOPICS
    a = names.parse(args, cfg.node_name, {}, env)
    what = f"the {cfg.topics} robot's"
    return names.check_topics([
        names.Topic("odometry", "nav_msgs/Odometry", t.odometry, f"{what} odometry topic {t.odometry}"),
        names.Topic("elevation map", "grid_map_msgs/GridMap", t.elevation_map, f"{what} map topic {t.elevation_map}"),
        names.Topic("goal", "geometry_msgs/PoseStamped", GOAL_TOPIC, f"the goal topic {GOAL_TOPIC}"),
        names.Topic("command", "geometry_msgs/Twist", t.command, f"{what} command topic {t.command}")], a.remapped)


def run(cfg: SimConfig, argv=None) -> dict[str, Any]:
    """Run one trial through ROS; returns its record (``taljax navigate``'s trial format plus
    ``ros``). Raises :class:`RosError` (no master, no planner), NavigationError (bad course)
    or :class:`~taljax.ros1.names.ArgumentError` (bad ROS arguments: :func:`check_arguments`)."""
    from taljax.ros1 import import_rospy
    from taljax.ros1._node import check_master

    import sys

    check_arguments(cfg, [a for a in (sys.argv if argv is None else argv) if ":=" in a])
    if not (cfg.odometry_hz > 0 and cfg.wait_command_s > 0):
        raise ValueError("odometry rate and command wait must be positive")
    tc, ter, start, goal = _setup(cfg)
    rospy = import_rospy()
    from geometry_msgs.msg import PoseStamped, Twist

    from taljax import navigate

    check_master()
    init_node(rospy, cfg.node_name, argv)
    try:
        robot = _Robot(rospy, cfg, ter, start, tc)
        commands = _Commands()
        rospy.Subscriber(robot.topics.command, Twist, commands, queue_size=10)
        goal_pub = publisher(rospy, GOAL_TOPIC, PoseStamped, queue_size=1, latch=True)
        g = PoseStamped()
        g.header.stamp, g.header.frame_id = rospy.Time.now(), "odom"
        g.pose.position.x, g.pose.position.y, g.pose.orientation.w = float(goal[0]), float(goal[1]), 1.0
        goal_pub.publish(g)
        rospy.loginfo(f"robot at ({start[0]:.2f}, {start[1]:.2f}), goal ({goal[0]:.2f}, {goal[1]:.2f}); "
                      f"waiting for {robot.topics.command}")
        _wait_for_command(rospy, robot, commands, cfg)
        rospy.loginfo("first command: trial started")
        r = _drive(rospy, robot, commands, cfg, tc, goal)
    finally:
        rospy.signal_shutdown("trial over")
    rec = navigate.trial_record(cfg.seed, r["outcome"], r["reason"], r["times"], r["poses"], start, goal,
                                plans=r["commands"], compute_ms_median=None, planning_hz=None,
                                control_hz=r["command_hz"])
    rec["ros"] = {k: r[k] for k in ("commands", "command_hz", "wall_s", "max_behind_s", "realtime_factor")}
    return rec
