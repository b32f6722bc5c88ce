"""Training data sets from ROS 2 bags: aligned ticks, transitions, terrain patches, split.

One builder serves the simulator's bags and a real robot's (topics and map sizes differ;
see :data:`TOPIC_PRESETS`). For each bag, streamed message by message:

1. **Chunks**: odometry stamps that go backwards start a new chunk (each chunk has its own
   clock); duplicated stamps are dropped.
2. **Ticks** at the model rate (default 10 Hz), on the global grid ``k / rate``: odometry
   interpolated (position and twist linearly, orientation by slerp), the command in force
   (the newest at or before the tick, no older than ``cmd_timeout_s``), the newest map
   published at or before the tick (no older than ``map_timeout_s``; maps are stale, as on
   a robot). Odometry gaps longer than ``odom_gap_s``, jumps faster than ``max_speed``,
   and ``reset`` events split the odometry; a tick missing command or map ends a segment.
   A **segment** is a run of consecutive complete ticks; no transition spans two.
3. **Maps** are decoded with the grid_map conventions (:mod:`taljax.bag`), their unknown
   cells filled with the nearest known value (a validity mask is kept), and resampled to
   the model's map (``map_cells`` over ``map_length``) with OpenCV. Each map is stored once;
   ticks refer to it by index.
4. **Patches** for pretraining: for every used map, ``patches_per_map`` query poses in the
   map frame with the footprint inside the map (uniform, plus a share ``path_fraction``
   taken from the driven path through the map: the ticks of the segments that use it),
   each with its yaw-aligned footprint patch (:mod:`taljax.patches`).

Then the **split**: each segment is cut into blocks of ``block_s`` seconds with one guard
tick between neighbouring blocks; per terrain kind (rocks / planar / ...), a seeded
draw puts about ``test_fraction`` of the transitions' blocks in the test split. A map used
on both sides would leak, so its test-side ticks become guards. Normalisation statistics
come from the train split.

Map frame: origin at the map centre, axes of the map's frame (``odom``), z unchanged.

Storage (a directory, every array a ``.npy`` readable with memory mapping):
``tick_*`` per tick, ``trans_*`` per transition (``trans_tick[n] = i``: x_t is tick i,
x_t+1 is tick i+1), ``map_*`` per map, ``patch_*`` per patch, ``manifest.json`` and
``stats.json``. :class:`Dataset` loads it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import math
import multiprocessing as mp
import os
import shutil
import signal
import tempfile
import threading
import zlib
from typing import Any, Iterator

import cv2
import numpy as np

from taljax import geometry
from taljax import _interrupt
from taljax._fs import publish, within
from taljax.bag import REAL_TOPICS, SIM_TOPICS, BagError, Topics, check_topics, iter_bag, read_metadata
from taljax.patches import PatchGeometry, extract_patch_cv2
from taljax.terrain import ElevationMap, fill_nearest  # noqa: F401  (fill_nearest: part of the data-set API too)

FORMAT_VERSION = 1
TOPIC_PRESETS = {"sim": SIM_TOPICS, "real": REAL_TOPICS}
SPLITS = {"train": 0, "test": 1}
GUARD = -1
# Stamps are integer nanoseconds; the tick grid is k / rate in float64. A microsecond of
# slack makes "at or before the tick" immune to that rounding.
TIME_EPS = 1e-6


class DatasetError(ValueError):
    """Bad input for a data set (with the reason), or a data set that cannot be read."""


@dataclasses.dataclass(frozen=True)
class DatasetConfig:
    """How bags become a data set. Times in seconds, lengths in metres."""

    rate_hz: float = 10.0
    map_cells: int = 64
    map_length: float = 2.88
    odom_gap_s: float = 0.25
    cmd_timeout_s: float = 0.5
    map_timeout_s: float = 1.0
    max_speed: float = 5.0            # faster apparent motion between odometry samples = a reset
    min_map_known: float = 0.02       # maps with a smaller known fraction are unusable
    patches_per_map: int = 16
    path_fraction: float = 0.25       # share of patch poses taken from the driven path
    footprint: tuple[float, float] = (0.6, 0.4)
    block_s: float = 30.0
    test_fraction: float = 0.1
    seed: int = 0

    @property
    def map_resolution(self) -> float:
        return self.map_length / self.map_cells

    @property
    def patch_geometry(self) -> PatchGeometry:
        return PatchGeometry(self.map_resolution, *self.footprint)

    def validate(self) -> None:
        if not (self.rate_hz > 0 and self.map_cells >= 8 and self.map_length > 0):
            raise DatasetError("rate, map cells (>= 8) and map length must be positive")
        if not 0 < self.test_fraction < 1:
            raise DatasetError(f"test fraction must be in (0, 1), got {self.test_fraction}")
        if self.patch_geometry.half_diagonal >= self.map_length / 2:
            raise DatasetError("the footprint does not fit in the map")
        if self.patches_per_map < 0 or not 0 <= self.path_fraction <= 1:
            raise DatasetError("patches per map must be >= 0 and the path fraction in [0, 1]")


def load_topics(spec: str) -> Topics:
    """A topic preset name (``sim``, ``real``) or a JSON file ``{"odometry": ..., ...}``."""
    if spec in TOPIC_PRESETS:
        return TOPIC_PRESETS[spec]
    if not os.path.isfile(spec):
        raise DatasetError(f"--topics {spec!r}: not a preset ({', '.join(TOPIC_PRESETS)}) nor a file")
    try:
        with open(spec) as f:
            d = json.load(f)
        return dataclasses.replace(Topics(), **d)
    except (ValueError, TypeError) as e:
        raise DatasetError(f"--topics {spec}: not a JSON object of topic names ({e})") from None


# ---------------------------------------------------------------------------------------
# Maps

def resample_map(emap: ElevationMap, cfg: DatasetConfig) -> tuple[np.ndarray, np.ndarray] | None:
    """A decoded map -> (filled heights ``[n, n]`` float32, known ``[n, n]`` bool) on the model grid.

    Same extent: ``cv2.resize`` with area averaging; otherwise ``cv2.warpAffine`` (bilinear)
    over the model's extent, centred on the map centre. None if (almost) nothing is known.
    """
    filled, known = fill_nearest(emap.heights)
    if known.mean() < cfg.min_map_known:
        return None
    n, sx, sy = cfg.map_cells, *emap.heights.shape
    if (sx, sy) == (n, n) and abs(emap.resolution - cfg.map_resolution) < 1e-9:
        return filled, known
    same_extent = (abs(sx * emap.resolution - cfg.map_length) < emap.resolution
                   and abs(sy * emap.resolution - cfg.map_length) < emap.resolution)
    if same_extent:
        out = cv2.resize(filled, (n, n), interpolation=cv2.INTER_AREA)
        frac = cv2.resize(known.astype(np.float32), (n, n), interpolation=cv2.INTER_AREA)
    else:
        k = cfg.map_resolution / emap.resolution
        m = np.array([[k, 0, (sy - 1) / 2 - k * (n - 1) / 2], [0, k, (sx - 1) / 2 - k * (n - 1) / 2]])
        out = cv2.warpAffine(filled, m, (n, n), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        frac = cv2.warpAffine(known.astype(np.float32), m, (n, n), flags=cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
    return out.astype(np.float32), frac >= 0.5


# ---------------------------------------------------------------------------------------
# One bag

@dataclasses.dataclass
class BagPart:
    """Arrays built from one bag (indices local to it)."""

    ticks: dict[str, np.ndarray]
    maps: dict[str, np.ndarray]
    patches: dict[str, np.ndarray]
    info: dict[str, Any]


def _sha256(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """``[start, stop)`` of the runs of True in a 1-D bool array."""
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.nonzero(d == 1)[0], np.nonzero(d == -1)[0]))


def process_bag(path: str, topics: Topics, cfg: DatasetConfig, index: int = 0, kind: str | None = None,
                sha256: str | None = None) -> BagPart:
    """Align one bag into ticks, maps and patches. Raises :class:`BagError` with the reason.
    ``sha256``: the file's digest if already known (:func:`build` hashes every input first)."""
    check_topics(path, topics)
    meta = read_metadata(path)
    kind = kind or meta.get("spec", {}).get("terrain") or "unknown"
    odom, cmds, maps, resets = [], [], [], []
    chunk, last_t = 0, -math.inf
    n_dup = n_back = n_maps_in = n_maps_empty = 0
    src_geom = None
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
            cmds.append((chunk, t, *v))
        elif role == "elevation_map":
            n_maps_in += 1
            src_geom = (list(v.heights.shape), v.resolution)
            r = resample_map(v, cfg)
            if r is None:
                n_maps_empty += 1
                continue
            maps.append((chunk, t, v.center, r[0], r[1]))
        elif role == "events" and v.get("event") == "reset":
            resets.append((chunk, t))
    if not odom:
        raise BagError(f"{path}: no odometry messages on {topics.odometry}")
    if n_maps_in == 0:
        raise BagError(f"{path}: no elevation maps on {topics.elevation_map}")
    if not maps:
        raise BagError(f"{path}: all {n_maps_in} elevation maps on {topics.elevation_map} are empty (NaN)")

    rate, half = cfg.rate_hz, cfg.map_length / 2
    ticks = {k: [] for k in ("time", "pose", "quat", "twist", "control", "map", "segment", "pose_map")}
    used_maps: dict[int, int] = {}
    n_segments = 0
    for c in sorted({o[0] for o in odom}):
        o = [x for x in odom if x[0] == c]
        ot = np.array([x[1] for x in o])
        order = np.argsort(ot, kind="stable")
        ot = ot[order]
        pos = np.array([o[k][2] for k in order])
        quat = np.array([o[k][3] for k in order])
        twist = np.array([np.concatenate([o[k][4], o[k][5]]) for k in order])
        cm = sorted((x[1], x[2], x[3]) for x in cmds if x[0] == c)
        ct = np.array([x[0] for x in cm]).reshape(-1)
        cv = np.array([x[1:] for x in cm]).reshape(-1, 2)
        mp_ = sorted(((x[1], i) for i, x in enumerate(maps) if x[0] == c))
        mt = np.array([x[0] for x in mp_]).reshape(-1)
        mi = np.array([x[1] for x in mp_], dtype=np.int64).reshape(-1)
        rt = np.array([x[1] for x in resets if x[0] == c]).reshape(-1)
        # Odometry runs: split at gaps, implausible jumps and resets.
        dt = np.diff(ot)
        speed = np.linalg.norm(np.diff(pos, axis=0), axis=1) / np.maximum(dt, 1e-9)
        cut = (dt > cfg.odom_gap_s) | (speed > cfg.max_speed)
        if rt.size:
            k = np.searchsorted(ot, rt)  # a reset between samples k-1 and k
            cut[np.clip(k - 1, 0, len(cut) - 1)[(k > 0) & (k < len(ot))]] = True
        starts = np.concatenate([[0], np.nonzero(cut)[0] + 1])
        stops = np.concatenate([np.nonzero(cut)[0] + 1, [len(ot)]])
        for a, b in zip(starts, stops):
            if b - a < 2:
                continue
            t0, t1 = ot[a], ot[b - 1]
            grid = np.arange(math.ceil(t0 * rate - TIME_EPS), math.floor(t1 * rate + TIME_EPS) + 1) / rate
            if grid.size < 2:
                continue
            seg_t = ot[a:b]
            k = np.clip(np.searchsorted(seg_t, grid + TIME_EPS, side="right") - 1, 0, b - a - 2)
            alpha = np.clip((grid - seg_t[k]) / (seg_t[k + 1] - seg_t[k]), 0.0, 1.0)
            p = pos[a:b][k] * (1 - alpha)[:, None] + pos[a:b][k + 1] * alpha[:, None]
            q = geometry.slerp(quat[a:b][k], quat[a:b][k + 1], alpha)
            tw = twist[a:b][k] * (1 - alpha)[:, None] + twist[a:b][k + 1] * alpha[:, None]
            j = np.searchsorted(ct, grid + TIME_EPS, side="right") - 1
            has_cmd = (j >= 0) & (grid - ct[np.maximum(j, 0)] <= cfg.cmd_timeout_s + TIME_EPS) if ct.size else \
                np.zeros(grid.size, bool)
            m = np.searchsorted(mt, grid + TIME_EPS, side="right") - 1
            has_map = (m >= 0) & (grid - mt[np.maximum(m, 0)] <= cfg.map_timeout_s + TIME_EPS) if mt.size else \
                np.zeros(grid.size, bool)
            midx = np.where(has_map, mi[np.maximum(m, 0)] if mi.size else 0, -1)
            centers = np.array([maps[x][2] if x >= 0 else (np.nan, np.nan) for x in midx]).reshape(-1, 2)
            inside = np.all(np.abs(p[:, :2] - centers) < half - cfg.patch_geometry.half_diagonal, axis=1)
            ok = has_cmd & has_map & inside
            rpy = geometry.euler_from_quat(q)
            for s0, s1 in _runs(ok):
                if s1 - s0 < 2:
                    continue
                sl = slice(s0, s1)
                pose = np.concatenate([p[sl], rpy[sl]], axis=1)
                local = np.array([used_maps.setdefault(int(x), len(used_maps)) for x in midx[sl]])
                ticks["time"].append(grid[sl])
                ticks["pose"].append(pose)
                ticks["quat"].append(q[sl])
                ticks["twist"].append(tw[sl])
                ticks["control"].append(cv[j[sl]])
                ticks["map"].append(local)
                ticks["segment"].append(np.full(s1 - s0, n_segments))
                pm = pose.copy()
                pm[:, :2] -= centers[sl]
                ticks["pose_map"].append(pm)
                n_segments += 1
    if not n_segments:
        raise BagError(f"{path}: no complete ticks (odometry, command and map together) at {rate:g} Hz")
    ticks = {k: np.concatenate(v) for k, v in ticks.items()}
    ticks["time"] = ticks["time"].astype(np.float64)
    ticks["control"] = ticks["control"].astype(np.float32)
    ticks["map"] = ticks["map"].astype(np.int32)
    ticks["segment"] = ticks["segment"].astype(np.int32)

    order = sorted(used_maps, key=used_maps.get)
    mp_out = {"heights": np.stack([maps[i][3] for i in order]),
              "known": np.stack([maps[i][4] for i in order]),
              "center": np.array([maps[i][2] for i in order], np.float64).reshape(-1, 2),
              "time": np.array([maps[i][1] for i in order], np.float64)}
    patches = _patches(mp_out, ticks, cfg, np.random.default_rng([cfg.seed, index]))
    odom_t = np.array([x[1] for x in odom])
    info = {"path": os.path.abspath(path), "sha256": sha256 or _sha256(path), "bytes": os.path.getsize(path),
            "kind": kind,
            "counts": {"odometry": len(odom) + n_dup, "commands": len(cmds), "maps": n_maps_in,
                       "maps_empty": n_maps_empty, "maps_used": len(order), "duplicate_stamps": n_dup,
                       "backward_stamps": n_back, "resets": len(resets), "segments": n_segments,
                       "ticks": int(len(ticks["time"])), "patches": int(len(patches["pose"]))},
            "rates_hz": {"odometry": _rate(odom_t), "commands": _rate(np.array([x[1] for x in cmds])),
                         "maps": _rate(np.array([x[1] for x in maps]))},
            "map_source": {"shape": src_geom[0], "resolution": src_geom[1]},
            "sim_metadata": bool(meta)}
    return BagPart(ticks, mp_out, patches, info)


