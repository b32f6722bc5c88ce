"""The drawing class: a viser server with the taljax scene (terrain, goal, vehicle, trail,
rollouts, chosen plan, predictions) and the chase camera.

Every node lives under one frame, ``/world``. The chase camera moves that frame, not the
browser's camera: the world is shown in the robot's (smoothed, level) frame, so any
client, and a recording replayed offline, follows the robot, while the user's orbit
around it is kept. With the chase off the frame is the identity (the world as it is).

Colours: terrain from low (blue-green) to high (brown-white); the vehicle violet; rollouts by cost rank from
cheapest (green) through yellow to costliest (red), the best ones thicker; the chosen plan
blue, its end (the planner's horizon) a blue ball; the goal a yellow pole and ring, and a
thin dark line from the robot to it.
"""

from __future__ import annotations

import contextlib
import errno
import math
import socket
import threading
import time
from typing import Any

import numpy as np

from taljax import geometry
from taljax.robot import VehicleParams
from taljax.terrain import Terrain
from taljax.viewer.panel import Panel
from taljax.viewer.timeline import PlanFrame, Timeline, plan_frame

WORLD = "/world"
# The default camera, in the chase frame (robot at the origin heading +x; metres): behind
# and above, the rollouts ahead filling the lower half of the frame.
CHASE_CAMERA = ((-0.8, -0.1, 1.35), (0.6, 0.0, -0.1))
CHASE_FOV = math.radians(45.0)   # vertical; narrower than viser's 75 deg: the robot and its plan fill the frame
BEST_THICK = 10     # the cheapest this many rollouts are drawn thicker
SHOWN = 400         # rollouts drawn by default (the GUI's "best N"): all of MPPI's default samples
RECORD_SHOWN = 100  # ... and by a viewer without a GUI (a headless recording: a quarter of the file)
PATH_LIFT = 0.03    # m: paths are drawn this far above the poses they join, not hidden in the ground
PLAN_LIFT = 0.08    # m: the chosen plan higher still, over the rollouts that surround it
PLAN_BLUE = (20, 60, 235)
GOAL_YELLOW = (250, 210, 0)
GOAL_LINE = (60, 60, 60)  # dark: the warm colours are the rollouts'
VEHICLE = (130, 70, 210)   # violet: no terrain band and no cost colour is near it

# Terrain colour ramp (height fraction -> RGB), like matplotlib's "terrain".
_RAMP = np.array([[0.0, 50, 110, 190], [0.15, 40, 170, 120], [0.35, 200, 200, 120], [0.6, 150, 110, 80],
                  [1.0, 245, 245, 245]])
# Rollout colour ramp (cost rank fraction -> RGB): green, yellow, red.
_COST_RAMP = np.array([[0.0, 40, 200, 60], [0.5, 240, 220, 40], [1.0, 230, 40, 40]])


def cost_colors(n: int) -> np.ndarray:
    """RGB ``[n, 3]`` uint8 for ``n`` paths sorted cheapest first (rank 0 green, last red)."""
    f = np.linspace(0.0, 1.0, n) if n > 1 else np.zeros(n)
    return np.stack([np.interp(f, _COST_RAMP[:, 0], _COST_RAMP[:, c]) for c in (1, 2, 3)], -1).astype(np.uint8)


