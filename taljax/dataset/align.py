"""One bag -> ticks, maps and patches, in four steps that each see the data once.

1. :func:`read_streams`: the bag's messages into arrays, each tagged with its chunk (a
   new chunk where odometry stamps go backwards; duplicated stamps dropped), maps
   resampled to the model's grid as they arrive.
2. :func:`chunks`: the streams grouped by chunk once (a stable sort), each chunk's
   odometry, commands and maps in time order.
3. :func:`interpolate`: per odometry run (split at gaps, jumps and resets), the tick grid
   ``k / rate`` with odometry interpolated and the command and map in force.
4. :func:`segments`: the runs of complete ticks (command, map, footprint in the map).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
from typing import Any, Iterator

import numpy as np

from taljax import geometry
from taljax.bag import STAMP_EPOCH_NS, BagError, Topics, check_topics, iter_bag, read_metadata
from taljax.bag.sources import open_source
from taljax.dataset.config import (MAX_ABS_HEIGHT_M, MAX_MAP_RELIEF_M, QUAT_NORM2_TOL, TIME_EPS, DatasetConfig,
                                   resample_map)
from taljax.patches import extract_patch_cv2

_TICK_KEYS = ("time", "pose", "quat", "twist", "control", "map", "segment", "pose_map")


@dataclasses.dataclass
class BagPart:
    """Arrays built from one bag (indices local to it)."""

    ticks: dict[str, np.ndarray]
    maps: dict[str, np.ndarray]
    patches: dict[str, np.ndarray]
    info: dict[str, Any]


@dataclasses.dataclass
class Streams:
    """One bag's messages as arrays in arrival order, each with its chunk id.

    odometry: ``odom_chunk [N]``, ``odom_t [N]`` s, ``pos [N, 3]`` m, ``quat [N, 4]`` wxyz,
    ``twist [N, 6]`` (linear m/s, angular rad/s); commands ``cmd_chunk / cmd_t [C]``,
    ``cmd [C, 2]``; usable maps ``map_chunk / map_t [M]``, ``map_center [M, 2]``,
    ``map_heights / map_known [M, n, n]``; resets ``reset_chunk / reset_t [R]``; counts;
    ``content_sha256``: the digest of what the data set takes from the bag (:class:`_Digest`).
    """

    odom_chunk: np.ndarray
    odom_t: np.ndarray
    pos: np.ndarray
    quat: np.ndarray
    twist: np.ndarray
    cmd_chunk: np.ndarray
    cmd_t: np.ndarray
    cmd: np.ndarray
    map_chunk: np.ndarray
    map_t: np.ndarray
    map_center: np.ndarray
    map_heights: list
    map_known: list
    reset_chunk: np.ndarray
    reset_t: np.ndarray
    counts: dict[str, int]
    map_source: dict[str, Any]
    content_sha256: str = ""


class Chunk:
    """One chunk's odometry, commands and maps in time order; map indices into the streams."""

    def __init__(self, s: Streams, odom: np.ndarray, cmd: np.ndarray, maps: np.ndarray, resets: np.ndarray):
        order = odom[np.argsort(s.odom_t[odom], kind="stable")]
        self.t, self.pos, self.quat, self.twist = s.odom_t[order], s.pos[order], s.quat[order], s.twist[order]
        # Commands by (time, throttle, steering), as Python's tuple order would sort them.
        c = cmd[np.lexsort((s.cmd[cmd, 1], s.cmd[cmd, 0], s.cmd_t[cmd]))]
        self.cmd_t, self.cmd = s.cmd_t[c], s.cmd[c].reshape(-1, 2)
        self.map_index = maps[np.argsort(s.map_t[maps], kind="stable")].astype(np.int64)
        self.map_t = s.map_t[self.map_index]
        self.reset_t = s.reset_t[resets]


def _stamp(t: float) -> str:
    """A message's time as the bag stamps it (ROS time, seconds)."""
    return f"stamp {STAMP_EPOCH_NS * 1e-9 + t:.3f} s"