def _rate(t: np.ndarray) -> float | None:
    d = np.diff(np.sort(t))
    d = d[d > 0]
    return round(float(1.0 / np.median(d)), 3) if d.size else None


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


# ---------------------------------------------------------------------------------------
# Split and statistics

def assign_split(segment: np.ndarray, kind: np.ndarray, tick_map: np.ndarray, cfg: DatasetConfig):
    """Per-tick ``(split, block)``: blocks of ``block_s`` with guard ticks between, a seeded
    ~``test_fraction`` of each kind's blocks in test, maps never shared across the split."""
    block_len = max(2, int(round(cfg.block_s * cfg.rate_hz)))
    block = np.full(len(segment), -1, np.int64)
    blocks = []  # (block id, kind, n transitions)
    starts = np.concatenate([[0], np.nonzero(np.diff(segment))[0] + 1])
    stops = np.concatenate([starts[1:], [len(segment)]])
    for a, b in zip(starts, stops):
        s = a
        while s < b:
            e = min(s + block_len, b)
            if e - s >= 2:
                block[s:e] = len(blocks)
                blocks.append((len(blocks), kind[s], e - s - 1))
            s = e + 1  # one guard tick between neighbouring blocks
    split = np.full(len(segment), GUARD, np.int8)
    test_blocks = set()
    for k in sorted({b[1] for b in blocks}):
        mine = [b for b in blocks if b[1] == k]
        rng = np.random.default_rng([cfg.seed, zlib.crc32(str(k).encode())])
        order = rng.permutation(len(mine))
        total = sum(b[2] for b in mine)
        got = 0
        for o in order:
            if got >= cfg.test_fraction * total or len(test_blocks & {b[0] for b in mine}) >= len(mine) - 1:
                break
            test_blocks.add(mine[o][0])
            got += mine[o][2]
    in_block = block >= 0
    split[in_block] = np.where(np.isin(block[in_block], list(test_blocks)), 1, 0)
    # A map seen from both sides would leak terrain from train to test: guard its test ticks.
    train_maps = set(np.unique(tick_map[split == 0]).tolist())
    leak = (split == 1) & np.isin(tick_map, list(train_maps))
    split[leak] = GUARD
    block[split == GUARD] = -1
    return split, block.astype(np.int32)


