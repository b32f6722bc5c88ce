"""Browser view (viser) of terrain, vehicle, MPPI rollouts and model predictions.

    v = Viewer(port=8080)             # prints the address; a busy port moves to the next
    v.show_terrain(terrain)           # a mesh coloured by height, sent once per terrain
    v.show_goal(goal_xy)
    v.show_vehicle(pose)              # chassis and wheels at a 6-DoF pose, and its trail
    v.show_rollouts(info)             # MPPI samples coloured by cost, the chosen plan
    v.show_predictions(true, {...})   # predicted vs true trajectories (replay)

Scene nodes (``/terrain``, ``/vehicle``, ``/trail``, ``/rollouts``, ``/plan``, ``/goal``,
``/predictions/*``) are replaced in place, so per-tick updates send only what moved.
Colours: terrain from low (blue-green) to high (brown-white); rollouts from cheap (green)
to costly (red); the chosen plan blue. Poses follow :mod:`taljax.geometry`.
"""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np

from taljax import _interrupt, geometry
from taljax.robot import VehicleParams
from taljax.terrain import Terrain

# Terrain colour ramp (height fraction -> RGB), like matplotlib's "terrain".
_RAMP = np.array([[0.0, 50, 110, 190], [0.15, 40, 170, 120], [0.35, 200, 200, 120], [0.6, 150, 110, 80],
                  [1.0, 245, 245, 245]])


def _by_cost(paths: np.ndarray, costs) -> tuple[np.ndarray, np.ndarray]:
    """Paths ``[N, S, 3]`` -> their segments ``[N * (S - 1), 2, 3]`` and colours (uint8),
    each path from green (its set's cheapest) to red (the costliest)."""
    c = np.asarray(costs, np.float64)
    f = (c - c.min()) / max(c.max() - c.min(), 1e-9)
    col = np.stack([255 * f, 200 * (1 - f) + 40, 60 * np.ones_like(f)], -1).astype(np.uint8)
    seg = np.stack([paths[:, :-1], paths[:, 1:]], 2).reshape(-1, 2, 3)
    return seg, np.repeat(col[:, None, None, :], paths.shape[1] - 1, 1).repeat(2, 2).reshape(-1, 2, 3)


