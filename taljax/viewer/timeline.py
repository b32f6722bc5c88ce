"""An episode as the view keeps it: one :class:`Frame` per plan (tick), enough to redraw any
tick (vehicle, trail, that tick's rollouts, the plots' cursor) after the fact.

NumPy only: no JAX, no simulator. The planner's ``last_plan`` is read duck-typed (MPPI's
:class:`taljax.mppi.PlanInfo` has ``rollouts``/``costs``/``chosen``; the WMVCT planner's is a
dict with ``arcs``/``costs``/``best``), and only the cheapest ``keep`` paths are kept.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

KEEP = 1000         # paths kept per tick, the cheapest (MPPI's default draws 400: all kept)
CHASE_TICKS = 5     # the chase camera follows the mean heading and height of this many ticks


class PlanFrame(NamedTuple):
    """One tick's plan for drawing: ``paths [N, S, 3]`` (metres, world) sorted cheapest
    first, their ``costs [N]`` (finite), the ``chosen [S, 3]`` path (or None)."""

    paths: np.ndarray
    costs: np.ndarray
    chosen: np.ndarray | None


class Frame(NamedTuple):
    """One tick: simulated time ``t`` (s), ``pose [6]`` (world, Z-Y-X Euler, metres and
    radians), ``speed`` (m/s over the last tick), ``plan_hz`` (1 / that plan's compute time),
    ``best_cost`` (the cheapest finite cost; NaN without one) and the ``plan`` (or None)."""

    t: float
    pose: np.ndarray
    speed: float
    plan_hz: float
    best_cost: float
    plan: PlanFrame | None


def plan_frame(last_plan, keep: int = KEEP) -> PlanFrame | None:
    """The drawable part of a planner's ``last_plan`` (None where it has none, or no finite
    path): the ``keep`` cheapest finite paths, positions only, as float32 host arrays."""
    if last_plan is None:
        return None
    if hasattr(last_plan, "rollouts"):
        paths, costs, chosen = last_plan.rollouts, last_plan.costs, last_plan.chosen
    elif isinstance(last_plan, dict) and "arcs" in last_plan:
        paths, costs = last_plan["arcs"], last_plan["costs"]
        chosen = np.asarray(paths)[int(last_plan["best"])]
    else:
        return None
    paths = np.asarray(paths, np.float32)[:, :, :3]
    costs = np.asarray(costs, np.float64)
    finite = np.isfinite(costs) & np.all(np.isfinite(paths), axis=(1, 2))
    order = np.argsort(np.where(finite, costs, np.inf), kind="stable")[:keep]
    order = order[finite[order]]
    if len(order) == 0:
        return None
    ch = np.asarray(chosen, np.float32)[:, :3]
    ch = ch if len(ch) >= 2 and np.all(np.isfinite(ch)) else None
    return PlanFrame(np.ascontiguousarray(paths[order]), costs[order], ch)


class Timeline:
    """The ticks of one episode, appended as it runs (one writer), read by index."""

    def __init__(self, dt: float = 0.1):
        self.dt = dt
        self.frames: list[Frame] = []
        self._poses: list[np.ndarray] = []

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, i: int) -> Frame:
        return self.frames[i]

    def append(self, t: float, pose, compute_s: float, last_plan=None, keep: int = KEEP) -> Frame:
        """Record a tick: ``t`` (s), ``pose [6]``, the plan's compute time ``compute_s`` (s)
        and the planner's ``last_plan``. Returns the frame."""
        pose = np.array(pose, np.float64)
        speed = 0.0
        if self.frames:
            prev = self.frames[-1]
            speed = float(np.linalg.norm(pose[:3] - prev.pose[:3]) / max(t - prev.t, 1e-6))
        plan = plan_frame(last_plan, keep)
        best = float(plan.costs[0]) if plan is not None else math.nan
        f = Frame(float(t), pose, speed, 1.0 / max(compute_s, 1e-9), best, plan)
        self.frames.append(f)
        self._poses.append(pose)
        return f

    def trail(self, i: int, length: int) -> np.ndarray:
        """Positions ``[M, 3]`` of the ticks up to ``i`` (at most ``length``)."""
        lo = max(0, i + 1 - length)
        return np.asarray([p[:3] for p in self._poses[lo:i + 1]], np.float32).reshape(-1, 3)

    def chase(self, i: int) -> tuple[np.ndarray, float]:
        """Where the chase camera centres at tick ``i``: the position ``[3]`` (metres) and the
        heading (rad), the heading and height averaged over the last ``CHASE_TICKS`` ticks so
        that a wheel on a rock does not shake the view. Depends on the index only, so a
        scrubbed tick looks as it did live."""
        ps = np.asarray(self._poses[max(0, i + 1 - CHASE_TICKS):i + 1])
        yaw = float(math.atan2(np.sin(ps[:, 5]).mean(), np.cos(ps[:, 5]).mean()))
        centre = np.array([ps[-1, 0], ps[-1, 1], ps[:, 2].mean()])
        return centre, yaw

    def series(self) -> dict[str, np.ndarray]:
        """Every tick's plotted values, ``[T]`` each: ``t`` (s), ``roll`` and ``pitch``
        (|deg|), ``speed`` (m/s), ``plan_hz`` (Hz), ``best_cost``."""
        fs = self.frames
        poses = np.asarray([f.pose for f in fs]).reshape(-1, 6)
        return {"t": np.array([f.t for f in fs], np.float64),
                "roll": np.degrees(np.abs(poses[:, 3])), "pitch": np.degrees(np.abs(poses[:, 4])),
                "speed": np.array([f.speed for f in fs], np.float64),
                "plan_hz": np.array([f.plan_hz for f in fs], np.float64),
                "best_cost": np.array([f.best_cost for f in fs], np.float64)}
