"""``taljax ros1 drive``: TAL-MPPI (or any registered planner) as a ROS 1 node.

Subscribes to the elevation map (``grid_map_msgs/GridMap``, any layout, decoded from the
connection's own definition: ``rospy.AnyMsg``), odometry (``nav_msgs/Odometry``) and a goal
(``geometry_msgs/PoseStamped``, RViz's "2D Nav Goal"); the callbacks only store the latest
of each (:class:`taljax.ros1.state.Inputs`). The main thread plans at a fixed rate (10 Hz,
the models' step) on the latest snapshot and publishes ``geometry_msgs/Twist`` on
``/cmd_vel``: ``linear.x`` throttle, ``angular.z`` steering, in [-1, 1]. Unknown map cells
are filled as the planners do (:func:`taljax.planners.filled_map`).

Safety: whenever the inputs are not fit to plan on (:func:`taljax.ros1.state.check`: stale
or missing odometry or map, a non-finite pose, an undecodable map, no goal, a map
coarser than the model's: finer ones, like the real robot's, are averaged down to the
model's grid by :func:`taljax.ros1.state.resample`) or the planner fails, the command is zero and
``rospy.logwarn`` says why (a new reason at once, the same one every
``SafetyConfig.warn_period_s``); planning resumes, with a log line, when data returns. A
shutdown (Ctrl-C, SIGTERM, ``rosnode kill``) publishes a final zero command. A plan is
never repeated: each tick publishes the plan made on that tick's data, or zero.

Topic names: the real robot's by default (:data:`taljax.bag.REAL_TOPICS`), the
simulator's with ``topics="sim"``; private parameters (``~odom_topic``, ``~map_topic``,
``~cmd_topic``, ``~goal_topic``, ``~goal``, ``~rate``) override the defaults and command-line
values override both. All of them, and the remappings, are checked before the node starts
and before the planner compiles (:func:`settings`): legal ROS names, parameters of the right
type, and no two of the node's topics one once resolved (a command published onto the
odometry it reads); each fault is one line naming the argument or parameter.
"""

from __future__ import annotations

import collections
import dataclasses
import math
import threading
import time
from typing import Any

import numpy as np

from taljax.ros1 import names, state
from taljax.ros1._node import init_node, publisher

TOPIC_SETS = ("real", "sim")
GOAL_TOPIC = "/move_base_simple/goal"        # RViz's "2D Nav Goal"
MAX_RATE_HZ = 1000.0                         # Hz: the planning rate's bound (--rate, ~rate)
RESOLUTION_TOLERANCE = 0.01                  # relative: maps within 1% of the model's cell size are planned on
KEEP_TIMES = 36_000                          # plan and latency times kept for the report: the last hour at 10 Hz


@dataclasses.dataclass(frozen=True)
class DriveConfig:
    """What the node runs. Topic fields None: the parameter server's ``~..._topic``, else the
    chosen topic set's."""

    planner: str = "tal"
    checkpoint: str | None = None
    samples: int | None = None              # None: the MPPI config's (400)
    horizon: int | None = None              # None: the MPPI config's (20)
    mppi_config: str | None = None          # a JSON of MPPIConfig fields over NAV_MPPI (taljax tune's)
    workers: int = 1                        # host threads per MPPI plan (taljax.mppi.Planner)
    rate_hz: float | None = None            # None: ~rate, else 10 Hz
    topics: str = "real"
    odometry_topic: str | None = None
    map_topic: str | None = None
    command_topic: str | None = None
    goal_topic: str | None = None
    goal: tuple[float, float] | None = None  # world (odometry frame) x, y; None: ~goal, else the topic
    goal_tolerance: float = 0.3             # m: within it the node stops (zero commands)
    layer: str = "elevation"
    seed: int = 0
    publish_plan: bool = False              # the chosen plan (~plan, nav_msgs/Path), best rollouts (~rollouts)
    safety: state.SafetyConfig = state.SafetyConfig()
    node_name: str = "taljax_drive"

    def mppi(self):
        """The MPPI planners' config: ``mppi_config``'s (or NAV_MPPI), ``samples`` and
        ``horizon`` over it where given. ValueError in one line for a bad file or size."""
        from taljax import mppi, planners

        base = mppi.load_config(self.mppi_config, planners.NAV_MPPI) if self.mppi_config else planners.NAV_MPPI
        sizes = {k: v for k, v in (("samples", self.samples), ("horizon", self.horizon)) if v is not None}
        cfg = dataclasses.replace(base, **sizes)
        cfg.validate()
        return cfg

    def validate(self) -> None:
        if self.mppi_config is not None or self.samples is not None or self.horizon is not None:
            self.mppi()
        if self.topics not in TOPIC_SETS:
            raise ValueError(f"unknown topic set {self.topics!r}; choose from {', '.join(TOPIC_SETS)}")
        if isinstance(self.workers, bool) or not isinstance(self.workers, int) or self.workers < 1:
            raise ValueError(f"workers must be an integer >= 1, got {self.workers!r}")
        if self.rate_hz is not None and not 0 < self.rate_hz <= MAX_RATE_HZ:
            raise ValueError(f"rate must be in (0, {MAX_RATE_HZ:g}] Hz, got {self.rate_hz}")
        if self.goal is not None and not all(math.isfinite(v) for v in self.goal):
            raise ValueError(f"goal must be finite, got {self.goal}")
        self.safety.validate()


