"""ROS 2 bags in MCAP: message definitions, CDR encoding, writing, fast reading into numpy.

Messages are the standard ones a real robot logs (``nav_msgs/msg/Odometry``,
``grid_map_msgs/msg/GridMap``, ``geometry_msgs/msg/Twist``, ``std_msgs/msg/String``), with
their exact ROS 2 definitions registered as ``ros2msg`` schemas, so any ROS 2 / MCAP tool
reads our bags and our reader reads a robot's. CDR (XCDR1, little endian) is encoded and
decoded here with ``struct`` and ``numpy`` so that large grid maps never pass through
Python lists; the tests check both directions against ``mcap_ros2``'s own codec.

grid_map layout (see ``shared/REFERENCE.md``): cell (0, 0) is the corner at
(+length_x/2, +length_y/2) from the map centre, the row index grows toward -x and the
column index toward -y; layers are column-major when ``layout.dim[0].label ==
"column_index"`` (the default), row-major when ``"row_index"``; ``outer_start_index`` /
``inner_start_index`` give the circular-buffer start of rows / columns.
:func:`grid_to_heights` and :func:`heights_to_grid` are the only conversions between that
layout and ours (``heights[i, j]``, i along +x; :mod:`taljax.terrain`).
"""

from __future__ import annotations

import dataclasses
import json
import os
import struct
from typing import Any, Iterable

import numpy as np
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from taljax import geometry
from taljax.terrain import ElevationMap

# ---------------------------------------------------------------------------------------
# Message definitions (ROS 2 Humble/Jazzy text; CDR is positional, so field order matters)

_SEP = "=" * 80
_DEFS = {
    "builtin_interfaces/Time": "int32 sec\nuint32 nanosec\n",
    "std_msgs/Header": "builtin_interfaces/Time stamp\nstring frame_id\n",
    "geometry_msgs/Point": "float64 x\nfloat64 y\nfloat64 z\n",
    "geometry_msgs/Quaternion": "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n",
    "geometry_msgs/Pose": "Point position\nQuaternion orientation\n",
    "geometry_msgs/PoseWithCovariance": "Pose pose\nfloat64[36] covariance\n",
    "geometry_msgs/Vector3": "float64 x\nfloat64 y\nfloat64 z\n",
    "geometry_msgs/Twist": "Vector3  linear\nVector3  angular\n",
    "geometry_msgs/TwistWithCovariance": "Twist twist\nfloat64[36] covariance\n",
    "nav_msgs/Odometry": ("std_msgs/Header header\nstring child_frame_id\n"
                          "geometry_msgs/PoseWithCovariance pose\ngeometry_msgs/TwistWithCovariance twist\n"),
    "std_msgs/MultiArrayDimension": "string label\nuint32 size\nuint32 stride\n",
    "std_msgs/MultiArrayLayout": "MultiArrayDimension[] dim\nuint32 data_offset\n",
    "std_msgs/Float32MultiArray": "MultiArrayLayout  layout\nfloat32[]         data\n",
    "grid_map_msgs/GridMapInfo": "float64 resolution\nfloat64 length_x\nfloat64 length_y\ngeometry_msgs/Pose pose\n",
    "grid_map_msgs/GridMap": ("std_msgs/Header header\ngrid_map_msgs/GridMapInfo info\nstring[] layers\n"
                              "string[] basic_layers\nstd_msgs/Float32MultiArray[] data\n"
                              "uint16 outer_start_index\nuint16 inner_start_index\n"),
    "std_msgs/String": "string data\n",
}
_DEPS = {
    "nav_msgs/Odometry": ["std_msgs/Header", "builtin_interfaces/Time", "geometry_msgs/PoseWithCovariance",
                          "geometry_msgs/Pose", "geometry_msgs/Point", "geometry_msgs/Quaternion",
                          "geometry_msgs/TwistWithCovariance", "geometry_msgs/Twist", "geometry_msgs/Vector3"],
    "grid_map_msgs/GridMap": ["std_msgs/Header", "builtin_interfaces/Time", "grid_map_msgs/GridMapInfo",
                              "geometry_msgs/Pose", "geometry_msgs/Point", "geometry_msgs/Quaternion",
                              "std_msgs/Float32MultiArray", "std_msgs/MultiArrayLayout",
                              "std_msgs/MultiArrayDimension"],
    "geometry_msgs/Twist": ["geometry_msgs/Vector3"],
    "std_msgs/String": [],
}
ODOMETRY, GRID_MAP, TWIST, STRING = ("nav_msgs/msg/Odometry", "grid_map_msgs/msg/GridMap",
                                     "geometry_msgs/msg/Twist", "std_msgs/msg/String")


