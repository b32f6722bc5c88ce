"""One reading interface over every bag format: :func:`iter_bag`, :func:`read_bag`, :func:`bag_info`.

A bare ``.mcap`` and the MCAP files of a ROS 2 folder are read by our numpy decoders
(:mod:`taljax.bag.mcap`: the fast path); ROS 1 bags and sqlite3 folders by ``rosbags``
(:mod:`taljax.bag.ros`). Paths are bags as :func:`taljax.bag.sources.open_source` takes them.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any, Iterable

import numpy as np

from taljax import geometry
from taljax.bag.common import ELEVATION_LAYER, ROLE_TYPES, ROLES, SIM_TOPICS, BagError, Topics
from taljax.bag.mcap import iter_mcap, mcap_info, mcap_metadata
from taljax.bag.ros import iter_ros, ros_info
from taljax.bag.sources import open_source
from taljax.terrain import ElevationMap

# ---------------------------------------------------------------------------------------
# Reading

@dataclasses.dataclass
class BagData:
    """A bag's messages as numpy arrays (times in seconds since the bag's epoch).

    odom_t ``[N]``, odom_position ``[N, 3]`` m, odom_quat ``[N, 4]`` wxyz, odom_pose ``[N, 6]``,
    odom_linear / odom_angular ``[N, 3]`` (child frame); cmd_t ``[C]``, cmd ``[C, 2]``
    (throttle, steering); map_t ``[M]``, maps ``[M, n_x, n_y]`` float32 (NaN = unknown),
    map_center ``[M, 2]``, map_resolution; terrain (an ElevationMap of the full ground
    truth, or None); events (list of (t, dict)); metadata (dict).
    """

    odom_t: np.ndarray
    odom_position: np.ndarray
    odom_quat: np.ndarray
    odom_linear: np.ndarray
    odom_angular: np.ndarray
    cmd_t: np.ndarray
    cmd: np.ndarray
    map_t: np.ndarray
    maps: np.ndarray
    map_center: np.ndarray
    map_resolution: float
    terrain: ElevationMap | None
    events: list
    metadata: dict

    @property
    def odom_pose(self) -> np.ndarray:
        return np.concatenate([self.odom_position, geometry.euler_from_quat(self.odom_quat)], axis=-1)




def iter_bag(path: str | os.PathLike, topics: Topics = SIM_TOPICS, layer: str = ELEVATION_LAYER):
    """Stream a bag's messages in time order, decoded, one at a time.

    Yields ``(role, t, value)`` with ``t`` in seconds since :data:`STAMP_EPOCH_NS` (header
    stamps where the message has one, else log time) and ``value``:
    ``odometry`` -> (position [3] m, quat wxyz [4], linear [3] m/s, angular [3] rad/s);
    ``command`` -> (throttle, steering); ``elevation_map`` / ``terrain`` -> ElevationMap;
    ``events`` -> dict. Raises :class:`BagError` for a path that is not a readable bag.
    """
    src = open_source(path)
    if src.format in ("mcap", "ros2-mcap"):
        for f in src.files:  # a split folder's files cover consecutive times, in metadata order
            yield from iter_mcap(f, topics, layer)
    else:
        yield from iter_ros(src, topics, layer)


def read_metadata(path: str | os.PathLike) -> dict:
    """The recorder's ``taljax`` metadata of a bag ({} for bags from elsewhere)."""
    src = open_source(path)
    return mcap_metadata(src.files[0]) if src.format in ("mcap", "ros2-mcap") else {}


def bag_info(path: str | os.PathLike) -> dict[str, Any]:
    """Like ``ros2 bag info``: format, files, duration, start / end, per-topic type and message count."""
    src = open_source(path)
    if src.format == "mcap":
        info = mcap_info(src.path)
    else:
        info = {"path": os.fspath(path), "size_bytes": src.size_bytes, **ros_info(src)}
    return {**info, "format": src.format, "files": list(src.files)}


