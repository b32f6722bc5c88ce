"""The drive node's state and safety rules, without ROS (so they are tested without it).

The subscriber callbacks only store what arrives (:class:`Inputs`, under a lock); the
planning loop reads a consistent snapshot at each tick and asks :func:`check` whether it
may plan. Anything wrong (no or stale odometry or map, a pose that is not finite, a map
that could not be decoded, no goal) gives a reason, and the node publishes a zero command
instead of a plan. :class:`Reasons` rate-limits the warnings and notices the recovery.

Times are seconds of one clock (the node passes ``time.monotonic()`` for receipt times:
staleness is judged by when data last *arrived*, not by its stamp, so a robot whose
clocks disagree by a second is not stopped for it, and a dead publisher is).
"""

from __future__ import annotations

import collections
import dataclasses
import math
import threading
from typing import Any

import numpy as np

from taljax import geometry
from taljax.terrain import ElevationMap

INCREMENT_S = 0.1     # s: the models' step; the planner's last-increment input spans it


@dataclasses.dataclass(frozen=True)
class SafetyConfig:
    """Limits (seconds) past which data counts as stale, and how often one reason is logged."""

    odometry_timeout_s: float = 0.5   # odometry comes at 50 Hz on the robot: 25 lost messages
    map_timeout_s: float = 1.5        # maps at 5 Hz: 7 lost ones (elevation_mapping's rate varies)
    warn_period_s: float = 2.0        # the same reason is logged at most this often

    def validate(self) -> None:
        if not (self.odometry_timeout_s > 0 and self.map_timeout_s > 0 and self.warn_period_s >= 0):
            raise ValueError("timeouts must be positive and the warning period non-negative")


@dataclasses.dataclass
class Snapshot:
    """What the loop plans on at one tick (copies: the callbacks may replace them meanwhile)."""

    odometry_t: float | None          # receipt time of the last odometry (None: none yet)
    pose: np.ndarray | None           # [6] latest pose
    prev_delta: np.ndarray | None     # [6] increment over the last INCREMENT_S (heading-delta form)
    map_t: float | None               # receipt time of the last map message
    emap: ElevationMap | None         # latest decoded map (None: none, or the last failed)
    map_error: str | None             # why the last map message was not usable
    goal: np.ndarray | None           # [2] world x, y


class Inputs:
    """Latest odometry, map and goal, written by subscriber threads, read by the loop."""

    def __init__(self, goal=None, history_s: float = 1.0):
        self._lock = threading.Lock()
        self._history: collections.deque = collections.deque()   # (stamp s, pose [6])
        self._history_s = history_s
        self._odom_t = self._map_t = None
        self._emap, self._map_error = None, None
        self._goal = None if goal is None else np.asarray(goal, float)

    def odometry(self, t_recv: float, stamp: float, pose: np.ndarray) -> None:
        with self._lock:
            self._odom_t = t_recv
            h = self._history
            if h and stamp < h[-1][0]:       # time went back (a restarted bag or simulator)
                h.clear()
            h.append((stamp, np.asarray(pose, float)))
            while h and h[0][0] < stamp - self._history_s:
                h.popleft()

    def elevation_map(self, t_recv: float, emap: ElevationMap | None, error: str | None = None) -> None:
        with self._lock:
            self._map_t, self._emap, self._map_error = t_recv, emap, error

    def goal(self, xy) -> None:
        with self._lock:
            self._goal = np.asarray(xy, float)

    def snapshot(self) -> Snapshot:
        with self._lock:
            pose = prev = None
            if self._history:
                t, pose = self._history[-1]
                prev = increment(list(self._history), INCREMENT_S)
            return Snapshot(self._odom_t, None if pose is None else pose.copy(), prev, self._map_t,
                            self._emap, self._map_error, None if self._goal is None else self._goal.copy())


def increment(history: list[tuple[float, np.ndarray]], span: float = INCREMENT_S) -> np.ndarray:
    """The heading-delta increment ``[6]`` from the pose ``span`` s before the latest (the
    nearest one held; the oldest if the history is shorter) to the latest."""
    t_last, last = history[-1]
    stamps = np.array([t for t, _ in history])
    i = int(np.argmin(np.abs(stamps - (t_last - span))))
    return geometry.heading_delta(history[i][1], last)


