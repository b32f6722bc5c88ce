"""ROS 1 messages <-> the project's arrays, at the node boundary (needs rospy: imported by
the nodes only, after :func:`taljax.ros1.import_rospy`).

* Odometry (``nav_msgs/Odometry``) -> pose ``[6]`` (x, y, z m; roll, pitch, yaw rad,
  :mod:`taljax.geometry`'s Z-Y-X convention; ROS quaternions are x, y, z, w).
* Commands: ``geometry_msgs/Twist`` with ``linear.x`` = throttle, ``angular.z`` =
  steering, both in [-1, 1] (the real robot's convention).
* Elevation maps: ``grid_map_msgs/GridMap`` (ROS 1 layout: the header inside ``info``).
  No grid_map_msgs package is needed: the drive node subscribes with ``rospy.AnyMsg`` and
  decodes the raw bytes with the connection's own message definition
  (:func:`decode_grid_map`); the simulator publishes through classes generated from
  :data:`GRID_MAP_DEFINITION` by genpy (:func:`grid_map_class`), so the type's md5sum is
  the real package's.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from taljax import geometry
from taljax.terrain import ElevationMap

GRID_MAP_TYPE = "grid_map_msgs/GridMap"
ELEVATION_LAYER = "elevation"
_SEP = "=" * 80
# grid_map_msgs (ROS 1) as the package defines it: genpy and the master check the md5sum
# of this text's fields, so the order and types are the package's, comments left out.
GRID_MAP_DEFINITION = "\n".join([
    "grid_map_msgs/GridMapInfo info\nstring[] layers\nstring[] basic_layers\n"
    "std_msgs/Float32MultiArray[] data\nuint16 outer_start_index\nuint16 inner_start_index\n",
    _SEP, "MSG: grid_map_msgs/GridMapInfo\n"
    "Header header\nfloat64 resolution\nfloat64 length_x\nfloat64 length_y\ngeometry_msgs/Pose pose\n",
    _SEP, "MSG: std_msgs/Header\nuint32 seq\ntime stamp\nstring frame_id\n",
    _SEP, "MSG: geometry_msgs/Pose\nPoint position\nQuaternion orientation\n",
    _SEP, "MSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z\n",
    _SEP, "MSG: geometry_msgs/Quaternion\nfloat64 x\nfloat64 y\nfloat64 z\nfloat64 w\n",
    _SEP, "MSG: std_msgs/Float32MultiArray\nMultiArrayLayout layout\nfloat32[] data\n",
    _SEP, "MSG: std_msgs/MultiArrayLayout\nMultiArrayDimension[] dim\nuint32 data_offset\n",
    _SEP, "MSG: std_msgs/MultiArrayDimension\nstring label\nuint32 size\nuint32 stride\n",
])


class MessageError(ValueError):
    """A message that cannot be turned into what the planner needs, with the reason."""


def pose_from_odometry(msg) -> np.ndarray:
    """``nav_msgs/Odometry`` -> pose ``[6]`` in its ``header.frame_id`` (NaN stays NaN)."""
    p, q = msg.pose.pose.position, msg.pose.pose.orientation
    wxyz = np.array([q.w, q.x, q.y, q.z], float)
    norm = float(np.linalg.norm(wxyz))
    if not (math.isfinite(norm) and norm > 1e-9):
        return np.array([p.x, p.y, p.z, np.nan, np.nan, np.nan], float)
    return np.concatenate([[p.x, p.y, p.z], geometry.euler_from_quat(wxyz)])


def odometry(stamp, pose: np.ndarray, quat_wxyz: np.ndarray, lin: np.ndarray, ang: np.ndarray,
             frame_id: str = "odom", child_frame_id: str = "base_link"):
    """A ``nav_msgs/Odometry``: pose in ``frame_id``, twist in ``child_frame_id`` (m/s, rad/s)."""
    from nav_msgs.msg import Odometry

    m = Odometry()
    m.header.stamp, m.header.frame_id, m.child_frame_id = stamp, frame_id, child_frame_id
    pp, o = m.pose.pose.position, m.pose.pose.orientation
    pp.x, pp.y, pp.z = (float(v) for v in pose[:3])
    o.w, o.x, o.y, o.z = (float(v) for v in quat_wxyz)
    t = m.twist.twist
    t.linear.x, t.linear.y, t.linear.z = (float(v) for v in lin)
    t.angular.x, t.angular.y, t.angular.z = (float(v) for v in ang)
    return m


def twist(throttle: float, steering: float):
    """The robot's command: ``linear.x`` = throttle, ``angular.z`` = steering."""
    from geometry_msgs.msg import Twist

    m = Twist()
    m.linear.x, m.angular.z = float(throttle), float(steering)
    return m


def command_from_twist(msg) -> tuple[float, float]:
    """(throttle, steering) of a ``geometry_msgs/Twist`` (the simulator clips them)."""
    return float(msg.linear.x), float(msg.angular.z)


@functools.lru_cache(maxsize=16)
def _generated(msgtype: str, definition: str):
    import genpy.dynamic

    return genpy.dynamic.generate_dynamic(msgtype, definition)


