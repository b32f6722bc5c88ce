"""The view's applications: ``taljax demo`` (:func:`run_demo`), ``taljax view --terrain``
(:func:`view_terrain`) and ``taljax view --bag`` (:func:`replay_bag`). Drawing is
:class:`~taljax.viewer.scene.Viewer`'s; the episode's bookkeeping is
:class:`~taljax.viewer.episode.EpisodeView`'s. The simulator, planners and models load
inside the functions that need them, never with this module.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from taljax import _interrupt, geometry
from taljax.terrain import Terrain
from taljax.viewer.episode import EpisodeView, _free_port, check_record_path
from taljax.viewer.scene import Viewer
from taljax.viewer.timeline import Timeline


def _default_settings(planner: str, seed: int, base=None) -> dict[str, Any]:
    from taljax import planners

    c = base or planners.NAV_MPPI
    return {"planner": planner, "preset": "fast", "samples": c.samples, "temperature": c.temperature,
            "noise_sigma": c.noise_sigma, "seed": seed}


def run_demo(port: int = 8080, seed: int = 1000, planner: str = "tal", course: str = "tricky",
             time_limit: float = 40.0, keep_open: bool = False, headless: bool = False,
             wait_client_s: float = 0.0, out=print, viewer: Viewer | None = None,
             view_hz: float = 20.0, record: str | None = None, overwrite: bool = False,
             workers: int = 1, mppi_config=None) -> dict[str, Any]:
    """One navigation episode with the view live: course ``seed``, ``planner`` (default
    TAL-MPPI with the shipped fast checkpoint). Prints the address, planning frequency
    and outcome; returns the trial record (plus ``view_hz``, ``clients_seen`` and, with
    ``record``, the recording's path and size).

    With a viewer, its GUI can pause, step, change planner / MPPI settings and start a
    new layout (the episode restarts); ``keep_open`` keeps serving after the episode (the
    timeline slider scrubs through it). The scene is redrawn at most ``view_hz`` times per
    second of wall time. ``record``: write the episode as one self-contained HTML file
    (checked before the episode starts; an existing one needs ``overwrite``); with
    ``headless`` too, the view is served on a free port nobody has to open. ``workers``:
    host threads per plan of an MPPI planner (:class:`taljax.mppi.Planner`). ``mppi_config``:
    the MPPI planners' config (default :data:`taljax.planners.NAV_MPPI`); the GUI's MPPI
    sliders start at its values.
    """
    if record is not None:
        record = check_record_path(record, overwrite)
    own = viewer is None
    if viewer is None and (not headless or record is not None):
        # Headless, a recording is still drawn through viser's scene (its serializer needs a
        # server): on a free loopback port, quiet, not on the port a view would take.
        viewer = Viewer(port=_free_port() if headless else port, quiet=headless, controls=not headless)
    if viewer is not None and wait_client_s > 0 and not viewer.clients:
        out(f"demo: waiting up to {wait_client_s:g} s for a browser at {viewer.url} (--wait-client 0: drive at once)")
        viewer.wait_for_client(wait_client_s)
    if viewer is not None and "planner" in viewer.gui:
        viewer.gui["planner"].value = planner
        viewer.gui["seed"].value = seed
        if mppi_config is not None:
            for k, v in (("samples", mppi_config.samples), ("temperature", mppi_config.temperature),
                         ("noise_throttle", mppi_config.noise_sigma[0]),
                         ("noise_steering", mppi_config.noise_sigma[1])):
                viewer.gui[k].value = v
    try:
        rec, name, settings = _episodes(viewer, planner, seed, course, time_limit, view_hz, record, out, workers,
                                        mppi_config)
        out(f"demo: {name} on {course} layout {settings['seed']}: {rec['outcome']} after {rec['time_s']:.1f} s, "
            f"path {rec['path_length_m']:.2f} m, planning {rec['planning_hz']:.1f} Hz "
            f"(median {rec['compute_ms_median']:.1f} ms per plan)")
        if viewer is not None:
            _report_view(viewer, rec, out, keep_open)
    finally:
        if own and viewer is not None:
            viewer.close()
    return rec


def _episodes(viewer, planner, seed, course, time_limit, view_hz, record, out, workers=1, base=None):
    """Episodes until one is not restarted from the GUI; returns its record, planner name
    and settings."""
    import dataclasses

    from taljax import navigate, planners
    from taljax import terrain as T

    controls = viewer is not None and "planner" in viewer.gui
    base = base or planners.NAV_MPPI
    settings = viewer.settings() if controls else _default_settings(planner, seed, base)
    while True:
        name = settings["planner"]
        if name == "tal" and settings["preset"] == "reference":
            out("viewer: the reference preset is not shipped; using fast")
        cfg = dataclasses.replace(base, samples=settings["samples"], temperature=settings["temperature"],
                                  noise_sigma=settings["noise_sigma"])
        pl = planners.make(name, mppi_config=cfg, workers=workers if planners.REGISTRY[name].mppi else 1)
        ter = T.course(settings["seed"], course)
        start, goal = navigate.start_and_goal(ter)
        ep = None
        if viewer is not None:
            ep = EpisodeView(viewer, ter, goal, record=record, view_hz=view_hz, stop=navigate.StopTrial)
            viewer.status(f"**{name}** on {course} layout {settings['seed']}: driving")
        rec = navigate.run_trial(pl, ter, settings["seed"], navigate.TrialConfig(time_limit_s=time_limit, level=course),
                                 callback=ep)
        if ep is not None:
            ep.finish(rec, name)
        if rec["outcome"] == "stopped" and controls:
            settings = viewer.settings()
            out(f"demo: restarting on layout {settings['seed']} with {settings['planner']}")
            continue
        return rec, name, settings


def _report_view(viewer: Viewer, rec: dict, out, keep_open: bool) -> None:
    rec["clients_seen"] = viewer.clients_seen
    out(f"demo: the view had {viewer.clients_seen} client(s); drawing took "
        f"{rec['view_ms_median']:.2f} ms per tick" if rec["view_ms_median"] is not None else "demo: no ticks drawn")
    if "record" in rec:
        r = rec["record"]
        out(f"demo: recorded {r['ticks']} ticks into {r['path']} ({r['bytes'] / 2**20:.1f} MiB); "
            f"open it in any browser")
    if keep_open:
        out(f"demo: serving {viewer.url} until Ctrl-C (the timeline slider replays the episode)")
        _serve(viewer, None)


def view_terrain(terrain: Terrain, port: int = 8080, seconds: float | None = None) -> Viewer:
    """Serve a terrain (until Ctrl-C, or for ``seconds``)."""
    v = Viewer(port=port, controls=False)
    v.gui["chase"].value = False            # no robot to follow: the whole terrain, from its side
    v.look(position=(-1.2, -4.2, 3.6), look_at=(0.0, 0.0, 0.0))
    v.show_terrain(terrain)
    _serve(v, seconds)
    return v


def _serve(v: Viewer, seconds: float | None) -> None:
    try:
        t_end = None if seconds is None else time.time() + seconds
        while t_end is None or time.time() < t_end:
            time.sleep(0.2)
    except KeyboardInterrupt:  # serving until Ctrl-C is the normal end
        _interrupt.acknowledge()


class _BagPredictions:
    """TAL's and WMVCT's open-loop predictions ``horizon`` ticks ahead of any tick of a
    bag (recorded controls, the map at that tick), computed when that tick is drawn."""

    def __init__(self, ticks, maps, horizon: int):
        import jax
        import jax.numpy as jnp

        from taljax import checkpoint as ckpt

        self.ticks, self.maps, self.horizon = ticks, maps, horizon
        self.models = {}
        for name, file in (("tal", "tal_fast"), ("wmvct", "wmvct")):
            c = ckpt.load(ckpt.default_path(file))
            self.models[name] = (c.model, jax.tree_util.tree_map(jnp.asarray, c.variables))

    def __call__(self, i: int) -> tuple[np.ndarray, dict[str, np.ndarray]] | None:
        """(true positions ``[horizon + 1, 3]``, {model: predicted ``[horizon + 1, 3]``}), or
        None where the tick has no map or the segment ends within the horizon."""
        import jax.numpy as jnp

        from taljax import evaluation
        from taljax.terrain import fill_nearest

        pose, control, seg, h = self.ticks["pose"], self.ticks["control"], self.ticks["segment"], self.horizon
        if i + h >= len(pose) or seg[i + h] != seg[i] or self.ticks["map"][i] < 0:
            return None
        mi = int(self.ticks["map"][i])
        hm = jnp.asarray(fill_nearest(self.maps["heights"][mi])[0].astype(np.float32)[None])
        centre = jnp.asarray(self.maps["center"][mi][None], jnp.float32)
        prev = pose[i - 1] if i > 0 and seg[i - 1] == seg[i] else pose[i]
        x0 = jnp.asarray(np.concatenate([pose[i], geometry.heading_delta(prev, pose[i])])[None].astype(np.float32))
        u = jnp.asarray(control[i:i + h][None].astype(np.float32))
        preds = {}
        for name, (m, var) in self.models.items():
            r = evaluation.rollout_batch(m, var, hm, centre, x0, u)
            preds[name] = np.concatenate([pose[i:i + 1, :3], np.asarray(r)[0, :, :3]])
        return pose[i:i + h + 1, :3], preds


def read_replay(path: str, topics=None):
    """What :func:`replay_bag` shows of bag ``path`` (any format :func:`taljax.bag.read_bag`
    reads: an MCAP file, a ROS 1 bag, a ROS 2 sqlite3 or MCAP folder), on ``topics``
    (default the simulator's): ``(BagData, BagPart)``, the bag's messages and its 10 Hz
    ticks. Raises :class:`~taljax.bag.BagError` with the reason, one line (a bag without
    elevation maps says so)."""
    from taljax.bag import SIM_TOPICS, BagError, read_bag
    from taljax.dataset import DatasetConfig, process_bag

    topics = topics or SIM_TOPICS
    data = read_bag(path, topics)
    if len(data.map_t) == 0:
        raise BagError(f"{path}: the bag has no elevation maps (no messages on {topics.elevation_map})")
    return data, process_bag(path, topics, DatasetConfig())


def replay_bag(path: str, port: int = 8080, horizon: int = 40, speed: float = 1.0, seconds: float | None = None,
               out=print) -> Viewer:
    """Replay a bag: the robot along its odometry and, from each tick, TAL's and WMVCT's
    open-loop predictions ``horizon`` steps ahead against what really happened (the
    paper's trajectory figure, in 3-D). It plays at ``speed`` times real time; the
    timeline slider scrubs to any tick and the replay goes on from there. Any bag
    :func:`taljax.bag.read_bag` reads (:func:`read_replay`)."""
    data, part = read_replay(path)
    predict = _BagPredictions(part.ticks, part.maps, horizon)
    v = Viewer(port=port, controls=False)
    if data.terrain is not None:
        e = data.terrain
        v.show_terrain(Terrain(np.where(np.isfinite(e.heights), e.heights, 0.0).astype(np.float32), e.resolution,
                               e.origin))
    tl = Timeline(0.1)
    pose = part.ticks["pose"]
    for i in range(len(pose)):
        tl.append(0.1 * i, pose[i], float("inf"))
    v.frame_hook = lambda i: _draw_predictions(v, predict(i))
    v.attach(tl, plots=("|roll|, |pitch| (deg)", "speed (m/s)"))
    out(f"replay: {len(pose)} ticks ({len(pose) / 10:.0f} s); predictions {horizon} steps ahead")
    _play(v, len(pose), speed, seconds)
    return v


def _draw_predictions(v: Viewer, got) -> None:
    if got is not None:
        v.show_predictions(*got)


def _play(v: Viewer, n: int, speed: float, seconds: float | None) -> None:
    """Advance the slider one tick per 0.1 s / ``speed`` (from wherever the user put it),
    then keep serving until ``seconds`` or Ctrl-C so that the replay can be scrubbed."""
    t_end = None if seconds is None else time.time() + seconds
    i = 0
    try:
        while t_end is None or time.time() < t_end:
            c0 = time.perf_counter()
            i = int(v.gui["timeline"].value) if v.scrubbed() else i
            if i < n:
                v.seek(i)
                i += 1
            time.sleep(max(0.0, 0.1 / speed - (time.perf_counter() - c0)))
    except KeyboardInterrupt:  # replaying until Ctrl-C is the normal end
        _interrupt.acknowledge()
