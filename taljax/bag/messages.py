"""Messages decoded with ``rosbags``' type system, from the definitions the bag carries.

A bag (or a ROS 1 connection) names each topic's type and carries its definition text;
:func:`typestore_for` registers the types of one definition, :func:`decode_ros1` /
:func:`decode_cdr` turn raw bytes into message objects, and the ``*_from_message``
functions turn those objects into our values.

``grid_map_msgs/GridMap`` comes in two layouts: ROS 1 keeps its header inside
``GridMapInfo`` (``info.header``, with ``seq``), ROS 2 has ``header`` at the top level.
:func:`grid_map_layout` tells them apart from the definition's fields and refuses anything
else with a one-line reason naming the topic and type.
"""

from __future__ import annotations

import functools

import numpy as np
from rosbags.typesys import Stores, TypesysError, get_types_from_msg, get_typestore

from taljax import geometry
from taljax.bag.cdr import grid_to_heights, message_definition
from taljax.bag.common import ELEVATION_LAYER, GRID_MAP, BagError
from taljax.terrain import ElevationMap

_INFO_FIELDS = ("resolution", "length_x", "length_y", "pose")
_BODY_FIELDS = ("layers", "basic_layers", "data", "outer_start_index", "inner_start_index")
ROS1_GRID_MAP_FIELDS = ("info",) + _BODY_FIELDS                   # info = (header,) + _INFO_FIELDS
ROS2_GRID_MAP_FIELDS = ("header", "info") + _BODY_FIELDS          # info = _INFO_FIELDS


# grid_map_msgs of ROS 1 (grid_map 1.6, Noetic): the header lives in GridMapInfo.
ROS1_GRID_MAP_DEFINITIONS = {
    "grid_map_msgs/msg/GridMap": ("grid_map_msgs/GridMapInfo info\nstring[] layers\nstring[] basic_layers\n"
                                  "std_msgs/Float32MultiArray[] data\nuint16 outer_start_index\n"
                                  "uint16 inner_start_index\n"),
    "grid_map_msgs/msg/GridMapInfo": ("Header header\nfloat64 resolution\nfloat64 length_x\nfloat64 length_y\n"
                                      "geometry_msgs/Pose pose\n"),
}


@functools.lru_cache(maxsize=None)
def ros1_typestore():
    """ROS Noetic's standard types plus ROS 1's ``grid_map_msgs`` (for writing and converting)."""
    store = get_typestore(Stores.ROS1_NOETIC)
    for name, text in ROS1_GRID_MAP_DEFINITIONS.items():
        store.register(get_types_from_msg(text, name))
    return store


@functools.lru_cache(maxsize=None)
def ros2_typestore():
    """ROS 2 Humble's standard types plus ROS 2's ``grid_map_msgs``: for bags without definitions
    (Humble's sqlite3 storage stores none) and as the target of :mod:`taljax.bag.convert`."""
    store = get_typestore(Stores.ROS2_HUMBLE)
    store.register(get_types_from_msg(message_definition(GRID_MAP), GRID_MAP))
    return store


def normalize_type(msgtype: str) -> str:
    """``"grid_map_msgs/GridMap"`` (ROS 1) -> ``"grid_map_msgs/msg/GridMap"`` (the names used here)."""
    pkg, _, name = msgtype.rpartition("/")
    return msgtype if "/msg/" in msgtype or not pkg else f"{pkg}/msg/{name}"


@functools.lru_cache(maxsize=64)
def typestore_for(msgtype: str, msgdef: str):
    """A ``rosbags`` type store holding ``msgtype`` and its dependencies from ``msgdef``.

    ``msgdef`` is ``.msg`` text as ROS 1 connections and ``ros2msg`` schemas carry it (the
    type's own fields, then ``MSG: pkg/Type`` sections). Cached: a stream asks once per
    connection. Raises :class:`BagError` for text that does not parse.
    """
    store = get_typestore(Stores.EMPTY)
    try:
        store.register(get_types_from_msg(msgdef, normalize_type(msgtype)))
    except (TypesysError, ValueError) as e:
        reason = " ".join(str(e).split())  # rosbags quotes the text over several lines
        raise BagError(f"message definition of {msgtype} does not parse ({reason})") from None
    try:
        store.get_msgdef(normalize_type(msgtype))  # builds the codec: every field's type must be defined
    except KeyError as e:
        raise BagError(f"message definition of {msgtype} does not define {e.args[0]}") from None
    return store


def decode_ros1(rawdata: bytes, msgtype: str, msgdef: str):
    """ROS 1 serialised bytes of ``msgtype`` (e.g. from rospy's ``AnyMsg._buff``) -> message object.

    ``msgdef``: the connection's full definition text (``_connection_header["message_definition"]``).
    Raises :class:`BagError` for bytes that do not decode as that type.
    """
    store = typestore_for(msgtype, msgdef)
    try:
        return store.deserialize_ros1(rawdata, normalize_type(msgtype))
    except Exception as e:  # rosbags raises struct / index / serde errors on short or foreign bytes
        raise BagError(f"{msgtype}: bytes do not decode with the given definition ({type(e).__name__}: {e})") \
            from None


