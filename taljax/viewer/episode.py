"""One episode on the view: the trial callback that records every tick into a
:class:`~taljax.viewer.timeline.Timeline`, redraws the newest at a bounded rate, holds at
Pause, and, with a recording, draws every tick into a one-file HTML replay.

The recording is viser's scene serializer (every scene message, stamped with simulated
time) inside viser's own static client, one self-contained HTML file that replays in any
browser, offline, with a play / pause button and a time slider. GUI widgets (the plots) are
not part of it; the chase camera is, because it moves the scene, not the camera.
"""

from __future__ import annotations

import os
import socket
import time

import numpy as np

from taljax import _fs
from taljax.viewer.scene import CHASE_CAMERA, CHASE_FOV, Viewer, ViewerError
from taljax.viewer.timeline import Timeline

TICK_S = 0.1     # the navigation control tick (s): a recording advances this much per plan
# A replay has no server to report to: the only notifications its page shows are viser's
# browser checks, whose "Software WebGL rendering detected" covers the view of every replay
# opened on a machine without a GPU (a laptop's browser in power-saving mode, a headless one).
QUIET_CSS = "<style>.mantine-Notifications-root{display:none!important}</style>"


def check_record_path(path: str, overwrite: bool = False, suffix: str | None = ".html") -> str:
    """``path`` as an absolute path if a recording can be written there: its folder exists
    and is writable, the name ends in ``suffix``, and an existing file is only replaced
    with ``overwrite`` (``suffix=None``: ``path`` is the folder itself). Raises
    :class:`ViewerError` with a one-line reason otherwise: before the episode, not after."""
    p = os.path.abspath(path)
    folder = p if suffix is None else os.path.dirname(p)
    if suffix is not None and not p.endswith(suffix):
        raise ViewerError(f"--record {path}: a recording is one {suffix} file (name it *{suffix})")
    if not os.path.isdir(folder):
        what = "is not a folder" if os.path.exists(folder) else "does not exist"
        raise ViewerError(f"--record {path}: {folder} {what}")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise ViewerError(f"--record {path}: the folder {folder} is not writable")
    if suffix is not None and os.path.isdir(p):
        raise ViewerError(f"--record {path} is a folder; give a file path")
    if suffix is not None and os.path.lexists(p):
        if not overwrite:
            raise ViewerError(f"--record {path} already exists (use --overwrite to replace it)")
        try:   # never a device, a FIFO or a file that is no replay
            _fs.check_replaceable(p, "--record", "an HTML replay", _fs.is_html_file)
        except ValueError as e:
            raise ViewerError(str(e)) from None
    return p


def with_camera(html: str, position, look_at, fov: float = CHASE_FOV) -> str:
    """viser's one-file client ``html`` opening at that camera (the view's frame, metres;
    ``fov`` vertical, radians), without its notifications (:data:`QUIET_CSS`):
    the client reads its initial camera from the page's URL, so a small script sets it
    there before the client starts, unless the URL already names one."""
    vec = lambda v: ",".join(f"{float(x):.3f}" for x in v)  # noqa: E731
    query = (f"initialCameraPosition={vec(position)}&initialCameraLookAt={vec(look_at)}&initialCameraUp=0,0,1"
             f"&initialCameraFov={fov:.4f}")
    script = ("<script>try{if(!location.search.includes('initialCamera')){history.replaceState(null,'',"
              f"location.pathname+'?{query}'+location.hash);}}}}catch(e){{}}</script>")
    i = html.index("<head>") + len("<head>")
    return html[:i] + QUIET_CSS + script + html[i:]


class EpisodeView:
    """The callback of :func:`taljax.navigate.run_trial` for one episode on ``viewer``.

    Every tick is appended to ``self.timeline``; the newest is drawn at most ``view_hz``
    times per second of wall time (lockstep planning runs faster than anyone watches, and
    every redraw costs the planner CPU), every tick while paused or recording. Raises
    :class:`taljax.navigate.StopTrial` when the GUI asks for a new layout.
    """

    def __init__(self, viewer: Viewer, terrain, goal, record: str | None = None, view_hz: float = 20.0,
                 stop=None):
        self.viewer, self.view_hz, self.record, self.stop = viewer, view_hz, record, stop
        self.timeline = Timeline(TICK_S)
        self.view_times: list[float] = []
        self._last_draw = -1.0
        viewer.show_terrain(terrain)
        viewer.show_goal(goal, float(terrain.height_at(goal[0], goal[1])))
        viewer.attach(self.timeline)
        # From here on every scene message is recorded, after a snapshot of the scene so far.
        self.serializer = viewer.server.get_scene_serializer() if record else None

    def __call__(self, t, pose, planner, compute_s) -> None:
        v = self.viewer
        c0 = time.perf_counter()
        self.timeline.append(t, pose, compute_s, getattr(planner, "last_plan", None))
        draw = self.serializer is not None or v.paused() or c0 - self._last_draw >= 1.0 / self.view_hz
        v.follow(draw)
        if draw:
            self._last_draw = c0
            self.view_times.append(time.perf_counter() - c0)
        if self.serializer is not None:
            self.serializer.insert_sleep(TICK_S)
        v.wait_if_paused()
        if self.stop is not None and v.restart_requested():
            raise self.stop

    def finish(self, rec: dict, title: str) -> dict:
        """After the trial: the last tick and the plots drawn, the status naming the outcome
        and time, the recording written. Adds the view's numbers to ``rec`` and returns it."""
        v = self.viewer
        if len(self.timeline):
            v.show_tick(len(self.timeline) - 1)
        v.status(f"**{title}**: {rec['outcome']} after {rec['time_s']:.1f} s")
        rec["view_ms_median"] = float(np.median(self.view_times) * 1e3) if self.view_times else None
        rec["view_updates"] = len(self.view_times)
        if self.serializer is not None:
            html = with_camera(self.serializer.as_html(), *CHASE_CAMERA)
            with _fs.atomic_file(self.record, "w") as f:
                f.write(html)
            rec["record"] = {"path": self.record, "bytes": len(html.encode()), "ticks": len(self.timeline)}
        return rec


def record_trial(planner, terrain, seed: int, cfg, path: str, goal=None, log=None) -> dict:
    """:func:`taljax.navigate.run_trial` with its replay written to ``path`` (an HTML file),
    through a viewer nobody needs to watch (a free port on this machine, no controls);
    ``log``: run_trial's, passed on."""
    from taljax import navigate

    start, goal = navigate.start_and_goal(terrain, goal)
    v = Viewer(port=_free_port(), quiet=True, controls=False)
    try:
        ep = EpisodeView(v, terrain, goal, record=path)
        rec = navigate.run_trial(planner, terrain, seed, cfg, goal=goal, callback=ep, log=log)
        return ep.finish(rec, getattr(planner, "name", "planner"))
    finally:
        v.close()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