def check(now: float, snap: Snapshot, cfg: SafetyConfig, topics: dict[str, str] | None = None) -> str | None:
    """None when the loop may plan on ``snap`` at time ``now``, else why not (one line)."""
    topics = topics or {}
    odom, emap_topic = topics.get("odometry", "odometry"), topics.get("elevation_map", "map")
    if snap.odometry_t is None:
        return f"no odometry yet on {odom}"
    age = now - snap.odometry_t
    if age > cfg.odometry_timeout_s:
        return f"odometry on {odom} is stale ({age:.1f} s old, limit {cfg.odometry_timeout_s:g} s)"
    if not (np.all(np.isfinite(snap.pose)) and np.all(np.isfinite(snap.prev_delta))):
        return f"odometry pose is not finite ({np.array2string(snap.pose, precision=2)})"
    if snap.map_t is None:
        return f"no map yet on {emap_topic}"
    if snap.map_error is not None:
        return f"map on {emap_topic} unusable: {snap.map_error}"
    age = now - snap.map_t
    if age > cfg.map_timeout_s:
        return f"map on {emap_topic} is stale ({age:.1f} s old, limit {cfg.map_timeout_s:g} s)"
    if not np.isfinite(snap.emap.heights).any():
        return f"map on {emap_topic} has no known cell"
    if snap.goal is None:
        return "no goal yet (set ~goal or publish a geometry_msgs/PoseStamped on the goal topic)"
    if not np.all(np.isfinite(snap.goal)):
        return "goal is not finite"
    return None


class Reasons:
    """Which reasons to log now: a new reason at once, the same one again after ``period``
    s, and the recovery once (``update`` returns ``(level, text)`` or None)."""

    def __init__(self, period: float):
        self.period = period
        self._last: str | None = None
        self._logged_at = -math.inf
        self.counts: collections.Counter = collections.Counter()   # ticks stopped, by reason's kind

    def update(self, now: float, reason: str | None) -> tuple[str, str] | None:
        if reason is None:
            if self._last is None:
                return None
            was, self._last = self._last, None
            return "info", f"recovered, planning again (was: {was})"
        self.counts[kind(reason)] += 1
        new = self._last is None or kind(reason) != kind(self._last)
        self._last = reason
        if new or now - self._logged_at >= self.period:
            self._logged_at = now
            return "warn", f"zero command: {reason}"
        return None


def kind(reason: str) -> str:
    """A reason without its numbers (``"odometry on /odom is stale"``): for counting, and
    so that a stale age ticking up is not a new reason each tick."""
    return reason.split(" (")[0]


def summary(values) -> dict[str, Any]:
    """Median, 90th percentile and maximum of ``values`` (None when empty)."""
    if not len(values):
        return {"n": 0, "median": None, "p90": None, "max": None}
    a = np.asarray(list(values), float)
    return {"n": int(a.size), "median": float(np.median(a)), "p90": float(np.percentile(a, 90)),
            "max": float(a.max())}


def resample(emap: ElevationMap, resolution: float, cells: int) -> ElevationMap:
    """``emap`` on ``cells`` x ``cells`` cells of ``resolution`` m about the same centre:
    each cell the mean of the known source cells whose centres lie in it, NaN where none
    does. For maps finer than the model's (the real robot's 0.008 m cells into the shipped
    TAL's 0.045 m); source cells outside the new extent are dropped."""
    h = np.asarray(emap.heights, np.float32)
    ox, oy = emap.origin
    base = (emap.center[0] - cells * resolution / 2, emap.center[1] - cells * resolution / 2)
    ix = np.floor((ox + np.arange(h.shape[0]) * emap.resolution - base[0]) / resolution).astype(np.int64)
    iy = np.floor((oy + np.arange(h.shape[1]) * emap.resolution - base[1]) / resolution).astype(np.int64)
    i, j = np.meshgrid(ix, iy, indexing="ij")
    use = (i >= 0) & (i < cells) & (j >= 0) & (j < cells) & np.isfinite(h)
    flat = i[use] * cells + j[use]
    total = np.bincount(flat, weights=h[use].astype(np.float64), minlength=cells * cells)
    count = np.bincount(flat, minlength=cells * cells)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = np.where(count > 0, total / count, np.nan).reshape(cells, cells).astype(np.float32)
    return ElevationMap(out, float(resolution), emap.center, emap.time, emap.frame_id)