# The private parameters the node reads, each with its check (taljax.ros1.names).
PARAMS = {"odom_topic": names.topic_param, "map_topic": names.topic_param, "cmd_topic": names.topic_param,
          "goal_topic": names.topic_param, "goal": names.xy_param, "rate": names.rate_param(0.0, MAX_RATE_HZ)}
# Each DriveConfig field as the command line (taljax ros1 drive) names it, in messages.
FLAGS = {"odometry_topic": "--odom-topic", "map_topic": "--map-topic", "command_topic": "--cmd-topic",
         "goal_topic": "--goal-topic", "goal": "--goal", "rate_hz": "--rate"}


def ros_arguments(argv=None) -> list[str]:
    """The ``name:=value`` arguments rospy reads from ``argv`` (default ``sys.argv``)."""
    import sys

    return [a for a in (sys.argv if argv is None else argv) if names.REMAP in a]


def settings(cfg: DriveConfig, args=(), server: dict[str, Any] | None = None, resolve=None,
             env=None) -> dict[str, Any]:
    """Topic names, rate and goal as the node will use them: ``cfg``'s (the command line),
    else the ``_param:=value`` arguments in ``args``, else ``server`` (the parameter
    server's private parameters, keys without ``~``), else the defaults. Every ROS
    argument, parameter and topic name is checked (:mod:`taljax.ros1.names`), and no two
    of the node's topics may resolve to one (``resolve``: name -> (global name, remapping
    or None); default: as rospy will, from ``args`` and ``ROS_NAMESPACE``). Raises
    :class:`~taljax.ros1.names.ArgumentError` (a ``ValueError``) naming the argument."""
    from taljax.bag import REAL_TOPICS, SIM_TOPICS

    t = REAL_TOPICS if cfg.topics == "real" else SIM_TOPICS
    a = names.parse(args, cfg.node_name, PARAMS, env)
    server = server or {}

    def pick(field, param, default, default_what):
        value = getattr(cfg, field)
        if value is not None:
            shown = " ".join(f"{v:g}" for v in value) if field == "goal" else names.shown(str(value))
            return value, f"{FLAGS[field]} {shown}"
        if param in a.params:
            return a.params[param]
        if param in server:
            try:
                value = PARAMS[param](server[param])
            except ValueError as e:
                raise names.ArgumentError(f"~{param} on the parameter server ({a.node}/{param}) {e}") from None
            return value, f"~{param} (the parameter server's {server[param]!r})"
        return default, f"{default_what} {default}"

    roles = (("odometry", "nav_msgs/Odometry", "odometry_topic", "odom_topic", t.odometry,
              f"the {cfg.topics} robot's odometry topic"),
             ("elevation map", "grid_map_msgs/GridMap", "map_topic", "map_topic", t.elevation_map,
              f"the {cfg.topics} robot's map topic"),
             ("goal", "geometry_msgs/PoseStamped", "goal_topic", "goal_topic", GOAL_TOPIC, "the default goal topic"),
             ("command", "geometry_msgs/Twist", "command_topic", "cmd_topic", t.command, "the default command topic"))
    topics = [names.Topic(role, kind, *pick(field, param, default, what))
              for role, kind, field, param, default, what in roles]
    if cfg.publish_plan:
        topics += [names.Topic("plan", "nav_msgs/Path", "~plan", "--publish-plan's ~plan"),
                   names.Topic("rollouts", "visualization_msgs/MarkerArray", "~rollouts", "--publish-plan's ~rollouts")]
    resolved = names.check_topics(topics, resolve or a.remapped)
    rate, _ = pick("rate_hz", "rate", 10.0, "the default rate")
    goal, _ = pick("goal", "goal", None, "no goal")
    by_role = {x.role: x.name for x in topics}
    return {"odometry": by_role["odometry"], "elevation_map": by_role["elevation map"], "command": by_role["command"],
            "goal": by_role["goal"], "rate_hz": float(rate), "goal_xy": None if goal is None else tuple(goal),
            "node": a.node, "resolved": resolved}