class _Digest:
    """The digest of what a data set takes from a bag, role by role: odometry (times,
    positions, quaternions, twists), commands (times, values), maps (stamps, centres,
    resolutions, source shapes, and the heights and known cells resampled to the data set's
    grid: what it stores, 1/30 of a 360 x 360 map's bytes to hash) and events (canonical
    JSON), each in the order read. One recording gives one digest in every format and
    encoding (a ROS 1 bag, its conversion to MCAP by taljax or by rosbags, a sqlite3 copy),
    whatever the bytes; the maps' part depends on the map settings, so digests compare
    within one data set's settings."""

    def __init__(self):
        self.maps = hashlib.sha256()
        self.events = hashlib.sha256()

    def elevation_map(self, t: float, m, resampled) -> None:
        self.maps.update(np.array([t, *m.center, m.resolution, *m.heights.shape], np.float64).tobytes())
        if resampled is None:
            self.maps.update(b"unusable")
        else:
            self.maps.update(np.ascontiguousarray(resampled[0], np.float32).data)
            self.maps.update(np.ascontiguousarray(resampled[1], np.bool_).data)

    def event(self, t: float, v) -> None:
        self.events.update(json.dumps([t, v], sort_keys=True).encode() + b"\n")

    def hexdigest(self, odom: np.ndarray, cmds: np.ndarray) -> str:
        h = hashlib.sha256()
        for part in (np.ascontiguousarray(odom, np.float64).tobytes(), np.ascontiguousarray(cmds, np.float64).tobytes(),
                     self.maps.digest(), self.events.digest()):
            h.update(hashlib.sha256(part).digest())
        return h.hexdigest()


def _check_map(path: str, topic: str, k: int, t: float, h: np.ndarray) -> None:
    """Refuse absurd heights in the ``k``-th map (:data:`MAX_ABS_HEIGHT_M`, :data:`MAX_MAP_RELIEF_M`);
    unknown cells (NaN, +-inf) are left to :func:`taljax.terrain.fill_nearest`."""
    flat = h.reshape(-1)
    lo, hi = np.fmin.reduce(flat), np.fmax.reduce(flat)   # NaN-ignoring, no copies: the common case
    if -MAX_ABS_HEIGHT_M <= lo and hi <= MAX_ABS_HEIGHT_M and hi - lo <= MAX_MAP_RELIEF_M:
        return
    known = flat[np.isfinite(flat)]
    if not known.size:
        return
    lo, hi = float(known.min()), float(known.max())
    where = f"{path}: elevation map {k + 1} on {topic} ({_stamp(t)})"
    if max(-lo, hi) > MAX_ABS_HEIGHT_M:
        bad = lo if -lo > hi else hi
        n = int((np.abs(known) > MAX_ABS_HEIGHT_M).sum())
        raise BagError(f"{where} has {n} cell(s) at heights like {bad:g} m, beyond +-{MAX_ABS_HEIGHT_M:g} m "
                       f"(unknown cells must be NaN)")
    if hi - lo > MAX_MAP_RELIEF_M:
        raise BagError(f"{where} has heights from {lo:g} m to {hi:g} m, more than {MAX_MAP_RELIEF_M:g} m apart "
                       f"within one map (unknown cells must be NaN)")


def _check_odometry(path: str, topic: str, t: np.ndarray, pos: np.ndarray, quat: np.ndarray) -> None:
    """Refuse odometry with non-finite positions or non-unit orientations (:data:`QUAT_NORM2_TOL`):
    its poses would be NaN."""
    n2 = np.einsum("ij,ij->i", quat, quat)
    bad = ~(np.abs(n2 - 1.0) <= QUAT_NORM2_TOL)     # NaN fails too
    if bad.any():
        i = int(np.argmax(bad))
        w, x, y, z = quat[i]
        more = f" (and {int(bad.sum()) - 1} more of {len(t)})" if bad.sum() > 1 else f" (of {len(t)})"
        raise BagError(f"{path}: odometry on {topic} at {_stamp(t[i])} has orientation (x, y, z, w) = "
                       f"({x:g}, {y:g}, {z:g}, {w:g}), not a unit quaternion{more}: |norm^2 - 1| must be at "
                       f"most {QUAT_NORM2_TOL:g}")
    bad = ~np.isfinite(pos).all(axis=1)
    if bad.any():
        i = int(np.argmax(bad))
        raise BagError(f"{path}: odometry on {topic} at {_stamp(t[i])} has position {pos[i].tolist()}, not finite "
                       f"({int(bad.sum())} of {len(t)} messages)")


