"""``taljax ros1 drive`` and ``taljax ros1 sim``: the planner and the simulator as ROS 1 nodes."""

from __future__ import annotations

import json

from taljax.cli import _common as c

REMAP_HELP = "ROS remappings and private parameters (name:=value, _param:=value), passed to rospy"


def _remap(v: str) -> str:
    import argparse

    if ":=" not in v:
        raise argparse.ArgumentTypeError(f"not a ROS remapping (name:=value): {v!r}")
    return v


def add_parsers(sub) -> None:
    r = sub.add_parser("ros1", help="ROS 1 nodes: drive a robot with TAL-MPPI, or run the simulator as one")
    rsub = r.add_subparsers(dest="ros1_command", required=True, parser_class=c.Parser)

    d = rsub.add_parser("drive", help="plan on a robot's map and odometry, publish /cmd_vel (until Ctrl-C, "
                                      "SIGTERM or rosnode kill; a final zero command then)")
    d.add_argument("--topics", choices=("real", "sim"), default="real",
                   help="default topic names: the real robot's (DLIO odometry, elevation_mapping) or the "
                        "simulator's (default: real)")
    d.add_argument("--odom-topic", help="nav_msgs/Odometry topic (default: ~odom_topic, else the topic set's)")
    d.add_argument("--map-topic", help="grid_map_msgs/GridMap topic (default: ~map_topic, else the topic set's)")
    d.add_argument("--cmd-topic", help="geometry_msgs/Twist output (default: ~cmd_topic, else /cmd_vel)")
    d.add_argument("--goal-topic", help="geometry_msgs/PoseStamped goals (default: ~goal_topic, else "
                                        "/move_base_simple/goal)")
    d.add_argument("--goal", type=float, nargs=2, metavar=("X", "Y"),
                   help="goal in the odometry frame, m (default: ~goal, else the goal topic)")
    d.add_argument("--rate", type=c.rate, default=None, help="planning rate, Hz (default: ~rate, else 10)")
    d.add_argument("--planner", default="tal", help="planner (default: tal, TAL-MPPI with the shipped checkpoint)")
    d.add_argument("--checkpoint", help="model checkpoint for the planner (default: the shipped one)")
    d.add_argument("--mppi-config", metavar="FILE", help="a JSON object of MPPIConfig fields over "
                   "taljax.planners.NAV_MPPI's (taljax tune's best_config.json)")
    d.add_argument("--samples", type=c.number(int, 2, inclusive=True, high=1_000_000), default=None,
                   help="MPPI samples (default: the config's, 400)")
    d.add_argument("--horizon", type=c.number(int, 1, inclusive=True, high=10_000), default=None,
                   help="MPPI steps (default: the config's, 20)")
    d.add_argument("--workers", type=c.number(int, 1, inclusive=True, high=256), default=1,
                   help="host threads sharing each MPPI plan's rollouts (default: 1; 2 plans faster on 2 cores)")
    d.add_argument("--goal-tolerance", type=c.positive, default=0.3, help="stop within this of the goal, m (default: 0.3)")
    d.add_argument("--layer", default="elevation", help="grid map layer to plan on (default: elevation)")
    d.add_argument("--odom-timeout", type=c.positive, default=0.5, help="odometry older than this is stale, s (default: 0.5)")
    d.add_argument("--map-timeout", type=c.positive, default=1.5, help="a map older than this is stale, s (default: 1.5)")
    d.add_argument("--publish-plan", action="store_true", help="publish the chosen plan (nav_msgs/Path, ~plan) and the 10 best "
                                                                 "rollouts (visualization_msgs/MarkerArray, ~rollouts)")
    d.add_argument("--seed", type=c.seed, default=0, help="MPPI noise seed (default: 0)")
    d.add_argument("--duration", type=c.seconds, default=None, help="stop after this many seconds")
    d.add_argument("--json", help="write the run's numbers (rates, plan time, latency, stops) to this file at the end")
    d.add_argument("--overwrite", action="store_true", help="replace an existing --json file")
    _add_master_wait(d)
    d.add_argument("remaps", nargs="*", type=_remap, metavar="name:=value", help=REMAP_HELP)
    d.set_defaults(func=_drive, compiles_planners=True)

    s = rsub.add_parser("sim", help="the simulated robot on a course in real time, publishing odometry (50 Hz) "
                                    "and elevation maps (5 Hz), driven by /cmd_vel; ends with the trial")
    s.add_argument("--seed", type=c.seed, default=1000, help="course layout / noise seed (default: 1000)")
    s.add_argument("--course", choices=("tricky", "hard"), default="tricky", help="generated course (default: tricky)")
    s.add_argument("--terrain", help="a terrain file (.npz) to drive on instead")
    s.add_argument("--goal", type=float, nargs=2, metavar=("X", "Y"), help="goal (world x, y) instead of the course's")
    s.add_argument("--time-limit", type=c.seconds, default=60.0, help="seconds of driving (default: 60)")
    s.add_argument("--goal-tolerance", type=c.positive, default=0.3, help="success radius, m (default: 0.3)")
    s.add_argument("--topics", choices=("sim", "real"), default="sim", help="topic names to publish on (default: sim)")
    s.add_argument("--row-major", action="store_true", help="publish maps in grid_map's row-major layout")
    s.add_argument("--wait", type=c.seconds, default=300.0,
                   help="seconds to wait for the first command; the trial clock starts with it (default: 300)")
    s.add_argument("--json", help="write the trial record (taljax navigate's format) to this file")
    s.add_argument("--overwrite", action="store_true", help="replace an existing --json file")
    _add_master_wait(s)
    s.add_argument("remaps", nargs="*", type=_remap, metavar="name:=value", help=REMAP_HELP)
    s.set_defaults(func=_sim)


