"""Physical plausibility of the simulated Verti-4-Wheeler (issue 2's numbers)."""

import math

import numpy as np
import pytest

from taljax import terrain as T
from taljax.sim.vehicle import VehicleParams, ackermann, turning_radius
from taljax.sim.world import Simulator

P = VehicleParams()
# Wheel slip under drive and the velocity servo's finite gain: speed within 10%.
SPEED_TOL = 0.10
# The bound on turning radius against the Ackermann value (tyre scrub, slip).
TURN_RADIUS_TOL = 0.30
# Straight-line drift over 3 m at zero steering: contact noise only.
DRIFT_TOL_M = 0.03
DRIFT_TOL_RAD = 0.02


@pytest.fixture(scope="module")
def flat():
    return T.planar()


@pytest.mark.parametrize("throttle", [0.3, 0.6, 1.0, -0.5])
def test_speed_follows_throttle(flat, throttle):
    s = Simulator(flat)
    s.reset(0.0, 0.0, 0.0)
    s.set_control(throttle, 0.0)
    s.step_seconds(2.5)
    v = s.state().linear_velocity[0]
    target = throttle * (P.max_speed_forward if throttle > 0 else P.max_speed_reverse)
    assert v == pytest.approx(target, rel=SPEED_TOL)


def test_straight_at_zero_steering(flat):
    s = Simulator(flat)
    s.reset(-2.0, 0.0, 0.0)
    s.set_control(1.0, 0.0)
    s.step_seconds(3.5)
    x, y, z, roll, pitch, yaw = s.state().pose
    assert x > 1.0
    assert abs(y) < DRIFT_TOL_M and abs(yaw) < DRIFT_TOL_RAD
    assert abs(roll) < DRIFT_TOL_RAD and abs(pitch) < DRIFT_TOL_RAD


def test_ackermann_geometry():
    left, right = ackermann(P, 1.0)
    assert left > right > 0  # inner (left) wheel turns more in a left turn
    # Both wheel axes meet at one point on the rear axle line.
    r_left = P.wheelbase / math.tan(left) + P.track / 2
    r_right = P.wheelbase / math.tan(right) - P.track / 2
    assert r_left == pytest.approx(r_right, rel=1e-9)


@pytest.mark.parametrize("steering", [1.0, -1.0])
def test_turning_radius_close_to_ackermann(flat, steering):
    s = Simulator(flat)
    s.reset(0.0, 0.0, 0.0)
    s.set_control(0.3, steering)
    s.step_seconds(4.0)
    st = s.state()
    radius = abs(st.linear_velocity[0] / st.angular_velocity[2])
    assert np.sign(st.angular_velocity[2]) == np.sign(steering)
    assert radius == pytest.approx(turning_radius(P, steering), rel=TURN_RADIUS_TOL)


def _drive_at_step(height):
    s = Simulator(T.step(height, x_step=0.0))
    s.reset(-0.8, 0.0, 0.0)
    s.set_control(0.5, 0.0)  # at most 3 m in 6 s: stays on the 6 m grid
    s.step_seconds(6.0)
    return s.state().pose


def test_climbs_a_10cm_step():
    x, _, z, *_ = _drive_at_step(0.10)
    assert x > P.length  # the whole robot is on top
    assert z == pytest.approx(0.10 + P.wheel_radius, abs=0.02)


def test_cannot_climb_a_30cm_wall():
    x, _, z, *_ = _drive_at_step(0.30)
    assert x < 0.0 and z < 0.15


def _side_slope_max_roll(deg):
    s = Simulator(T.slope(math.radians(deg), axis="y"))
    s.reset(0.0, 0.0, 0.0, settle_s=0.0, roll=math.radians(deg))  # left side uphill
    rolls = []
    for _ in range(40):
        s.step_seconds(0.1)
        rolls.append(s.state().pose[3])
    return np.degrees(np.abs(rolls)).max(), np.degrees(rolls[-1])


def test_rolls_over_on_50_degree_side_slope():
    max_roll, _ = _side_slope_max_roll(50)
    assert max_roll > 90


def test_stays_upright_on_20_degree_side_slope():
    max_roll, final = _side_slope_max_roll(20)
    assert max_roll < 30 and final == pytest.approx(20, abs=6)