def _stats(x: np.ndarray) -> dict[str, list[float]]:
    x = np.asarray(x, np.float64)
    return {"mean": x.mean(axis=0).tolist(), "std": np.maximum(x.std(axis=0), 1e-8).tolist(), "count": int(len(x))}


# ---------------------------------------------------------------------------------------
# Building

def _ignore_sigint() -> None:
    # Pool initializer: a terminal's Ctrl-C reaches the whole process group; only the
    # parent handles it (terminates the pool, removes the temporary directory).
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _work(args):
    path, topics, cfg, index, kind, digest = args
    try:
        return process_bag(path, topics, cfg, index, kind, digest)
    except (BagError, OSError) as e:
        return str(e)


def expand_inputs(inputs: list[str]) -> list[str]:
    """Bag files and directories (their ``*.mcap``, sorted) -> bag paths."""
    out = []
    for p in inputs:
        if os.path.isdir(p):
            found = sorted(os.path.join(p, f) for f in os.listdir(p) if f.endswith(".mcap") and not f.startswith("."))
            if not found:
                raise DatasetError(f"{p}: no .mcap files in this directory")
            out += found
        elif os.path.isfile(p):
            out.append(p)
        else:
            raise DatasetError(f"{p}: no such file or directory")
    if not out:
        raise DatasetError("no input bags")
    return out


