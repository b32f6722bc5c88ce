"""Stepping the vehicle on a terrain: controls in, 6-DoF state out.

Controls are ``(throttle, steering)`` in [-1, 1], held for one control period
(0.1 s, 10 Hz). Throttle sets one wheel speed for all four wheels
(``throttle * max_speed / wheel_radius``); steering sets the Ackermann front wheel angles.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import mujoco
import numpy as np

from taljax import geometry
from taljax.sim.vehicle import WHEELS, VehicleParams, ackermann, build_model
from taljax.terrain import Terrain

CONTROL_RATE_HZ = 10.0


class VehicleState(NamedTuple):
    """What the robot's odometry would report.

    time: seconds of simulated time.
    pose: ``[6]`` x, y, z (m), roll, pitch, yaw (rad, Z-Y-X; :mod:`taljax.geometry`).
    quat: ``[4]`` ``[w, x, y, z]`` orientation of ``base_link``.
    linear_velocity: ``[3]`` m/s in ``base_link``.
    angular_velocity: ``[3]`` rad/s in ``base_link``.
    """

    time: float
    pose: np.ndarray
    quat: np.ndarray
    linear_velocity: np.ndarray
    angular_velocity: np.ndarray


class Simulator:
    """One vehicle on one terrain. Deterministic: same calls, same results."""

    def __init__(self, terrain: Terrain, params: VehicleParams = VehicleParams(),
                 timestep: float = 0.004):
        if not (0.0005 <= timestep <= 0.01):
            raise ValueError(f"physics timestep must be in [0.5, 10] ms, got {timestep * 1e3:.2f} ms")
        self.terrain = terrain
        self.params = params
        self.model = build_model(params, terrain, timestep)
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._drive = [m.actuator(f"drive_{w}").id for w in WHEELS]
        self._steer = [m.actuator(f"steer_{w}").id for w in ("fl", "fr")]
        self._terrain_geom = m.geom("terrain").id
        self._is_tyre = np.zeros(m.ngeom, bool)
        self._is_tyre[[m.geom(f"tyre_{w}").id for w in WHEELS]] = True
        self.control = np.zeros(2)

    @property
    def timestep(self) -> float:
        return float(self.model.opt.timestep)

    @property
    def time(self) -> float:
        return float(self.data.time)

    def reset(self, x: float, y: float, yaw: float, settle_s: float = 0.6,
              roll: float = 0.0, pitch: float = 0.0) -> VehicleState:
        """Place the robot at ``(x, y)`` with the given attitude just above the terrain; settle.

        The height is chosen so that the lowest point of the tyres and skid plate clears
        the terrain beneath it by 1 cm, so the robot never starts inside a rock. Settling
        runs with zero control; the clock keeps running (a real reset takes time too).
        """
        p = self.params
        rot = geometry.matrix_from_euler(roll, pitch, yaw)
        # Underside points in base_link: a grid over the footprint at tyre-bottom height.
        u, v = np.meshgrid(np.linspace(-p.length / 2, p.length / 2, 9),
                           np.linspace(-p.width / 2, p.width / 2, 5), indexing="ij")
        pts = np.stack([u.ravel(), v.ravel(), np.full(u.size, -p.wheel_radius)], -1) @ rot.T
        ground = self.terrain.height_at(x + pts[:, 0], y + pts[:, 1])
        z = float(np.max(ground - pts[:, 2])) + 0.01
        t = self.data.time
        mujoco.mj_resetData(self.model, self.data)
        self.data.time = t
        self.data.qpos[0:3] = (x, y, z)
        self.data.qpos[3:7] = geometry.quat_from_euler(roll, pitch, yaw)
        self.set_control(0.0, 0.0)
        mujoco.mj_forward(self.model, self.data)
        self.step_seconds(settle_s)
        return self.state()

    def set_control(self, throttle: float, steering: float) -> None:
        """Apply ``(throttle, steering)``, each clipped to [-1, 1]."""
        throttle = float(np.clip(throttle, -1.0, 1.0)) if math.isfinite(throttle) else 0.0
        steering = float(np.clip(steering, -1.0, 1.0)) if math.isfinite(steering) else 0.0
        self.control = np.array([throttle, steering])
        p = self.params
        v = throttle * (p.max_speed_forward if throttle >= 0 else p.max_speed_reverse)
        self.data.ctrl[self._drive] = v / p.wheel_radius
        self.data.ctrl[self._steer] = ackermann(p, steering)

    def step(self, n: int = 1) -> None:
        """Advance ``n`` physics steps."""
        mujoco.mj_step(self.model, self.data, nstep=n)

    def step_seconds(self, seconds: float) -> None:
        self.step(max(int(round(seconds / self.timestep)), 0))

    def state(self) -> VehicleState:
        d = self.data
        q = d.qpos[3:7].copy()
        rot = geometry.matrix_from_quat(q)
        rpy = geometry.euler_from_quat(q)
        pose = np.concatenate([d.qpos[0:3], rpy])
        # Freejoint qvel: [0:3] world-frame linear, [3:6] body-frame angular.
        return VehicleState(float(d.time), pose, q, rot.T @ d.qvel[0:3], d.qvel[3:6].copy())

    def wheel_penetration(self) -> float:
        """Deepest tyre-terrain penetration among the current contacts, metres (>= 0)."""
        n = self.data.ncon
        if n == 0:
            return 0.0
        con = self.data.contact[:n]
        g1, g2, dist = np.asarray(con.geom1), np.asarray(con.geom2), np.asarray(con.dist)
        tyre = self._is_tyre[g1] | self._is_tyre[g2]
        return float(max(0.0, -dist[tyre].min())) if tyre.any() else 0.0

    def in_bounds(self, margin: float = 0.3) -> bool:
        """Whether the chassis is at least ``margin`` metres inside the terrain grid."""
        x0, x1, y0, y1 = self.terrain.extent
        x, y = self.data.qpos[0], self.data.qpos[1]
        return bool(x0 + margin <= x <= x1 - margin and y0 + margin <= y <= y1 - margin)

    def is_finite(self) -> bool:
        return bool(np.all(np.isfinite(self.data.qpos)) and np.all(np.isfinite(self.data.qvel)))
