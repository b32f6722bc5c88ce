"""ROS 1 bags and ROS 2 bag folders read with ``rosbags``, decoded from their own definitions.

Each connection's definition text is registered on its own (:func:`messages.typestore_for`),
so a ROS 1 GridMap (header in ``GridMapInfo``) and a ROS 2 one both decode; a bag without
definitions (Humble's sqlite3 storage stores none) is read with ROS 2 Humble's types.
"""

from __future__ import annotations

import json
from typing import Any, Iterator

from rosbags.interfaces import MessageDefinitionFormat

from taljax.bag import messages
from taljax.bag.common import ELEVATION_LAYER, ROLES, SIM_TOPICS, STAMP_EPOCH_NS, BagError, Topics
from taljax.bag.sources import BagSource


def _reader(src: BagSource):
    if src.format == "ros1":
        from rosbags.rosbag1 import Reader
    else:
        from rosbags.rosbag2 import Reader
    return Reader(src.path)


def open_reader(src: BagSource):
    """The open rosbags reader of ``src``; its errors as :class:`BagError` naming the bag."""
    reader = _reader(src)
    try:
        reader.open()
    except Exception as e:
        what = "ROS 1 bag" if src.format == "ros1" else "ROS 2 bag"
        raise BagError(f"{src.path}: not a readable {what} ({type(e).__name__}: {' '.join(str(e).split())})") \
            from None
    return reader


def connection_typestore(conn, ros1: bool):
    if conn.msgdef.format == MessageDefinitionFormat.MSG and conn.msgdef.data:
        return messages.typestore_for(conn.msgtype, conn.msgdef.data)
    return messages.ros1_typestore() if ros1 else messages.ros2_typestore()


def _decoder(conn, role: str, ros1: bool, layer: str, epoch: int):
    """``(log_time_ns, raw) -> (t, value)`` for one connection (values as :func:`taljax.bag.iter_bag`)."""
    store = connection_typestore(conn, ros1)
    if conn.msgtype not in store.fielddefs:
        raise BagError(f"{conn.topic}: no definition of {conn.msgtype} in the bag")
    deserialize = store.deserialize_ros1 if ros1 else store.deserialize_cdr
    typ = conn.msgtype
    if role == "odometry":
        return lambda ts, raw: messages.odometry_from_message(deserialize(raw, typ), epoch)
    if role == "command":
        return lambda ts, raw: ((ts - epoch) * 1e-9, messages.twist_from_message(deserialize(raw, typ)))
    if role in ("elevation_map", "terrain"):
        messages.grid_map_layout(store, typ, conn.topic)

        def grid_map(ts, raw):
            m = messages.grid_map_from_message(deserialize(raw, typ), layer, epoch)
            return m.time, m
        return grid_map
    return lambda ts, raw: ((ts - epoch) * 1e-9, json.loads(deserialize(raw, typ).data))


def iter_ros(src: BagSource, topics: Topics = SIM_TOPICS, layer: str = ELEVATION_LAYER) -> Iterator:
    """``(role, t, value)`` of a ROS 1 bag or ROS 2 folder in time order (see :func:`taljax.bag.iter_bag`)."""
    by_topic = {getattr(topics, r): r for r in ROLES}
    ros1 = src.format == "ros1"
    reader = open_reader(src)
    try:
        conns = [c for c in reader.connections if c.topic in by_topic]
        if not conns:   # rosbags reads every connection when given none: nothing of ours here
            return
        decoders = {c.id: (by_topic[c.topic], _decoder(c, by_topic[c.topic], ros1, layer, STAMP_EPOCH_NS))
                    for c in conns}
        for conn, ts, raw in reader.messages(connections=conns):
            role, decode = decoders[conn.id]
            yield (role, *decode(ts, raw))
    except BagError as e:
        raise BagError(f"{src.path}: {e}") from None
    except Exception as e:
        raise BagError(f"{src.path}: truncated or corrupt {src.format} bag "
                       f"({type(e).__name__}: {' '.join(str(e).split())})") from None
    finally:
        reader.close()


def ros_info(src: BagSource) -> dict[str, Any]:
    """Duration, start / end and per-topic type and count of a ROS 1 bag or ROS 2 folder."""
    reader = open_reader(src)
    try:
        encoding = "ros1" if src.format == "ros1" else "cdr"
        topics = [{"topic": name, "type": t.msgtype or "", "encoding": encoding, "count": int(t.msgcount)}
                  for name, t in sorted(reader.topics.items())]
        n = int(reader.message_count)
        start, end = (int(reader.start_time), int(reader.end_time)) if n else (0, 0)
    finally:
        reader.close()
    # rosbags' end_time is one past the last message (a half-open range)
    end = max(start, end - 1) if n else 0
    return {"messages": n, "start_ns": start, "end_ns": end, "duration_s": (end - start) * 1e-9, "topics": topics}
