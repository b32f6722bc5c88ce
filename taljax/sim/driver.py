"""A teleoperation-like data-collection driver, and rollover / stuck detection.

The driver mixes what a person driving to collect data does: smooth random throttle and
steering, goal-seeking passes across the testbed, deliberate attempts at the biggest
rocks, and reversing out when stuck. :class:`Monitor` decides when the robot has rolled
over or is stuck (so the recorder resets it, as a person would pick it up).
"""

from __future__ import annotations

import collections
import dataclasses
import math

import numpy as np

from taljax.geometry import wrap_angle
from taljax.terrain import TESTBED_SIZE, Terrain


@dataclasses.dataclass(frozen=True)
class DriverConfig:
    """Behaviour mix and reflexes. Times in seconds, distances in metres."""

    p_wander: float = 0.3
    p_pass: float = 0.45
    p_attack: float = 0.25            # planar terrain: folded into passes
    wander_s: tuple[float, float] = (4.0, 12.0)
    pass_timeout_s: float = 30.0
    attack_s: tuple[float, float] = (5.0, 12.0)
    noise_tau_s: float = 1.5          # correlation time of the random throttle/steering
    stuck_check_s: float = 2.5        # reverse if less than stuck_progress in this time
    stuck_progress: float = 0.05
    reverse_s: tuple[float, float] = (1.5, 3.0)
    p_start_on_testbed: float = 0.35  # else before/after it, facing it
    start_tries: int = 30             # on the testbed: candidate starts, the most level is taken
    return_margin: tuple[float, float] = (1.3, 0.45)  # x, y: how far off the testbed before driving back
    wander_throttle: float = 0.4      # mean; the random part adds +-0.35 (1 sigma)
    pass_throttle: tuple[float, float] = (0.3, 0.65)  # rocks are crawled, not raced
    attack_throttle: tuple[float, float] = (0.5, 0.8)
    reverse_throttle: float = -0.4
    reverse_steer_max: float = 0.4    # reversing at full lock down a rock tips the robot
    # A careful driver backs off when the robot tilts this much; attacks are careful less
    # often, so the data still holds rollovers.
    p_careful: float = 0.7
    p_careful_attack: float = 0.35
    careful_roll: float = math.radians(32.0)
    careful_pitch: float = math.radians(38.0)


@dataclasses.dataclass(frozen=True)
class MonitorConfig:
    """Failure criteria (the navigation trials use the same ones)."""

    rollover_angle: float = math.radians(75.0)  # |roll| or |pitch| beyond this...
    rollover_hold_s: float = 0.5                # ...for this long
    stuck_window_s: float = 5.0                 # less than stuck_progress in this window
    stuck_progress: float = 0.05


class Monitor:
    """Tracks the pose at 10 Hz; ``update`` returns "rollover", "stuck" or None."""

    def __init__(self, config: MonitorConfig = MonitorConfig()):
        self.config = config
        self.reset(0.0)

    def reset(self, t: float) -> None:
        self._hist = collections.deque()
        self._tilt_since = None
        self._t0 = t

    def progress(self, t: float, window: float) -> float | None:
        """Farthest x-y distance (m) the robot got from where it was ``window`` seconds ago.

        The farthest point, not the end point: driving into a rock and backing out to
        where it started is progress, not being stuck. None until ``window`` has passed.
        """
        start = None
        far = 0.0
        for (ht, hx, hy) in self._hist:
            if ht <= t - window + 1e-9:
                start = (hx, hy)
                far = 0.0
            elif start is not None:
                far = max(far, math.hypot(hx - start[0], hy - start[1]))
        return None if start is None else far

    def update(self, t: float, pose: np.ndarray) -> str | None:
        c = self.config
        self._hist.append((t, float(pose[0]), float(pose[1])))
        while self._hist and self._hist[0][0] < t - 2 * c.stuck_window_s:
            self._hist.popleft()
        tilted = abs(pose[3]) > c.rollover_angle or abs(pose[4]) > c.rollover_angle
        if tilted:
            self._tilt_since = t if self._tilt_since is None else self._tilt_since
            if t - self._tilt_since >= c.rollover_hold_s - 1e-9:
                return "rollover"
        else:
            self._tilt_since = None
        p = self.progress(t, c.stuck_window_s)
        if p is not None and p < c.stuck_progress:
            return "stuck"
        return None