def read_streams(path: str, topics: Topics, cfg: DatasetConfig) -> Streams:
    """Step 1: every message of the bag once. Raises :class:`BagError` for a bag without
    odometry or usable maps, or with data no data set may hold, naming the message's stamp:
    odometry of non-finite positions or non-unit orientations, non-finite commands, maps of
    absurd heights (:data:`~taljax.dataset.config.QUAT_NORM2_TOL`, ``MAX_ABS_HEIGHT_M``,
    ``MAX_MAP_RELIEF_M``)."""
    odom, cmds, maps, resets = [], [], [], []
    chunk, last_t = 0, -math.inf
    n_dup = n_back = n_maps_in = n_maps_empty = 0
    src_geom = None
    digest = _Digest()
    for role, t, v in iter_bag(path, topics):
        if role == "odometry":
            if abs(t - last_t) < 1e-9:
                n_dup += 1
                continue
            if t < last_t:
                n_back += 1
                chunk += 1
            last_t = t
            odom.append((chunk, t, *v))
        elif role == "command":
            if not (math.isfinite(v[0]) and math.isfinite(v[1])):
                raise BagError(f"{path}: command on {topics.command} at {_stamp(t)} is (throttle, steering) = "
                               f"({v[0]:g}, {v[1]:g}), not finite")
            cmds.append((chunk, t, *v))
        elif role == "elevation_map":
            _check_map(path, topics.elevation_map, n_maps_in, t, v.heights)
            n_maps_in += 1
            src_geom = {"shape": list(v.heights.shape), "resolution": v.resolution}
            r = resample_map(v, cfg)
            digest.elevation_map(t, v, r)
            if r is None:
                n_maps_empty += 1
                continue
            maps.append((chunk, t, v.center, r[0], r[1]))
        elif role == "events":
            digest.event(t, v)
            if v.get("event") == "reset":
                resets.append((chunk, t))
    if not odom:
        raise BagError(f"{path}: no odometry messages on {topics.odometry}")
    if n_maps_in == 0:
        raise BagError(f"{path}: no elevation maps on {topics.elevation_map}")
    if not maps:
        raise BagError(f"{path}: all {n_maps_in} elevation maps on {topics.elevation_map} are empty (NaN)")
    n, c = len(odom), len(cmds)
    odom_t, pos, quat = np.array([o[1] for o in odom]), np.array([o[2] for o in odom]), np.array([o[3] for o in odom])
    _check_odometry(path, topics.odometry, odom_t, pos, quat)
    twist = np.array([np.concatenate([o[4], o[5]]) for o in odom]).reshape(n, 6)
    cmd_t, cmd = np.array([x[1] for x in cmds]).reshape(c), np.array([x[2:] for x in cmds]).reshape(c, 2)
    odom_all = np.concatenate([odom_t[:, None], pos, quat, twist], axis=1)
    return Streams(
        odom_chunk=np.array([o[0] for o in odom]), odom_t=odom_t, pos=pos, quat=quat, twist=twist,
        cmd_chunk=np.array([x[0] for x in cmds], np.int64).reshape(c), cmd_t=cmd_t, cmd=cmd,
        map_chunk=np.array([m[0] for m in maps]), map_t=np.array([m[1] for m in maps]),
        map_center=np.array([m[2] for m in maps], np.float64).reshape(-1, 2),
        map_heights=[m[3] for m in maps], map_known=[m[4] for m in maps],
        reset_chunk=np.array([r[0] for r in resets], np.int64).reshape(-1),
        reset_t=np.array([r[1] for r in resets]).reshape(-1),
        counts={"odometry": n + n_dup, "commands": c, "maps": n_maps_in, "maps_empty": n_maps_empty,
                "duplicate_stamps": n_dup, "backward_stamps": n_back, "resets": len(resets)},
        map_source=src_geom,
        content_sha256=digest.hexdigest(odom_all, np.concatenate([cmd_t[:, None], cmd], axis=1)))