def check_topics(path: str | os.PathLike, topics: Topics,
                 required: Iterable[str] = ("odometry", "elevation_map", "command")) -> dict[str, str]:
    """Check that ``path`` has the ``required`` roles of ``topics`` with the right message types.

    Returns ``{topic: type}`` of the whole bag. Raises :class:`BagError` naming the missing
    topic (and listing those present) or the topic of the wrong type.
    """
    info = bag_info(path)
    present = {t["topic"]: t["type"] for t in info["topics"]}
    counts = {t["topic"]: t["count"] for t in info["topics"]}
    listing = ", ".join(f"{k} [{v}]" for k, v in sorted(present.items())) or "none"
    for role in required:
        topic = getattr(topics, role)
        if topic not in present:
            raise BagError(f"{path}: missing topic {topic} ({role}); topics present: {listing}")
        if present[topic] != ROLE_TYPES[role]:
            raise BagError(f"{path}: topic {topic} has type {present[topic]}, expected {ROLE_TYPES[role]}")
        if counts[topic] == 0:
            raise BagError(f"{path}: topic {topic} ({role}) has no messages")
    for role in set(ROLES) - set(required):
        topic = getattr(topics, role)
        if topic in present and present[topic] != ROLE_TYPES[role]:
            raise BagError(f"{path}: topic {topic} has type {present[topic]}, expected {ROLE_TYPES[role]}")
    return present


def read_bag(path: str | os.PathLike, topics: Topics = SIM_TOPICS, layer: str = ELEVATION_LAYER) -> BagData:
    """Read odometry, commands, elevation maps, terrain and events of ``topics`` into arrays.

    Raises :class:`BagError` for a path that is not a readable bag.
    """
    odom_t, odom, cmd, maps, events = [], [], [], [], []
    terrain = None
    for role, t, v in iter_bag(path, topics, layer):
        if role == "odometry":
            odom_t.append(t)
            odom.append(v)
        elif role == "command":
            cmd.append((t, *v))
        elif role == "elevation_map":
            maps.append((t, v))
        elif role == "terrain":
            terrain = v
        else:
            events.append((t, v))
    if maps:
        shapes = {m.heights.shape for _, m in maps}
        if len(shapes) > 1:
            raise BagError(f"{path}: elevation maps change size within the bag ({sorted(shapes)})")
    n = len(odom)
    return BagData(
        odom_t=np.array(odom_t).reshape(n),
        odom_position=np.array([o[0] for o in odom]).reshape(n, 3),
        odom_quat=np.array([o[1] for o in odom]).reshape(n, 4),
        odom_linear=np.array([o[2] for o in odom]).reshape(n, 3),
        odom_angular=np.array([o[3] for o in odom]).reshape(n, 3),
        cmd_t=np.array([c[0] for c in cmd]).reshape(len(cmd)),
        cmd=np.array([c[1:] for c in cmd]).reshape(len(cmd), 2),
        map_t=np.array([t for t, _ in maps]).reshape(len(maps)),
        maps=np.stack([m.heights for _, m in maps]) if maps else np.zeros((0, 0, 0), np.float32),
        map_center=np.array([m.center for _, m in maps]).reshape(len(maps), 2),
        map_resolution=maps[0][1].resolution if maps else float("nan"),
        terrain=terrain, events=events, metadata=read_metadata(path))


def read_events(path: str | os.PathLike, topics: Topics = SIM_TOPICS) -> list[tuple[float, dict]]:
    """The bag's events ``[(t, dict)]`` in time order (``t`` as :func:`iter_bag`'s), reading
    only the events topic (no maps decoded)."""
    # Every other role on a name no topic has ("" is not a valid ROS topic name).
    only = dataclasses.replace(topics, **{r: "" for r in ROLES if r != "events"})
    return [(t, v) for role, t, v in iter_bag(path, only) if role == "events"]


def format_info(info: dict[str, Any]) -> str:
    lines = [f"Bag:               {info['path']}",
             f"Files:             {', '.join(os.path.basename(f) for f in info.get('files', [info['path']]))}",
             f"Bag size:          {info['size_bytes'] / 2**20:.2f} MiB",
             f"Storage id:        {info.get('format', 'mcap')}",
             f"Duration:          {info['duration_s']:.3f}s",
             f"Start:             {info['start_ns'] * 1e-9:.3f}",
             f"End:               {info['end_ns'] * 1e-9:.3f}",
             f"Messages:          {info['messages']}",
             "Topic information:"]
    w = max((len(t["topic"]) for t in info["topics"]), default=0)
    for t in info["topics"]:
        lines.append(f"  Topic: {t['topic']:<{w}} | Type: {t['type']} | Count: {t['count']} | "
                     f"Serialization Format: {t['encoding']}")
    return "\n".join(lines)
