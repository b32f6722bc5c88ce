"""Names shared by every bag format: topics, message types, the stamp epoch, the error."""

from __future__ import annotations

import dataclasses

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


class BagError(ValueError):
    """A file that is not a readable bag, or a bag without what was asked for."""



ROLES = ("odometry", "elevation_map", "command", "terrain", "events")
ROLE_TYPES = {"odometry": ODOMETRY, "elevation_map": GRID_MAP, "command": TWIST, "terrain": GRID_MAP,
              "events": STRING}
