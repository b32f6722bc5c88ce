"""Messages built as ``rosbags`` objects (independently of taljax's codec), for fixture bags.

grid_map's layout written out here by hand: cell (0, 0) at the (+x, +y) corner, rows
toward -x, columns toward -y, column-major storage by default.
"""

import numpy as np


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


def vector3(store, v):
    return store.types["geometry_msgs/msg/Vector3"](*map(float, v))


def twist(store, lin, ang):
    return store.types["geometry_msgs/msg/Twist"](linear=vector3(store, lin), angular=vector3(store, ang))


def odometry(store, t_ns, xyz, quat_xyzw, lin, ang, seq=0):
    T = store.types
    cov = np.zeros(36)
    return T["nav_msgs/msg/Odometry"](
        header=header(store, t_ns, "odom", seq), child_frame_id="base_link",
        pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose(store, xyz, quat_xyzw), covariance=cov),
        twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=twist(store, lin, ang), covariance=cov))


def grid_map(store, t_ns, heights, resolution, center, layer="elevation", row_major=False, seq=0):
    """grid_map_msgs/GridMap of the store's layout (ROS 1: header inside info) from ``heights[i, j]``
    (i along +x)."""
    T = store.types
    m = np.asarray(heights, np.float32)[::-1, ::-1]
    rows, cols = m.shape
    Dim = T["std_msgs/msg/MultiArrayDimension"]
    dims = ([Dim("row_index", rows, rows * cols), Dim("column_index", cols, cols)] if row_major
            else [Dim("column_index", cols, rows * cols), Dim("row_index", rows, rows)])
    arr = T["std_msgs/msg/Float32MultiArray"](layout=T["std_msgs/msg/MultiArrayLayout"](dim=dims, data_offset=0),
                                              data=m.ravel(order="C" if row_major else "F"))
    ros1 = "header" in dict(store.fielddefs["grid_map_msgs/msg/GridMapInfo"][1])
    info_kw = {"header": header(store, t_ns, "odom", seq)} if ros1 else {}
    info = T["grid_map_msgs/msg/GridMapInfo"](resolution=float(resolution), length_x=rows * resolution,
                                              length_y=cols * resolution, pose=pose(store, (*center, 0.0)), **info_kw)
    top_kw = {} if ros1 else {"header": header(store, t_ns, "odom")}
    return T["grid_map_msgs/msg/GridMap"](info=info, layers=[layer], basic_layers=[], data=[arr],
                                          outer_start_index=0, inner_start_index=0, **top_kw)