def is_dataset(path: str) -> bool:
    """Whether directory ``path`` holds a data set of this project (any format version)."""
    try:
        with open(os.path.join(path, "manifest.json")) as f:
            return json.load(f).get("format") == "taljax-dataset"
    except (OSError, ValueError, AttributeError):
        return False


def _check_out(out: str, paths: list[str], overwrite: bool) -> None:
    """Before any bag is read: ``out`` may receive the data set built from bag files ``paths``.

    Refused (:class:`DatasetError` naming it): an ``out`` that is or contains one of the
    bags (real paths, so links and ``..`` do not hide it; even with ``overwrite``); an
    existing ``out`` without ``overwrite``; with ``overwrite``, anything but a data set
    (a file, a link, a directory without a data-set manifest), so that nothing else is
    ever deleted.
    """
    for p in paths:
        if within(p, out):
            how = "is" if os.path.realpath(p) == os.path.realpath(out) else "contains"
            raise DatasetError(f"--out {out} {how} the input {p}; write the data set elsewhere")
    if not os.path.lexists(out):
        return
    if not overwrite:
        raise DatasetError(f"--out {out} already exists (use --overwrite to replace it)")
    if os.path.islink(out):
        raise DatasetError(f"--out {out} is a symbolic link; --overwrite replaces only a data set: "
                           f"give its real path")
    if not os.path.isdir(out):
        raise DatasetError(f"--out {out} is a file, not a data set; --overwrite replaces only a data set")
    if not is_dataset(out):
        raise DatasetError(f"--out {out} is not a taljax data set (no data-set manifest.json); "
                           f"--overwrite replaces only a data set")


