"""A known drive written by ``rosbags`` (not by taljax) as a ROS 1 bag or a ROS 2 bag folder.

Used by the tests (tests/test_bag_formats.py), benchmarks/bag_read_speed.py and
experiments/bag_formats.py. Messages are built as ``rosbags`` objects with grid_map's
layout written out here by hand (cell (0, 0) at the (+x, +y) corner, rows toward -x,
columns toward -y, column-major), independently of taljax's codec.

The drive: a circle of radius ``R`` at ``V`` m/s over :func:`terrain_height` (a ramp with
a bump), odometry at ``odom_hz``, commands at ``cmd_hz`` (throttle 0.001 k, steering -0.5),
robot-centric maps at ``map_hz`` sampled from the terrain at their cell centres.
"""

from __future__ import annotations

import dataclasses
import math
import os
import shutil

import numpy as np

R, V = 0.5, 0.3
EPOCH_NS = 1_600_000_000 * 10**9   # a 2020 stamp, as the Verti-Wheelers bags carry
TOPICS = {"odometry": "/dlio/odom_node/odom", "elevation_map": "/elevation_mapping/elevation_map_raw",
          "command": "/cmd_vel"}
ODOMETRY, GRID_MAP, TWIST = "nav_msgs/msg/Odometry", "grid_map_msgs/msg/GridMap", "geometry_msgs/msg/Twist"


def terrain_height(x, y):
    """The known terrain, metres: a 10 degree ramp along +x and a smooth bump."""
    return math.tan(math.radians(10)) * np.asarray(x) + 0.05 * np.sin(2.0 * np.asarray(x)) * np.cos(1.5 * np.asarray(y))


def circle(t):
    """(x, y, yaw) on the circle at time ``t`` s."""
    th = V / R * t
    return R * math.cos(th), R * math.sin(th), th + math.pi / 2


@dataclasses.dataclass(frozen=True)
class Drive:
    duration: float = 12.0
    odom_hz: float = 50.0
    cmd_hz: float = 20.0
    map_hz: float = 5.0
    map_cells: int = 360
    map_resolution: float = 0.008

    def events(self):
        """``(log_ns, role, t)`` in time order; t in seconds from the drive's start."""
        ev = [(round((0.013 + k / self.odom_hz) * 1e9), "odometry") for k in range(int(self.duration * self.odom_hz))]
        ev += [(round((0.05 + k / self.cmd_hz) * 1e9), "command") for k in range(int(self.duration * self.cmd_hz))]
        ev += [(round((0.07 + k / self.map_hz) * 1e9), "elevation_map") for k in range(int(self.duration * self.map_hz))]
        return [(EPOCH_NS + ns, role, ns * 1e-9) for ns, role in sorted(ev, key=lambda e: (e[0], e[1]))]

    def map_heights(self, cx, cy):
        n, res = self.map_cells, self.map_resolution
        off = (np.arange(n) - (n - 1) / 2) * res
        x, y = np.meshgrid(cx + off, cy + off, indexing="ij")
        return terrain_height(x, y).astype(np.float32)


# ---------------------------------------------------------------------------------------
# Messages as rosbags objects

def _time(store, t_ns):
    return store.types["builtin_interfaces/msg/Time"](sec=t_ns // 10**9, nanosec=t_ns % 10**9)


def header(store, t_ns, frame_id="odom", seq=0):
    """std_msgs/Header of either ROS (ROS 1's has ``seq``)."""
    kw = {"seq": seq} if "seq" in dict(store.fielddefs["std_msgs/msg/Header"][1]) else {}
    return store.types["std_msgs/msg/Header"](stamp=_time(store, t_ns), frame_id=frame_id, **kw)


def pose(store, xyz, quat_xyzw=(0.0, 0.0, 0.0, 1.0)):
    T = store.types
    return T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](*map(float, xyz)),
                                       orientation=T["geometry_msgs/msg/Quaternion"](*map(float, quat_xyzw)))


def twist(store, lin, ang):
    V3 = store.types["geometry_msgs/msg/Vector3"]
    return store.types["geometry_msgs/msg/Twist"](linear=V3(*map(float, lin)), angular=V3(*map(float, ang)))


def odometry(store, t_ns, xyz, quat_xyzw, lin, ang, seq=0):
    T = store.types
    cov = np.zeros(36)
    return T["nav_msgs/msg/Odometry"](
        header=header(store, t_ns, "odom", seq), child_frame_id="base_link",
        pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose(store, xyz, quat_xyzw), covariance=cov),
        twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=twist(store, lin, ang), covariance=cov))


def grid_map(store, t_ns, heights, resolution, center, layer="elevation", row_major=False, seq=0):
    """grid_map_msgs/GridMap in the store's layout (ROS 1: header inside info) from ``heights[i, j]``
    (i along +x)."""
    T = store.types
    m = np.asarray(heights, np.float32)[::-1, ::-1]
    rows, cols = m.shape
    Dim = T["std_msgs/msg/MultiArrayDimension"]
    dims = ([Dim("row_index", rows, rows * cols), Dim("column_index", cols, cols)] if row_major
            else [Dim("column_index", cols, rows * cols), Dim("row_index", rows, rows)])
    arr = T["std_msgs/msg/Float32MultiArray"](layout=T["std_msgs/msg/MultiArrayLayout"](dim=dims, data_offset=0),
                                              data=m.ravel(order="C" if row_major else "F"))
    hdr = header(store, t_ns, "odom", seq)
    # Header where the store's definition has one: ROS 1 in info, ROS 2 at the top (a
    # definition with neither gets none).
    info = _make(store, "grid_map_msgs/msg/GridMapInfo", header=hdr, resolution=float(resolution),
                 length_x=rows * resolution, length_y=cols * resolution, pose=pose(store, (*center, 0.0)))
    return _make(store, GRID_MAP, header=hdr, info=info, layers=[layer], basic_layers=[], data=[arr],
                 outer_start_index=0, inner_start_index=0)


