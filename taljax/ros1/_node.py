"""Starting a ROS 1 node: the master check (a clear error instead of rospy's endless retry)
and the parameters shared by both nodes."""

from __future__ import annotations

import os
import socket
import warnings

MASTER_TIMEOUT_S = 3.0   # s: a master on the robot's network answers in milliseconds


class RosError(RuntimeError):
    """A node that cannot start or run, with the reason (one line)."""


def master_uri() -> str:
    return os.environ.get("ROS_MASTER_URI", "http://localhost:11311")


def check_master(timeout: float = MASTER_TIMEOUT_S) -> None:
    """Raise :class:`RosError` unless the master at ``ROS_MASTER_URI`` answers within ``timeout`` s."""
    import rosgraph

    old = socket.getdefaulttimeout()
    socket.setdefaulttimeout(timeout)
    try:
        rosgraph.Master("/taljax_check").getPid()
    except Exception as e:  # refused, unresolvable, timed out, not a master: all the same to the user
        raise RosError(f"ROS master at {master_uri()} is not reachable ({type(e).__name__}: {e}); "
                       "start roscore or set ROS_MASTER_URI") from None
    finally:
        socket.setdefaulttimeout(old)


def init_node(rospy, name: str, argv=None) -> None:
    """``rospy.init_node`` without rospy's signal handlers: SIGINT / SIGTERM stay with
    :mod:`taljax._interrupt` (a ``KeyboardInterrupt`` in the loop, which then stops cleanly);
    ``rosnode kill`` still reaches rospy's shutdown hooks."""
    check_master()
    rospy.init_node(name, anonymous=False, disable_signals=True, argv=argv)


def publisher(rospy, topic: str, data_class, queue_size: int | None, latch: bool = False):
    """A publisher; ``queue_size=None`` publishes synchronously (the command publisher: a
    final zero command must leave before the node's connections close), without rospy's
    warning that suggests a queue."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SyntaxWarning)
        return rospy.Publisher(topic, data_class, queue_size=queue_size, latch=latch)