def _node_params(rospy) -> dict[str, Any]:
    """The node's private parameters on the parameter server (after ``init_node``)."""
    return {p: rospy.get_param(f"~{p}") for p in PARAMS if rospy.has_param(f"~{p}")}


def build_planner(cfg: DriveConfig):
    """The planner, compiled (one plan on a flat map of the model's size before any data
    arrives, so the first real tick is not a multi-second compile), and the model's map
    cell size (m) and cells a side."""
    from taljax import planners
    from taljax.terrain import MAP_CELLS, MAP_LENGTH, ElevationMap

    nav = cfg.mppi()
    # Without ~plan and ~rollouts to publish, the plan skips the trajectories only they show.
    nav = dataclasses.replace(nav, trajectories=bool(cfg.publish_plan))
    p = planners.make(cfg.planner, cfg.checkpoint, nav, cfg.workers)
    mc = getattr(getattr(p, "model", None), "config", None)
    cells = getattr(mc, "map_cells", MAP_CELLS)     # a model-free planner: the shipped models' map
    res = getattr(mc, "map_length", MAP_LENGTH) / cells
    pose = np.zeros(6)
    emap = ElevationMap(np.zeros((cells, cells), np.float32), res, (0.0, 0.0))
    p.reset(np.array([1.0, 0.0]), cfg.seed)
    p.act(planners.NavObservation(0.0, pose, np.zeros(6), emap, np.array([1.0, 0.0])))
    return p, res, cells