# Only what ends a command with exit 130: a drive node interrupted while it starts (once it
# runs, Ctrl-C / SIGTERM are its normal end: a final zero command, the report, exit 0).
INTERRUPTED = {"ros1": lambda a: ("trial stopped; no --json written" if a is not None and a.ros1_command == "sim"
                                  else "stopped while starting; nothing published, nothing written")}


def _write(path, obj):
    from taljax._fs import atomic_file

    with atomic_file(path, "w") as f:
        json.dump(obj, f, indent=1)


def _master_missing(wait_s: float) -> str | None:
    """Why no node can start (rospy missing, no master within ``wait_s``), before JAX or
    MuJoCo load; one line on stderr while it waits."""
    import sys

    from taljax.ros1 import RosUnavailable, import_rospy
    from taljax.ros1._node import RosError, wait_for_master

    try:
        import_rospy()
        wait_for_master(wait_s, say=lambda line: print(line, file=sys.stderr, flush=True))
    except (RosUnavailable, RosError) as e:
        return str(e)
    return None


def _add_master_wait(p) -> None:
    from taljax.ros1._node import MASTER_WAIT_S

    p.add_argument("--master-wait", type=c.number(float, 0, inclusive=True, high=86400.0), default=MASTER_WAIT_S,
                   metavar="S", help=f"wait this long for the ROS master to answer, s (default: {MASTER_WAIT_S:g}; "
                                     f"0: only look once)")


def _drive(args) -> int:
    from taljax.ros1 import RosUnavailable, drive, state
    from taljax.ros1._node import RosError

    cfg = drive.DriveConfig(planner=args.planner, checkpoint=args.checkpoint, samples=args.samples,
                            horizon=args.horizon, mppi_config=args.mppi_config, workers=args.workers, rate_hz=args.rate, topics=args.topics,
                            odometry_topic=args.odom_topic, map_topic=args.map_topic, command_topic=args.cmd_topic,
                            goal_topic=args.goal_topic, goal=tuple(args.goal) if args.goal else None,
                            goal_tolerance=args.goal_tolerance, layer=args.layer, seed=args.seed,
                            publish_plan=args.publish_plan,
                            safety=state.SafetyConfig(odometry_timeout_s=args.odom_timeout,
                                                      map_timeout_s=args.map_timeout))
    try:
        cfg.validate()
        drive.settings(cfg, args.remaps)    # topics, remappings, _param:= values: before any node starts
    except ValueError as e:
        return c.fail(str(e))
    if (why := _master_missing(args.master_wait)) is not None:
        return c.fail(why, 1)
    from taljax import checkpoint
    from taljax._fs import check_output_file

    try:
        if args.json:
            check_output_file(args.json, args.overwrite, "--json")
        rep = drive.run(cfg, argv=["taljax"] + args.remaps, duration_s=args.duration)
    except (RosUnavailable, RosError) as e:
        return c.fail(str(e), 1)
    except (checkpoint.CheckpointError, ValueError) as e:
        return c.fail(str(e))
    hz = rep["planning_hz"]
    lat = rep["map_to_command_s"]["median"]
    print(f"{rep['planner']}: {rep['plans']} plans ({hz:.1f} Hz)" if hz else f"{rep['planner']}: no plans", end="")
    print(f", {rep['commands']} commands ({rep['zero_commands']} zero)"
          + (f", map-to-command {lat * 1e3:.0f} ms median" if lat is not None else "")
          + (", stopped for: " + "; ".join(f"{k} ({n} ticks)" for k, n in rep["stopped_ticks"].items())
             if rep["stopped_ticks"] else ""))
    if args.json:
        _write(args.json, rep)
    return 0


def _sim(args) -> int:
    from taljax.ros1 import sim

    cfg = sim.SimConfig(seed=args.seed, course=args.course, terrain_path=args.terrain,
                        goal=tuple(args.goal) if args.goal else None, time_limit_s=args.time_limit,
                        goal_tolerance=args.goal_tolerance, topics=args.topics, row_major=args.row_major,
                        wait_command_s=args.wait)
    try:
        sim.check_arguments(cfg, args.remaps)   # remappings and topics: before any node starts
    except ValueError as e:
        return c.fail(str(e))
    if (why := _master_missing(args.master_wait)) is not None:
        return c.fail(why, 1)
    from taljax import navigate
    from taljax._fs import check_output_file
    from taljax.ros1 import RosUnavailable
    from taljax.ros1._node import RosError

    try:
        if args.json:
            check_output_file(args.json, args.overwrite, "--json")
        rec = sim.run(cfg, argv=["taljax"] + args.remaps)
    except (RosUnavailable, RosError) as e:
        return c.fail(str(e), 1)
    except (navigate.NavigationError, ValueError) as e:
        return c.fail(str(e))
    hz = rec["ros"]["command_hz"]
    print(f"seed {rec['seed']}: {rec['outcome']}{' (' + rec['reason'] + ')' if rec['reason'] else ''} after "
          f"{rec['time_s']:.1f} s, {rec['path_length_m']:.2f} m, {rec['ros']['commands']} commands"
          + (f" ({hz:.1f} Hz)" if hz else ""))
    if args.json:
        _write(args.json, rec)
    return 0