def decode_cdr(rawdata: bytes, msgtype: str, msgdef: str):
    """ROS 2 CDR bytes of ``msgtype`` -> message object (see :func:`decode_ros1`)."""
    store = typestore_for(msgtype, msgdef)
    try:
        return store.deserialize_cdr(rawdata, normalize_type(msgtype))
    except Exception as e:
        raise BagError(f"{msgtype}: bytes do not decode with the given definition ({type(e).__name__}: {e})") \
            from None


def _field_names(store, msgtype: str) -> tuple[str, ...]:
    return tuple(name for name, _ in store.fielddefs[msgtype][1])


def grid_map_layout(store, msgtype: str = GRID_MAP, topic: str = "?") -> str:
    """``"ros1"`` or ``"ros2"``: which GridMap layout ``store`` defines for ``msgtype``.

    Raises :class:`BagError` (naming ``topic`` and the type) for a definition that is neither.
    """
    msgtype = normalize_type(msgtype)
    fields = _field_names(store, msgtype)
    info_type = dict(store.fielddefs[msgtype][1]).get("info", (None, None))[1]
    info = _field_names(store, info_type) if isinstance(info_type, str) and info_type in store.fielddefs else ()
    if fields == ROS2_GRID_MAP_FIELDS and info[:4] == _INFO_FIELDS:
        return "ros2"
    if fields == ROS1_GRID_MAP_FIELDS and info[:5] == ("header",) + _INFO_FIELDS:
        return "ros1"
    raise BagError(f"{topic}: unknown {msgtype} definition (fields {', '.join(fields)}; info: "
                   f"{', '.join(info) or '-'}): neither ROS 1's (header in info) nor ROS 2's (header at top)")


def check_grid_map_definition(msgtype: str, msgdef: str, topic: str = "?") -> str:
    """The layout (``"ros1"`` / ``"ros2"``) of a GridMap definition text, or :class:`BagError`."""
    return grid_map_layout(typestore_for(msgtype, msgdef), msgtype, topic)


def _stamp_ns(stamp) -> int:
    return int(stamp.sec) * 10**9 + int(stamp.nanosec)


def grid_map_from_message(msg, layer: str = ELEVATION_LAYER, epoch_ns: int = 0) -> ElevationMap:
    """A decoded ``grid_map_msgs/GridMap`` of either layout -> :class:`ElevationMap` of ``layer``.

    Heights ``[rows, cols]`` in metres, i along +x (:func:`taljax.bag.cdr.grid_to_heights`);
    ``time`` = header stamp - ``epoch_ns`` in seconds (subtracted in integer nanoseconds).
    Raises :class:`BagError` for a missing layer or an object that is neither layout.
    """
    info = getattr(msg, "info", None)
    header = getattr(msg, "header", None) or getattr(info, "header", None)
    if info is None or header is None:
        raise BagError(f"not a grid_map_msgs/GridMap message ({type(msg).__name__})")
    layers = list(msg.layers)
    if layer not in layers:
        raise BagError(f"grid map has no layer {layer!r} (layers: {layers})")
    arr = msg.data[layers.index(layer)]
    dims = arr.layout.dim
    rows = int(round(info.length_x / info.resolution))
    cols = int(round(info.length_y / info.resolution))
    column_major = not dims or dims[0].label != "row_index"
    h = grid_to_heights(np.asarray(arr.data, np.float32), rows, cols, column_major=column_major,
                        start_index=(msg.outer_start_index, msg.inner_start_index))
    p = info.pose.position
    return ElevationMap(h, float(info.resolution), (float(p.x), float(p.y)),
                        (_stamp_ns(header.stamp) - epoch_ns) * 1e-9, header.frame_id)


def odometry_from_message(msg, epoch_ns: int = 0):
    """A decoded ``nav_msgs/Odometry`` -> (t s since ``epoch_ns``, (position [3] m, quat wxyz [4],
    linear [3] m/s, angular [3] rad/s)), the twist in the child frame."""
    p, o = msg.pose.pose.position, msg.pose.pose.orientation
    lin, ang = msg.twist.twist.linear, msg.twist.twist.angular
    q = geometry.quat_wxyz_from_xyzw(np.array([o.x, o.y, o.z, o.w]))
    return ((_stamp_ns(msg.header.stamp) - epoch_ns) * 1e-9,
            (np.array([p.x, p.y, p.z]), q, np.array([lin.x, lin.y, lin.z]), np.array([ang.x, ang.y, ang.z])))


def twist_from_message(msg) -> tuple[float, float]:
    """A decoded ``geometry_msgs/Twist`` -> (throttle ``linear.x``, steering ``angular.z``)."""
    return float(msg.linear.x), float(msg.angular.z)