def _unique_bags(paths: list[str]) -> tuple[list[tuple[str, str | None]], list[dict]]:
    """Drop repeated bags: ``(kept [(path, sha256)], duplicates [{path, same_as, reason}])``,
    ``reason`` "same file" or "same content" (sha256), ``same_as`` the kept bag's absolute path.

    A bag given twice (a directory and a file in it, two paths to one file, a link) or a
    copy with the same content would be read twice, and a copy's ticks could land on both
    sides of the split. The first of each is kept; each file is hashed once.
    """
    kept, dups, by_real, by_digest = [], [], {}, {}
    for p in paths:
        rp = os.path.realpath(p)
        if rp in by_real:
            dups.append({"path": os.path.abspath(p), "same_as": by_real[rp], "reason": "same file"})
            continue
        try:
            digest = _sha256(p)
        except OSError:  # unreadable: reading it fails with the reason (or skips it, with skip_bad)
            kept.append((p, None))
            continue
        if digest in by_digest:
            dups.append({"path": os.path.abspath(p), "same_as": by_digest[digest], "reason": "same content"})
            by_real[rp] = by_digest[digest]
            continue
        by_real[rp] = by_digest[digest] = os.path.abspath(p)
        kept.append((p, digest))
    return kept, dups


@contextlib.contextmanager
def _signals_held():
    """Hold SIGINT / SIGTERM back over a few renames that belong together: yields the list of
    those that arrived; the first is delivered again (to the handler in force before) at the
    end. A signal the process ignores stays ignored. Only the main thread can change
    handlers: elsewhere this holds nothing."""
    got: list[int] = []
    if threading.current_thread() is not threading.main_thread():
        yield got
        return
    previous = {s: signal.signal(s, lambda signum, _frame: got.append(signum))
                for s in (signal.SIGINT, signal.SIGTERM) if signal.getsignal(s) not in (signal.SIG_IGN, None)}
    try:
        yield got
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
        for s in got[:1]:
            signal.raise_signal(s)


def _move_into_place(tmp: str, out: str) -> None:
    """Rename the finished directory ``tmp`` to ``out``, replacing the data set there if any.

    The old data set stays whole until the new one is renamed into place, and is put back
    if that rename fails or an interrupt (SIGINT, SIGTERM: held back meanwhile) arrives
    during the renames; an interrupt while the old one is then deleted ends the command
    with the new one complete. No ``.old-*`` directory is left either way.
    """
    _interrupt.check()  # an interrupt a callback swallowed earlier must not commit the build
    old = out + ".old-" + os.path.basename(tmp) if os.path.lexists(out) else None
    try:
        with _signals_held() as interrupted:
            if old is not None:
                os.replace(out, old)
            try:
                os.replace(tmp, out)
                if interrupted:  # undo: an interrupt before the commit keeps what was there
                    os.replace(out, tmp)
                    raise KeyboardInterrupt
            except BaseException:
                if old is not None:
                    os.replace(old, out)
                raise
            if old is not None:
                shutil.rmtree(old, ignore_errors=True)
    except OSError as e:
        raise DatasetError(f"cannot move the data set into {out} ({e.strerror})") from None