def message_definition(schema: str) -> str:
    """The ``ros2msg`` schema text of ``schema`` (e.g. ``"nav_msgs/msg/Odometry"``)."""
    key = schema.replace("/msg/", "/")
    parts = [_DEFS[key]] + [f"{_SEP}\nMSG: {d}\n{_DEFS[d]}" for d in _DEPS[key]]
    return "\n".join(parts)


@dataclasses.dataclass(frozen=True)
class Topics:
    """Topic names of one robot stack."""

    odometry: str = "/odom"
    elevation_map: str = "/elevation_map"
    command: str = "/cmd_vel"
    terrain: str = "/taljax/terrain"      # full ground-truth terrain, once (simulator only)
    events: str = "/taljax/events"        # resets, rollovers, stuck (simulator only)


SIM_TOPICS = Topics()
REAL_TOPICS = Topics(odometry="/dlio/odom_node/odom", elevation_map="/elevation_mapping/elevation_map_raw",
                     command="/cmd_vel")
ELEVATION_LAYER = "elevation"
STAMP_EPOCH_NS = 1_700_000_000 * 10**9   # sim time 0 in bag stamps: fixed, so bags are reproducible


class BagError(ValueError):
    """A file that is not a readable bag, or a bag without what was asked for."""


# ---------------------------------------------------------------------------------------
# CDR

class _Out:
    def __init__(self):
        self.buf = bytearray(b"\x00\x01\x00\x00")  # CDR_LE encapsulation

    def align(self, n):
        pad = (-(len(self.buf) - 4)) % n
        self.buf += b"\x00" * pad

    def prim(self, fmt, *vals):
        self.align(struct.calcsize("<" + fmt.lstrip("0123456789")[0]))
        self.buf += struct.pack("<" + fmt, *vals)

    def string(self, s):
        b = s.encode() + b"\x00"
        self.prim("I", len(b))
        self.buf += b

    def array(self, a, dtype, with_length=True):
        a = np.ascontiguousarray(a, dtype=dtype)
        if with_length:
            self.prim("I", a.size)
        self.align(a.dtype.itemsize)
        self.buf += a.tobytes()


class _In:
    def __init__(self, data):
        self.data = memoryview(data)
        if len(data) < 4 or bytes(data[:2]) not in (b"\x00\x01",):
            raise BagError("not a little-endian CDR message")
        self.pos = 4

    def align(self, n):
        self.pos += (-(self.pos - 4)) % n

    def prim(self, fmt):
        self.align(struct.calcsize("<" + fmt.lstrip("0123456789")[0]))
        v = struct.unpack_from("<" + fmt, self.data, self.pos)
        self.pos += struct.calcsize("<" + fmt)
        return v if len(v) > 1 else v[0]

    def string(self):
        n = self.prim("I")
        s = bytes(self.data[self.pos:self.pos + n - 1]).decode()
        self.pos += n
        return s

    def array(self, dtype, n=None):
        if n is None:
            n = self.prim("I")
        dt = np.dtype(dtype)
        self.align(dt.itemsize)
        a = np.frombuffer(self.data, dtype=dt.newbyteorder("<"), count=n, offset=self.pos)
        self.pos += n * dt.itemsize
        return a


