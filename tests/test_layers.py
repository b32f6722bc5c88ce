"""Data flows one way: the online code (models, planner, navigation planners, the robot's
numbers) loads no simulator, bag or browser code, and the robot's dimensions live once."""

import subprocess
import sys

OFFLINE = ("mujoco", "mcap", "viser", "taljax.sim", "taljax.bag", "taljax.dataset", "taljax.record")


def test_online_modules_import_nothing_offline():
    code = ("import sys; import taljax.robot, taljax.models, taljax.mppi, taljax.planners; "
            f"print(sorted(m for m in {OFFLINE!r} if m in sys.modules))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]"


def test_one_robot_everywhere():
    from taljax import mppi, robot
    from taljax.sim import vehicle

    assert vehicle.VehicleParams is robot.VehicleParams and vehicle.ackermann is robot.ackermann
    cfg, v4w = mppi.MPPIConfig(), robot.VehicleParams()
    assert (cfg.wheelbase, cfg.track) == (v4w.wheelbase, v4w.track) == (0.312, v4w.width - v4w.wheel_width)


def test_one_registry_of_planners():
    """Every registered planner builds, is a Planner, and the CLI's help names them all."""
    import typing

    from taljax import cli, planners

    assert planners.PLANNERS == tuple(planners.REGISTRY) and "tal_reference" not in planners.SHIPPED
    for name in planners.SHIPPED:
        p = planners.make(name)
        assert p.name == name and all(callable(getattr(p, m)) for m in ("reset", "act")) and hasattr(p, "last_plan")
    hints = typing.get_type_hints(planners.Planner)
    assert set(hints) == {"name", "last_plan"}
    nav = next(a for a in cli.build_parser()._subparsers._group_actions[0].choices["navigate"]._actions
               if a.dest == "planner")
    assert tuple(nav.help.split(", ")) == planners.PLANNERS
