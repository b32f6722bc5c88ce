"""ROS 2 message definitions and CDR (XCDR1, little endian) encoding and decoding in numpy.

Messages are the standard ones a real robot logs (``nav_msgs/msg/Odometry``,
``grid_map_msgs/msg/GridMap``, ``geometry_msgs/msg/Twist``, ``std_msgs/msg/String``), with
their exact ROS 2 definitions registered as ``ros2msg`` schemas, so any ROS 2 / MCAP tool
reads our bags and our reader reads a robot's. CDR is encoded and decoded here with
``struct`` and ``numpy`` so that large grid maps never pass through Python lists; the tests
check both directions against ``mcap_ros2``'s own codec.

grid_map layout (see ``shared/REFERENCE.md``): cell (0, 0) is the corner at
(+length_x/2, +length_y/2) from the map centre, the row index grows toward -x and the
column index toward -y; layers are column-major when ``layout.dim[0].label ==
"column_index"`` (the default), row-major when ``"row_index"``; ``outer_start_index`` /
``inner_start_index`` give the circular-buffer start of rows / columns.
:func:`grid_to_heights` and :func:`heights_to_grid` are the only conversions between that
layout and ours (``heights[i, j]``, i along +x; :mod:`taljax.terrain`).
"""

from __future__ import annotations

import struct

import numpy as np

from taljax import geometry
from taljax.bag.common import ELEVATION_LAYER, BagError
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


def message_definition(schema: str) -> str:
    """The ``ros2msg`` schema text of ``schema`` (e.g. ``"nav_msgs/msg/Odometry"``)."""
    key = schema.replace("/msg/", "/")
    parts = [_DEFS[key]] + [f"{_SEP}\nMSG: {d}\n{_DEFS[d]}" for d in _DEPS[key]]
    return "\n".join(parts)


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
    if any(start_index):  # np.roll copies even a zero shift: a map's 0.5 MB once less per message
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


