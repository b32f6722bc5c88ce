"""A ROS 1 bag or a ROS 2 sqlite3 bag -> a ROS 2 MCAP bag with the same messages in ROS 2 types.

Every message is decoded with the source's own definitions and moved field by field into
ROS 2 Humble's type of the same name (``rosbags``' migration: ROS 1's ``Header.seq`` is
dropped, durations and times keep their values); ROS 1's GridMap also takes its header
from ``info.header`` to the top level. Types Humble lacks keep the source's definition.
Output: ``OUT.mcap`` (a bare MCAP file, what ``taljax view --bag`` and ``ros2 bag`` read)
or a ROS 2 bag folder (``metadata.yaml`` + one ``.mcap``), written under a temporary name
and renamed when complete, one conversion at a time per OUT (its lock); missing parent
folders are made. Any error or interrupt leaves no temporary folder and an old OUT as it was.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import tempfile

from rosbags.typesys import Stores, get_typestore

from taljax import _interrupt
from taljax.bag import messages
from taljax.bag.common import GRID_MAP, BagError, parent_problem, write_failure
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

    Returns ``{"in", "out", "format", "messages", "topics"}``. Raises :class:`BagError` (one
    line) for an unreadable input, an input already in MCAP, an ``out`` in the way, another
    process writing the same ``out`` (its lock, :func:`taljax._fs.exclusive`, held from
    before ``out`` is checked until it is in place), or a write the file system refuses
    (full, read-only, a folder gone): ``out`` appears only complete, an old one (with
    ``overwrite``) stays as it was until then, and no temporary folder is left on any error
    or interrupt. Missing parent folders of ``out`` are made (as every ``--out``), and
    removed again if the conversion fails. ``progress(n)`` is called every 1000 messages.
    """
    from taljax import _fs

    src = open_source(src_path)
    if src.format in ("mcap", "ros2-mcap"):
        raise BagError(f"{src_path}: already a {src.format} bag; convert reads ROS 1 and sqlite3 bags")
    out = os.path.abspath(out)
    if os.path.realpath(out) in {os.path.realpath(f) for f in (src.path, *src.files)}:
        raise BagError(f"{out} is the input; write the converted bag elsewhere")
    existed = os.path.lexists(out)
    problem = None if existed else parent_problem(out, "OUT")
    if problem:
        raise BagError(problem)
    try:
        with _fs.exclusive(out, "OUT"):
            return _convert(src, src_path, out, overwrite, progress)
    except _fs.OutputBusy as e:
        raise BagError(str(e)) from None
    except OSError as e:     # making the parent folders or the lock file
        raise BagError(_write_error(out, e, existed)) from None


def _write_error(out: str, e: OSError, existed: bool) -> str:
    """One line for a write the file system refused: where, why, and what was kept."""
    name = os.path.abspath(os.fspath(e.filename)) if e.filename else None
    partial = "." + os.path.basename(out) + ".partial-"
    if name and partial in name:      # the temporary folder or a file in it: gone, so not named
        name = None
    where = f" ({name})" if name and name != out else ""
    kept = f"{out} is as it was" if existed else "nothing written"
    return f"cannot write {out}: {e.strerror or e}{where}; {kept}, no partial bag left"


def _convert(src, src_path: str, out: str, overwrite: bool, progress) -> dict:
    from rosbags.rosbag2 import StoragePlugin, Writer

    _check_out(out, overwrite)
    existed = os.path.lexists(out)
    bare = out.endswith(".mcap")
    name = os.path.splitext(os.path.basename(out))[0] if bare else os.path.basename(out)
    try:
        tmp = tempfile.mkdtemp(prefix="." + os.path.basename(out) + ".partial-", dir=os.path.dirname(out))
    except OSError as e:
        raise BagError(_write_error(out, e, existed)) from None
    ros1 = src.format == "ros1"
    reader = None
    n = 0
    try:
        reader = open_reader(src)    # in here: a corrupt input leaves no temporary folder either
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
        _interrupt.check()  # an interrupt a callback swallowed must not commit the conversion
        _publish(os.path.join(tmp, name), out, bare, tmp)
    except BagError:
        raise
    except Exception as e:
        os_error = write_failure(e)
        if os_error is not None and not _is_input(os_error, src):
            raise BagError(_write_error(out, os_error, existed)) from None
        raise BagError(f"{src_path}: conversion failed ({type(e).__name__}: {' '.join(str(e).split())})") from None
    finally:
        if reader is not None:
            reader.close()
        shutil.rmtree(tmp, ignore_errors=True)
    return {"in": os.path.abspath(src_path), "out": out, "format": "mcap" if bare else "ros2-mcap",
            "from_format": src.format, "messages": n, "topics": topics}


def _is_input(e: OSError, src) -> bool:
    """Whether ``e`` is about reading the input (it names one of the input's files)."""
    return bool(e.filename) and os.path.realpath(os.fspath(e.filename)) in {
        os.path.realpath(f) for f in (src.path, *src.files)}


def _publish(folder: str, out: str, bare: bool, tmp: str) -> None:
    """The finished folder (or its one .mcap file) into place at ``out``. A file replaces a file
    in one rename; a folder in the way is first moved into ``tmp`` (removed with it by the
    caller), and put back if the rename fails or is interrupted."""
    what = os.path.join(folder, os.path.basename(folder) + ".mcap") if bare else folder
    old = os.path.join(tmp, ".old")
    moved = False
    try:
        if os.path.isdir(out) and not os.path.islink(out):
            os.replace(out, old)
            moved = True
        os.replace(what, out)
    except BaseException:
        if moved:
            os.replace(old, out)
        raise