def _groups(ids: np.ndarray, chunk_ids: np.ndarray) -> dict[int, np.ndarray]:
    """``{chunk: indices}`` (in arrival order) of each chunk in ``chunk_ids``, one stable sort."""
    order = np.argsort(ids, kind="stable")
    bounds = np.searchsorted(ids[order], np.concatenate([chunk_ids, chunk_ids + 1]))
    k = len(chunk_ids)
    return {int(c): order[bounds[i]:bounds[k + i]] for i, c in enumerate(chunk_ids)}


def chunks(s: Streams) -> Iterator[Chunk]:
    """Step 2: the chunks of the odometry in order, each with its own commands, maps, resets."""
    ids = np.unique(s.odom_chunk)
    odom, cmd = _groups(s.odom_chunk, ids), _groups(s.cmd_chunk, ids)
    maps, resets = _groups(s.map_chunk, ids), _groups(s.reset_chunk, ids)
    for c in ids:
        yield Chunk(s, odom[int(c)], cmd[int(c)], maps[int(c)], resets[int(c)])


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """``[start, stop)`` of the runs of True in a 1-D bool array."""
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.nonzero(d == 1)[0], np.nonzero(d == -1)[0]))


def odometry_runs(ch: Chunk, cfg: DatasetConfig) -> list[tuple[int, int]]:
    """``[a, b)`` of the chunk's odometry between gaps, implausible jumps and resets."""
    dt = np.diff(ch.t)
    speed = np.linalg.norm(np.diff(ch.pos, axis=0), axis=1) / np.maximum(dt, 1e-9)
    cut = (dt > cfg.odom_gap_s) | (speed > cfg.max_speed)
    if ch.reset_t.size:
        k = np.searchsorted(ch.t, ch.reset_t)  # a reset between samples k-1 and k
        cut[np.clip(k - 1, 0, len(cut) - 1)[(k > 0) & (k < len(ch.t))]] = True
    starts = np.concatenate([[0], np.nonzero(cut)[0] + 1])
    stops = np.concatenate([np.nonzero(cut)[0] + 1, [len(ch.t)]])
    return list(zip(starts, stops))


@dataclasses.dataclass
class Ticks:
    """Step 3's output for one odometry run: ``grid [G]`` s, ``p [G, 3]``, ``q [G, 4]``,
    ``tw [G, 6]``, the command in force ``j [G]`` (index into the chunk's commands), the map in
    force ``midx [G]`` (-1: none), its centre ``centers [G, 2]`` and ``ok [G]`` (complete)."""

    grid: np.ndarray
    p: np.ndarray
    q: np.ndarray
    tw: np.ndarray
    j: np.ndarray
    midx: np.ndarray
    centers: np.ndarray
    ok: np.ndarray


def interpolate(ch: Chunk, a: int, b: int, s: Streams, cfg: DatasetConfig) -> Ticks | None:
    """Step 3: ticks of odometry run ``[a, b)`` (None if it spans fewer than two)."""
    rate, half = cfg.rate_hz, cfg.map_length / 2
    t0, t1 = ch.t[a], ch.t[b - 1]
    grid = np.arange(math.ceil(t0 * rate - TIME_EPS), math.floor(t1 * rate + TIME_EPS) + 1) / rate
    if grid.size < 2:
        return None
    seg_t = ch.t[a:b]
    k = np.clip(np.searchsorted(seg_t, grid + TIME_EPS, side="right") - 1, 0, b - a - 2)
    alpha = np.clip((grid - seg_t[k]) / (seg_t[k + 1] - seg_t[k]), 0.0, 1.0)
    pos, quat, twist = ch.pos[a:b], ch.quat[a:b], ch.twist[a:b]
    p = pos[k] * (1 - alpha)[:, None] + pos[k + 1] * alpha[:, None]
    q = geometry.slerp(quat[k], quat[k + 1], alpha)
    tw = twist[k] * (1 - alpha)[:, None] + twist[k + 1] * alpha[:, None]
    ct, mt, mi = ch.cmd_t, ch.map_t, ch.map_index
    j = np.searchsorted(ct, grid + TIME_EPS, side="right") - 1
    has_cmd = (j >= 0) & (grid - ct[np.maximum(j, 0)] <= cfg.cmd_timeout_s + TIME_EPS) if ct.size else \
        np.zeros(grid.size, bool)
    m = np.searchsorted(mt, grid + TIME_EPS, side="right") - 1
    has_map = (m >= 0) & (grid - mt[np.maximum(m, 0)] <= cfg.map_timeout_s + TIME_EPS) if mt.size else \
        np.zeros(grid.size, bool)
    midx = np.where(has_map, mi[np.maximum(m, 0)] if mi.size else 0, -1)
    centers = np.array([s.map_center[x] if x >= 0 else (np.nan, np.nan) for x in midx]).reshape(-1, 2)
    inside = np.all(np.abs(p[:, :2] - centers) < half - cfg.patch_geometry.half_diagonal, axis=1)
    return Ticks(grid, p, q, tw, j, midx, centers, has_cmd & has_map & inside)


