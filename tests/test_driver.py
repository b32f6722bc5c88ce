"""Rollover / stuck detection and the data-collection driver's reflexes."""

import math

import numpy as np

from taljax import terrain as T
from taljax.sim.driver import Driver, Monitor, MonitorConfig

C = MonitorConfig()


def _feed(mon, poses, dt=0.1):
    out = []
    for k, p in enumerate(poses):
        out.append(mon.update(k * dt, np.asarray(p, float)))
    return out


def test_standing_still_is_stuck_after_the_window():
    mon = Monitor()
    res = _feed(mon, [[0, 0, 0, 0, 0, 0]] * 60)
    first = res.index("stuck")
    assert first * 0.1 == C.stuck_window_s          # exactly when the window has passed
    assert all(r is None for r in res[:first])


def test_driving_in_and_backing_out_is_not_stuck():
    # 40 cm forward over 2.5 s, then back to the start: it made progress.
    xs = list(np.linspace(0, 0.4, 26)) + list(np.linspace(0.4, 0.0, 26))
    assert "stuck" not in _feed(Monitor(), [[x, 0, 0, 0, 0, 0] for x in xs])


def test_creeping_below_the_threshold_is_stuck():
    xs = np.arange(80) * 0.0008  # 4 cm in 5 s
    assert "stuck" in _feed(Monitor(), [[x, 0, 0, 0, 0, 0] for x in xs])


def test_rollover_needs_the_tilt_held():
    over = math.radians(80)
    brief = [[0.1 * k, 0, 0, over if 10 <= k < 13 else 0, 0, 0] for k in range(30)]  # 0.3 s
    assert "rollover" not in _feed(Monitor(), brief)
    held = [[0.1 * k, 0, 0, 0, -over if k >= 10 else 0, 0] for k in range(30)]
    res = _feed(Monitor(), held)
    assert res.index("rollover") == 10 + round(C.rollover_hold_s / 0.1)


def test_driver_is_seeded_and_commands_are_bounded():
    ter = T.rocks(0)

    def run(seed):
        d = Driver(ter, np.random.default_rng(seed))
        pose = np.array([*d.start_pose()[:2], 0.06, 0, 0, d.start_pose()[2]])
        d.reset(0.0)
        return np.array([d.act(0.1 * k, pose) for k in range(300)])

    a, b, c = run(1), run(1), run(2)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    assert np.abs(a).max() <= 1.0
    # Held in one place it backs out (negative throttle) after the stuck-check time.
    assert (a[:, 0] < 0).any()


def test_start_poses_on_the_rocks_are_fairly_level():
    ter = T.rocks(5)
    d = Driver(ter, np.random.default_rng(0))
    x0, x1, y0, y1 = d.testbed
    on = [p for p in (d.start_pose() for _ in range(200)) if x0 <= p[0] <= x1 and y0 <= p[1] <= y1]
    assert len(on) > 30
    chosen = np.median([d._footprint_relief(*p) for p in on])
    rng = np.random.default_rng(1)
    random = [d._footprint_relief(rng.uniform(x0 + 0.2, x1 - 0.2), rng.uniform(y0 + 0.1, y1 - 0.1),
                                  rng.uniform(-np.pi, np.pi)) for _ in range(200)]
    assert chosen < np.percentile(random, 20)  # far more level than a random spot
