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


def check_master(timeout: float = MASTER_TIMEOUT_S, uri: str | None = None) -> None:
    """Raise :class:`RosError` unless the master at ``uri`` (default ``ROS_MASTER_URI``)
    answers within ``timeout`` s."""
    from taljax.ros1 import import_rospy

    import_rospy()
    import rosgraph

    uri = uri or master_uri()
    old = socket.getdefaulttimeout()
    socket.setdefaulttimeout(timeout)
    try:
        rosgraph.Master("/taljax_check", master_uri=uri).getPid()
    except Exception as e:  # refused, unresolvable, timed out, not a master: all the same to the user
        raise RosError(f"ROS master at {uri} is not reachable ({type(e).__name__}: {e}); "
                       "start roscore or set ROS_MASTER_URI") from None
    finally:
        socket.setdefaulttimeout(old)


MASTER_WAIT_S = 30.0     # s: how long a node waits for a master still starting (roscore takes 2-3 s)
MASTER_POLL_S = 0.5      # s between looks


def wait_for_master(wait_s: float = MASTER_WAIT_S, uri: str | None = None, say=None) -> None:
    """As rospy's nodes do, wait for the master at ``uri`` to answer, at most ``wait_s``
    seconds (``roscore & taljax ros1 drive`` starts both at once); ``say(line)`` is called
    once if it does not answer at first. Raises :class:`RosError` when the wait is over."""
    import time

    uri = uri or master_uri()
    end = time.monotonic() + wait_s
    told = False
    while True:
        left = end - time.monotonic()
        try:
            check_master(MASTER_TIMEOUT_S if wait_s == 0 else max(0.1, min(MASTER_TIMEOUT_S, left)), uri)
            return
        except RosError as e:
            if left <= 0:
                if wait_s == 0:
                    raise
                why = str(e).split("; start roscore")[0]
                raise RosError(f"{why} after {wait_s:g} s of waiting; start roscore or set ROS_MASTER_URI "
                               f"(--master-wait S waits longer)") from None
        if not told and say is not None:
            say(f"taljax: waiting up to {wait_s:g} s for the ROS master at {uri}")
            told = True
        time.sleep(max(0.0, min(MASTER_POLL_S, end - time.monotonic())))


def private_params(node: str, params, timeout: float = MASTER_TIMEOUT_S, uri: str | None = None) -> dict:
    """The private parameters ``params`` (names without ``~``) of the node ``node`` (its
    global name) that the parameter server holds, read before the node starts (a launch
    file's ``<param>``); raises :class:`RosError` if the master does not answer."""
    from taljax.ros1 import import_rospy

    import_rospy()
    import rosgraph

    uri = uri or master_uri()
    old = socket.getdefaulttimeout()
    socket.setdefaulttimeout(timeout)
    try:
        m = rosgraph.Master("/taljax_check", master_uri=uri)
        return {p: m.getParam(f"{node}/{p}") for p in params if m.hasParam(f"{node}/{p}")}
    except Exception as e:  # the master went away since check_master, or refused the call
        raise RosError(f"ROS master at {uri}: cannot read {node}'s parameters ({type(e).__name__}: {e})") from None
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


def free_port() -> int:
    """A TCP port free on loopback now (for a private roscore)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Roscore:
    """A private ``roscore -p PORT`` (tests, benchmarks): ``env`` points ROS at it (and its
    logs at ``home``); :meth:`close` ends it. Raises :class:`RosError` if it does not come up."""

    def __init__(self, home: str, port: int | None = None, timeout: float = 30.0):
        import subprocess
        import time

        self.port = port or free_port()
        self.uri = f"http://127.0.0.1:{self.port}"
        self.env = dict(os.environ, ROS_MASTER_URI=self.uri, ROS_HOME=home, ROS_IP="127.0.0.1")
        self._log = open(os.path.join(home, "roscore.log"), "wb") if os.path.isdir(home) else subprocess.DEVNULL
        # Its own process group: ending it ends rosmaster and rosout with it.
        self.proc = subprocess.Popen(["roscore", "-p", str(self.port)], env=self.env, stdout=self._log,
                                     stderr=subprocess.STDOUT, start_new_session=True)
        t_end = time.monotonic() + timeout
        while True:
            try:
                check_master(1.0, self.uri)
                break
            except RosError:
                if self.proc.poll() is not None or time.monotonic() > t_end:
                    self.close()
                    raise RosError(f"roscore on port {self.port} did not start") from None
                time.sleep(0.2)

    def close(self) -> None:
        import signal
        import subprocess

        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGINT)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait()
        if self._log is not subprocess.DEVNULL:
            self._log.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