class Driver:
    """Produces ``(throttle, steering)`` at 10 Hz from the robot's pose. Seeded, deterministic."""

    def __init__(self, terrain: Terrain, rng: np.random.Generator, config: DriverConfig = DriverConfig()):
        self.terrain = terrain
        self.rng = rng
        self.config = config
        tb = terrain.params.get("testbed")
        if tb is None:
            bx, by = TESTBED_SIZE[0] / 2, TESTBED_SIZE[1] / 2
            tb = [-bx, bx, -by, by]
        self.testbed = tuple(tb)
        self.has_rocks = terrain.kind == "rocks"
        self._noise = np.zeros(2)
        self.mode = "wander"
        self._mode_until = 0.0
        self._goal = None
        self._fwd = 0.6
        self._last = (0.0, 0.0)
        self._reverse_steer = 0.0
        self.careful = True
        self._hist = collections.deque()

    # -- starting poses
    def start_pose(self) -> tuple[float, float, float]:
        """A reset pose ``(x, y, yaw)``: mostly before/after the testbed facing it, else on it."""
        x0, x1, y0, y1 = self.testbed
        r = self.rng
        if r.uniform() >= self.config.p_start_on_testbed or not self.has_rocks:
            side = r.choice([-1.0, 1.0])
            x = side * (x1 + r.uniform(0.4, 1.0))
            y = r.uniform(y0, y1)
            yaw = (0.0 if side < 0 else math.pi) + r.uniform(-0.5, 0.5)
        else:
            # On the rocks, set down where the footprint is most level of a few tries, as a
            # person would (a rugged testbed has no truly flat spot).
            cands = [(r.uniform(x0 + 0.2, x1 - 0.2), r.uniform(y0 + 0.1, y1 - 0.1), r.uniform(-math.pi, math.pi))
                     for _ in range(self.config.start_tries)]
            x, y, yaw = min(cands, key=lambda c: self._footprint_relief(*c))
        return float(x), float(y), float(wrap_angle(yaw))

    def _footprint_relief(self, x, y, yaw) -> float:
        """Height range (m) of the terrain under a 0.5 m x 0.25 m footprint at a pose."""
        u, v = np.meshgrid(np.linspace(-0.25, 0.25, 6), np.linspace(-0.125, 0.125, 4), indexing="ij")
        c, s = math.cos(yaw), math.sin(yaw)
        h = self.terrain.height_at(x + c * u - s * v, y + s * u + c * v)
        return float(h.max() - h.min())

    def reset(self, t: float) -> None:
        self._noise[:] = 0.0
        self._hist.clear()
        self._new_mode(t, None)

    # -- behaviour
    def _new_mode(self, t, pose):
        c, r = self.config, self.rng
        x0, x1, y0, y1 = self.testbed
        p = np.array([c.p_wander, c.p_pass, c.p_attack if self.has_rocks else 0.0])
        mode = r.choice(["wander", "pass", "attack"], p=p / p.sum())
        if pose is not None and self._far_out(pose):
            mode = "pass"  # a driver brings the robot back to the testbed
        self.mode = mode
        self.careful = bool(r.uniform() < (c.p_careful_attack if mode == "attack" else c.p_careful))
        if mode == "wander":
            self._mode_until = t + r.uniform(*c.wander_s)
            self._goal = None
        elif mode == "pass":
            px = 0.0 if pose is None else pose[0]
            side = -1.0 if px > 0 else 1.0
            if pose is not None and self._far_out(pose):  # come back onto the testbed first
                self._goal = (float(np.clip(px, x0, x1)) * r.uniform(0.2, 0.8), r.uniform(y0, y1) * 0.7)
            else:
                self._goal = (side * (x1 + r.uniform(0.5, 1.2)), r.uniform(y0, y1))
            self._mode_until = t + c.pass_timeout_s
            self._fwd = r.uniform(*c.pass_throttle)
        else:
            self._goal = self._big_rock()
            self._mode_until = t + r.uniform(*c.attack_s)
            self._fwd = r.uniform(*c.attack_throttle)

    def _big_rock(self):
        x0, x1, y0, y1 = self.testbed
        xs = self.rng.uniform(x0, x1, 200)
        ys = self.rng.uniform(y0, y1, 200)
        h = self.terrain.height_at(xs, ys)
        k = int(np.argsort(h)[-1 - self.rng.integers(0, 5)])
        return float(xs[k]), float(ys[k])

    def _far_out(self, pose):
        """Off the testbed by more than the driver tolerates (it then drives back)."""
        x0, x1, y0, y1 = self.testbed
        m = self.config.return_margin
        return not (x0 - m[0] <= pose[0] <= x1 + m[0] and y0 - m[1] <= pose[1] <= y1 + m[1])

    def act(self, t: float, pose: np.ndarray, dt: float = 0.1) -> tuple[float, float]:
        """Command for the next control period, given the current pose ``[6]``."""
        c, r = self.config, self.rng
        a = math.exp(-dt / c.noise_tau_s)
        self._noise = a * self._noise + math.sqrt(1 - a * a) * r.standard_normal(2)
        self._hist.append((t, pose[0], pose[1]))
        while self._hist and self._hist[0][0] < t - c.stuck_check_s - 1e-9:
            self._hist.popleft()

        if self.mode != "reverse" and (t >= self._mode_until or (self.mode != "pass" and self._far_out(pose))):
            self._new_mode(t, pose)
        if self.mode == "reverse":
            if t >= self._mode_until:
                self._new_mode(t, pose)
            else:
                self._last = (c.reverse_throttle, self._reverse_steer)
                return self._last
        # Stuck while pushing forward, or (careful) nosing up too steeply: back out, the
        # wheels turned a little the other way.
        stuck = (self._hist and t - self._hist[0][0] >= c.stuck_check_s - 1e-9 and self._last[0] > 0.2
                 and math.hypot(pose[0] - self._hist[0][1], pose[1] - self._hist[0][2]) < c.stuck_progress)
        nose_up = self.careful and self._last[0] > 0 and abs(pose[4]) > c.careful_pitch
        if stuck or nose_up:
            self.mode = "reverse"
            self._mode_until = t + r.uniform(*c.reverse_s)
            self._reverse_steer = -math.copysign(r.uniform(0.0, c.reverse_steer_max),
                                                 self._last[1] if self._last[1] != 0 else r.uniform(-1, 1))
            self._hist.clear()
            self._last = (c.reverse_throttle, self._reverse_steer)
            return self._last
        # Careful and rolling: slow down and steer toward the low side (positive roll
        # raises the left side, so steer right).
        if self.careful and abs(pose[3]) > c.careful_roll:
            self._last = (0.3, float(-math.copysign(0.7, pose[3])))
            return self._last

        if self.mode == "wander":
            throttle = c.wander_throttle + 0.35 * self._noise[0]
            steering = 1.2 * self._noise[1]
        else:
            gx, gy = self._goal
            err = wrap_angle(math.atan2(gy - pose[1], gx - pose[0]) - pose[5])
            steering = 2.0 * err + 0.25 * self._noise[1]
            throttle = self._fwd + 0.1 * self._noise[0]
            if abs(err) > 2.0:  # goal behind: turn around slowly
                throttle = 0.4
            if math.hypot(gx - pose[0], gy - pose[1]) < 0.4:
                self._mode_until = t
        self._last = (float(np.clip(throttle, -1, 1)), float(np.clip(steering, -1, 1)))
        return self._last
