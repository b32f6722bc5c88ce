"""A ROS 1 bag or a ROS 2 sqlite3 bag -> a ROS 2 MCAP bag with the same messages in ROS 2 types.

Every message is decoded with the source's own definitions and moved field by field into
ROS 2 Humble's type of the same name (``rosbags``' migration: ROS 1's ``Header.seq`` is
dropped, durations and times keep their values); ROS 1's GridMap also takes its header
from ``info.header`` to the top level. Types Humble lacks keep the source's definition.
Output: ``OUT.mcap`` (a bare MCAP file, what ``taljax view --bag`` and ``ros2 bag`` read)
or a ROS 2 bag folder (``metadata.yaml`` + one ``.mcap``), written under a temporary name
and renamed when complete.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import tempfile

from rosbags.typesys import Stores, get_typestore

from taljax.bag import messages
from taljax.bag.common import GRID_MAP, BagError
from taljax.bag.ros import connection_typestore, open_reader
from taljax.bag.sources import open_source


def _target_store(conns, ros1: bool):
    """Humble's types + ROS 2 GridMap, plus any source type Humble does not define."""
    dst = get_typestore(Stores.ROS2_HUMBLE)
    dst.register({k: v for k, v in messages.ros2_typestore().fielddefs.items() if k.startswith("grid_map_msgs/")})
    extra = {}
    for conn in conns:
        for name, fields in connection_typestore(conn, ros1).fielddefs.items():
            if name not in dst.fielddefs:
                extra[name] = fields
    dst.register(extra)
    return dst


def _migrate(src, dst, typ: str, msg, layout: str | None, cache: dict):
    from rosbags.convert.converter import migrate_message

    out = migrate_message(src, dst, typ, typ, cache, msg)
    if layout == "ros1":  # the header moves from info to the top
        header = migrate_message(src, dst, "std_msgs/msg/Header", "std_msgs/msg/Header", cache, msg.info.header)
        out = dataclasses.replace(out, header=header)
    return out


def _check_out(out: str, overwrite: bool) -> None:
    if not os.path.lexists(out):
        return
    is_bag = (os.path.isfile(out) and out.endswith(".mcap")) or os.path.isfile(os.path.join(out, "metadata.yaml"))
    if not overwrite:
        raise BagError(f"{out} already exists (use --overwrite to replace it)")
    if os.path.islink(out) or not is_bag:
        raise BagError(f"{out} is not an MCAP file or ROS 2 bag folder; --overwrite replaces only a bag")


def convert(src_path: str, out: str, overwrite: bool = False, progress=None) -> dict:
    """Convert ``src_path`` (ROS 1 ``.bag`` or ROS 2 sqlite3 bag) to ROS 2 MCAP at ``out``.

    Returns ``{"in", "out", "format", "messages", "topics"}``. Raises :class:`BagError` for
    an unreadable input, an input already in MCAP, or an ``out`` in the way; nothing is left
    at ``out`` on failure. ``progress(n)`` is called every 1000 messages.
    """
    from rosbags.rosbag2 import StoragePlugin, Writer

    src = open_source(src_path)
    if src.format in ("mcap", "ros2-mcap"):
        raise BagError(f"{src_path}: already a {src.format} bag; convert reads ROS 1 and sqlite3 bags")
    out = os.path.abspath(out)
    if os.path.realpath(out) in {os.path.realpath(f) for f in (src.path, *src.files)}:
        raise BagError(f"{out} is the input; write the converted bag elsewhere")
    _check_out(out, overwrite)
    bare = out.endswith(".mcap")
    name = os.path.splitext(os.path.basename(out))[0] if bare else os.path.basename(out)
    tmp = tempfile.mkdtemp(prefix="." + os.path.basename(out) + ".partial-", dir=os.path.dirname(out))
    ros1 = src.format == "ros1"
    reader = open_reader(src)
    n = 0
    try:
        conns = list(reader.connections)
        dst = _target_store(conns, ros1)
        cache: dict = {}
        with Writer(os.path.join(tmp, name), version=8, storage_plugin=StoragePlugin.MCAP) as w:
            plan = {}
            for conn in conns:
                s = connection_typestore(conn, ros1)
                layout = messages.grid_map_layout(s, GRID_MAP, conn.topic) if conn.msgtype == GRID_MAP else None
                plan[conn.id] = (s, layout, w.add_connection(conn.topic, conn.msgtype, typestore=dst))
            for conn, ts, raw in reader.messages():
                s, layout, wc = plan[conn.id]
                msg = s.deserialize_ros1(raw, conn.msgtype) if ros1 else s.deserialize_cdr(raw, conn.msgtype)
                w.write(wc, ts, dst.serialize_cdr(_migrate(s, dst, conn.msgtype, msg, layout, cache), conn.msgtype))
                n += 1
                if progress is not None and n % 1000 == 0:
                    progress(n)
        topics = sorted({c.topic for c in conns})
        reader.close()
        reader = None
        _publish(os.path.join(tmp, name), out, bare, overwrite)
    except BagError:
        raise
    except Exception as e:
        raise BagError(f"{src_path}: conversion failed ({type(e).__name__}: {' '.join(str(e).split())})") from None
    finally:
        if reader is not None:
            reader.close()
        shutil.rmtree(tmp, ignore_errors=True)
    return {"in": os.path.abspath(src_path), "out": out, "format": "mcap" if bare else "ros2-mcap",
            "from_format": src.format, "messages": n, "topics": topics}


def _publish(folder: str, out: str, bare: bool, overwrite: bool) -> None:
    """The finished folder (or its one .mcap file) into place at ``out``."""
    what = os.path.join(folder, os.path.basename(folder) + ".mcap") if bare else folder
    if overwrite and os.path.lexists(out):
        if os.path.isdir(out):
            shutil.rmtree(out)
        else:
            os.unlink(out)
    os.replace(what, out)