def build(inputs: list[str], out: str, topics: Topics = SIM_TOPICS, cfg: DatasetConfig = DatasetConfig(),
          jobs: int | None = None, skip_bad: bool = False, kind: str | None = None, overwrite: bool = False,
          show_progress: bool = True) -> dict:
    """Build a data set from bags into directory ``out``; returns the manifest.

    ``out`` is checked before any bag is read (:func:`_check_out`: never one of the inputs
    or a folder holding one; with ``overwrite`` only a data set is replaced). The directory
    appears only when complete (built under a temporary name, then renamed); until then an
    old data set there is untouched, and an error or interrupt leaves it as it was and no
    temporary directory behind. A bag given twice or a copy of one is read once and listed
    in the manifest's ``duplicates`` (:func:`_unique_bags`). A bad bag stops the build with
    its reason, or with ``skip_bad`` is listed in the manifest's ``skipped`` and left out.
    """
    from tqdm import tqdm

    cfg.validate()
    all_paths = expand_inputs(inputs)
    out = os.path.abspath(out)
    _check_out(out, all_paths, overwrite)
    parent = os.path.dirname(out)
    try:
        os.makedirs(parent, exist_ok=True)
        tmp = tempfile.mkdtemp(prefix="." + os.path.basename(out) + ".partial-", dir=parent)
    except OSError as e:
        raise DatasetError(f"cannot write to {parent} ({e.strerror})") from None
    try:
        bags, duplicates = _unique_bags(all_paths)
        parts, skipped = [], []
        jobs = max(1, min(jobs or os.cpu_count() or 1, len(bags)))
        # The index (the seed of the bag's patch draw) counts unique bags: a duplicate
        # changes nothing in the data set.
        args = [(p, topics, cfg, i, kind, digest) for i, (p, digest) in enumerate(bags)]
        bar = tqdm(total=len(bags), unit="bag", desc="building data set", disable=not show_progress)
        if jobs == 1:
            results = map(_work, args)
            pool = None
        else:
            pool = mp.get_context("spawn").Pool(jobs, initializer=_ignore_sigint)
            results = pool.imap(_work, args)
        try:
            for (p, _), r in zip(bags, results):
                bar.update()
                if isinstance(r, str):
                    if not skip_bad:
                        raise DatasetError(r)
                    skipped.append({"path": os.path.abspath(p), "reason": r})
                else:
                    parts.append(r)
        finally:
            bar.close()
            if pool is not None:
                pool.terminate()
                pool.join()
        if not parts:
            raise DatasetError("no usable bags" + (f" ({len(skipped)} skipped)" if skipped else ""))
        manifest = _assemble(parts, skipped, tmp, topics, cfg, duplicates)
        publish(tmp, directory=True)
        _move_into_place(tmp, out)
        return manifest
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _assemble(parts: list[BagPart], skipped: list, d: str, topics: Topics, cfg: DatasetConfig,
              duplicates: list | tuple = ()) -> dict:
    """Concatenate the bags' arrays with global indices, split, compute stats, write ``d``."""
    tick_off = map_off = seg_off = 0
    T = {k: [] for k in parts[0].ticks}
    M = {k: [] for k in parts[0].maps}
    P = {k: [] for k in parts[0].patches}
    tick_bag, tick_kind = [], []
    for b, part in enumerate(parts):
        n = len(part.ticks["time"])
        for k, v in part.ticks.items():
            T[k].append(v + map_off if k == "map" else v + seg_off if k == "segment" else v)
        for k, v in part.maps.items():
            M[k].append(v)
        for k, v in part.patches.items():
            P[k].append(v + map_off if k == "map" else v)
        tick_bag.append(np.full(n, b, np.int16))
        tick_kind.append(np.full(n, part.info["kind"]))
        tick_off += n
        map_off += len(part.maps["center"])
        seg_off += int(part.ticks["segment"].max()) + 1
    T = {k: np.concatenate(v) for k, v in T.items()}
    M = {k: np.concatenate(v) for k, v in M.items()}
    P = {k: np.concatenate(v) for k, v in P.items()}
    T["bag"] = np.concatenate(tick_bag)
    kinds = np.concatenate(tick_kind)
    T["split"], T["block"] = assign_split(T["segment"], kinds, T["map"], cfg)

    # Transitions: x_t at tick i, x_t+1 at tick i + 1, both in one block.
    blk = T["block"]
    i = np.nonzero((blk[:-1] >= 0) & (blk[:-1] == blk[1:]))[0]
    has_prev = (i > 0) & (blk[np.maximum(i - 1, 0)] == blk[i])
    tr = {"tick": i.astype(np.int32), "split": T["split"][i], "has_prev": has_prev}
    # Maps and their patches take the split of the ticks that use them.
    map_split = np.full(len(M["center"]), GUARD, np.int8)
    for s in (0, 1):
        map_split[np.unique(T["map"][T["split"] == s])] = s
    M["split"] = map_split
    P["split"] = map_split[P["map"]]

    train = tr["split"] == 0
    ti = tr["tick"][train]
    delta = geometry.heading_delta(T["pose"][ti], T["pose"][ti + 1])
    tp = tr["tick"][train & tr["has_prev"]]
    prev = geometry.heading_delta(T["pose"][tp - 1], T["pose"][tp])
    train_maps = np.nonzero(map_split == 0)[0]
    rng = np.random.default_rng(cfg.seed)
    sample_ticks = rng.choice(np.nonzero(T["split"] == 0)[0], min(2000, int((T["split"] == 0).sum())), replace=False)
    rel = (M["heights"][T["map"][sample_ticks]] - T["pose"][sample_ticks, 2][:, None, None])[
        M["known"][T["map"][sample_ticks]]]
    pt = P["split"] == 0
    change = delta.copy()  # roll and pitch as changes, not absolute values
    change[:, 3:5] = geometry.wrap_angle(T["pose"][ti + 1, 3:5] - T["pose"][ti, 3:5])
    stats = {"delta": _stats(delta), "change": _stats(change), "state": _stats(prev),
             "control": _stats(T["control"][ti]),
             "pose_map": _stats(T["pose_map"][ti]), "map_height_rel_robot": _stats(rel.reshape(-1, 1)),
             "map_height": _stats(M["heights"][train_maps][M["known"][train_maps]].reshape(-1, 1)),
             "patch": _stats(P["patch"][pt].reshape(-1, 1)) if pt.any() else None,
             "note": ("delta/state: [dx, dy (heading frame), dz, roll, pitch, dyaw] per transition "
                      "(geometry.heading_delta); change: the same with roll and pitch as changes; "
                      "from the train split only")}

    arrays = {**{f"tick_{k}": v for k, v in T.items()}, **{f"trans_{k}": v for k, v in tr.items()},
              **{f"map_{k}": v for k, v in M.items()}, **{f"patch_{k}": v for k, v in P.items()}}
    arrays["map_known"] = arrays["map_known"].astype(np.uint8)
    for name, a in arrays.items():
        np.save(os.path.join(d, name + ".npy"), np.ascontiguousarray(a))
    kinds_list = sorted(set(kinds.tolist()))
    split_counts = {}
    for name, s in SPLITS.items():
        split_counts[name] = {"transitions": int((tr["split"] == s).sum()), "ticks": int((T["split"] == s).sum()),
                              "maps": int((map_split == s).sum()), "patches": int((P["split"] == s).sum()),
                              "by_kind": {k: int(((tr["split"] == s) & (kinds[tr["tick"]] == k)).sum())
                                          for k in kinds_list}}
    manifest = {"format": "taljax-dataset", "format_version": FORMAT_VERSION, "config": dataclasses.asdict(cfg),
                "topics": dataclasses.asdict(topics), "sources": [p.info for p in parts], "skipped": skipped,
                "duplicates": list(duplicates), "kinds": kinds_list,
                "map_geometry": {"cells": cfg.map_cells, "length": cfg.map_length,
                                 "resolution": cfg.map_resolution, "frame": "map centre, axes of odom"},
                "patch_geometry": {"shape": list(cfg.patch_geometry.shape), "footprint": list(cfg.footprint)},
                "split": split_counts,
                "arrays": {name: {"shape": list(a.shape), "dtype": str(a.dtype)} for name, a in arrays.items()}}
    with open(os.path.join(d, "stats.json"), "w") as f:
        json.dump(stats, f, indent=1)
    with open(os.path.join(d, "manifest.json"), "w") as f:
        json.dump(manifest, f, indent=1)
    return manifest