def _make(store, typ, **kw):
    fields = [name for name, _ in store.fielddefs[typ][1]]
    return store.types[typ](**{k: v for k, v in kw.items() if k in fields})


def drive_messages(drive: Drive, store):
    """``(role, log_ns, message)`` of the drive in time order, as ``store``'s types."""
    omega = V / R
    for k, (ns, role, t) in enumerate(drive.events()):
        x, y, yaw = circle(t)
        if role == "odometry":
            z = float(terrain_height(x, y)) + 0.06
            q = (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))
            yield role, ns, odometry(store, ns, (x, y, z), q, (V, 0, 0), (0, 0, omega), seq=k)
        elif role == "command":
            j = round((t - 0.05) * drive.cmd_hz)
            yield role, ns, twist(store, (0.001 * j, 0, 0), (0, 0, -0.5))
        else:
            yield role, ns, grid_map(store, ns, drive.map_heights(x, y), drive.map_resolution, (x, y), seq=k)


_TYPES = {"odometry": ODOMETRY, "elevation_map": GRID_MAP, "command": TWIST}


# ---------------------------------------------------------------------------------------
# Writers

def write_ros1(path, drive: Drive, compression: str | None = None, topics=TOPICS, store=None, roles=tuple(_TYPES)):
    """A ROS 1 bag with chunk ``compression`` None, "bz2" or "lz4" (rosbags' writer), of ``roles``'
    topics; ``store``: the types (and so the definitions) to write (ROS Noetic's by default)."""
    from rosbags.rosbag1 import Writer

    from taljax.bag.messages import ros1_typestore
    store = store or ros1_typestore()
    w = Writer(path)
    if compression:
        w.set_compression(Writer.CompressionFormat[compression.upper()])
    with w:
        conns = {role: w.add_connection(topics[role], _TYPES[role], typestore=store) for role in roles}
        for role, ns, msg in drive_messages(drive, store):
            if role in conns:
                w.write(conns[role], ns, store.serialize_ros1(msg, _TYPES[role]))
    return path


def write_ros2(path, drive: Drive, storage: str = "sqlite3", split: int = 1, topics=TOPICS, store=None):
    """A ROS 2 bag folder (rosbags' writer, ``storage`` "sqlite3" or "mcap"), in ``split`` files.

    rosbags writes one storage file per bag, so a split bag is written as ``split`` bags of
    consecutive parts of the drive whose files are then gathered in one folder under one
    ``metadata.yaml`` listing them in order (as ``ros2 bag record --max-bag-duration`` does).
    """
    from rosbags.rosbag2 import StoragePlugin, Writer

    from taljax.bag.messages import ros2_typestore
    store = store or ros2_typestore()
    n = len(drive.events())
    parts = np.array_split(np.arange(n), split)
    dirs = [path if split == 1 else f"{path}.part{i}" for i in range(split)]
    msgs = drive_messages(drive, store)   # a generator: a 5-minute drive's maps need not fit in memory
    for d, idx in zip(dirs, parts):
        with Writer(d, version=9, storage_plugin=StoragePlugin[storage.upper()]) as w:
            conns = {role: w.add_connection(topics[role], typ, typestore=store) for role, typ in _TYPES.items()}
            for _ in idx:
                role, ns, msg = next(msgs)
                w.write(conns[role], ns, store.serialize_cdr(msg, _TYPES[role]))
    if split > 1:
        _gather(path, dirs)
    return path


def _gather(path, dirs):
    """Move the parts' storage files into ``path`` under one metadata.yaml."""
    from ruamel.yaml import YAML

    yaml = YAML(typ="safe")
    metas = [yaml.load(open(os.path.join(d, "metadata.yaml")))["rosbag2_bagfile_information"] for d in dirs]
    os.makedirs(path)
    names = []
    for i, (d, m) in enumerate(zip(dirs, metas)):
        (src,) = m["relative_file_paths"]
        name = f"{os.path.basename(path)}_{i}{os.path.splitext(src)[1]}"
        shutil.move(os.path.join(d, src), os.path.join(path, name))
        names.append(name)
        shutil.rmtree(d)
    meta = metas[0]
    start = min(m["starting_time"]["nanoseconds_since_epoch"] for m in metas)
    end = max(m["starting_time"]["nanoseconds_since_epoch"] + m["duration"]["nanoseconds"] for m in metas)
    meta["relative_file_paths"] = names
    meta["starting_time"]["nanoseconds_since_epoch"] = start
    meta["duration"]["nanoseconds"] = end - start
    meta["message_count"] = sum(m["message_count"] for m in metas)
    for k, t in enumerate(meta["topics_with_message_count"]):
        t["message_count"] = sum(m["topics_with_message_count"][k]["message_count"] for m in metas)
    meta["files"] = [{**f, "path": n} for m, n in zip(metas, names) for f in m.get("files", [])]
    with open(os.path.join(path, "metadata.yaml"), "w") as f:
        YAML().dump({"rosbag2_bagfile_information": meta}, f)