def _stamp(out: _Out, t_ns: int, frame_id: str):
    out.prim("iI", t_ns // 10**9, t_ns % 10**9)
    out.string(frame_id)


def encode_odometry(t_ns: int, pose: np.ndarray, quat_wxyz: np.ndarray, lin: np.ndarray, ang: np.ndarray,
                    frame_id: str = "odom", child_frame_id: str = "base_link") -> bytes:
    """``nav_msgs/Odometry``: pose in ``frame_id``, twist in ``child_frame_id`` (ROS convention)."""
    o = _Out()
    _stamp(o, t_ns, frame_id)
    o.string(child_frame_id)
    q = geometry.quat_xyzw_from_wxyz(quat_wxyz)
    o.prim("7d", *pose[:3], *q)
    o.array(np.zeros(36), np.float64, with_length=False)
    o.prim("6d", *lin, *ang)
    o.array(np.zeros(36), np.float64, with_length=False)
    return bytes(o.buf)


def encode_twist(throttle: float, steering: float) -> bytes:
    """``geometry_msgs/Twist`` command: ``linear.x`` throttle, ``angular.z`` steering."""
    o = _Out()
    o.prim("6d", throttle, 0.0, 0.0, 0.0, 0.0, steering)
    return bytes(o.buf)


def encode_string(s: str) -> bytes:
    o = _Out()
    o.string(s)
    return bytes(o.buf)


def encode_grid_map(t_ns: int, emap: ElevationMap, layer: str = ELEVATION_LAYER,
                    row_major: bool = False, start_index: tuple[int, int] = (0, 0)) -> bytes:
    """``grid_map_msgs/GridMap`` with one layer, in grid_map's layout (column-major by default)."""
    data, rows, cols = heights_to_grid(emap.heights, row_major=row_major, start_index=start_index)
    o = _Out()
    _stamp(o, t_ns, emap.frame_id)
    o.prim("3d", emap.resolution, rows * emap.resolution, cols * emap.resolution)
    o.prim("7d", emap.center[0], emap.center[1], 0.0, 0.0, 0.0, 0.0, 1.0)
    for names in ([layer], []):  # layers, basic_layers
        o.prim("I", len(names))
        for s in names:
            o.string(s)
    o.prim("I", 1)  # one Float32MultiArray
    dims = ([("row_index", rows, rows * cols), ("column_index", cols, cols)] if row_major
            else [("column_index", cols, rows * cols), ("row_index", rows, rows)])
    o.prim("I", len(dims))
    for label, size, stride in dims:
        o.string(label)
        o.prim("II", size, stride)
    o.prim("I", 0)  # data_offset
    o.array(data, np.float32)
    o.prim("HH", *start_index)
    return bytes(o.buf)


def heights_to_grid(heights: np.ndarray, row_major: bool = False, start_index=(0, 0)):
    """Our ``heights[i, j]`` (i along +x) -> (flat grid_map layer data, rows, cols)."""
    m = np.asarray(heights, np.float32)[::-1, ::-1]  # row toward -x, column toward -y
    rows, cols = m.shape
    m = np.roll(m, shift=(start_index[0], start_index[1]), axis=(0, 1))  # circular buffer
    return (m.ravel(order="C" if row_major else "F"), rows, cols)


def grid_to_heights(data: np.ndarray, rows: int, cols: int, column_major: bool = True,
                    start_index=(0, 0)) -> np.ndarray:
    """Flat grid_map layer data -> our ``heights[i, j]`` (i along +x), ``[rows, cols]``."""
    data = np.asarray(data, np.float32)
    if data.size != rows * cols:
        raise BagError(f"grid map layer has {data.size} cells, expected {rows} x {cols}")
    m = data.reshape((cols, rows)).T if column_major else data.reshape((rows, cols))
    m = np.roll(m, shift=(-int(start_index[0]), -int(start_index[1])), axis=(0, 1))
    return np.ascontiguousarray(m[::-1, ::-1])


def decode_grid_map(data: bytes, layer: str = ELEVATION_LAYER, epoch_ns: int = 0) -> ElevationMap:
    """One ``grid_map_msgs/GridMap`` CDR message -> :class:`ElevationMap` of ``layer``.

    ``time`` is the header stamp minus ``epoch_ns``, in seconds (subtracted in integer
    nanoseconds: float64 seconds since 1970 resolve only ~0.2 us).
    """
    i = _In(data)
    sec, nsec = i.prim("iI")
    frame = i.string()
    res, lx, ly = i.prim("3d")
    px, py, _pz, *_q = i.prim("7d")
    layers = [i.string() for _ in range(i.prim("I"))]
    for _ in range(i.prim("I")):
        i.string()
    n_arrays = i.prim("I")
    if layer not in layers:
        raise BagError(f"grid map has no layer {layer!r} (layers: {layers})")
    chosen = None
    for k in range(n_arrays):
        dims = [(i.string(), *i.prim("II")) for _ in range(i.prim("I"))]
        i.prim("I")  # data_offset
        arr = i.array(np.float32)
        if k == layers.index(layer):
            chosen = (dims, arr)
    outer, inner = i.prim("HH")
    dims, arr = chosen
    rows = int(round(lx / res))
    cols = int(round(ly / res))
    column_major = not dims or dims[0][0] != "row_index"
    h = grid_to_heights(arr, rows, cols, column_major=column_major, start_index=(outer, inner))
    return ElevationMap(h, float(res), (float(px), float(py)), (sec * 10**9 + nsec - epoch_ns) * 1e-9, frame)


def decode_odometry(data: bytes, epoch_ns: int = 0):
    """-> (stamp s since ``epoch_ns``, [3] position, [4] quaternion wxyz, [3] linear, [3] angular,
    frame, child)."""
    i = _In(data)
    sec, nsec = i.prim("iI")
    frame = i.string()
    child = i.string()
    p = i.prim("7d")
    i.array(np.float64, 36)
    tw = i.prim("6d")
    q = geometry.quat_wxyz_from_xyzw(np.array(p[3:7]))
    t = (sec * 10**9 + nsec - epoch_ns) * 1e-9
    return t, np.array(p[:3]), q, np.array(tw[:3]), np.array(tw[3:]), frame, child


def decode_twist(data: bytes):
    """-> ([3] linear, [3] angular)."""
    v = _In(data).prim("6d")
    return np.array(v[:3]), np.array(v[3:])


def decode_string(data: bytes) -> str:
    return _In(data).string()


# ---------------------------------------------------------------------------------------
# Writing

class BagWriter:
    """Writes one MCAP bag; visible under its final name only once finished.

    Use as a context manager. On an exception the partial file is deleted, so an
    interrupted recording never leaves a file that looks complete.
    """

    def __init__(self, path: str | os.PathLike, topics: Topics = SIM_TOPICS, metadata: dict[str, Any] | None = None):
        self.path = os.fspath(path)
        self.tmp_path = os.path.join(os.path.dirname(self.path) or ".",
                                     "." + os.path.basename(self.path) + ".partial")
        self.topics = topics
        self._metadata = metadata or {}
        self._file = None

    def __enter__(self):
        self._file = open(self.tmp_path, "wb")
        self._w = Writer(self._file, compression=CompressionType.ZSTD)
        self._w.start(profile="ros2", library="taljax")
        schema_ids = {s: self._w.register_schema(s, "ros2msg", message_definition(s).encode())
                      for s in (ODOMETRY, GRID_MAP, TWIST, STRING)}
        t = self.topics
        self._ch = {
            "odom": self._w.register_channel(t.odometry, "cdr", schema_ids[ODOMETRY]),
            "map": self._w.register_channel(t.elevation_map, "cdr", schema_ids[GRID_MAP]),
            "cmd": self._w.register_channel(t.command, "cdr", schema_ids[TWIST]),
            "terrain": self._w.register_channel(t.terrain, "cdr", schema_ids[GRID_MAP]),
            "events": self._w.register_channel(t.events, "cdr", schema_ids[STRING]),
        }
        self._seq = dict.fromkeys(self._ch, 0)
        if self._metadata:
            self._w.add_metadata("taljax", {k: json.dumps(v) for k, v in self._metadata.items()})
        return self

    def _add(self, key, t_ns, data):
        self._w.add_message(self._ch[key], log_time=t_ns, data=data, publish_time=t_ns, sequence=self._seq[key])
        self._seq[key] += 1

    @staticmethod
    def stamp(t: float) -> int:
        """Sim seconds -> bag nanoseconds."""
        return STAMP_EPOCH_NS + int(round(t * 1e9))

    def odometry(self, t, state, log_t: float | None = None):
        """``state`` stamped ``t``; logged at ``log_t`` (default ``t``), as a recorder logs at receipt."""
        ns = self.stamp(t)
        self._add("odom", self.stamp(t if log_t is None else log_t),
                  encode_odometry(ns, state.pose, state.quat, state.linear_velocity, state.angular_velocity))

    def command(self, t, throttle, steering):
        self._add("cmd", self.stamp(t), encode_twist(throttle, steering))

    def elevation_map(self, emap: ElevationMap):
        ns = self.stamp(emap.time)
        self._add("map", ns, encode_grid_map(ns, emap))

    def terrain(self, t, terrain):
        nx, ny = terrain.shape
        cx = terrain.origin[0] + (nx - 1) * terrain.resolution / 2
        cy = terrain.origin[1] + (ny - 1) * terrain.resolution / 2
        ns = self.stamp(t)
        self._add("terrain", ns, encode_grid_map(ns, ElevationMap(terrain.heights, terrain.resolution, (cx, cy), t)))

    def event(self, t, kind: str, **info):
        self._add("events", self.stamp(t), encode_string(json.dumps({"event": kind, **info}, sort_keys=True)))

    def __exit__(self, exc_type, exc, tb):
        try:
            if exc_type is None:
                self._w.finish()
            self._file.close()
            if exc_type is None:
                os.replace(self.tmp_path, self.path)
        finally:
            if os.path.exists(self.tmp_path):
                os.unlink(self.tmp_path)
        return False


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


MCAP_MAGIC = b"\x89MCAP0\r\n"


def _open_reader(f, path):
    """An MCAP reader on ``f``, after checking the magic at both ends of the file."""
    head = f.read(len(MCAP_MAGIC))
    if head != MCAP_MAGIC:
        raise BagError(f"{path}: not an MCAP file (no MCAP magic at the start)")
    f.seek(0, os.SEEK_END)
    if f.tell() < 2 * len(MCAP_MAGIC):
        raise BagError(f"{path}: truncated MCAP (only {f.tell()} bytes)")
    f.seek(-len(MCAP_MAGIC), os.SEEK_END)
    if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
        raise BagError(f"{path}: truncated MCAP (no closing magic: the recording did not finish)")
    f.seek(0)
    try:
        return make_reader(f)
    except Exception as e:
        raise BagError(f"{path}: not a readable MCAP file ({e})") from None


ROLES = ("odometry", "elevation_map", "command", "terrain", "events")
ROLE_TYPES = {"odometry": ODOMETRY, "elevation_map": GRID_MAP, "command": TWIST, "terrain": GRID_MAP,
              "events": STRING}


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


def iter_bag(path: str | os.PathLike, topics: Topics = SIM_TOPICS, layer: str = ELEVATION_LAYER):
    """Stream a bag's messages in log-time order, decoded, one at a time.

    Yields ``(role, t, value)`` with ``t`` in seconds since :data:`STAMP_EPOCH_NS` (header
    stamps where the message has one, else log time) and ``value``:
    ``odometry`` -> (position [3], quat wxyz [4], linear [3], angular [3]);
    ``command`` -> (throttle, steering); ``elevation_map`` / ``terrain`` -> ElevationMap;
    ``events`` -> dict. Raises :class:`BagError` for a file that is not MCAP or is corrupt.
    """
    path = os.fspath(path)
    epoch = STAMP_EPOCH_NS
    by_topic = {getattr(topics, r): r for r in ROLES}
    with open(path, "rb") as f:
        reader = _open_reader(f, path)
        try:
            for _schema, channel, msg in reader.iter_messages(topics=list(by_topic), log_time_order=True):
                role = by_topic[channel.topic]
                if role == "odometry":
                    t, p, q, lin, ang, _frame, _child = decode_odometry(msg.data, epoch)
                    yield role, t, (p, q, lin, ang)
                elif role == "command":
                    lin, ang = decode_twist(msg.data)
                    yield role, (msg.log_time - epoch) * 1e-9, (float(lin[0]), float(ang[2]))
                elif role in ("elevation_map", "terrain"):
                    m = decode_grid_map(msg.data, layer, epoch)
                    yield role, m.time, m
                else:
                    yield role, (msg.log_time - epoch) * 1e-9, json.loads(decode_string(msg.data))
        except BagError as e:
            raise BagError(f"{path}: {e}") from None
        except Exception as e:
            raise BagError(f"{path}: truncated or corrupt MCAP ({type(e).__name__}: {e})") from None


def read_metadata(path: str | os.PathLike) -> dict:
    """The ``taljax`` MCAP metadata record of a bag ({} for bags from elsewhere)."""
    path = os.fspath(path)
    with open(path, "rb") as f:
        reader = _open_reader(f, path)
        try:
            for md in reader.iter_metadata():
                if md.name == "taljax":
                    return {k: json.loads(v) for k, v in md.metadata.items()}
        except Exception as e:
            raise BagError(f"{path}: truncated or corrupt MCAP ({type(e).__name__}: {e})") from None
    return {}


def read_bag(path: str | os.PathLike, topics: Topics = SIM_TOPICS, layer: str = ELEVATION_LAYER) -> BagData:
    """Read odometry, commands, elevation maps, terrain and events of ``topics`` into arrays.

    Raises :class:`BagError` for a file that is not MCAP or is truncated.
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


def bag_info(path: str | os.PathLike) -> dict[str, Any]:
    """Like ``ros2 bag info``: duration, start/end, and per-topic type and message count."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise BagError(f"{path}: no such file")
    with open(path, "rb") as f:
        reader = _open_reader(f, path)
        try:
            summary = reader.get_summary()
        except Exception as e:
            raise BagError(f"{path}: truncated or corrupt MCAP ({type(e).__name__}: {e})") from None
        if summary is None or summary.statistics is None:
            raise BagError(f"{path}: MCAP file has no summary (truncated or still being written)")
        st = summary.statistics
        topics = []
        for cid, ch in sorted(summary.channels.items()):
            sch = summary.schemas.get(ch.schema_id)
            topics.append({"topic": ch.topic, "type": sch.name if sch else "",
                           "encoding": ch.message_encoding, "count": int(st.channel_message_counts.get(cid, 0))})
    return {"path": path, "size_bytes": os.path.getsize(path), "messages": int(st.message_count),
            "start_ns": int(st.message_start_time), "end_ns": int(st.message_end_time),
            "duration_s": (st.message_end_time - st.message_start_time) * 1e-9, "topics": topics}


def format_info(info: dict[str, Any]) -> str:
    lines = [f"Files:             {info['path']}",
             f"Bag size:          {info['size_bytes'] / 2**20:.2f} MiB",
             "Storage id:        mcap",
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
