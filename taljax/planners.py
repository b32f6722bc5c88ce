"""Navigation planners behind one interface, from open loop to TAL-MPPI.

Every planner (:class:`taljax.interfaces.Planner`) has ``name``, ``reset(goal, seed)``,
``act(obs) -> control [2]`` (throttle, steering in [-1, 1]) and ``last_plan`` (what the view draws: for MPPI the
:class:`taljax.mppi.PlanInfo`, for WMVCT the scored arcs; None otherwise). The observation
(:class:`NavObservation`) is what the robot has: odometry pose, the increment over the last
0.1 s, the latest elevation map (NaN = unknown) and the goal.

* ``ol``: open loop: constant throttle, the steering that the initial heading error asks for.
* ``rb``: rule based (Verti-Wheelers style): steer toward the goal; above a roll or pitch
  threshold slow down and steer away from the tilt.
* ``bc``: behaviour cloning (:mod:`taljax.models.bc`).
* ``wmvct``: the WMVCT planner: 11 arcs of 5 steps of 0.2 m scored with the WMVCT model
  (roll, pitch above 10 degrees, elevation change, steps too high to climb, leaving the
  map, goal distance); the best arc is tracked by heading control at a constant low
  throttle, replanning at 5 Hz.
* ``tal`` (fast), ``tal_reference``, ``mppi_wmvct``, ``mppi_explicit``, ``mppi_kinematic``:
  MPPI (:mod:`taljax.mppi`) with that model.

Jit boundaries: :func:`taljax.mppi.plan` (its jitted core, behind host-side input checks),
:func:`score_arcs` and :func:`bc_control`.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from taljax import checkpoint as ckpt
from taljax import geometry, models, mppi, patches
from taljax.interfaces import Planner
from taljax.models import wmvct
from taljax.terrain import ElevationMap, fill_nearest



@dataclasses.dataclass
class NavObservation:
    time: float                 # s since the start of the trial
    pose: np.ndarray            # [6] world pose (odometry)
    prev_delta: np.ndarray      # [6] increment over the last 0.1 s (heading-delta form)
    emap: ElevationMap          # robot-centric map, NaN where unknown
    goal: np.ndarray            # [2] world x, y


def filled_map(emap: ElevationMap, pose: np.ndarray, ride: float = 0.06) -> np.ndarray:
    """The map with unknown cells filled by the nearest known one (the data sets' rule);
    all unknown: flat at the ground under the robot."""
    h = np.asarray(emap.heights, np.float32)
    if not np.isfinite(h).any():
        return np.full(h.shape, pose[2] - ride, np.float32)
    return fill_nearest(h)[0].astype(np.float32)


def _heading_error(pose, goal) -> float:
    return float(geometry.wrap_angle(math.atan2(goal[1] - pose[1], goal[0] - pose[0]) - pose[5]))


class OpenLoop:
    name = "ol"
    last_plan = None

    def __init__(self, throttle: float = 0.5, gain: float = 1.5):
        self.throttle, self.gain = throttle, gain
        self._steer = None

    def reset(self, goal, seed: int = 0):
        self.goal, self._steer = np.asarray(goal, float), None

    def act(self, obs: NavObservation):
        if self._steer is None:
            self._steer = float(np.clip(self.gain * _heading_error(obs.pose, obs.goal), -1, 1))
        return np.array([self.throttle, self._steer])


class RuleBased:
    """Steer to the goal; react to tilt (positive roll raises the left side: steer right)."""

    name = "rb"
    last_plan = None

    def __init__(self, throttle: float = 0.5, slow: float = 0.3, gain: float = 1.5,
                 roll_limit: float = math.radians(20), pitch_limit: float = math.radians(20)):
        self.throttle, self.slow, self.gain = throttle, slow, gain
        self.roll_limit, self.pitch_limit = roll_limit, pitch_limit

    def reset(self, goal, seed: int = 0):
        self.goal = np.asarray(goal, float)

    def act(self, obs: NavObservation):
        roll, pitch = obs.pose[3], obs.pose[4]
        steer = float(np.clip(self.gain * _heading_error(obs.pose, obs.goal), -1, 1))
        throttle = self.throttle
        if abs(roll) > self.roll_limit:
            throttle, steer = self.slow, -math.copysign(0.8, roll)
        elif abs(pitch) > self.pitch_limit:
            throttle = self.slow
        return np.array([throttle, steer])


@functools.partial(jax.jit, static_argnames=("model",))
def bc_control(model, variables, heights, center, pose, prev_delta, goal):
    return model.apply(variables, model.features(heights, center, pose, prev_delta, goal))


class BehaviourCloning:
    name = "bc"
    last_plan = None

    def __init__(self, model, variables):
        self.model, self.variables = model, jax.tree_util.tree_map(jnp.asarray, variables)

    def reset(self, goal, seed: int = 0):
        self.goal = np.asarray(goal, float)

    def act(self, obs: NavObservation):
        h = filled_map(obs.emap, obs.pose)
        u = bc_control(self.model, self.variables, jnp.asarray(h), jnp.asarray(obs.emap.center, jnp.float32),
                       jnp.asarray(obs.pose, jnp.float32), jnp.asarray(obs.prev_delta, jnp.float32),
                       jnp.asarray(obs.goal, jnp.float32))
        return np.asarray(u, np.float64)


class Relabel:
    """DAgger's driver: ``actor`` drives and ``teacher`` is asked on the same observation
    every tick; its command is :attr:`last_label`, which a trial's log records beside the
    command sent (:func:`taljax.navigate.run_trial`: a ``label`` event), so that the policy
    learns the teacher's commands on the states it visits itself (Ross et al. 2011).
    ``beta``: the chance, drawn each tick from the trial's seed, that the teacher's command
    is sent instead (DAgger's mixture; 0 = the actor always drives)."""

    def __init__(self, actor, teacher, beta: float = 0.0):
        _check_beta(beta)
        self.actor, self.teacher, self.beta = actor, teacher, float(beta)
        self.name = f"{actor.name}+{teacher.name}"
        self.last_label = None

    @property
    def last_plan(self):
        """The teacher's last plan: a teacher without a finite sample ends the trial."""
        return self.teacher.last_plan

    def reset(self, goal, seed: int = 0):
        self.actor.reset(goal, seed)
        self.teacher.reset(goal, seed)
        self.rng = np.random.default_rng([seed, 31])
        self.last_label = None

    def act(self, obs: NavObservation):
        self.last_label = np.asarray(self.teacher.act(obs), np.float64)
        u = np.asarray(self.actor.act(obs), np.float64)
        return self.last_label if self.rng.random() < self.beta else u


@dataclasses.dataclass(frozen=True)
class ArcConfig:
    """The WMVCT planner's arcs and cost (static)."""

    n_arcs: int = 11
    steps: int = 5
    step_length: float = 0.2            # m
    tilt_limit: float = math.radians(10)
    tilt_weight: float = 10.0
    elevation_weight: float = 2.0       # per metre of |dz| along the arc
    climb_limit: float = 0.12           # m: a rise per step beyond this gets the robot stuck
    stuck_weight: float = 50.0
    map_weight: float = 100.0
    map_margin: float = 0.15
    goal_weight: float = 4.0
    throttle: float = 0.45
    heading_gain: float = 2.0
    replan_ticks: int = 2               # 5 Hz at the 10 Hz control rate


@functools.partial(jax.jit, static_argnames=("model", "cfg"))
def score_arcs(model, variables, heights, center, pose, goal, cfg: ArcConfig):
    """Poses ``[A, S, 6]`` along the arcs and their costs ``[A]`` (the WMVCT planner's core)."""
    g = variables["gains"]
    kappa = wmvct.curvature(g, jnp.linspace(-1.0, 1.0, cfg.n_arcs))                   # [A] 1/m
    s = cfg.step_length * jnp.arange(1, cfg.steps + 1)                                # [S] arc length
    dyaw = kappa[:, None] * s[None, :]
    # The chord as sin/kappa, not wmvct.chord's sinc form: equal to rounding, but the
    # committed navigation results were driven with this form, and closed loops amplify
    # rounding into different paths.
    safe = jnp.where(jnp.abs(kappa) < 1e-6, 1e-6, kappa)[:, None]
    fwd = jnp.where(jnp.abs(kappa[:, None]) < 1e-6, s[None, :], jnp.sin(dyaw) / safe)
    left = jnp.where(jnp.abs(kappa[:, None]) < 1e-6, 0.0, (1 - jnp.cos(dyaw)) / safe)
    c, sn = jnp.cos(pose[5]), jnp.sin(pose[5])
    x = pose[0] + c * fwd - sn * left
    y = pose[1] + sn * fwd + c * left
    yaw = pose[5] + dyaw
    res = model.config.resolution
    xy_map = jnp.stack([x - center[0], y - center[1]], -1)
    z = patches.map_height(heights, res, xy_map) + g["ride"]
    pm = jnp.stack([xy_map[..., 0], xy_map[..., 1], yaw], -1)
    patch = jax.vmap(jax.vmap(lambda p: patches.extract_patch(heights, model.config.patch_geometry, p)))(pm)
    roll, pitch = model.attitude(variables, patch)
    z0 = patches.map_height(heights, res, pose[:2] - center) + g["ride"]
    dz = jnp.diff(jnp.concatenate([jnp.full((cfg.n_arcs, 1), z0), z], 1), axis=1)
    half = model.config.map_length / 2 - cfg.map_margin
    outside = jnp.any(jnp.abs(xy_map) > half, axis=-1)
    tilt = jax.nn.relu(jnp.abs(roll) - cfg.tilt_limit) + jax.nn.relu(jnp.abs(pitch) - cfg.tilt_limit)
    d_goal = jnp.linalg.norm(jnp.stack([x[:, -1], y[:, -1]], -1) - goal, axis=-1)
    cost = (cfg.tilt_weight * jnp.sum(tilt, 1) + cfg.elevation_weight * jnp.sum(jnp.abs(dz), 1)
            + cfg.stuck_weight * jnp.any(dz > cfg.climb_limit, 1) + cfg.map_weight * jnp.any(outside, 1)
            + cfg.goal_weight * d_goal)
    poses = jnp.stack([x, y, z, roll, pitch, yaw], -1)
    return poses, cost


class WMVCTPlanner:
    name = "wmvct"

    def __init__(self, model, variables, cfg: ArcConfig = ArcConfig()):
        self.model, self.variables, self.cfg = model, jax.tree_util.tree_map(jnp.asarray, variables), cfg
        self.last_plan = None

    def reset(self, goal, seed: int = 0):
        self.goal = np.asarray(goal, float)
        self._tick = 0
        self._target = None
        self.last_plan = None

    def act(self, obs: NavObservation):
        cfg = self.cfg
        if self._tick % cfg.replan_ticks == 0 or self._target is None:
            h = filled_map(obs.emap, obs.pose)
            poses, cost = score_arcs(self.model, self.variables, jnp.asarray(h),
                                     jnp.asarray(obs.emap.center, jnp.float32), jnp.asarray(obs.pose, jnp.float32),
                                     jnp.asarray(obs.goal, jnp.float32), cfg)
            poses, cost = np.asarray(poses), np.asarray(cost)
            best = int(np.argmin(cost))
            self._target = poses[best, -1, :2]
            self.last_plan = {"arcs": poses, "costs": cost, "best": best}
        self._tick += 1
        err = _heading_error(obs.pose, self._target)
        return np.array([cfg.throttle, float(np.clip(cfg.heading_gain * err, -1, 1))])


class MPPIPlanner:
    """MPPI with a model (:class:`taljax.mppi.Planner`: ``workers`` host threads share each
    plan's rollouts; 1, the default, is :func:`taljax.mppi.plan` bitwise). With the guide
    on (``guide_cells``) it computes the guide's field once a map (:meth:`_guide`), not
    once a plan."""

    def __init__(self, name: str, model, variables, config: mppi.MPPIConfig = mppi.MPPIConfig(), workers: int = 1):
        config.validate()
        self.name, self.model, self.config = name, model, config
        self.planner = mppi.Planner(config, model, variables, workers=workers)
        self.variables = self.planner.variables
        self.last_plan = None

    def reset(self, goal, seed: int = 0):
        self.goal = np.asarray(goal, float)
        self.state = mppi.init_state(self.config, jax.random.PRNGKey(seed))
        self.last_plan = None
        self._field = None

    def _guide(self, o):
        """The guide's field for this map and goal: computed when the filled heights, the
        map's centre or the goal differ from the last plan's, else the last one
        (:func:`taljax.mppi.guide_field` is a function of those three alone). By content,
        not by the map object: a ROS node resamples each map into a new one, and a
        standing robot's new map has the old centre."""
        key = (np.asarray(o.heights), np.asarray(o.center), np.asarray(o.goal))
        last = self._field
        if last is None or not all(np.array_equal(a, b) for a, b in zip(key, last[0])):
            self._field = last = (key, mppi.guide_field(self.config, self.model, self.variables, o))
        return last[1]

    def act(self, obs: NavObservation):
        h = filled_map(obs.emap, obs.pose)
        o = mppi.observation(h, obs.emap.center, obs.pose, obs.goal, obs.prev_delta)
        if self.config.guide_cells:
            o = o._replace(guide=self._guide(o))
        u, self.state, info = self.planner(self.state, o)
        self.last_plan = info
        return np.asarray(u, np.float64)


def _load(name: str, path: str | None, kind: str, preset: str | None = None):
    c = ckpt.load(path or ckpt.default_path(name), model=kind, preset=preset)
    return c.model, c.variables


# MPPI for navigation: the library defaults, with a forward throttle floor (0.4). Below
# that the robot stalls against rocks that the learned models predict it will creep over
# (asked for 0.03 throttle against a rock, TAL predicted a 0.9 rad pivot in 2 s where the
# robot does not move). The floor was chosen on validation layouts 1-20 of both course
# kinds, disjoint from the test layouts (``experiments/navigation.py --floors``): TAL-MPPI
# with the paper-data model reached the goal on 16 + 8 of 20 + 20 (tricky + hard) at 0.2,
# 18 + 14 at 0.35, 17 + 15 at 0.4; 0.35 is the lower of the two best. With the shipped
# course-trained model: 20 + 13, 19 + 14, 19 + 12; with it and the belly term below: 20 + 14,
# 19 + 16, 19 + 17; with the tilt weights below too: 19 + 18, 19 + 16, 19 + 19, and on
# layouts 21-40 20 + 16 at 0.35, 20 + 17 at 0.4: the floor is 0.4 since then.
# The high-centring term (``belly_weight``): TAL-MPPI stalled on field rocks under the
# chassis while its model predicted progress (hard validation layouts: 9 of 16 failures
# stuck). On layouts 1-40 of both kinds it reached 39 + 24 goals without the term, 39 + 31
# at a 0.045 m belly clearance, 39 + 32 at 0.035 (MPPI with the explicit patch: 35 + 37
# without, hard 34 at 0.045). 0.045 m is 60% of the skid plate's 0.075 m at rest: room for
# suspension travel, and for the 4.5 cm map cells rounding rock tops down.
# Tilt weights: the library's (2 and 1 per rad above 0.17 rad, as the reference planner)
# let TAL-MPPI average 5° of roll on tricky layouts, against WMVCT's 3.4°. With 40 and 20
# per rad above 0.05 rad it reached 39 + 32 validation goals (39 + 31 before) at 2.7° roll
# and 1.4° pitch on tricky layouts (hard: 5.8° and 3.0°, from 10°); 15 and 8 above 0.08:
# 40 + 31 at 3.6° and 1.9°.
# Ground tilt (``map_tilt``): the tilt terms count the larger of the model's attitude and
# the ground's under the four wheels (:func:`mppi.map_tilt`). The learned models are more
# accurate than the plane fit on average but miss its tail (hard test transitions, 20-step
# open-loop roll error: TAL fast 7.9° mean, 68° at the 99th percentile; kinematic 9.9°
# and 58°): TAL-MPPI's hard validation failures included rollovers its model did not see
# coming. On layouts 1-40 of both kinds TAL-MPPI reached 40 + 37 goals with it (39 + 36
# without) at 1.4° / 0.8° mean roll / pitch on tricky layouts (2.6° / 1.5°), and 1.7° /
# 1.5° on hard ones (5.3° / 2.4°); MPPI with the explicit patch 40 + 37 (39 + 33), with
# the kinematic model 40 + 32 (40 + 35: its attitude is already the plane fit), with
# WMVCT 36 + 22 (37 + 20).
# Smoothing (a 5-step moving average of the updated sequence): without it the steering
# jumped between plans (-1, 0.66, -1, 0.41 on four ticks before a stall on hard layout 7),
# so the driven line left the planned one by more than the width of the gaps between field
# rocks. TAL-MPPI: hard layouts 1-40 37 goals unsmoothed, 37 at width 3, 38 at 5, 38 at 7
# (more roll); checked on fresh hard layouts 41-80: 38 unsmoothed, 40 at width 5, mean roll
# / pitch 2.0° / 1.8° to 1.1° / 0.7°. Tricky 1-40 at width 5: 40, at 0.9° / 0.5°. The
# other MPPI planners on layouts 1-40 at width 5: kinematic 40 + 39, explicit patch 40 + 35,
# WMVCT 38 + 25.
# Every choice above was made on courses without side walls, where the MPPI planners
# mostly drove round the testbed on the flat floor. On the walled courses
# (terrain.COURSE_WALL_GAP; the goal is only reachable across the rocks) this config gives,
# on layouts 1-40 of both kinds: TAL 39 + 19, kinematic 37 + 14, explicit patch 39 + 15,
# WMVCT model 35 + 7 (WMVCT arcs: 38 + 6). Checked there afterwards, hard layouts 1-40,
# TAL-MPPI goals (kinematic in brackets), one change each: no map_tilt 20; horizon 15:
# 14 (15), 30: 13, 40: 6; 1000 samples 15; 2 iterations 18; goal and terminal weights 15:
# 15 (15), 40: 20 (16); floor 0.55: 16 (16); backing out of stalls (MPPI in reverse for
# 1.5 s after 2 s with under 3 cm of progress) 19 (15), on layouts 41-80 19 (19); a cost
# on the model predicting under half the commanded speed, weight 10: 16 (14), 30: 14.
# None is clearly better than the config as it stands (19), so it stays. Across 15 such
# runs (both models) a layout was reached by 0-14 of them, 3 by none, none by all: here
# one layout's outcome is close to a coin flip, and only many layouts rank planners.
# The guide (guide_cells: the goal terms pay a cost-to-go from the model's own probes,
# taljax.mppi.guide), pre-registered (experiments/results/guide): with goal and terminal
# weights 20, TAL-MPPI 67 of 100 hard validation layouts (41-140) against 52, then 95 of
# 200 fresh hard layouts (4000-4199) against the shipped 80, kinematic 81, explicit patch
# 83 (Holm p 0.16-0.22), Table 1 8 of 10: it stays off.
NAV_MPPI = mppi.MPPIConfig(u_min=(0.4, -1.0), belly_weight=20.0, belly_clearance=0.045,
                           roll_weight=40.0, pitch_weight=20.0, tilt_threshold=0.05, map_tilt=True,
                           smoothing=5)


@dataclasses.dataclass(frozen=True)
class PlannerSpec:
    """One registered planner: its name, a line for help texts, how to build it from an
    optional checkpoint and the MPPI config, and whether its model ships with the package."""

    name: str
    description: str
    build: Callable[..., Planner]    # (checkpoint, MPPI config, workers) for an MPPI planner, else (checkpoint, config)
    shipped: bool = True
    mppi: bool = False               # an MPPIPlanner: takes the MPPI config and ``workers``
    model_file: str | None = None    # its shipped checkpoint's name (checkpoint.default_path), if any


def _reference(checkpoint, cfg, workers=1):
    if checkpoint is None:
        raise ckpt.CheckpointError("tal_reference needs --checkpoint (a trained reference TAL; not shipped)")
    return MPPIPlanner("tal_reference", *_load("tal_fast", checkpoint, "tal", "reference"), cfg, workers)


def _kinematic(checkpoint, cfg, workers=1):
    k = models.kinematic()
    return MPPIPlanner("mppi_kinematic", k, k.init(), cfg, workers)


# The planners by name, in the order help texts and the view list them: one place for names.
REGISTRY: dict[str, PlannerSpec] = {s.name: s for s in (
    PlannerSpec("tal", "MPPI with TAL fast (the shipped checkpoint)",
                lambda ck, cfg, w: MPPIPlanner("tal", *_load("tal_fast", ck, "tal", "fast"), cfg, w), mppi=True,
                model_file="tal_fast"),
    PlannerSpec("tal_reference", "MPPI with TAL reference (needs --checkpoint: not shipped)", _reference,
                shipped=False, mppi=True),
    PlannerSpec("mppi_kinematic", "MPPI with a kinematic Ackermann model, attitude from the map", _kinematic,
                mppi=True),
    PlannerSpec("mppi_explicit", "MPPI with TAL's heads on the footprint patch",
                lambda ck, cfg, w: MPPIPlanner("mppi_explicit", *_load("explicit", ck, "explicit"), cfg, w),
                mppi=True, model_file="explicit"),
    PlannerSpec("mppi_wmvct", "MPPI with the WMVCT model",
                lambda ck, cfg, w: MPPIPlanner("mppi_wmvct", *_load("wmvct", ck, "wmvct"), cfg, w), mppi=True,
                model_file="wmvct"),
    PlannerSpec("wmvct", "WMVCT's arc planner", lambda ck, cfg: WMVCTPlanner(*_load("wmvct", ck, "wmvct")),
                model_file="wmvct"),
    PlannerSpec("rb", "rule based: steer to the goal, away from tilt", lambda ck, cfg: RuleBased()),
    PlannerSpec("bc", "behaviour cloning", lambda ck, cfg: BehaviourCloning(*_load("bc", ck, "bc")), model_file="bc"),
    PlannerSpec("ol", "open loop: the initial heading, constant throttle", lambda ck, cfg: OpenLoop()),
)}
PLANNERS = tuple(REGISTRY)                                        # every name
SHIPPED = tuple(n for n, spec in REGISTRY.items() if spec.shipped)  # those that run without a checkpoint


def make(name: str, checkpoint: str | None = None, mppi_config: mppi.MPPIConfig | None = None,
         workers: int = 1) -> Planner:
    """A planner by name (:data:`REGISTRY`); ``checkpoint`` overrides the shipped model
    (required for ``tal_reference``: its checkpoint is too large to ship); ``workers``:
    host threads per plan of an MPPI planner (:class:`taljax.mppi.Planner`)."""
    spec = REGISTRY.get(name)
    if spec is None:
        raise ValueError(f"unknown planner {name!r}; choose from {', '.join(PLANNERS)}")
    check_workers(name, workers)
    if spec.mppi:
        return spec.build(checkpoint, mppi_config or NAV_MPPI, workers)
    return spec.build(checkpoint, mppi_config or NAV_MPPI)


def check_workers(name: str, workers) -> None:
    """Raise ``ValueError`` unless ``workers`` is an integer >= 1, and 1 for a planner
    that is not MPPI (it has no rollouts to share)."""
    mppi.check_workers(workers)
    spec = REGISTRY.get(name)
    if workers > 1 and spec is not None and not spec.mppi:
        raise ValueError(f"workers={workers}: {name} is not an MPPI planner (workers share an MPPI plan's rollouts)")


def overrides(config: mppi.MPPIConfig) -> dict[str, Any]:
    """The fields of ``config`` that differ from :data:`NAV_MPPI`, as hashable values: the
    ``mppi_kw`` that :class:`PlannerFactory` and :func:`taljax.navigate.run_trials` take to
    build that config (``dataclasses.replace(NAV_MPPI, **overrides(c)) == c``)."""
    return {f.name: getattr(config, f.name) for f in dataclasses.fields(config)
            if getattr(config, f.name) != getattr(NAV_MPPI, f.name)}


@dataclasses.dataclass(frozen=True)
class PlannerFactory:
    """A picklable, hashable recipe for a planner (:func:`make`'s arguments): what a trial
    worker builds its planner from. ``mppi_kw``: ``(field, value)`` pairs replacing
    :data:`NAV_MPPI`'s (MPPI planners only); ``workers``: host threads per MPPI plan.
    ``teacher``: the planner is :class:`Relabel` of this one and the shipped ``teacher``
    (its own defaults: :data:`NAV_MPPI`, one thread)."""

    name: str
    checkpoint: str | None = None
    mppi_kw: tuple[tuple[str, Any], ...] = ()
    workers: int = 1
    teacher: str | None = None        # a shipped planner asked on every observation (:class:`Relabel`)
    beta: float = 0.0                 # with a teacher: the chance it drives a tick

    def __post_init__(self):
        check_teacher(self.teacher, self.beta)
        for name in (self.name, self.teacher):
            if name is not None and name not in REGISTRY:
                raise ValueError(f"unknown planner {name!r}; choose from {', '.join(PLANNERS)}")
        check_workers(self.name, self.workers)

    def __call__(self) -> Planner:
        actor = make(self.name, self.checkpoint, dataclasses.replace(NAV_MPPI, **dict(self.mppi_kw)), self.workers)
        return actor if self.teacher is None else Relabel(actor, make(self.teacher), self.beta)


def _check_beta(beta: float) -> None:
    if not 0.0 <= beta <= 1.0:
        raise ValueError(f"beta is a probability, in [0, 1], not {beta:g}")


def shipped_checkpoint(name: str) -> str | None:
    """The path of the checkpoint planner ``name`` loads when given none (None: it has no
    model file, or none ships)."""
    spec = REGISTRY[name]
    return ckpt.default_path(spec.model_file) if spec.model_file and spec.shipped else None


def check_teacher(teacher: str | None, beta: float) -> None:
    """Raise ``ValueError`` unless ``teacher`` is None or a planner that runs without a
    checkpoint (:data:`SHIPPED`) and ``beta`` a probability (0 without a teacher)."""
    if teacher is None:
        if beta:
            raise ValueError(f"beta={beta:g} is the chance the teacher drives: it needs a teacher")
        return
    if teacher not in SHIPPED:
        raise ValueError(f"teacher {teacher!r}: choose a planner that runs without a checkpoint "
                         f"({', '.join(SHIPPED)})")
    _check_beta(beta)