class DriveNode:
    """The subscribers, the command publisher and one planning tick (:meth:`tick`)."""

    def __init__(self, rospy, cfg: DriveConfig, planner, resolution: float, cells: int, names: dict[str, Any]):
        from geometry_msgs.msg import PoseStamped, Twist
        from nav_msgs.msg import Odometry

        self.rospy, self.cfg, self.planner, self.names = rospy, cfg, planner, names
        self.resolution, self.cells = resolution, cells        # the model's map: cell size m, cells a side
        self.inputs = state.Inputs(names["goal_xy"])
        self.reasons = state.Reasons(cfg.safety.warn_period_s)
        self._planned_goal = None
        self._at_goal = False
        self._stopped = False
        self._last_map_stamp = None
        self.stats = {"ticks": 0, "plans": 0, "commands": 0, "zero_commands": 0, "overruns": 0,
                      "first_command": None, "last_command": None, "first_plan": None, "last_plan": None,
                      "maps": 0, "odometry": 0,
                      **{k: collections.deque(maxlen=KEEP_TIMES) for k in ("plan_s", "map_to_command_s",
                                                                           "receipt_to_command_s")}}
        self._lock = threading.Lock()
        self.pub = publisher(rospy, names["command"], Twist, queue_size=None)
        self.path_pub = self.rollouts_pub = None
        if cfg.publish_plan:
            from nav_msgs.msg import Path
            from visualization_msgs.msg import MarkerArray

            self.path_pub = publisher(rospy, "~plan", Path, queue_size=1)
            self.rollouts_pub = publisher(rospy, "~rollouts", MarkerArray, queue_size=1)
        rospy.on_shutdown(lambda: self.stop("shutdown"))
        self._subs = [rospy.Subscriber(names["odometry"], Odometry, self._on_odometry, queue_size=10),
                      rospy.Subscriber(names["elevation_map"], rospy.AnyMsg, self._on_map, queue_size=1,
                                       buff_size=2**24),
                      rospy.Subscriber(names["goal"], PoseStamped, self._on_goal, queue_size=1)]

    # -- callbacks: store only -----------------------------------------------------------
    def _on_odometry(self, msg):
        from taljax.ros1.messages import pose_from_odometry

        self.stats["odometry"] += 1
        self.inputs.odometry(time.monotonic(), msg.header.stamp.to_sec(), pose_from_odometry(msg))

    def _on_map(self, msg):
        from taljax.ros1.messages import MessageError, decode_grid_map

        t = time.monotonic()
        self.stats["maps"] += 1
        header = getattr(msg, "_connection_header", None) or {}
        try:
            emap = decode_grid_map(msg._buff, header.get("type", "?"), header.get("message_definition", ""),
                                   self.cfg.layer, self.names["elevation_map"])
        except MessageError as e:
            self.inputs.elevation_map(t, None, str(e))
            return
        self.inputs.elevation_map(t, emap)

    def _on_goal(self, msg):
        p = msg.pose.position
        self.rospy.loginfo(f"new goal ({p.x:.2f}, {p.y:.2f}) in {msg.header.frame_id or 'the odometry frame'}")
        self.inputs.goal((p.x, p.y))

    # -- the loop's side ---------------------------------------------------------------------
    def _publish(self, u) -> bool:
        with self._lock:
            if self._stopped:
                return False
            self.pub.publish(_twist(u))
        now = time.monotonic()
        s = self.stats
        s["commands"] += 1
        s["zero_commands"] += int(u[0] == 0.0 and u[1] == 0.0)
        s["first_command"] = s["first_command"] or now
        s["last_command"] = now
        return True

    def stop(self, why: str) -> None:
        """Publish the final zero command (once) and publish nothing after it."""
        with self._lock:
            if self._stopped:
                return
            self._stopped = True
            try:
                self.pub.publish(_twist((0.0, 0.0)))
            except Exception:   # connections already gone: nothing more to do
                return
        self.rospy.loginfo(f"stopped ({why}): zero command published")

    def _plan(self, snap) -> tuple[np.ndarray | None, str | None]:
        """One plan on ``snap`` -> (control [2], None) or (None, why not)."""
        from taljax.planners import NavObservation

        emap = snap.emap
        if emap.resolution > (1 + RESOLUTION_TOLERANCE) * self.resolution:
            return None, (f"map resolution {emap.resolution:g} m is coarser than the model's {self.resolution:g} m "
                          "(a finer map is averaged down; a coarser one is not made up)")
        finer = emap.resolution < (1 - RESOLUTION_TOLERANCE) * self.resolution
        if finer or emap.heights.shape != (self.cells, self.cells):
            emap = state.resample(emap, self.resolution, self.cells)      # the model's grid about the same centre
        goal = snap.goal
        if self._planned_goal is None or not np.array_equal(goal, self._planned_goal):
            self.planner.reset(goal, self.cfg.seed)
            self._planned_goal, self._at_goal = goal, False
        if math.hypot(snap.pose[0] - goal[0], snap.pose[1] - goal[1]) <= self.cfg.goal_tolerance:
            if not self._at_goal:
                self.rospy.loginfo(f"goal ({goal[0]:.2f}, {goal[1]:.2f}) reached: holding a zero command")
            self._at_goal = True
        if self._at_goal:
            return np.zeros(2), None
        try:
            c0 = time.perf_counter()
            u = np.asarray(self.planner.act(NavObservation(emap.time, snap.pose, snap.prev_delta, emap, goal)), float)
            self.stats["plan_s"].append(time.perf_counter() - c0)
        except Exception as e:  # any planner failure stops the robot, with the reason
            return None, f"planner error: {type(e).__name__}: {' '.join(str(e).split())[:200]}"
        if u.shape != (2,) or not np.all(np.isfinite(u)):
            return None, f"planner returned a bad command {u.tolist()}"
        return np.clip(u, -1.0, 1.0), None

    def tick(self) -> None:
        now = time.monotonic()
        snap = self.inputs.snapshot()
        reason = state.check(now, snap, self.cfg.safety, self.names)
        u = None
        if reason is None:
            u, reason = self._plan(snap)
        planned = reason is None and not self._at_goal
        if reason is not None:
            u = np.zeros(2)
        if not self._publish(u):
            return
        s = self.stats
        s["ticks"] += 1
        if planned:
            t_pub = time.monotonic()
            s["plans"] += 1
            s["first_plan"] = s["first_plan"] or t_pub
            s["last_plan"] = t_pub
            if snap.emap.time != self._last_map_stamp:   # first command made from this map
                self._last_map_stamp = snap.emap.time
                s["map_to_command_s"].append(time.time() - snap.emap.time)
                s["receipt_to_command_s"].append(t_pub - snap.map_t)
            self._publish_plan()
        log = self.reasons.update(now, reason)
        if log is not None:
            (self.rospy.logwarn if log[0] == "warn" else self.rospy.loginfo)(log[1])

    def _publish_plan(self):
        info = getattr(self.planner, "last_plan", None)
        if self.path_pub is None or not hasattr(info, "chosen"):
            return
        from taljax.ros1.messages import path, rollout_markers

        stamp = self.rospy.Time.now()
        self.path_pub.publish(path(np.asarray(info.chosen), stamp))
        self.rollouts_pub.publish(rollout_markers(np.asarray(info.rollouts), np.asarray(info.weights), stamp))

    def report(self) -> dict[str, Any]:
        """The run's numbers: counts, rates (Hz), plan time and map-to-command latency (s)."""
        s = self.stats

        def rate(n, a, b):
            return (n - 1) / (b - a) if n > 1 and b > a else None

        return {"planner": self.cfg.planner, "topics": {k: self.names[k] for k in ("odometry", "elevation_map",
                                                                                   "command", "goal")},
                "rate_hz": self.names["rate_hz"], "ticks": s["ticks"], "plans": s["plans"],
                "commands": s["commands"], "zero_commands": s["zero_commands"], "overruns": s["overruns"],
                "maps_received": s["maps"], "odometry_received": s["odometry"],
                "planning_hz": rate(s["plans"], s["first_plan"], s["last_plan"]),
                "command_hz": rate(s["commands"], s["first_command"], s["last_command"]),
                "plan_s": state.summary(s["plan_s"]), "map_to_command_s": state.summary(s["map_to_command_s"]),
                "receipt_to_command_s": state.summary(s["receipt_to_command_s"]),
                "stopped_ticks": dict(self.reasons.counts)}


