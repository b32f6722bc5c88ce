"""Names shared by every bag format: topics, message types, the stamp epoch, the error;
what the commands that write a bag or a data set say of a write the file system refused."""

from __future__ import annotations

import dataclasses
import os

ODOMETRY, GRID_MAP, TWIST, STRING = ("nav_msgs/msg/Odometry", "grid_map_msgs/msg/GridMap",
                                     "geometry_msgs/msg/Twist", "std_msgs/msg/String")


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
MCAP_MAGIC = b"\x89MCAP0\r\n"           # an MCAP file's first (and last) bytes


class BagError(ValueError):
    """A file that is not a readable bag, or a bag without what was asked for."""



ROLES = ("odometry", "elevation_map", "command", "terrain", "events")
ROLE_TYPES = {"odometry": ODOMETRY, "elevation_map": GRID_MAP, "command": TWIST, "terrain": GRID_MAP,
              "events": STRING}


# ---------------------------------------------------------------------------------------
# Where an output may be written

def parent_problem(path: str, flag: str) -> str | None:
    """Why output ``path`` (a file or a folder, made with its missing parent folders, as every
    ``--out`` is) cannot be created there, in one line, or None: its nearest existing
    ancestor is not a folder, is on a read-only file system, or is not writable."""
    d = os.path.dirname(os.path.abspath(path))
    while not os.path.lexists(d):
        d = os.path.dirname(d)
    if not os.path.isdir(d):
        return f"{flag} {path}: {d} is not a folder"
    try:
        read_only = bool(os.statvfs(d).f_flag & os.ST_RDONLY)
    except OSError:
        read_only = False
    if read_only:
        return f"{flag} {path}: {d} is on a read-only file system"
    if not os.access(d, os.W_OK | os.X_OK):
        return f"{flag} {path}: {d} is not writable"
    return None


def write_failure(e: OSError) -> OSError | None:
    """The OSError behind ``e`` (``e`` itself, or what it was raised from: rosbags wraps some),
    or None."""
    seen = set()
    while e is not None and id(e) not in seen:
        if isinstance(e, OSError):
            return e
        seen.add(id(e))
        e = e.__cause__ or e.__context__
    return None
