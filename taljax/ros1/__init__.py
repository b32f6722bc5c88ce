"""TAL-MPPI on a ROS 1 (Noetic-generation) robot, and the simulator as one.

* :mod:`taljax.ros1.drive`: ``taljax ros1 drive``, the planner node: map and odometry in,
  ``/cmd_vel`` out, at a fixed rate, with the safety rules of :mod:`taljax.ros1.safety`.
* :mod:`taljax.ros1.sim`: ``taljax ros1 sim``, the MuJoCo robot on a course in real time,
  publishing what the real robot publishes and judging the trial as ``taljax navigate`` does.
* :mod:`taljax.ros1.messages`: conversions between ROS 1 messages and the project's arrays.

Nothing else in taljax imports this package, and this module imports no ROS: rospy is
found by :func:`import_rospy` when a node starts.

Where rospy comes from: a Noetic install's ``setup.bash`` puts its Python packages on
``PYTHONPATH``, and then rospy imports as is. Debian's packages (``apt-get install
ros-core python3-rospy python3-nav-msgs python3-geometry-msgs python3-visualization-msgs``)
install for the system Python, in ``/usr/lib/python3/dist-packages``; a virtual
environment does not see that folder. :func:`import_rospy` then appends it to
``sys.path``, at the end (so the environment's own numpy, yaml, ... keep precedence and
nothing of the system's replaces them), and only when the interpreter's major.minor version
is the system Python's (its compiled modules, e.g. yaml's, are built for that version).
"""

from __future__ import annotations

import importlib
import os
import subprocess
import sys

SYSTEM_DIST_PACKAGES = "/usr/lib/python3/dist-packages"   # Debian's system-Python packages
SYSTEM_PYTHON = "/usr/bin/python3"
# The ROS Python packages a node needs (Debian: python3-rospy, -nav-msgs, -geometry-msgs, ...).
ROS_MODULES = ("rospy", "genpy", "std_msgs.msg", "nav_msgs.msg", "geometry_msgs.msg", "visualization_msgs.msg")


class RosUnavailable(ImportError):
    """rospy (or a message package it needs) cannot be imported here; the message says how to get it."""


def _system_python_version() -> tuple[int, int] | None:
    if not os.path.exists(SYSTEM_PYTHON):
        return None
    try:
        out = subprocess.run([SYSTEM_PYTHON, "-c", "import sys; print(*sys.version_info[:2])"],
                             capture_output=True, text=True, timeout=10).stdout.split()
        return int(out[0]), int(out[1])
    except (OSError, ValueError, IndexError, subprocess.SubprocessError):
        return None


def import_rospy():
    """Import and return rospy (with the message packages of :data:`ROS_MODULES`), adding
    Debian's dist-packages to the end of ``sys.path`` when needed and compatible; raises
    :class:`RosUnavailable` with the reason otherwise."""
    try:
        for m in ROS_MODULES:
            importlib.import_module(m)
        return importlib.import_module("rospy")
    except ImportError:
        pass
    if os.path.isdir(os.path.join(SYSTEM_DIST_PACKAGES, "rospy")) and SYSTEM_DIST_PACKAGES not in sys.path:
        if _system_python_version() != tuple(sys.version_info[:2]):
            raise RosUnavailable(
                f"rospy is installed for {SYSTEM_PYTHON} ({SYSTEM_DIST_PACKAGES}), a different Python version "
                f"from this one ({sys.version_info[0]}.{sys.version_info[1]}): run taljax with a virtual environment "
                f"made from {SYSTEM_PYTHON}, or source a ROS Noetic setup.bash") from None
        sys.path.append(SYSTEM_DIST_PACKAGES)
    missing = []
    for m in ROS_MODULES:
        try:
            importlib.import_module(m)
        except ImportError as e:
            missing.append(f"{m} ({e})")
    if missing:
        raise RosUnavailable("ROS 1 Python packages missing: " + "; ".join(missing) + ". Install them with "
                             "`apt-get install ros-core python3-rospy python3-nav-msgs python3-geometry-msgs "
                             "python3-visualization-msgs` (Debian) or source a ROS Noetic setup.bash")
    return importlib.import_module("rospy")


def available() -> str | None:
    """None when rospy imports here (see :func:`import_rospy`) and a ``roscore`` is on PATH,
    else the reason (the ROS tests skip with it)."""
    import shutil

    try:
        import_rospy()
    except RosUnavailable as e:
        return str(e)
    if shutil.which("roscore") is None:
        return "no roscore on PATH (Debian: apt-get install ros-core)"
    return None
