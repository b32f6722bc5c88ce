"""Closed-loop navigation trials: a planner drives the simulated robot across a rock course.

A trial: the robot starts before the testbed, the goal lies beyond it
(:func:`taljax.terrain.course`, or any terrain file with a start and goal). Every 0.1 s the
planner gets a :class:`taljax.planners.NavObservation` (odometry pose, the last increment,
the latest 5 Hz elevation map from :class:`taljax.sim.perception.ElevationMapper`) and
returns a command. Outcomes:

* ``success``: within ``goal_tolerance`` m of the goal before ``time_limit_s``;
* ``rollover``: |roll| or |pitch| beyond 75 degrees for 0.5 s (:class:`taljax.sim.driver.MonitorConfig`);
* ``stuck``: less than 5 cm of progress in 5 s (same monitor as the data collection);
* ``timeout``: none of these by the time limit (or the robot left the terrain grid upright;
  leaving it tumbling is a rollover);
* ``non_finite``: an MPPI plan had no sample with a finite cost (``PlanInfo.finite`` 0:
  the model returned NaN or infinity for every one), so its command is only the kept warm
  start: the trial ends there, with the reason, rather than drive it until a timeout.

Timing modes:

* ``lockstep`` (default): the simulation waits for the planner; each command acts for 0.1 s.
* ``realtime``: the simulation runs on while the planner computes; a command takes effect
  only after the measured planning time times ``compute_scale`` (emulating a slower
  onboard computer), and the next plan starts from the state at that moment. A planner
  faster than the 10 Hz control rate waits for the next tick.

Trials are seeded: trial ``i`` of ``run_trials(seed=s)`` drives course layout ``s + i`` with
sensor noise and MPPI keys from the same number. Lockstep trials are reproducible
exactly; realtime trials depend on measured compute times.

Comparing planners on the same layouts: :func:`wilson_interval` (a success rate's 95%
interval), :func:`paired_comparison` (layouts only one of two planners got across, and
the exact sign test on them: the layouts are shared, so they are paired samples) and
:func:`holm_adjust` (p-values of several such comparisons, adjusted for their number).
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import statistics
import time
from typing import Any, Callable

import numpy as np

from taljax import geometry
from taljax import terrain as T
from taljax.journal import TrialJournal, checkpoint_file, run_key  # noqa: F401 (TrialJournal: this module's API)
from taljax.interfaces import PITCH, ROLL, X, XYZ, Y
from taljax.sim.driver import Monitor, MonitorConfig
from taljax.sim.perception import ElevationMapper, MapConfig
from taljax.sim.world import Simulator
from taljax.trial_stats import (OUTCOMES, holm_adjust, paired_comparison, summarize,  # noqa: F401 (this module's API)
                                 trial_record, wilson_interval)

MODES = ("lockstep", "realtime")
TICK = 0.1  # s: the control period
ODOM_RATE_HZ = 50.0  # odometry a trial's log receives: the rate taljax simulate records (record.BagSpec)
MAX_TRIALS = 100_000  # one run's trials: their records are held in memory until it ends


class NavigationError(ValueError):
    """Bad trial input (terrain, goal, mode), with the reason."""


@dataclasses.dataclass(frozen=True)
class TrialConfig:
    time_limit_s: float = 60.0
    goal_tolerance: float = 0.3
    mode: str = "lockstep"
    compute_scale: float = 1.0
    level: str = "tricky"                  # course generator when no terrain file is given
    map: MapConfig = MapConfig()
    monitor: MonitorConfig = MonitorConfig()
    record_plans: bool = False             # keep every plan's chosen trajectory (for pictures)

    def validate(self) -> None:
        if self.mode not in MODES:
            raise NavigationError(f"unknown mode {self.mode!r}; choose from {', '.join(MODES)}")
        if not (self.time_limit_s > 0 and self.goal_tolerance > 0 and self.compute_scale > 0):
            raise NavigationError("time limit, goal tolerance and compute scale must be positive")
        if self.level not in T.COURSES:
            raise NavigationError(f"unknown course {self.level!r}; choose from {', '.join(T.COURSES)}")


def start_and_goal(ter: T.Terrain, goal=None) -> tuple[np.ndarray, np.ndarray]:
    """Start ``(x, y, yaw)`` and goal ``(x, y)``: the terrain's own, else before and beyond its
    testbed (or its x extent) on the centre line; a given ``goal`` must lie on the terrain."""
    x0, x1, y0, y1 = ter.extent
    p = ter.params or {}
    if "start" in p:
        start = np.asarray(p["start"], float)
    elif "testbed" in p:
        start = np.array([p["testbed"][0] - 0.9, 0.5 * (p["testbed"][2] + p["testbed"][3]), 0.0])
    else:
        start = np.array([x0 + 1.0, 0.5 * (y0 + y1), 0.0])
    if goal is None:
        if "goal" in p:
            goal = p["goal"]
        elif "testbed" in p:
            goal = [p["testbed"][1] + 0.9, start[1]]
        else:
            goal = [x1 - 1.0, start[1]]
    goal = np.asarray(goal, float)
    margin = 0.3
    if not (x0 + margin <= goal[0] <= x1 - margin and y0 + margin <= goal[1] <= y1 - margin):
        raise NavigationError(f"goal ({goal[0]:.2f}, {goal[1]:.2f}) is outside the terrain "
                              f"(x {x0:.2f}..{x1:.2f}, y {y0:.2f}..{y1:.2f}, less {margin} m)")
    if not (x0 + margin <= start[0] <= x1 - margin and y0 + margin <= start[1] <= y1 - margin):
        raise NavigationError(f"start ({start[0]:.2f}, {start[1]:.2f}) is outside the terrain")
    start[2] = math.atan2(goal[1] - start[1], goal[0] - start[0]) if "start" not in p else start[2]
    return start, goal


class StopTrial(Exception):
    """Raised by a trial callback to end the trial early (outcome ``stopped``)."""


def run_trial(planner, ter: T.Terrain, seed: int, cfg: TrialConfig = TrialConfig(), goal=None,
              callback=None, timer: Callable[[], float] = time.perf_counter, log=None) -> dict[str, Any]:
    """Drive one trial; returns its record (outcome, time, path, attitude, planning rate).

    ``callback(t, pose, planner, compute_s)``, if given, runs after every plan (the view
    hooks in here); it may raise :class:`StopTrial`. ``timer()`` (seconds) measures each
    plan's compute time, which realtime mode turns into simulated delay; a test passes a
    clock of its own to make that delay exact. ``log`` (a
    :class:`taljax.interfaces.TrialLog`, e.g. a :class:`taljax.bag.BagWriter`) receives
    what the robot saw and did, stamped on the simulator's clock as ``taljax simulate``
    stamps (the trial starts once the robot settled, at ``t0`` > 0): the odometry at
    :data:`ODOM_RATE_HZ`, each elevation map, each command, and the events ``start``,
    ``goal``, a ``label`` beside each command where the planner has a teacher
    (:class:`taljax.planners.Relabel`) and, last, the outcome's. The trial is the same
    with or without it (the physics steps the same counts, split at the odometry's instants).
    """
    from taljax.planners import NavObservation

    cfg.validate()
    start, goal = start_and_goal(ter, goal)
    sim, mapper, monitor, pose, emap = _start_trial(planner, ter, seed, cfg, start, goal)
    t0 = sim.time
    map_period = 1.0 / cfg.map.rate_hz
    clock = {"next_tick": TICK, "next_map": map_period, "emap": emap, "outcome": None, "reason": "",
             "steps": int(round(t0 / sim.timestep))}    # the simulator's steps: the odometry's phase is simulate's
    poses, times, compute, plans = [pose.copy()], [0.0], [], []
    eps = 0.5 * sim.timestep
    per_odom = max(1, int(round(1.0 / (ODOM_RATE_HZ * sim.timestep))))
    if log is not None:
        # The stuck monitor's window, so that a reader of the bag knows when a stuck robot stalled.
        log.event(t0, "start", pose=_rounded(pose), stuck_window_s=cfg.monitor.stuck_window_s)
        log.event(t0, "goal", xy=_rounded(goal))
        log.odometry(t0, sim.state())
        log.elevation_map(dataclasses.replace(emap, time=t0 + emap.time))

    def step(seconds):
        """``sim.step_seconds``, the log given the odometry at its instants on the way."""
        n = max(int(round(seconds / sim.timestep)), 0)
        while n > 0:
            k = n if log is None else min(n, per_odom - clock["steps"] % per_odom)
            sim.step(k)
            clock["steps"] += k
            n -= k
            if log is not None and clock["steps"] % per_odom == 0 and sim.is_finite():
                log.odometry(sim.time, sim.state())

    def control(u):
        sim.set_control(*u)
        if log is not None:
            log.command(sim.time, float(u[0]), float(u[1]))
            label = getattr(planner, "last_label", None)   # a teacher's command (planners.Relabel)
            if label is not None:
                log.event(sim.time, "label", u=_rounded(label))

    def on_tick(t, p):
        """Bookkeeping at a control-tick boundary: map, record, monitor, end conditions."""
        fresh = t >= clock["next_map"] - eps
        if fresh:
            clock["emap"] = mapper.observe(p, t)
            clock["next_map"] += map_period
        poses.append(p.copy())
        times.append(t)
        clock["outcome"], clock["reason"] = judge(sim, monitor, t, p, goal, cfg)
        if fresh and log is not None and clock["outcome"] is None:   # the maps the planner was given
            log.elevation_map(dataclasses.replace(clock["emap"], time=t0 + clock["emap"].time))

    def advance(seconds):
        """Run the simulation ``seconds`` on, handling every tick boundary crossed."""
        end = sim.time - t0 + seconds
        while clock["outcome"] is None and sim.time - t0 < end - eps:
            now = sim.time - t0
            step(min(end, clock["next_tick"]) - now)
            now = sim.time - t0
            if now >= clock["next_tick"] - eps:
                on_tick(now, sim.state().pose)
                clock["next_tick"] += TICK

    while clock["outcome"] is None:
        p = sim.state().pose
        prev = poses[-2] if len(poses) > 1 else p
        obs = NavObservation(sim.time - t0, p, geometry.heading_delta(prev, poses[-1]), clock["emap"], goal)
        u, dt_plan = _act(planner, obs, timer, plans if cfg.record_plans else None)
        compute.append(dt_plan)
        bad = _no_finite_sample(planner)
        if bad:
            clock["outcome"], clock["reason"] = "non_finite", bad
            break
        if callback is not None:
            try:
                callback(sim.time - t0, p, planner, dt_plan)
            except StopTrial:
                clock["outcome"], clock["reason"] = "stopped", "stopped by the caller"
                break
        if cfg.mode == "lockstep":
            control(u)
            advance(TICK)
            continue
        # Realtime: the old command acts while the planner computes.
        delay = dt_plan * cfg.compute_scale
        advance(delay)
        control(u)
        # A planner faster than the control rate waits for the next tick.
        wait = clock["next_tick"] - (sim.time - t0)
        if delay < TICK and wait > eps:
            advance(wait)
    if log is not None:
        log.event(sim.time, clock["outcome"], reason=clock["reason"], pose=_rounded(np.nan_to_num(poses[-1])))
    rec = trial_record(seed, clock["outcome"], clock["reason"], times, poses, start, goal,
                       **_compute_rates(compute, cfg))
    if cfg.record_plans:
        rec["plans_xyz"] = [p.round(4).tolist() for p in plans]
    return rec


def _rounded(v) -> list[float]:
    return [round(float(x), 6) for x in v]


def _compute_rates(compute: list[float], cfg: TrialConfig) -> dict[str, Any]:
    """Plans, median compute time and the planning / control rates of a trial's plan times (s)."""
    med = statistics.median(compute) if compute else float("nan")
    eff = cfg.compute_scale * med if cfg.mode == "realtime" else med
    return {"plans": len(compute), "compute_ms_median": med * 1e3, "planning_hz": float(1.0 / max(eff, 1e-9)),
            "control_hz": (float(min(1.0 / TICK, 1.0 / max(eff, 1e-9))) if cfg.mode == "realtime" else 1.0 / TICK)}


def _act(planner, obs, timer, plans: list | None):
    """The planner's command ``[2]`` and its compute time (s); MPPI's chosen path ``[H, 3]``
    appended to ``plans`` where given."""
    from taljax.mppi import PlanInfo

    c0 = timer()
    u = np.asarray(planner.act(obs), float)
    dt_plan = timer() - c0
    if plans is not None and isinstance(planner.last_plan, PlanInfo):
        plans.append(np.asarray(planner.last_plan.chosen)[:, XYZ])
    return u, dt_plan


def _no_finite_sample(planner) -> str:
    """The reason to end a trial if the planner's last plan (an MPPI plan's
    :class:`taljax.mppi.PlanInfo`) had no sample with a finite cost, else ``""``. Reads
    the count the plan computed already (its command is on the host: no wait)."""
    from taljax.mppi import PlanInfo

    info = getattr(planner, "last_plan", None)
    if not isinstance(info, PlanInfo) or info.finite is None or int(info.finite) > 0:
        return ""
    return (f"no finite sample in the plan: all {np.shape(info.costs)[-1]} samples' costs were NaN or infinite "
            f"(the model or the cost diverged)")


def _start_trial(planner, ter: T.Terrain, seed: int, cfg: TrialConfig, start, goal):
    """The robot placed at ``start``, the mapper's first map, the planner compiled and
    warmed up outside the clock (compile time is not planning time), the monitor reset."""
    from taljax.planners import NavObservation

    sim = Simulator(ter)
    sim.reset(start[0], start[1], start[2])
    mapper = ElevationMapper(ter, cfg.map, np.random.default_rng([seed, 17]))
    monitor = Monitor(cfg.monitor)
    pose = sim.state().pose.copy()
    emap = mapper.observe(pose, 0.0)
    planner.reset(goal, seed)
    planner.act(NavObservation(0.0, pose, geometry.heading_delta(pose, pose), emap, goal))
    planner.reset(goal, seed)
    monitor.reset(0.0)
    return sim, mapper, monitor, pose, emap


def judge(sim: Simulator, monitor: Monitor, t: float, p: np.ndarray, goal: np.ndarray,
          cfg: TrialConfig) -> tuple[str | None, str]:
    """The trial's state at a control tick (``t`` s since its start, pose ``p`` [6]):
    ``(outcome, reason)``, outcome None while it goes on. Feeds ``monitor`` the pose, so
    call it once a tick (10 Hz), as :func:`run_trial` and ``taljax ros1 sim`` do."""
    ev = monitor.update(t, p)
    if not sim.is_finite():
        return "rollover", "simulation diverged"
    if ev is not None:
        return ev, ""
    if math.hypot(p[X] - goal[0], p[Y] - goal[1]) <= cfg.goal_tolerance:
        return "success", ""
    if not sim.in_bounds(0.3):
        tumbling = max(abs(p[ROLL]), abs(p[PITCH])) > cfg.monitor.rollover_angle
        return ("rollover" if tumbling else "timeout"), "left the terrain" + (" tumbling" if tumbling else "")
    if t >= cfg.time_limit_s - 0.5 * sim.timestep:
        return "timeout", "time limit"
    return None, ""


# ---------------------------------------------------------------------------------------
# Many trials: on both cores, or as tasks on a Ray cluster (taljax.executor)

_WORKER: dict[str, Any] = {}
MEASURED = ("compute_ms_median", "planning_hz", "control_hz")   # record fields timed, not simulated


def _init_worker(threads: int):
    # One XLA thread pool per process, sized to its share of the cores.
    os.environ.setdefault("XLA_FLAGS", f"--xla_cpu_multi_thread_eigen={'true' if threads > 1 else 'false'} "
                                       f"intra_op_parallelism_threads={threads}")


def _unit_worker(threads: int, cache: str | None):
    """A trial worker's set-up (a pool process or a Ray worker), before JAX is imported:
    its share of the cores, and the driver's compilation cache (one compile, not one a
    worker; on another machine a cache of the same path there)."""
    _init_worker(threads)
    from taljax import _cache

    if cache:
        _cache.enable(cache)


def _trial_job(name, checkpoint, mppi_kw, workers, teacher, terrain, cfg, goal, outputs, remote, seed):
    """One trial (a unit of :mod:`taljax.executor`); ``checkpoint`` and ``terrain`` are
    paths, or :class:`taljax.executor.FileBlob` s sent to a machine without the driver's
    disk. ``outputs`` (a :class:`taljax.trial_outputs.TrialOutputs`, or None): the files
    the trial writes, here or (``remote``) as bytes in its record. ``teacher``: None, or
    ``(planner, beta)`` (:class:`taljax.planners.Relabel`)."""
    from taljax import executor, planners

    ck_key = checkpoint.digest if isinstance(checkpoint, executor.FileBlob) else checkpoint
    key = (name, ck_key, tuple(sorted(mppi_kw.items())), workers, teacher)
    if _WORKER.get("key") != key:
        ck = executor.land(checkpoint) if isinstance(checkpoint, executor.FileBlob) else checkpoint
        _WORKER["planner"] = planners.PlannerFactory(name, ck, tuple(sorted(mppi_kw.items())), workers,
                                                     *(teacher or (None, 0.0)))()
        _WORKER["key"] = key
    about = {"mppi": mppi_kw, "workers": workers, "checkpoint": checkpoint, "terrain": terrain,   # for the bags
             **({"teacher": teacher[0], "beta": teacher[1]} if teacher else {})}
    if isinstance(terrain, executor.FileBlob):
        terrain = executor.land(terrain)
    ter = T.Terrain.load(terrain) if terrain else T.course(seed, cfg.level)
    if outputs is None:
        return run_trial(_WORKER["planner"], ter, seed, cfg, goal)
    return outputs.run(_WORKER["planner"], ter, seed, cfg, goal, name, remote=remote, about=about)


def _check_inputs(planner, trials, seed, cfg, terrain_path, checkpoint, goal, workers=1, mppi_kw=None,
                  teacher=None, beta=0.0):
    from taljax import planners

    cfg.validate()
    if planner not in planners.PLANNERS:
        raise NavigationError(f"unknown planner {planner!r}; choose from {', '.join(planners.PLANNERS)}")
    try:
        planners.check_workers(planner, workers)
        planners.check_teacher(teacher, beta)
    except ValueError as e:
        raise NavigationError(str(e)) from None
    if teacher and cfg.mode == "realtime":
        # The teacher's planning would count as the actor's compute (its delay, its rate) and
        # its label would belong to a state the delay has left behind.
        raise NavigationError("a teacher labels lockstep trials only: in realtime mode its planning time would "
                              "delay the actor's commands")
    samples = (mppi_kw or {}).get("samples", planners.NAV_MPPI.samples)
    if planners.REGISTRY[planner].mppi:
        # Before any trial starts (or a worker or Ray task): a config too large to plan
        # (mppi.MPPIConfig's size budget) or out of range fails here, in one line.
        try:
            dataclasses.replace(planners.NAV_MPPI, **(mppi_kw or {})).validate()
        except TypeError as e:    # a key that is no MPPIConfig field
            raise NavigationError(f"mppi_kw: {e}") from None
        except ValueError as e:
            raise NavigationError(str(e)) from None
    if cfg.record_plans and not (mppi_kw or {}).get("trajectories", True):
        raise NavigationError("record_plans keeps each plan's chosen trajectory, which trajectories=False "
                              "does not compute")
    if samples % workers:
        raise NavigationError(f"{samples} MPPI samples do not split into workers={workers} equal blocks")
    if not 1 <= trials <= MAX_TRIALS:
        raise NavigationError(f"trials must be in 1..{MAX_TRIALS}, got {trials}")
    if terrain_path is not None:
        try:
            ter = T.Terrain.load(terrain_path)
        except (OSError, T.TerrainError, ValueError) as e:
            raise NavigationError(f"{terrain_path}: cannot load the terrain ({e})") from None
        start_and_goal(ter, goal)
    else:
        start_and_goal(T.course(seed, cfg.level), goal)
    if not planners.REGISTRY[planner].shipped:
        planners.make(planner, checkpoint)  # fails here, not in a worker, without a checkpoint


def _canonical(planner: str, mppi_kw: dict | None) -> dict:
    """``mppi_kw`` as the fields that differ from NAV_MPPI's (none for a planner that is
    not MPPI): equal configs, however spelled (``{}`` or ``{"samples": 400}``), are one
    run's settings, so their journalled trials are interchangeable."""
    from taljax import planners

    if not planners.REGISTRY[planner].mppi:
        return {}
    return planners.overrides(dataclasses.replace(planners.NAV_MPPI, **(mppi_kw or {})))


def run_trials(planner: str, trials: int, seed: int = 0, cfg: TrialConfig = TrialConfig(),
               terrain_path: str | None = None, checkpoint: str | None = None, mppi_kw: dict | None = None,
               jobs: int | None = None, goal=None, show_progress: bool = True, ray: str | None = None,
               journal: str | None = None, outputs=None, workers: int = 1, teacher: str | None = None,
               beta: float = 0.0) -> dict[str, Any]:
    """``trials`` trials of one planner (layouts ``seed .. seed + trials - 1``) on ``jobs``
    processes, or as tasks on the Ray cluster at ``ray`` (``"auto"`` or ``HOST:PORT``);
    returns ``{"planner", "successes", "trials": [...], ...}``, trials in seed order.

    ``journal``: a file that receives every finished trial as it finishes; trials found
    there from an earlier, interrupted run of the same settings (:func:`run_key`) are
    kept, not run again. The caller removes it once the results are safe elsewhere.
    ``outputs`` (a :class:`taljax.trial_outputs.TrialOutputs`): each trial's files (an
    HTML replay, a bag), written by this process when the trials run on Ray. ``workers``: host
    threads per plan of an MPPI planner (:class:`taljax.mppi.Planner`; realtime trials and
    a robot gain from them, lockstep ones only run faster). ``teacher`` (a shipped planner):
    asked on every observation, its commands recorded in the bags as labels, and sending
    its command instead with probability ``beta`` (DAgger: :class:`taljax.planners.Relabel`).
    Raises :class:`taljax.executor.ExecutorError` when Ray is missing or unreachable."""
    from tqdm import tqdm

    from taljax import _cache, executor

    _check_inputs(planner, trials, seed, cfg, terrain_path, checkpoint, goal, workers, mppi_kw, teacher, beta)
    if teacher and (outputs is None or not outputs.bags):
        raise NavigationError("a teacher's labels are kept in the trial bags: give outputs with a bags folder")
    mppi_kw = _canonical(planner, mppi_kw)
    pair = (teacher, float(beta)) if teacher else None
    from taljax.planners import shipped_checkpoint

    # The teacher's model file too: labels of another teacher model are other trials.
    key = run_key(planner, cfg, terrain_path, checkpoint, mppi_kw, goal, workers,
                  pair and (*pair, shipped_checkpoint(teacher)))
    log = TrialJournal(journal, key) if journal else None
    done = log.load() if log else {}
    seeds = [seed + i for i in range(trials) if seed + i not in done]
    results = {s: r for s, r in done.items() if seed <= s < seed + trials}
    cores = os.cpu_count() or 1
    local = max(1, min(jobs or cores, len(seeds)))
    # Realtime trials measure compute time: each worker gets its own share of the cores
    # (a Ray task its one CPU).
    ex = executor.make(ray, jobs, max(1, len(seeds)), _unit_worker,
                       (1 if ray else max(1, cores // local), os.environ.get(_cache.ENV)))
    t0 = time.perf_counter()
    bar = tqdm(total=trials, initial=len(results), unit="trial", desc=f"navigate {planner}",
               disable=not show_progress)
    outputs = outputs if outputs is not None and outputs.kinds() else None
    if outputs is not None and seeds:
        outputs.make_folders()
    shared = (planner, checkpoint, mppi_kw or {}, workers, pair, terrain_path, cfg, goal, outputs, False)
    if ex.remote:   # the files travel with the tasks, to machines without this disk, and back
        shared = (planner, checkpoint and executor.FileBlob.read(checkpoint_file(checkpoint)), mppi_kw or {},
                  workers, pair, terrain_path and executor.FileBlob.read(terrain_path), cfg, goal, outputs, True)
    if not ex.remote and ex.workers == 1:   # in this process, no pool to start
        _init_worker(cores)
        units = ((i, _trial_job(*shared, s)) for i, s in enumerate(seeds))
    else:
        units = ex.run(_trial_job, [(s,) for s in seeds], shared=shared)
    with contextlib.closing(units), bar:    # the bar closed before an interrupt's line is printed
        for i, rec in units:
            if outputs is not None:
                outputs.land(rec, planner)
            results[seeds[i]] = rec
            if log:
                log.add(rec)
            bar.update()
    return summarize(planner, cfg, terrain_path, seed, [results[seed + i] for i in range(trials)],
                     time.perf_counter() - t0)
