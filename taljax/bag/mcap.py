"""MCAP files: the recorder's writer and the fast reader (our numpy CDR decoders)."""

from __future__ import annotations

import json
import os
from typing import Any

from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from taljax.bag.cdr import (decode_grid_map, decode_odometry, decode_string, decode_twist, encode_grid_map,
                            encode_odometry, encode_string, encode_twist, message_definition)
from taljax.bag.common import (ELEVATION_LAYER, GRID_MAP, MCAP_MAGIC, ODOMETRY, ROLES, SIM_TOPICS, STAMP_EPOCH_NS,
                               STRING, TWIST, BagError, Topics)
from taljax.bag.messages import check_grid_map_definition, decode_cdr, grid_map_from_message
from taljax.terrain import ElevationMap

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


def is_mcap_file(path: str | os.PathLike) -> bool:
    """Whether ``path`` starts as an MCAP file does (what ``navigate --bags`` may overwrite)."""
    try:
        with open(path, "rb") as f:
            return f.read(len(MCAP_MAGIC)) == MCAP_MAGIC
    except OSError:
        return False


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


def iter_mcap(path: str | os.PathLike, topics: Topics = SIM_TOPICS, layer: str = ELEVATION_LAYER):
    """Stream a bag's messages in log-time order, decoded, one at a time.

    Yields ``(role, t, value)`` with ``t`` in seconds since :data:`STAMP_EPOCH_NS` (header
    stamps where the message has one, else log time) and ``value``:
    ``odometry`` -> (position [3], quat wxyz [4], linear [3], angular [3]);
    ``command`` -> (throttle, steering); ``elevation_map`` / ``terrain`` -> ElevationMap;
    ``events`` -> dict. Raises :class:`BagError` for a file that is not MCAP or is corrupt.
    """
    path = os.fspath(path)
    by_topic = {getattr(topics, r): r for r in ROLES}
    decoders = {}
    with open(path, "rb") as f:
        reader = _open_reader(f, path)
        try:
            for schema, channel, msg in reader.iter_messages(topics=list(by_topic), log_time_order=True):
                role = by_topic[channel.topic]
                if channel.id not in decoders:
                    decoders[channel.id] = _decoder(role, schema, channel.topic, layer)
                yield (role, *decoders[channel.id](msg))
        except BagError as e:
            raise BagError(f"{path}: {e}") from None
        except Exception as e:
            raise BagError(f"{path}: truncated or corrupt MCAP ({type(e).__name__}: {e})") from None


def _decoder(role: str, schema, topic: str, layer: str, epoch: int = STAMP_EPOCH_NS):
    """``msg -> (t, value)`` for one channel: our numpy CDR decoders, except for a GridMap schema
    of ROS 1's layout (decoded by rosbags from the schema text); any other GridMap is refused."""
    if role == "odometry":
        def odometry(msg):
            t, p, q, lin, ang, _frame, _child = decode_odometry(msg.data, epoch)
            return t, (p, q, lin, ang)
        return odometry
    if role == "command":
        def command(msg):
            lin, ang = decode_twist(msg.data)
            return (msg.log_time - epoch) * 1e-9, (float(lin[0]), float(ang[2]))
        return command
    if role in ("elevation_map", "terrain"):
        # A ros2msg schema says which layout; without one (or as IDL) it is ROS 2's, as the type name says.
        msg_text = schema is not None and schema.encoding == "ros2msg" and schema.data
        name, text = (schema.name, schema.data.decode()) if msg_text else (GRID_MAP, "")
        layout = check_grid_map_definition(name, text, topic) if text else "ros2"
        if layout == "ros2":
            def grid_map(msg):
                m = decode_grid_map(msg.data, layer, epoch)
                return m.time, m
        else:
            def grid_map(msg):
                m = grid_map_from_message(decode_cdr(msg.data, name, text), layer, epoch)
                return m.time, m
        return grid_map

    def event(msg):
        return (msg.log_time - epoch) * 1e-9, json.loads(decode_string(msg.data))
    return event


def mcap_metadata(path: str | os.PathLike) -> dict:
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


def mcap_info(path: str | os.PathLike) -> dict[str, Any]:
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


