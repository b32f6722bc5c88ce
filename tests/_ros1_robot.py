"""A scripted ROS 1 robot for the drive node's bad-input test (run as a script, against the
master in ROS_MASTER_URI): it publishes odometry and maps on the simulator's topics in
phases (odometry but no map yet, good data, a map of an unknown GridMap definition, good
again with a finer map, odometry stopped, a NaN pose), records every /cmd_vel it receives with the phase it came in, then shuts the
drive node down as ``rosnode kill`` does and records what comes after.

Usage: python _ros1_robot.py OUT.json PHASE_SECONDS
"""

import json
import sys
import threading
import time

import numpy as np

from taljax.ros1 import import_rospy

rospy = import_rospy()

from geometry_msgs.msg import Twist  # noqa: E402
from nav_msgs.msg import Odometry  # noqa: E402

from taljax.ros1 import messages as M  # noqa: E402
from taljax.ros1._node import publisher  # noqa: E402
from taljax.terrain import ElevationMap  # noqa: E402

# A GridMap whose fields are neither layout's (no info, resolution at the top): the node
# must refuse it by its definition, whatever its md5sum.
UNKNOWN_DEFINITION = "float64 resolution\nstring[] layers\nfloat32[] data\n"
PHASES = ("no_map", "good", "unknown_map", "good_again", "odometry_stopped", "nan_pose")


def main(out: str, phase_s: float) -> None:
    rospy.init_node("scripted_robot", disable_signals=True)
    odom_pub = publisher(rospy, "/odom", Odometry, queue_size=10)
    map_pub = publisher(rospy, "/elevation_map", M.grid_map_class(), queue_size=2)
    bad_cls = M._generated(M.GRID_MAP_TYPE, UNKNOWN_DEFINITION)[M.GRID_MAP_TYPE]
    bad_pub = None
    got, lock, phase = [], threading.Lock(), ["startup"]

    def on_cmd(msg):
        with lock:
            got.append((time.monotonic(), phase[0], msg.linear.x, msg.angular.z))

    rospy.Subscriber("/cmd_vel", Twist, on_cmd, queue_size=100)
    heights = np.zeros((64, 64), np.float32)
    heights[:8] = np.nan                                    # unknown cells, filled by the planner
    emap = ElevationMap(heights, 0.045, (0.0, 0.0))
    # After the bad maps, a finer one (twice the cells, half their size): averaged down.
    fine = ElevationMap(np.repeat(np.repeat(heights, 2, 0), 2, 1), 0.0225, (0.0, 0.0))
    quat = np.array([1.0, 0.0, 0.0, 0.0])
    t0 = time.monotonic()
    while not got and time.monotonic() - t0 < 120:          # the node is up once it commands
        odom_pub.publish(M.odometry(rospy.Time.now(), np.zeros(6), quat, np.zeros(3), np.zeros(3)))
        time.sleep(0.02)
    for name in PHASES:
        with lock:
            phase[0] = name
        if name == "unknown_map":
            map_pub.unregister()                             # one publisher per topic and type
            bad_pub = publisher(rospy, "/elevation_map", bad_cls, queue_size=2)
        if name == "good_again":
            bad_pub.unregister()
            map_pub = publisher(rospy, "/elevation_map", M.grid_map_class(), queue_size=2)
        end, k = time.monotonic() + phase_s, 0
        while time.monotonic() < end:
            pose = np.full(6, np.nan) if name == "nan_pose" else np.zeros(6)
            if name != "odometry_stopped":
                odom_pub.publish(M.odometry(rospy.Time.now(), pose, quat, np.zeros(3), np.zeros(3)))
            if k % 10 == 0 and name != "no_map":
                if name == "unknown_map":
                    bad_pub.publish(bad_cls(resolution=0.045, layers=["elevation"], data=[0.0] * 16))
                else:
                    map_pub.publish(M.grid_map(fine if name == "good_again" else emap, rospy.Time.now(), k))
            k += 1
            time.sleep(0.02)
    with lock:
        phase[0] = "killed"
    import rosnode

    killed = rosnode.kill_nodes(["/taljax_drive"])
    time.sleep(1.5)
    if rospy.has_param("/taljax_drive/goal"):      # set by the node's _goal:= (the master outlives it)
        rospy.delete_param("/taljax_drive/goal")
    with lock:
        rec = {"killed": killed[0], "commands": [(t - t0, p, u, s) for t, p, u, s in got]}
    with open(out, "w") as f:
        json.dump(rec, f)
    rospy.signal_shutdown("done")


if __name__ == "__main__":
    main(sys.argv[1], float(sys.argv[2]))