def path_segments(paths: np.ndarray, colors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Paths ``[N, S, 3]`` and their colours ``[N, 3]`` -> segments ``[N * (S - 1), 2, 3]``
    and per-end colours of the same shape (uint8)."""
    seg = np.stack([paths[:, :-1], paths[:, 1:]], 2).reshape(-1, 2, 3)
    col = np.broadcast_to(colors[:, None, None, :], (len(paths), paths.shape[1] - 1, 2, 3)).reshape(-1, 2, 3)
    return seg, col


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


def chase_transform(centre, yaw: float) -> tuple[tuple, tuple]:
    """The ``/world`` frame's (position, wxyz) that puts ``centre [3]`` at the origin with
    heading ``yaw`` (rad) along +x: the inverse of that planar pose."""
    c, s = math.cos(yaw), math.sin(yaw)
    x, y, z = (float(v) for v in centre)
    pos = (-(c * x + s * y), -(-s * x + c * y), -z)
    return pos, (math.cos(-yaw / 2), 0.0, 0.0, math.sin(-yaw / 2))


class ViewerError(Exception):
    """The view cannot be served (no port can be bound)."""


PORT_TRIES = 100   # a busy port moves on to the next, this many at most


def free_port(host: str, port: int, tries: int = PORT_TRIES) -> int:
    """The first port from ``port`` on that ``host`` can bind (a busy one moves on, as
    viser does, but within ``tries`` ports). Raises :class:`ViewerError` with the reason
    at once where viser would retry forever: a port outside 1-65535, a port the process
    may not bind (below 1024 without the privilege), a host that is not this machine's."""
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


@contextlib.contextmanager
def _viser_quiet(quiet: bool):
    """viser prints its address panel on start and "(viser) Server stopped" on stop to
    rich's console whatever its ``verbose``: a quiet view (a recording's, that nobody opens)
    says nothing, least of all into a progress bar."""
    if not quiet:
        yield
        return
    import rich

    console = rich.get_console()
    was, console.quiet = console.quiet, True
    try:
        yield
    finally:
        console.quiet = was


class Viewer(Panel):
    """A viser server with the taljax scene and (see :class:`Panel`) controls, plots and
    the timeline. Thread-safe for one writer."""

    def __init__(self, port: int = 8080, host: str = "127.0.0.1", bands: int = 10, trail: int = 600,
                 controls: bool = True, quiet: bool = False):
        import viser

        # viser moves past a port it cannot bind and, when none binds, waits forever:
        # find one first (the same rule, bounded, with the reason when there is none).
        with _viser_quiet(quiet):
            self.server = viser.ViserServer(host=host, port=free_port(host, port), verbose=False)
        self.port = int(self.server.get_port())
        self.host, self.quiet = host, quiet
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
        self._chase = (np.zeros(3), 0.0)
        self.shown = SHOWN if controls else RECORD_SHOWN   # rollouts drawn where no GUI says
        self._goal: np.ndarray | None = None
        self.server.on_client_connect(self._on_connect)
        # Lights of the scene's own, no environment map: viser loads that from the server,
        # which a recording opened from a file does not have (it would render washed out).
        self.server.scene.configure_environment_map(None)
        self.server.scene.configure_default_lights(True, cast_shadow=False)
        self.server.scene.add_light_ambient("/ambient", intensity=0.6)
        self.world = self.server.scene.add_frame(WORLD, show_axes=False)
        self.look(*CHASE_CAMERA)
        self.params = VehicleParams()
        self._vehicle_nodes()
        self.gui: dict[str, Any] = {}
        self._panel_init(controls)

    # -- setup
    def _on_connect(self, client) -> None:
        with self._lock:
            self.clients_seen += 1

    def look(self, position, look_at) -> None:
        """Camera for clients that connect from now on (the view's frame, metres: with the
        chase on, the robot is at the origin heading +x)."""
        cam = self.server.initial_camera
        cam.position = tuple(float(v) for v in position)
        cam.look_at = tuple(float(v) for v in look_at)
        cam.up = (0.0, 0.0, 1.0)
        cam.fov = CHASE_FOV

    @property
    def clients(self) -> int:
        return len(self.server.get_clients())

    def _vehicle_nodes(self) -> None:
        p, sc = self.params, self.server.scene
        self.vehicle = sc.add_frame(f"{WORLD}/vehicle", show_axes=False)
        sc.add_box(f"{WORLD}/vehicle/chassis", color=VEHICLE,
                   dimensions=(p.length * 0.8, p.width - 2 * p.wheel_width, 0.09), position=(0.0, 0.0, 0.05))
        for i, (sx, sy) in enumerate(((1, 1), (1, -1), (-1, 1), (-1, -1))):
            sc.add_cylinder(f"{WORLD}/vehicle/wheel{i}", radius=p.wheel_radius, height=p.wheel_width,
                            color=(30, 30, 30), wxyz=(np.cos(np.pi / 4), np.sin(np.pi / 4), 0.0, 0.0),
                            position=(sx * p.wheelbase / 2, sy * (p.track / 2), 0.0))

    # -- chase camera
    def set_chase(self, centre, yaw: float) -> None:
        """Centre the view on ``centre [3]`` (metres) heading ``yaw`` (rad), when the chase is on."""
        self._chase = (np.asarray(centre, float), float(yaw))
        if self.chase_on():
            pos, wxyz = chase_transform(centre, yaw)
            self.world.position, self.world.wxyz = pos, wxyz

    def release_chase(self) -> None:
        """The world back to its own frame; every client's camera moves with it, so the view
        does not jump when the chase is switched off."""
        centre, yaw = self._chase
        c, s = math.cos(yaw), math.sin(yaw)
        R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])   # view -> world
        for client in self.server.get_clients().values():
            cam = client.camera
            pos, at = (R @ np.asarray(v, float) + centre for v in (cam.position, cam.look_at))
            cam.position, cam.look_at = tuple(pos), tuple(at)
        self.world.position, self.world.wxyz = (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0)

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
            name = f"{WORLD}/terrain/band{k}"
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
        one RGB, at ``/world{name}``. Redraws update the existing scene node's arrays in
        one atomic message group instead of creating a node: several times cheaper for the
        planner's thread (no per-node setup) and for the browser (no new object)."""
        pts = np.ascontiguousarray(points, np.float32)
        col = np.asarray(colors, np.uint8)
        if col.ndim == 1:
            col = np.broadcast_to(col, pts.shape)
        col = np.ascontiguousarray(col)
        h = self._lines.get(name)
        if h is None or h.thickness != thickness:
            h = self.server.scene.add_line_segments(WORLD + name, pts, col, thickness=thickness, thickness_units=units)
            self._lines[name] = h
        else:
            with self.server.atomic():
                h.points = pts
                h.colors = col
                h.visible = True
        return h

    def _hide(self, name: str) -> None:
        if name in self._lines:
            self._lines[name].visible = False

    def show_goal(self, goal_xy, z: float = 0.0, radius: float = 0.3) -> None:
        """The goal at ``goal_xy [2]`` (ground height ``z``): a pole seen from afar, a ring
        of the goal tolerance ``radius`` (metres)."""
        sc, gx, gy = self.server.scene, float(goal_xy[0]), float(goal_xy[1])
        sc.add_cylinder(f"{WORLD}/goal", radius=0.03, height=0.8, color=GOAL_YELLOW, position=(gx, gy, z + 0.4))
        sc.add_icosphere(f"{WORLD}/goal_top", radius=0.08, color=GOAL_YELLOW, position=(gx, gy, z + 0.82))
        ring = np.linspace(0, 2 * np.pi, 33)
        pts = np.stack([gx + radius * np.cos(ring), gy + radius * np.sin(ring), np.full(33, z + 0.02)], -1)
        sc.add_line_segments(f"{WORLD}/goal_radius", np.stack([pts[:-1], pts[1:]], 1), GOAL_YELLOW, thickness=0.02)
        self._goal = np.array([gx, gy, z + PATH_LIFT], np.float32)

    def show_vehicle(self, pose, trail: bool = True) -> None:
        """Move the vehicle to ``pose [6]`` (world, Z-Y-X Euler) and extend its trail."""
        pose = np.asarray(pose, float)
        if trail:
            self._trail.append(pose[:3].copy())
            self._trail = self._trail[-self.trail_len:]
        self._place_vehicle(pose, np.asarray(self._trail, np.float32).reshape(-1, 3) if trail else None)

    def _place_vehicle(self, pose: np.ndarray, trail: np.ndarray | None) -> None:
        q = geometry.quat_from_euler(pose[3], pose[4], pose[5])
        with self.server.atomic():
            self.vehicle.position = tuple(float(v) for v in pose[:3])
            self.vehicle.wxyz = tuple(float(v) for v in q)
        if trail is not None and len(trail) >= 2:
            self._segments("/trail", np.stack([trail[:-1], trail[1:]], 1), VEHICLE, thickness=0.015)
        self.updates += 1

    def draw_frame(self, timeline: Timeline, i: int) -> None:
        """Tick ``i`` of ``timeline`` as it was: vehicle, trail up to it, its plan, the chase."""
        f = timeline[i]
        self.set_chase(*timeline.chase(i))
        self._place_vehicle(f.pose, timeline.trail(i, self.trail_len))
        if self._goal is not None:   # the bearing to the goal, which the chase camera may not see
            self._segments("/goal_line", np.stack([f.pose[:3].astype(np.float32), self._goal])[None], GOAL_LINE,
                           thickness=0.012)
        if f.plan is not None:
            self.draw_plan(f.plan)
        else:
            for name in ("/rollouts", "/rollouts_best", "/plan"):
                self._hide(name)

    def draw_plan(self, plan: PlanFrame, best_n: int | None = None) -> None:
        """``plan``'s cheapest ``best_n`` paths coloured by cost rank (the best
        ``BEST_THICK`` thicker), the chosen path blue and its end (the horizon) a ball."""
        if not self.rollouts_on():
            return
        if best_n is None:
            best_n = int(self.gui["best_n"].value) if "best_n" in self.gui else self.shown
        paths = plan.paths[:best_n] + np.float32((0.0, 0.0, PATH_LIFT))
        col = cost_colors(len(paths))
        k = min(BEST_THICK, len(paths))
        self._plan_handles["best"] = self._segments("/rollouts_best", *path_segments(paths[:k], col[:k]), 0.04)
        if len(paths) > k:
            # 3 cm: the fan's edges wide enough for the default camera's 2% of the frame
            # where the samples bunch (2.4 cm drew 1.9-2.2% on the demo's default episode).
            self._plan_handles["rollouts"] = self._segments("/rollouts", *path_segments(paths[k:], col[k:]), 0.03)
        else:
            self._hide("/rollouts")
        if plan.chosen is not None:
            ch = plan.chosen + np.float32((0.0, 0.0, PLAN_LIFT))
            self._plan_handles["plan"] = self._segments("/plan", np.stack([ch[:-1], ch[1:]], 1), PLAN_BLUE, 0.035)
            self._plan_handles["horizon"] = self.server.scene.add_icosphere(
                f"{WORLD}/horizon", radius=0.045, color=PLAN_BLUE, position=tuple(float(v) for v in ch[-1]))

    def show_rollouts(self, info, best_n: int | None = None) -> None:
        """MPPI samples ``info.rollouts [K, H, 6]`` coloured by cost and the chosen plan
        ``info.chosen [H, 6]`` (see :meth:`draw_plan`); ``best_n``: only the cheapest N."""
        pf = plan_frame(info)
        if pf is not None:
            self.draw_plan(pf, best_n)

    def show_plan(self, planner) -> None:
        """Whatever the planner's ``last_plan`` holds (MPPI info or WMVCT arcs)."""
        pf = plan_frame(getattr(planner, "last_plan", None))
        if pf is not None:
            self.draw_plan(pf)

    def show_predictions(self, true_xyz, predictions: dict[str, np.ndarray]) -> None:
        """True trajectory ``[H, 3]`` (black) and each model's prediction ``[H, 3]``."""
        colors = {"tal": PLAN_BLUE, "wmvct": (220, 40, 40)}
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
        with _viser_quiet(self.quiet):
            self.server.stop()