def segments(tk: Ticks, ch: Chunk, used_maps: dict[int, int], first: int) -> list[dict[str, np.ndarray]]:
    """Step 4: the runs of complete ticks (two or more), numbered from ``first``; maps get local
    indices in order of first use (``used_maps``: stream index -> local)."""
    out = []
    rpy = geometry.euler_from_quat(tk.q)
    for s0, s1 in _runs(tk.ok):
        if s1 - s0 < 2:
            continue
        sl = slice(s0, s1)
        pose = np.concatenate([tk.p[sl], rpy[sl]], axis=1)
        local = np.array([used_maps.setdefault(int(x), len(used_maps)) for x in tk.midx[sl]])
        pm = pose.copy()
        pm[:, :2] -= tk.centers[sl]
        out.append({"time": tk.grid[sl], "pose": pose, "quat": tk.q[sl], "twist": tk.tw[sl],
                    "control": ch.cmd[tk.j[sl]], "map": local, "segment": np.full(s1 - s0, first + len(out)),
                    "pose_map": pm})
    return out


def align(s: Streams, cfg: DatasetConfig) -> tuple[dict[str, np.ndarray], list[int]]:
    """Steps 2-4: (ticks of every segment, the used maps' stream indices in local order)."""
    used_maps: dict[int, int] = {}
    segs: list[dict[str, np.ndarray]] = []
    for ch in chunks(s):
        for a, b in odometry_runs(ch, cfg):
            if b - a < 2:
                continue
            tk = interpolate(ch, a, b, s, cfg)
            if tk is not None:
                segs += segments(tk, ch, used_maps, len(segs))
    if not segs:
        return {}, []
    ticks = {k: np.concatenate([g[k] for g in segs]) for k in _TICK_KEYS}
    ticks["time"] = ticks["time"].astype(np.float64)
    ticks["control"] = ticks["control"].astype(np.float32)
    ticks["map"] = ticks["map"].astype(np.int32)
    ticks["segment"] = ticks["segment"].astype(np.int32)
    return ticks, sorted(used_maps, key=used_maps.get)


def _rate(t: np.ndarray) -> float | None:
    d = np.diff(np.sort(t))
    d = d[d > 0]
    return round(float(1.0 / np.median(d)), 3) if d.size else None


