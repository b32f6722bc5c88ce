"""Which bag a path is, and the bags a folder holds at any depth.

Formats (:data:`FORMATS`): ``mcap`` (a bare ``.mcap`` file, as the recorder writes),
``ros1`` (a ROS 1 ``.bag``, version 2.0), ``ros2-sqlite3`` and ``ros2-mcap`` (a ROS 2 bag
folder: ``metadata.yaml`` beside its storage files, read in the order it lists them; a
bare ``.db3`` is ``ros2-sqlite3`` of one file). A storage file inside a bag folder stands
for the folder, so a folder and its file given together are one bag.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import sqlite3

from taljax.bag.common import MCAP_MAGIC, BagError

FORMATS = ("mcap", "ros1", "ros2-sqlite3", "ros2-mcap")
BAG_SUFFIXES = (".bag", ".mcap", ".db3")
METADATA = "metadata.yaml"
ROS1_MAGIC = b"#ROSBAG V2.0\n"
SQLITE_MAGIC = b"SQLite format 3\x00"
_STORAGE = {"sqlite3": "ros2-sqlite3", "mcap": "ros2-mcap"}


@dataclasses.dataclass(frozen=True)
class BagSource:
    """One bag: ``path`` as given (file or folder), its ``format``, its storage ``files`` in order."""

    path: str
    format: str
    files: tuple[str, ...]

    @property
    def size_bytes(self) -> int:
        return sum(os.path.getsize(f) for f in self.files)

    def sha256(self) -> str:
        """Digest of the storage files' bytes in order (of the file itself for a one-file bag)."""
        h = hashlib.sha256()
        for p in self.files:
            with open(p, "rb") as f:
                for block in iter(lambda: f.read(1 << 20), b""):
                    h.update(block)
        return h.hexdigest()


def _folder_files(path: str) -> tuple[str, tuple[str, ...]]:
    """(format, storage files) from a ROS 2 bag folder's ``metadata.yaml``."""
    from ruamel.yaml import YAML, YAMLError

    meta = os.path.join(path, METADATA)
    try:
        with open(meta) as f:
            info = YAML(typ="safe").load(f)["rosbag2_bagfile_information"]
        storage, names = info["storage_identifier"], list(info["relative_file_paths"])
    except (OSError, YAMLError, KeyError, TypeError) as e:
        raise BagError(f"{meta}: not a ROS 2 bag's metadata ({type(e).__name__}: {e})".replace("\n", " ")) from None
    if storage not in _STORAGE:
        raise BagError(f"{meta}: storage {storage!r} is not one this reads (sqlite3, mcap)")
    files = tuple(os.path.join(path, os.path.basename(n)) for n in names)
    missing = [os.path.basename(f) for f in files if not os.path.isfile(f)]
    if missing or not files:
        raise BagError(f"{meta}: names storage files that are missing: {', '.join(missing) or 'none listed'}")
    return _STORAGE[storage], files


def _check_sqlite_bag(path: str) -> None:
    try:
        con = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
        try:
            tables = {r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type='table'")}
        finally:
            con.close()
    except sqlite3.Error as e:
        raise BagError(f"{path}: not a readable sqlite3 file ({e})") from None
    if not {"messages", "topics"} <= tables:
        raise BagError(f"{path}: a sqlite3 file but not a ROS 2 bag (no messages / topics tables; "
                       f"tables: {', '.join(sorted(tables)) or 'none'})")


def bag_folder(path: str) -> str | None:
    """The ROS 2 bag folder a storage file belongs to (its folder's metadata.yaml lists it), else None."""
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isfile(os.path.join(folder, METADATA)):
        return None
    try:
        _fmt, files = _folder_files(folder)
    except BagError:
        return None
    real = os.path.realpath(path)
    return folder if any(os.path.realpath(f) == real for f in files) else None


def open_source(path: str | os.PathLike) -> BagSource:
    """The bag at ``path`` (a file or a ROS 2 bag folder). Raises :class:`BagError` with the reason."""
    path = os.fspath(path)
    if os.path.isdir(path):
        if not os.path.isfile(os.path.join(path, METADATA)):
            raise BagError(f"{path}: a folder without {METADATA}, not a ROS 2 bag")
        fmt, files = _folder_files(path)
        return BagSource(path, fmt, files)
    if not os.path.isfile(path):
        raise BagError(f"{path}: no such file")
    with open(path, "rb") as f:
        head = f.read(16)
    if head.startswith(ROS1_MAGIC):
        return BagSource(path, "ros1", (path,))
    if head.startswith(MCAP_MAGIC):
        return BagSource(path, "mcap", (path,))
    if head.startswith(SQLITE_MAGIC):
        _check_sqlite_bag(path)
        return BagSource(path, "ros2-sqlite3", (path,))
    if path.endswith(".bag"):
        raise BagError(f"{path}: not a ROS 1 bag (no '#ROSBAG V2.0' header)")
    if path.endswith(".db3"):
        raise BagError(f"{path}: not a sqlite3 file")
    raise BagError(f"{path}: not an MCAP file (no MCAP magic at the start), nor a ROS 1 bag or sqlite3 file")


def find_bags(paths: list[str], unique: bool = True) -> list[str]:
    """Bag paths from files and folders: a folder that is a ROS 2 bag is one bag; any other folder
    is searched at every depth (sorted; a bag folder is not searched further). A storage file
    inside a bag folder stands for the folder; a bag named twice is listed once (first place)
    unless ``unique`` is False (the data-set builder reports such duplicates itself).
    Raises :class:`BagError` for a path that does not exist or a folder holding no bag."""
    out, seen = [], set()

    def add(p):
        key = os.path.realpath(p)
        if key not in seen or not unique:
            seen.add(key)
            out.append(p)

    for p in paths:
        p = os.fspath(p)
        if os.path.isfile(p):
            add(bag_folder(p) or p)
        elif os.path.isdir(p):
            found = _walk(p)
            if not found:
                raise BagError(f"{p}: no bags (.bag, .mcap, .db3 or ROS 2 bag folders) at any depth")
            for q in found:
                add(q)
        else:
            raise BagError(f"{p}: no such file or directory")
    return out


def _walk(root: str) -> list[str]:
    if os.path.isfile(os.path.join(root, METADATA)):
        return [root]
    found = []
    for d, dirs, files in os.walk(root):
        dirs[:] = sorted(x for x in dirs if not x.startswith("."))
        if d != root and os.path.isfile(os.path.join(d, METADATA)):
            found.append(d)
            dirs[:] = []
            continue
        found += [os.path.join(d, f) for f in sorted(files) if f.endswith(BAG_SUFFIXES) and not f.startswith(".")]
    return sorted(found)
