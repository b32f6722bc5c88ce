"""The robot itself: the Verti-4-Wheeler's named dimensions, limits and steering geometry.

A leaf module (no simulator, no JAX): the simulation builds its MuJoCo model from these
(:mod:`taljax.sim.vehicle`), and the online code (the models' kinematics, the planner's
wheel-contact probes, the view's vehicle) reads the same numbers from here.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np


@dataclasses.dataclass(frozen=True)
class VehicleParams:
    """Named physical parameters (SI units). Defaults follow the paper's V4W.

    Dimensions from the paper (length 0.523 m, width 0.249 m, height 0.2 m, wheelbase
    0.312 m); speeds and steering limits from the real robot's public config, with the
    low-gear top speed on rocks.
    """

    length: float = 0.523
    width: float = 0.249
    height: float = 0.20
    wheelbase: float = 0.312
    wheel_radius: float = 0.06
    wheel_width: float = 0.045
    chassis_mass: float = 2.9          # sprung mass: body, battery, electronics, cage
    wheel_mass: float = 0.15           # per wheel, with its hub
    upright_mass: float = 0.05         # per corner, suspension upright
    com_height: float = 0.035          # sprung-mass centre above the axle plane (battery low, as on crawlers)
    ground_clearance: float = 0.075    # mid-chassis skid plate above flat ground, at rest
    suspension_travel: float = 0.03    # +- around the loaded rest position
    suspension_sag: float = 0.012      # static compression under the vehicle's weight
    suspension_damping_ratio: float = 0.6
    max_speed_forward: float = 1.0     # m/s at throttle +1 (low gear)
    max_speed_reverse: float = 0.6     # m/s at throttle -1
    steer_left_max: float = 0.38       # rad, virtual centre wheel at steering +1
    steer_right_max: float = 0.43      # rad, at steering -1
    wheel_torque_max: float = 3.0      # N m per wheel (low-gear motor and gearing limit)
    drive_gain: float = 1.5            # N m per rad/s of wheel-speed error
    steer_gain: float = 10.0           # N m per rad (steering servo)
    friction: float = 1.2              # tyre-rock sliding friction coefficient

    @property
    def track(self) -> float:
        """Distance between left and right wheel centres, metres."""
        return self.width - self.wheel_width

    @property
    def total_mass(self) -> float:
        return self.chassis_mass + 4 * (self.wheel_mass + self.upright_mass)

    def validate(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"vehicle parameter {f.name} must be positive and finite, got {v}")
        if self.wheelbase >= self.length:
            raise ValueError("wheelbase must be shorter than the vehicle")


def ackermann(params: VehicleParams, steering: float) -> tuple[float, float]:
    """Steering command in [-1, 1] -> (left, right) front wheel angles, radians.

    The command sets the angle of a virtual centre wheel (bicycle model); the inner wheel
    turns more so that both axes meet on the rear axle line.
    """
    s = float(np.clip(steering, -1.0, 1.0))
    delta = s * (params.steer_left_max if s >= 0 else params.steer_right_max)
    if abs(delta) < 1e-9:
        return 0.0, 0.0
    big_r = params.wheelbase / math.tan(delta)  # signed radius of the centre, + = left turn
    half = params.track / 2
    left = math.atan(params.wheelbase / (big_r - half))
    right = math.atan(params.wheelbase / (big_r + half))
    return left, right


def turning_radius(params: VehicleParams, steering: float) -> float:
    """Ackermann turning radius (metres) of the chassis centre for a steering command.

    The chassis centre lies half a wheelbase ahead of the rear axle, so its radius is
    ``sqrt(R_rear^2 + (L/2)^2)`` with ``R_rear = L / tan(delta)``.
    """
    s = float(np.clip(steering, -1.0, 1.0))
    delta = s * (params.steer_left_max if s >= 0 else params.steer_right_max)
    r_rear = params.wheelbase / math.tan(abs(delta))
    return math.hypot(r_rear, params.wheelbase / 2)