def _twist(u):
    from taljax.ros1.messages import twist

    return twist(float(u[0]), float(u[1]))


def run(cfg: DriveConfig, argv=None, duration_s: float | None = None, on_ready=None) -> dict[str, Any]:
    """Run the node until ROS shuts it down, an interrupt, or ``duration_s``; returns
    :meth:`DriveNode.report`. Raises :class:`~taljax.ros1._node.RosError` (no master) or
    :class:`~taljax.ros1.names.ArgumentError` (bad arguments or parameters, :func:`settings`),
    both before the planner compiles."""
    from taljax import _interrupt
    from taljax.ros1 import import_rospy
    from taljax.ros1._node import check_master, private_params

    cfg.validate()
    args = ros_arguments(argv)
    node_name = settings(cfg, args)["node"]     # the command line's arguments: before anything starts
    rospy = import_rospy()
    check_master()                              # before minutes of compiling, not after
    settings(cfg, args, private_params(node_name, PARAMS))   # and the parameter server's
    planner, resolution, cells = build_planner(cfg)
    init_node(rospy, cfg.node_name, argv)
    # Once more as the node reads them now, resolved by rospy itself.
    chosen = settings(cfg, args, _node_params(rospy), resolve=lambda n: (rospy.resolve_name(n), None))
    node = DriveNode(rospy, cfg, planner, resolution, cells, chosen)
    period = 1.0 / node.names["rate_hz"]
    rospy.loginfo(f"{cfg.planner} planning at {node.names['rate_hz']:g} Hz: {node.names['elevation_map']} + "
                  f"{node.names['odometry']} -> {node.names['command']}")
    if on_ready is not None:
        on_ready(node)
    t_end = None if duration_s is None else time.monotonic() + duration_s
    next_t = time.monotonic()
    ended = "duration"
    try:
        while t_end is None or time.monotonic() < t_end:
            # rospy's bare excepts (closing a dead connection in publish, for one) swallow a
            # KeyboardInterrupt that lands inside them: the signal is still on record, so end now.
            _interrupt.check()
            if rospy.is_shutdown():
                ended = "ROS shutdown (e.g. rosnode kill)"
                break
            node.tick()
            next_t += period
            wait = next_t - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            else:                       # a tick longer than the period: start the next at once, not in a burst
                node.stats["overruns"] += 1
                next_t = time.monotonic()
    except KeyboardInterrupt:           # Ctrl-C / SIGTERM (taljax._interrupt): the way a node is ended
        ended = f"interrupted ({_interrupt.received() or 'SIGINT'})"
        _interrupt.acknowledge()        # the expected end: the report is still written
    finally:
        node.stop(ended)
        rospy.signal_shutdown("taljax ros1 drive stopped")
    rep = node.report()
    rep["ended"] = ended
    return rep