def process_bag(path: str, topics: Topics, cfg: DatasetConfig, index: int = 0, kind: str | None = None,
                sha256: str | None = None) -> BagPart:
    """Align one bag (any format :mod:`taljax.bag` reads) into ticks, maps and patches.
    Raises :class:`BagError` with the reason. ``sha256``: the bag's digest if already known
    (:func:`taljax.dataset.build` hashes every input first); ``info["content_sha256"]`` is
    that of what the data set takes from it (the same recording in any format: :class:`_Digest`)."""
    src = open_source(path)
    check_topics(path, topics)
    meta = read_metadata(path)
    # A recording's bag names its terrain in its spec, a navigation trial's in its trial.
    kind = kind or meta.get("spec", {}).get("terrain") or meta.get("trial", {}).get("kind") or "unknown"
    s = read_streams(path, topics, cfg)
    ticks, order = align(s, cfg)
    if not ticks:
        raise BagError(f"{path}: no complete ticks (odometry, command and map together) at {cfg.rate_hz:g} Hz")
    mp_out = {"heights": np.stack([s.map_heights[i] for i in order]),
              "known": np.stack([s.map_known[i] for i in order]),
              "center": s.map_center[order].reshape(-1, 2), "time": s.map_t[order].astype(np.float64)}
    patches = _patches(mp_out, ticks, cfg, np.random.default_rng([cfg.seed, index]))
    n_segments = int(ticks["segment"].max()) + 1
    c = s.counts
    info = {"path": os.path.abspath(path), "sha256": sha256 or src.sha256(), "content_sha256": s.content_sha256,
            "bytes": src.size_bytes, "kind": kind,
            "counts": {"odometry": c["odometry"], "commands": c["commands"], "maps": c["maps"],
                       "maps_empty": c["maps_empty"], "maps_used": len(order), "duplicate_stamps": c["duplicate_stamps"],
                       "backward_stamps": c["backward_stamps"], "resets": c["resets"], "segments": n_segments,
                       "ticks": int(len(ticks["time"])), "patches": int(len(patches["pose"]))},
            "rates_hz": {"odometry": _rate(s.odom_t), "commands": _rate(s.cmd_t), "maps": _rate(s.map_t)},
            "map_source": s.map_source, "sim_metadata": bool(meta), "format": src.format}
    return BagPart(ticks, mp_out, patches, info)


def redraw_patches(part: BagPart, cfg: DatasetConfig, index: int) -> None:
    """Draw ``part``'s patches again as :func:`process_bag` would for the bag at ``index``
    (the data-set builder, when a bag before it turned out to repeat another's messages)."""
    part.patches = _patches(part.maps, part.ticks, cfg, np.random.default_rng([cfg.seed, index]))


def _patches(maps, ticks, cfg: DatasetConfig, rng) -> dict[str, np.ndarray]:
    """``patches_per_map`` query poses per map (uniform + along the driven path) and their patches."""
    geom = cfg.patch_geometry
    lim = cfg.map_length / 2 - geom.half_diagonal - cfg.map_resolution
    n_path = int(round(cfg.patches_per_map * cfg.path_fraction))
    poses, which, source = [], [], []
    for m in range(len(maps["center"])):
        # The driven path through this map: every tick of the segments that use it (past and
        # future of the robot there), in this map's frame, where the footprint fits.
        segs = np.unique(ticks["segment"][ticks["map"] == m])
        on_path = ticks["pose"][np.isin(ticks["segment"], segs)].copy()
        on_path[:, :2] -= maps["center"][m]
        on_path = on_path[np.all(np.abs(on_path[:, :2]) <= lim, axis=1)]
        k = min(n_path, len(on_path))
        chosen = on_path[rng.choice(len(on_path), k, replace=False)] if k else np.zeros((0, 6))
        uni = cfg.patches_per_map - k
        u = np.stack([rng.uniform(-lim, lim, uni), rng.uniform(-lim, lim, uni), rng.uniform(-np.pi, np.pi, uni)], 1)
        poses.append(np.concatenate([chosen[:, [0, 1, 5]], u]))
        which.append(np.full(cfg.patches_per_map, m))
        source.append(np.concatenate([np.ones(k), np.zeros(uni)]))
    poses = np.concatenate(poses) if poses else np.zeros((0, 3))
    which = np.concatenate(which).astype(np.int32) if which else np.zeros(0, np.int32)
    n_l, n_w = geom.shape
    patch = np.empty((len(poses), n_l, n_w), np.float32)
    known = np.empty(len(poses), np.float32)
    for i, (pz, m) in enumerate(zip(poses, which)):
        patch[i] = extract_patch_cv2(maps["heights"][m], geom, *pz)
        known[i] = extract_patch_cv2(maps["known"][m].astype(np.float32), geom, *pz).mean()
    return {"pose": poses.astype(np.float32), "map": which, "patch": patch, "known": known,
            "from_path": np.concatenate(source).astype(bool) if source else np.zeros(0, bool)}