def height_colors(h: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """RGB ``[..., 3]`` uint8 for heights ``h`` on the terrain ramp between ``lo`` and ``hi``."""
    f = np.clip((np.asarray(h, float) - lo) / max(hi - lo, 1e-6), 0, 1)
    return np.stack([np.interp(f, _RAMP[:, 0], _RAMP[:, c]) for c in (1, 2, 3)], -1).astype(np.uint8)


def terrain_mesh(terrain: Terrain, max_cells: int = 60_000) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertices ``[V, 3]``, faces ``[F, 3]`` and per-face heights ``[F]`` of a (strided) terrain grid."""
    h = terrain.heights
    stride = max(1, int(np.ceil(np.sqrt(h.size / max_cells))))
    hs = h[::stride, ::stride]
    xs = terrain.xs()[::stride]
    ys = terrain.ys()[::stride]
    nx, ny = hs.shape
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    verts = np.stack([X.ravel(), Y.ravel(), hs.ravel()], -1).astype(np.float32)
    idx = np.arange(nx * ny).reshape(nx, ny)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, c], -1), np.stack([a, c, d], -1)]).astype(np.uint32)
    return verts, faces, verts[faces, 2].mean(axis=1)


class ViewerError(Exception):
    """The view cannot be served (no port can be bound)."""


PORT_TRIES = 100   # a busy port moves on to the next, this many at most


def free_port(host: str, port: int, tries: int = PORT_TRIES) -> int:
    """The first port from ``port`` on that ``host`` can bind (a busy one moves on, as
    viser does, but within ``tries`` ports). Raises :class:`ViewerError` with the reason
    at once where viser would retry forever: a port outside 1-65535, a port the process
    may not bind (below 1024 without the privilege), a host that is not this machine's."""
    import errno
    import socket

    if not 1 <= port <= 65535:
        raise ViewerError(f"port {port} is outside 1-65535")
    last = None
    for p in range(port, min(port + tries, 65536)):
        try:
            infos = socket.getaddrinfo(host, p, type=socket.SOCK_STREAM)
        except socket.gaierror as e:
            raise ViewerError(f"cannot serve on host {host!r} ({e.strerror})") from None
        family, _, _, _, addr = infos[0]
        with socket.socket(family, socket.SOCK_STREAM) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                s.bind(addr)
                return p
            except OSError as e:
                if e.errno != errno.EADDRINUSE:
                    hint = " (ports below 1024 need privileges)" if e.errno == errno.EACCES and p < 1024 else ""
                    raise ViewerError(f"cannot bind port {p} on {host}: {e.strerror}{hint}") from None
                last = e
    raise ViewerError(f"ports {port}-{min(port + tries, 65536) - 1} on {host} are all busy ({last.strerror})")


class Viewer:
    """A viser server with the taljax scene and controls. Thread-safe for one writer."""

    def __init__(self, port: int = 8080, host: str = "127.0.0.1", bands: int = 8, trail: int = 600,
                 controls: bool = True, quiet: bool = False):
        import viser

        # viser moves past a port it cannot bind and, when none binds, waits forever:
        # find one first (the same rule, bounded, with the reason when there is none).
        self.server = viser.ViserServer(host=host, port=free_port(host, port), verbose=False)
        self.port = int(self.server.get_port())
        self.host = host
        self.url = f"http://{'localhost' if host in ('0.0.0.0', '127.0.0.1') else host}:{self.port}"
        if not quiet:
            if self.port != port:
                print(f"viewer: port {port} is busy, using {self.port}", flush=True)
            print(f"viewer: open {self.url}", flush=True)
        self.bands = bands
        self.trail_len = trail
        self._terrain_id = None
        self._trail: list[np.ndarray] = []
        self._lock = threading.Lock()
        self.clients_seen = 0
        self.updates = 0
        self.held = 0           # ticks that have waited at Pause (each one drawn first)
        self._plan_handles: dict[str, Any] = {}
        self._lines: dict[str, Any] = {}
        self.server.on_client_connect(self._on_connect)
        self.look(position=(-1.2, -4.2, 3.6), look_at=(0.0, 0.0, 0.0))
        self.params = VehicleParams()
        self._vehicle_nodes()
        self.gui: dict[str, Any] = {}
        if controls:
            self._controls()

    # -- setup
    def _on_connect(self, client) -> None:
        with self._lock:
            self.clients_seen += 1

    def look(self, position, look_at) -> None:
        """Camera for clients that connect from now on (world frame, metres)."""
        cam = self.server.initial_camera
        cam.position = tuple(float(v) for v in position)
        cam.look_at = tuple(float(v) for v in look_at)
        cam.up = (0.0, 0.0, 1.0)

    @property
    def clients(self) -> int:
        return len(self.server.get_clients())

    def _vehicle_nodes(self) -> None:
        p, sc = self.params, self.server.scene
        self.vehicle = sc.add_frame("/vehicle", show_axes=False)
        sc.add_box("/vehicle/chassis", color=(230, 120, 30), dimensions=(p.length * 0.8, p.width - 2 * p.wheel_width, 0.09),
                   position=(0.0, 0.0, 0.05))
        for i, (sx, sy) in enumerate(((1, 1), (1, -1), (-1, 1), (-1, -1))):
            sc.add_cylinder(f"/vehicle/wheel{i}", radius=p.wheel_radius, height=p.wheel_width, color=(30, 30, 30),
                            wxyz=(np.cos(np.pi / 4), np.sin(np.pi / 4), 0.0, 0.0),
                            position=(sx * p.wheelbase / 2, sy * (p.track / 2), 0.0))

    def _controls(self) -> None:
        g = self.server.gui
        self.gui["status"] = g.add_markdown("**taljax**: waiting")
        self.gui["pause"] = g.add_checkbox("Pause", False)
        self.gui["step"] = g.add_button("Step (when paused)")
        self.gui["seed"] = g.add_number("Rock layout (seed)", 1000, min=0, step=1)
        self.gui["new_layout"] = g.add_button("New layout")
        from taljax.planners import SHIPPED

        self.gui["planner"] = g.add_dropdown("Planner", SHIPPED, initial_value="tal")
        self.gui["preset"] = g.add_dropdown("TAL preset", ("fast", "reference"), initial_value="fast")
        self.gui["samples"] = g.add_slider("MPPI samples", 50, 2000, 50, 400)
        self.gui["temperature"] = g.add_slider("MPPI temperature", 0.01, 1.0, 0.01, 0.1)
        self.gui["noise_throttle"] = g.add_slider("Noise: throttle", 0.0, 1.0, 0.05, 0.2)
        self.gui["noise_steering"] = g.add_slider("Noise: steering", 0.0, 1.0, 0.05, 0.5)
        self.gui["show_rollouts"] = g.add_checkbox("Show rollouts", True)
        self.gui["best_n"] = g.add_slider("Rollouts shown (best N)", 10, 2000, 10, 100)
        self._step_requested = threading.Event()
        self._restart_requested = threading.Event()
        self.gui["step"].on_click(lambda _: self.request_step())
        self.gui["new_layout"].on_click(lambda _: self._restart_requested.set())
        self.gui["show_rollouts"].on_update(lambda _: self._toggle_rollouts())

    # -- GUI state for the loop that drives the robot
    def settings(self) -> dict[str, Any]:
        """What the GUI asks for (planner, preset, MPPI settings, seed)."""
        g = self.gui
        return {"planner": g["planner"].value, "preset": g["preset"].value, "samples": int(g["samples"].value),
                "temperature": float(g["temperature"].value),
                "noise_sigma": (float(g["noise_throttle"].value), float(g["noise_steering"].value)),
                "seed": int(g["seed"].value)}

    def wait_if_paused(self, poll: float = 0.05) -> None:
        """Block while "Pause" is ticked, letting one tick through per "Step" press."""
        if "pause" not in self.gui or not self.gui["pause"].value:
            return
        self.held += 1
        while self.gui["pause"].value and not self._restart_requested.is_set():
            if self._step_requested.wait(poll):
                self._step_requested.clear()
                return

    def request_step(self) -> None:
        """What "Step" does: let one paused tick through (nothing when not paused, so a
        press while driving is not held over to the next pause)."""
        if self.gui.get("pause") is not None and self.gui["pause"].value:
            self._step_requested.set()

    def restart_requested(self) -> bool:
        if "new_layout" not in self.gui or not self._restart_requested.is_set():
            return False
        self._restart_requested.clear()
        return True

    def status(self, text: str) -> None:
        if "status" in self.gui:
            self.gui["status"].content = text

    # -- scene
    def show_terrain(self, terrain: Terrain, force: bool = False) -> bool:
        """Send the terrain mesh (once per terrain object unless ``force``). Returns whether it was sent."""
        if self._terrain_id == id(terrain) and not force:
            return False
        verts, faces, fh = terrain_mesh(terrain)
        lo, hi = float(terrain.heights.min()), float(max(terrain.heights.max(), terrain.heights.min() + 0.05))
        edges = np.linspace(lo, hi, self.bands + 1)
        band = np.clip(np.digitize(fh, edges[1:-1]), 0, self.bands - 1)
        for k in range(self.bands):
            sel = faces[band == k]
            name = f"/terrain/band{k}"
            if len(sel) == 0:
                self.server.scene.add_mesh_simple(name, np.zeros((3, 3), np.float32), np.array([[0, 1, 2]], np.uint32),
                                                  visible=False)
                continue
            color = tuple(int(c) for c in height_colors(0.5 * (edges[k] + edges[k + 1]), lo, hi))
            self.server.scene.add_mesh_simple(name, verts, sel, color=color, flat_shading=False)
        self._terrain_id = id(terrain)
        self._trail = []
        return True

    def _segments(self, name: str, points, colors, thickness: float, units: str = "world"):
        """Line segments ``points [N, 2, 3]`` (metres, world), ``colors [N, 2, 3]`` uint8 or
        one RGB. Redraws update the existing scene node's arrays in one atomic message
        group instead of creating a node: several times cheaper for the planner's thread
        (no per-node setup) and for the browser (no new object)."""
        pts = np.ascontiguousarray(points, np.float32)
        col = np.asarray(colors, np.uint8)
        if col.ndim == 1:
            col = np.broadcast_to(col, pts.shape)
        col = np.ascontiguousarray(col)
        h = self._lines.get(name)
        if h is None or h.thickness != thickness:
            h = self.server.scene.add_line_segments(name, pts, col, thickness=thickness, thickness_units=units)
            self._lines[name] = h
        else:
            with self.server.atomic():
                h.points = pts
                h.colors = col
        return h

    def show_goal(self, goal_xy, z: float = 0.0, radius: float = 0.3) -> None:
        self.server.scene.add_icosphere("/goal", radius=0.06, color=(250, 220, 0), position=(goal_xy[0], goal_xy[1], z + 0.1))
        ring = np.linspace(0, 2 * np.pi, 33)
        pts = np.stack([goal_xy[0] + radius * np.cos(ring), goal_xy[1] + radius * np.sin(ring), np.full(33, z + 0.02)], -1)
        self.server.scene.add_line_segments("/goal_radius", np.stack([pts[:-1], pts[1:]], 1), (250, 220, 0),
                                            thickness=0.01)

    def show_vehicle(self, pose, trail: bool = True) -> None:
        """Move the vehicle to ``pose [6]`` (world, Z-Y-X Euler) and extend its trail."""
        pose = np.asarray(pose, float)
        q = geometry.quat_from_euler(pose[3], pose[4], pose[5])
        self.vehicle.position = tuple(pose[:3])
        self.vehicle.wxyz = tuple(q)
        if trail:
            self._trail.append(pose[:3].copy())
            self._trail = self._trail[-self.trail_len:]
            if len(self._trail) >= 2:
                p = np.asarray(self._trail, np.float32)
                self._segments("/trail", np.stack([p[:-1], p[1:]], 1), (230, 120, 30), thickness=0.012)
        self.updates += 1

    def _toggle_rollouts(self) -> None:
        vis = bool(self.gui["show_rollouts"].value)
        for h in self._plan_handles.values():
            h.visible = vis

    def show_rollouts(self, info, best_n: int | None = None) -> None:
        """MPPI samples ``info.rollouts [K, H, 6]`` as segments coloured by cost, and the
        chosen plan ``info.chosen [H, 6]`` highlighted. ``best_n``: only the cheapest N."""
        if "show_rollouts" in self.gui and not self.gui["show_rollouts"].value:
            return
        if best_n is None and "best_n" in self.gui:
            best_n = int(self.gui["best_n"].value)
        ro = np.asarray(info.rollouts, np.float32)[:, :, :3]
        cost = np.asarray(info.costs, np.float64)
        finite = np.isfinite(cost) & np.all(np.isfinite(ro), axis=(1, 2))
        order = np.argsort(np.where(finite, cost, np.inf))
        order = order[:best_n] if best_n else order
        order = order[finite[order]]
        if len(order) == 0:
            return
        self._plan_handles["rollouts"] = self._segments("/rollouts", *_by_cost(ro[order], cost[order]), 1.5, "screen")
        ch = np.asarray(info.chosen, np.float32)[:, :3]
        if np.all(np.isfinite(ch)) and len(ch) >= 2:
            self._plan_handles["plan"] = self._segments("/plan", np.stack([ch[:-1], ch[1:]], 1), (30, 90, 255), 4.0,
                                                        "screen")

    def show_arcs(self, plan: dict) -> None:
        """The WMVCT planner's scored arcs (best one blue)."""
        if "show_rollouts" in self.gui and not self.gui["show_rollouts"].value:
            return
        arcs = np.asarray(plan["arcs"], np.float32)[:, :, :3]
        self._plan_handles["rollouts"] = self._segments("/rollouts", *_by_cost(arcs, plan["costs"]), 2.0, "screen")
        b = arcs[plan["best"]]
        self._plan_handles["plan"] = self._segments("/plan", np.stack([b[:-1], b[1:]], 1), (30, 90, 255), 4.0, "screen")

    def show_plan(self, planner) -> None:
        """Whatever the planner's ``last_plan`` holds (MPPI info or WMVCT arcs)."""
        plan = getattr(planner, "last_plan", None)
        if plan is None:
            return
        if hasattr(plan, "rollouts"):
            self.show_rollouts(plan)
        elif isinstance(plan, dict) and "arcs" in plan:
            self.show_arcs(plan)

    def show_predictions(self, true_xyz, predictions: dict[str, np.ndarray]) -> None:
        """True trajectory ``[H, 3]`` (black) and each model's prediction ``[H, 3]``."""
        colors = {"tal": (30, 90, 255), "wmvct": (220, 40, 40)}
        t = np.asarray(true_xyz, np.float32)
        self._segments("/predictions/true", np.stack([t[:-1], t[1:]], 1), (10, 10, 10), 0.015)
        for name, p in predictions.items():
            p = np.asarray(p, np.float32)
            self._segments(f"/predictions/{name}", np.stack([p[:-1], p[1:]], 1), colors.get(name, (0, 160, 0)), 0.012)

    def wait_for_client(self, timeout: float) -> bool:
        t_end = time.time() + timeout
        while time.time() < t_end:
            if self.clients:
                return True
            time.sleep(0.05)
        return False

    def close(self) -> None:
        self.server.stop()


# ---------------------------------------------------------------------------------------
# The demo and the `taljax view` modes

def run_demo(port: int = 8080, seed: int = 1000, planner: str = "tal", course: str = "tricky",
             time_limit: float = 40.0, keep_open: bool = False, headless: bool = False,
             wait_client_s: float = 0.0, out=print, viewer: Viewer | None = None,
             view_hz: float = 20.0) -> dict[str, Any]:
    """One navigation episode with the view live: course ``seed``, ``planner`` (default
    TAL-MPPI with the shipped fast checkpoint). Prints the address, planning frequency
    and outcome; returns the trial record (plus ``view_hz`` and ``clients_seen``).

    With a viewer, its GUI can pause, step, change planner / MPPI settings and start a
    new layout (the episode restarts); ``keep_open`` keeps serving after the episode.
    The scene is redrawn at most ``view_hz`` times per second of wall time: lockstep
    planning runs faster than anyone watches, and every redraw costs the planner time.
    """
    import dataclasses

    from taljax import navigate, planners
    from taljax import terrain as T

    own = viewer is None
    if viewer is None and not headless:
        viewer = Viewer(port=port, quiet=False)
    if viewer is not None and wait_client_s > 0:
        viewer.wait_for_client(wait_client_s)
    if viewer is not None:
        viewer.gui["planner"].value = planner
        viewer.gui["seed"].value = seed
        settings = viewer.settings()
    else:
        settings = {"planner": planner, "preset": "fast", "samples": planners.NAV_MPPI.samples,
                    "temperature": planners.NAV_MPPI.temperature, "noise_sigma": planners.NAV_MPPI.noise_sigma,
                    "seed": seed}
    while True:
        name = settings["planner"]
        if name == "tal" and settings["preset"] == "reference":
            out("viewer: the reference preset is not shipped; using fast")
        cfg = dataclasses.replace(planners.NAV_MPPI, samples=settings["samples"], temperature=settings["temperature"],
                                  noise_sigma=settings["noise_sigma"])
        pl = planners.make(name, mppi_config=cfg)
        ter = T.course(settings["seed"], course)
        start, goal = navigate.start_and_goal(ter)
        view_times: list[float] = []
        last_draw = [-1.0]
        if viewer is not None:
            viewer.show_terrain(ter)
            viewer.show_goal(goal, float(ter.height_at(goal[0], goal[1])))
            viewer.status(f"**{name}** on {course} layout {settings['seed']}: driving")

        def tick(t, pose, p, compute_s):
            if viewer is None:
                return
            c0 = time.perf_counter()
            if c0 - last_draw[0] >= 1.0 / view_hz or viewer.gui.get("pause") is not None and viewer.gui["pause"].value:
                viewer.show_vehicle(pose)
                viewer.show_plan(p)
                last_draw[0] = c0
                view_times.append(time.perf_counter() - c0)
            viewer.wait_if_paused()
            if viewer.restart_requested():
                raise navigate.StopTrial

        rec = navigate.run_trial(pl, ter, settings["seed"], navigate.TrialConfig(time_limit_s=time_limit, level=course),
                                 callback=tick)
        rec["view_ms_median"] = float(np.median(view_times) * 1e3) if view_times else None
        rec["view_updates"] = len(view_times)
        if rec["outcome"] == "stopped" and viewer is not None:
            settings = viewer.settings()
            out(f"demo: restarting on layout {settings['seed']} with {settings['planner']}")
            continue
        break
    out(f"demo: {name} on {course} layout {settings['seed']}: {rec['outcome']} after {rec['time_s']:.1f} s, "
        f"path {rec['path_length_m']:.2f} m, planning {rec['planning_hz']:.1f} Hz "
        f"(median {rec['compute_ms_median']:.1f} ms per plan)")
    if viewer is not None:
        rec["clients_seen"] = viewer.clients_seen
        out(f"demo: the view had {viewer.clients_seen} client(s); drawing took "
            f"{rec['view_ms_median']:.2f} ms per tick" if rec["view_ms_median"] is not None else "demo: no ticks drawn")
        viewer.status(f"**{name}**: {rec['outcome']} after {rec['time_s']:.1f} s")
        if keep_open:
            out(f"demo: serving {viewer.url} until Ctrl-C")
            try:
                while True:
                    time.sleep(1.0)
            except KeyboardInterrupt:  # the way to end --keep-open: the record is still written
                _interrupt.acknowledge()
        if own:
            viewer.close()
    return rec


def view_terrain(terrain: Terrain, port: int = 8080, seconds: float | None = None) -> Viewer:
    """Serve a terrain (until Ctrl-C, or for ``seconds``)."""
    v = Viewer(port=port, controls=False)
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


def replay_bag(path: str, port: int = 8080, horizon: int = 40, speed: float = 1.0, seconds: float | None = None,
               out=print) -> Viewer:
    """Replay a bag: the robot along its odometry and, from each tick, TAL's and WMVCT's
    open-loop predictions ``horizon`` steps ahead (recorded controls, the map at that tick)
    against what really happened: the paper's trajectory figure, in 3-D."""
    import jax
    import jax.numpy as jnp

    from taljax import checkpoint as ckpt
    from taljax import evaluation
    from taljax.bag import SIM_TOPICS, BagError, read_bag
    from taljax.dataset import DatasetConfig, process_bag
    from taljax.terrain import fill_nearest

    data = read_bag(path)
    if len(data.map_t) == 0:
        raise BagError(f"{path}: the bag has no elevation maps (topic {SIM_TOPICS.elevation_map})")
    part = process_bag(path, SIM_TOPICS, DatasetConfig())
    ticks, maps = part.ticks, part.maps
    models = {}
    for name, file in (("tal", "tal_fast"), ("wmvct", "wmvct")):
        c = ckpt.load(ckpt.default_path(file))
        models[name] = (c.model, jax.tree_util.tree_map(jnp.asarray, c.variables))
    v = Viewer(port=port, controls=False)
    if data.terrain is not None:
        e = data.terrain
        h = np.where(np.isfinite(e.heights), e.heights, 0.0).astype(np.float32)
        v.show_terrain(Terrain(h, e.resolution, e.origin))
    pose, control, seg = ticks["pose"], ticks["control"], ticks["segment"]
    n = len(pose)
    out(f"replay: {n} ticks ({n / 10:.0f} s); predictions {horizon} steps ahead")
    t_end = None if seconds is None else time.time() + seconds
    try:
        for i in range(0, n - horizon):
            if t_end is not None and time.time() > t_end:
                break
            c0 = time.perf_counter()
            v.show_vehicle(pose[i])
            if seg[i + horizon] == seg[i] and ticks["map"][i] >= 0:
                mi = int(ticks["map"][i])
                hm = fill_nearest(maps["heights"][mi])[0].astype(np.float32)[None]
                prev = pose[i - 1] if i > 0 and seg[i - 1] == seg[i] else pose[i]
                x0 = np.concatenate([pose[i], geometry.heading_delta(prev, pose[i])])[None].astype(np.float32)
                u = control[i:i + horizon][None].astype(np.float32)
                preds = {}
                for name, (m, var) in models.items():
                    r = evaluation.rollout_batch(m, var, jnp.asarray(hm), jnp.asarray(maps["center"][mi][None],
                                                                                      jnp.float32),
                                                 jnp.asarray(x0), jnp.asarray(u))
                    preds[name] = np.concatenate([pose[i:i + 1, :3], np.asarray(r)[0, :, :3]])
                v.show_predictions(pose[i:i + horizon + 1, :3], preds)
            time.sleep(max(0.0, 0.1 / speed - (time.perf_counter() - c0)))
    except KeyboardInterrupt:  # replaying until Ctrl-C is the normal end
        _interrupt.acknowledge()
    return v