def grid_map_class():
    """The ``grid_map_msgs/GridMap`` message class, generated from :data:`GRID_MAP_DEFINITION`."""
    return _generated(GRID_MAP_TYPE, GRID_MAP_DEFINITION)[GRID_MAP_TYPE]


def grid_map(emap: ElevationMap, stamp, seq: int = 0, layer: str = ELEVATION_LAYER, row_major: bool = False,
             start_index: tuple[int, int] = (0, 0)):
    """A ROS 1 ``grid_map_msgs/GridMap`` of ``emap`` (one layer, grid_map's layout:
    column-major unless ``row_major``, circular-buffer start ``start_index``)."""
    from taljax.bag import heights_to_grid

    classes = _generated(GRID_MAP_TYPE, GRID_MAP_DEFINITION)
    data, rows, cols = heights_to_grid(emap.heights, row_major=row_major, start_index=start_index)
    m = classes[GRID_MAP_TYPE]()
    m.info.header.seq, m.info.header.stamp, m.info.header.frame_id = seq, stamp, emap.frame_id
    m.info.resolution = emap.resolution
    m.info.length_x, m.info.length_y = rows * emap.resolution, cols * emap.resolution
    m.info.pose.position.x, m.info.pose.position.y = float(emap.center[0]), float(emap.center[1])
    m.info.pose.orientation.w = 1.0
    m.layers, m.basic_layers = [layer], []
    arr = classes["std_msgs/Float32MultiArray"]()
    dim = classes["std_msgs/MultiArrayDimension"]
    dims = ([("row_index", rows, rows * cols), ("column_index", cols, cols)] if row_major
            else [("column_index", cols, rows * cols), ("row_index", rows, rows)])
    arr.layout.dim = [dim(label=lb, size=n, stride=s) for lb, n, s in dims]
    arr.data = data.tolist()
    m.data = [arr]
    m.outer_start_index, m.inner_start_index = start_index
    return m


def decode_grid_map(raw: bytes, msgtype: str, definition: str, layer: str = ELEVATION_LAYER,
                    topic: str = "?") -> ElevationMap:
    """A ``rospy.AnyMsg``'s bytes, with its connection's type and message definition ->
    :class:`ElevationMap` of ``layer`` (either GridMap layout: :mod:`taljax.bag.messages`).
    ``time`` is the header stamp, seconds since 1970. Raises :class:`MessageError` with the
    reason (another type, a definition that is no GridMap layout, bytes that do not decode,
    a missing layer)."""
    from taljax import bag

    if msgtype != GRID_MAP_TYPE:
        raise MessageError(f"{topic} carries {msgtype}, not {GRID_MAP_TYPE}")
    if not definition:
        raise MessageError(f"{topic}: the connection sent no message definition")
    try:
        bag.check_grid_map_definition(msgtype, definition, topic)
        return bag.grid_map_from_message(bag.decode_ros1(raw, msgtype, definition), layer)
    except bag.BagError as e:
        raise MessageError(str(e)) from None


def path(poses: np.ndarray, stamp, frame_id: str = "odom"):
    """A ``nav_msgs/Path`` through ``poses`` ``[H, 6]`` (a plan's trajectory)."""
    from geometry_msgs.msg import PoseStamped
    from nav_msgs.msg import Path

    msg = Path()
    msg.header.stamp, msg.header.frame_id = stamp, frame_id
    for p in np.asarray(poses, float):
        ps = PoseStamped()
        ps.header = msg.header
        ps.pose.position.x, ps.pose.position.y, ps.pose.position.z = (float(v) for v in p[:3])
        o = ps.pose.orientation
        o.w, o.x, o.y, o.z = (float(v) for v in geometry.quat_from_euler(*p[3:6]))
        msg.poses.append(ps)
    return msg


def rollout_markers(rollouts: np.ndarray, weights: np.ndarray, stamp, frame_id: str = "odom", n: int = 10):
    """A ``visualization_msgs/MarkerArray`` of the ``n`` highest-weight rollouts
    ``[K, H, 6]`` as line strips (ids 0..n-1 in weight order, best first; opacity by weight
    relative to the best)."""
    from geometry_msgs.msg import Point
    from visualization_msgs.msg import Marker, MarkerArray

    w = np.nan_to_num(np.asarray(weights, float), nan=0.0)
    best = np.argsort(-w, kind="stable")[:n]
    top = max(float(w[best[0]]), 1e-12) if best.size else 1.0
    out = MarkerArray()
    for rank, k in enumerate(best):
        m = Marker()
        m.header.stamp, m.header.frame_id = stamp, frame_id
        m.ns, m.id, m.type, m.action = "taljax_rollouts", rank, Marker.LINE_STRIP, Marker.ADD
        m.pose.orientation.w, m.scale.x = 1.0, 0.01
        m.color.r, m.color.g, m.color.b = 0.1, 0.6, 1.0
        m.color.a = float(0.2 + 0.8 * w[k] / top)
        m.points = [Point(float(x), float(y), float(z)) for x, y, z in np.asarray(rollouts[k], float)[:, :3]]
        out.markers.append(m)
    return out