# ---------------------------------------------------------------------------------------
# Loading

class Dataset:
    """A built data set, arrays memory-mapped. ``ds.train`` / ``ds.test`` are views."""

    def __init__(self, path: str, arrays: dict[str, np.ndarray], manifest: dict, stats: dict):
        self.path = path
        self.arrays = arrays
        self.manifest = manifest
        self.stats = stats

    @classmethod
    def load(cls, path: str | os.PathLike, mmap: bool = True) -> "Dataset":
        path = os.fspath(path)
        try:
            with open(os.path.join(path, "manifest.json")) as f:
                manifest = json.load(f)
            with open(os.path.join(path, "stats.json")) as f:
                stats = json.load(f)
        except FileNotFoundError:
            raise DatasetError(f"{path}: not a taljax data set (no manifest.json / stats.json)") from None
        except ValueError as e:
            raise DatasetError(f"{path}: unreadable manifest ({e})") from None
        if manifest.get("format") != "taljax-dataset" or manifest.get("format_version") != FORMAT_VERSION:
            raise DatasetError(f"{path}: data set format {manifest.get('format_version')}, "
                               f"this taljax reads {FORMAT_VERSION}")
        arrays = {}
        for name, spec in manifest["arrays"].items():
            try:
                a = np.load(os.path.join(path, name + ".npy"), mmap_mode="r" if mmap else None)
            except (OSError, ValueError) as e:
                raise DatasetError(f"{path}: array {name} missing or unreadable ({e})") from None
            if list(a.shape) != spec["shape"]:
                raise DatasetError(f"{path}: array {name} has shape {list(a.shape)}, manifest says {spec['shape']}")
            arrays[name] = a
        return cls(path, arrays, manifest, stats)

    @property
    def config(self) -> DatasetConfig:
        c = dict(self.manifest["config"])
        c["footprint"] = tuple(c["footprint"])
        return DatasetConfig(**c)

    def view(self, split: str, kind: str | None = None) -> "DatasetView":
        if split not in SPLITS and split != "all":
            raise DatasetError(f"split must be one of train, test, all; got {split!r}")
        return DatasetView(self, split, kind)

    @property
    def train(self) -> "DatasetView":
        return self.view("train")

    @property
    def test(self) -> "DatasetView":
        return self.view("test")

    def tick_kind(self) -> np.ndarray:
        kinds = np.array([s["kind"] for s in self.manifest["sources"]])
        return kinds[np.asarray(self.arrays["tick_bag"])]

    def maps_at(self, idx) -> np.ndarray:
        """Heights ``[len(idx), n, n]`` (float32, metres) of maps ``idx``, in that order
        (read from the memory map in sorted order, which is much faster)."""
        idx = np.asarray(idx)
        h = np.asarray(self.arrays["map_heights"][np.sort(idx)], np.float32)
        return h[np.argsort(np.argsort(idx))]

    def previous_pose(self, ticks) -> np.ndarray:
        """Poses ``[len(ticks), 6]`` one tick before each of ``ticks``; a tick that starts a
        segment (no transition into it) is its own previous pose."""
        a = self.arrays
        if not hasattr(self, "_has_prev"):
            self._has_prev = np.zeros(len(a["tick_pose"]), bool)
            self._has_prev[np.asarray(a["trans_tick"])] = np.asarray(a["trans_has_prev"])
        ticks = np.asarray(ticks)
        pose = np.asarray(a["tick_pose"][ticks])
        return np.where(self._has_prev[ticks][:, None], np.asarray(a["tick_pose"][np.maximum(ticks - 1, 0)]), pose)

    def sequence_arrays(self, starts, horizon: int) -> dict[str, np.ndarray]:
        """``horizon`` steps from each tick of ``starts`` (:meth:`DatasetView.sequence_starts`):
        ``poses [S, horizon + 1, 6]`` (the start and after each step), ``pose_prev [S, 6]``
        (:meth:`previous_pose`), ``controls [S, horizon, 2]``, ``map_index [S]`` (the start's map)."""
        a = self.arrays
        starts = np.asarray(starts)
        n = len(starts)
        steps = starts[:, None] + np.arange(horizon + 1)[None, :]
        return {"poses": np.asarray(a["tick_pose"][steps.reshape(-1)]).reshape(n, horizon + 1, 6),
                "pose_prev": self.previous_pose(starts),
                "controls": np.asarray(a["tick_control"][steps[:, :-1].reshape(-1)]).reshape(n, horizon, 2),
                "map_index": np.asarray(a["tick_map"][starts])}


