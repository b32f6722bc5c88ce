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


def test_one_registry_of_models():
    """Every shipped checkpoint's kind is registered with its config class, and builds a
    model of that kind; what is not a model config is refused."""
    import pytest

    from taljax import checkpoint as ckpt
    from taljax import models

    for name in ckpt.SHIPPED:
        c = ckpt.load(ckpt.default_path(name))
        assert type(c.config) is models.REGISTRY[c.kind].config and models.from_config(c.config).name == c.kind
    k = models.kinematic()
    assert k.name == "kinematic" and type(k.config) is models.REGISTRY["kinematic"].config
    with pytest.raises(TypeError, match="not a model config: str"):
        models.from_config("tal")


def test_trials_take_a_picklable_planner_factory():
    import pickle

    import pytest

    from taljax import planners

    f = planners.PlannerFactory("ol", mppi_kw=(("samples", 64),))
    g = pickle.loads(pickle.dumps(f))
    assert g == f and hash(g) == hash(f) and g().name == "ol"
    with pytest.raises(ValueError, match="unknown planner 'nope'"):
        planners.PlannerFactory("nope")


def test_the_state_is_read_by_name():
    """The index constants pick what the state layout says, against literal NumPy indexing."""
    import numpy as np

    from taljax import interfaces as I
    from taljax import models

    pose = np.array([1.0, 2.0, 3.0, 0.1, -0.2, 0.3], np.float32)
    x = np.asarray(models.initial_state(pose))
    assert x.shape == (I.STATE_DIM,) and np.array_equal(x[I.POSE], pose)
    assert np.array_equal(x[I.PREV], np.r_[0, 0, 0, pose[3:5], 0]) and np.array_equal(pose[I.ATTITUDE], pose[3:5])
    assert np.array_equal(pose[I.PLANAR], pose[[0, 1, 5]]) and (pose[I.X], pose[I.Y], pose[I.Z]) == (1, 2, 3)
    assert (pose[I.ROLL], pose[I.PITCH], pose[I.YAW]) == (pose[3], pose[4], pose[5])
    assert np.array_equal(pose[I.XY], [1, 2]) and np.array_equal(pose[I.ANGLES], pose[3:])


def test_training_defaults_are_what_the_shipped_models_were_trained_with():
    """The configs' defaults (which the CLI shows) are the settings of every shipped checkpoint."""
    from taljax import checkpoint as ckpt
    from taljax import cli
    from taljax.train import config as tc

    for name in ckpt.SHIPPED:
        c = ckpt.load(ckpt.default_path(name))
        rec, stage = c.meta["train_config"], c.meta["stage"]
        cfg = tc.TrainConfig(stage=stage) if stage in tc.STAGES else tc.BaselineConfig().for_model(stage)
        assert all(rec[k] == getattr(cfg, k) for k in ("epochs", "batch_size", "lr", "warmup_steps", "seed")), name
    train = cli.build_parser()._subparsers._group_actions[0].choices["train"]
    for kind in tc.BASELINES:
        sub = train._subparsers._group_actions[0].choices[kind]
        got = {a.dest: a.default for a in sub._actions if a.dest in ("epochs", "lr", "batch", "seed")}
        assert got == {"epochs": tc.DEFAULT_EPOCHS[kind], "lr": tc.BaselineConfig.lr,
                       "batch": tc.BaselineConfig.batch_size, "seed": tc.BaselineConfig.seed}, kind