def pad_rows(x: np.ndarray, n: int) -> np.ndarray:
    """``x`` with its last row repeated up to ``n`` rows (fixed batch shapes for ``jit``)."""
    return np.concatenate([x, np.repeat(x[-1:], n - len(x), axis=0)]) if len(x) < n else x


class DatasetView:
    """One split (``train``, ``test`` or ``all``), optionally one terrain kind."""

    def __init__(self, ds: Dataset, split: str, kind: str | None):
        self.ds, self.split, self.kind = ds, split, kind
        a = ds.arrays
        tr_split = np.asarray(a["trans_split"])
        sel = tr_split >= 0 if split == "all" else tr_split == SPLITS[split]
        p_sel = np.asarray(a["patch_split"]) >= 0 if split == "all" else np.asarray(a["patch_split"]) == SPLITS[split]
        if kind is not None:
            tk = ds.tick_kind()
            sel &= tk[np.asarray(a["trans_tick"])] == kind
            map_kind = np.full(len(a["map_center"]), "", dtype=tk.dtype)
            map_kind[np.asarray(a["tick_map"])] = tk
            p_sel &= map_kind[np.asarray(a["patch_map"])] == kind
        self.transitions = np.nonzero(sel)[0]
        self.patches = np.nonzero(p_sel)[0]

    def __len__(self) -> int:
        return len(self.transitions)

    def transition_arrays(self, idx: np.ndarray) -> dict[str, np.ndarray]:
        """Transition fields for transition indices ``idx`` (into this data set's arrays)."""
        a = self.ds.arrays
        i = np.asarray(a["trans_tick"])[idx]
        has_prev = np.asarray(a["trans_has_prev"])[idx]
        pose = np.asarray(a["tick_pose"][i])
        prev = np.where(has_prev[:, None], np.asarray(a["tick_pose"][np.maximum(i - 1, 0)]), pose)
        return {"pose_prev": prev, "pose": pose, "pose_next": np.asarray(a["tick_pose"][i + 1]),
                "control": np.asarray(a["tick_control"][i]), "map_index": np.asarray(a["tick_map"][i]),
                "pose_map": np.asarray(a["tick_pose_map"][i]), "has_prev": has_prev, "tick": i}

    def patch_arrays(self, idx: np.ndarray) -> dict[str, np.ndarray]:
        a = self.ds.arrays
        return {"map_index": np.asarray(a["patch_map"][idx]), "pose": np.asarray(a["patch_pose"][idx]),
                "patch": np.asarray(a["patch_patch"][idx]), "known": np.asarray(a["patch_known"][idx])}

    @staticmethod
    def _batches(n: int, batch_size: int, seed: int, epochs: int) -> Iterator[np.ndarray]:
        if batch_size < 1:
            raise DatasetError(f"batch size must be >= 1, got {batch_size}")
        rng = np.random.default_rng(seed)
        for _ in range(epochs):
            perm = rng.permutation(n)
            for b in range(n // batch_size):  # drop the remainder: fixed shapes for jit
                yield np.sort(perm[b * batch_size:(b + 1) * batch_size])

    def transition_batches(self, batch_size: int, seed: int = 0, epochs: int = 1) -> Iterator[dict[str, np.ndarray]]:
        """Shuffled (seeded) fixed-size batches of transitions; the remainder is dropped."""
        for b in self._batches(len(self.transitions), batch_size, seed, epochs):
            yield self.transition_arrays(self.transitions[b])

    def patch_batches(self, batch_size: int, seed: int = 0, epochs: int = 1) -> Iterator[dict[str, np.ndarray]]:
        """Shuffled (seeded) fixed-size batches of (map index, query pose, patch)."""
        for b in self._batches(len(self.patches), batch_size, seed, epochs):
            yield self.patch_arrays(self.patches[b])

    def sequence_starts(self, horizon: int) -> np.ndarray:
        """Ticks i from which ``horizon`` consecutive transitions stay in one block of this view."""
        a = self.ds.arrays
        blk = np.asarray(a["tick_block"])
        ticks = np.asarray(a["trans_tick"])[self.transitions]
        ok = ticks + horizon < len(blk)
        ticks = ticks[ok]
        return ticks[blk[ticks + horizon] == blk[ticks]]


def info(path: str) -> dict:
    """Summary of a built data set (its manifest plus split sizes)."""
    return Dataset.load(path).manifest
