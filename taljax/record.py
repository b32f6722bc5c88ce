"""Recording simulated driving into ROS 2 bags: one bag per rock layout (or planar run).

A recording is a list of :class:`BagSpec`; :func:`record` runs them in worker processes
(one per core) and writes ``manifest.json`` beside the bags. Every bag is written under a
hidden temporary name and renamed when complete, so an interrupted recording leaves only
finished bags under ``*.mcap`` names; bags already present are kept, not redone (the same
spec always gives the same bag).
"""

from __future__ import annotations

import dataclasses
import json
import math
import multiprocessing as mp
import os
import tempfile
import time
from typing import Callable

import numpy as np

from taljax import terrain as terrain_mod
from taljax.bag import SIM_TOPICS, BagError, BagWriter, bag_info
from taljax.sim.driver import Driver, DriverConfig, Monitor, MonitorConfig
from taljax.sim.perception import ElevationMapper, MapConfig
from taljax.sim.vehicle import VehicleParams
from taljax.sim.world import CONTROL_RATE_HZ, Simulator

PRESETS = ("paper", "courses", "walled")


@dataclasses.dataclass(frozen=True)
class BagSpec:
    """Everything that determines one bag. Durations in seconds of recorded driving."""

    name: str
    terrain: str                     # a terrain.KINDS name
    terrain_seed: int
    seed: int                        # driver, sensor noise
    duration_s: float
    timestep: float = 0.004
    odom_rate_hz: float = 50.0
    map: MapConfig = MapConfig()
    vehicle: VehicleParams = VehicleParams()
    driver: DriverConfig = DriverConfig()
    monitor: MonitorConfig = MonitorConfig()
    walls: bool = False              # course layouts only: with the navigation trials' walls

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


def plan(terrain: str, minutes: float, seed: int, bag_minutes: float = 5.0, map_config: MapConfig = MapConfig(),
         prefix: str | None = None, walls: bool = False) -> list[BagSpec]:
    """Split ``minutes`` of driving on ``terrain`` into bags of at most ``bag_minutes``.

    Each rock or course bag gets its own layout (a new terrain seed), like shuffling the
    testbed; course layouts are drawn from seeds ``>= terrain.NAV_SEEDS``, never a
    navigation trial's. ``walls`` (courses only) records them walled in, as the navigation
    trials drive them, on other layouts than the unwalled recording of the same ``seed``.
    """
    if terrain not in terrain_mod.KINDS:
        raise ValueError(f"unknown terrain {terrain!r}; choose from {', '.join(terrain_mod.KINDS)}")
    if walls and terrain not in terrain_mod.COURSES:
        raise ValueError(f"walls are for course terrains ({', '.join(terrain_mod.COURSES)}), not {terrain!r}")
    if not (minutes > 0 and math.isfinite(minutes)):
        raise ValueError(f"minutes must be positive, got {minutes}")
    if not bag_minutes > 0:
        raise ValueError(f"bag minutes must be positive, got {bag_minutes}")
    n = max(1, math.ceil(minutes / bag_minutes - 1e-9))
    # The walled entry keeps the unwalled recordings' layouts (the shipped models' data) as they were.
    ss = np.random.SeedSequence([seed, terrain_mod.KINDS.index(terrain)] + ([1] if walls else []))
    seeds = [int(s.generate_state(1)[0]) for s in ss.spawn(2 * n)]
    prefix = prefix or f"{terrain}_s{seed}"
    specs = []
    for k in range(n):
        dur = 60.0 * min(bag_minutes, minutes - k * bag_minutes)
        t_seed = seeds[2 * k] % 2**31
        if terrain in terrain_mod.COURSES:
            t_seed = terrain_mod.NAV_SEEDS + t_seed % (2**31 - terrain_mod.NAV_SEEDS)
        specs.append(BagSpec(name=f"{prefix}_{k:03d}", terrain=terrain, terrain_seed=t_seed,
                             seed=seeds[2 * k + 1] % 2**31, duration_s=round(dur, 6), map=map_config,
                             walls=walls))
    return specs


def preset(name: str, seed: int, map_config: MapConfig = MapConfig()) -> list[BagSpec]:
    """``paper``: 30 min on rocks over six layouts + 30 min planar, like the paper's data.
    ``courses``: 30 min on tricky and 30 min on hard navigation courses, six layouts each
    (none of them a navigation trial's), to add to ``paper`` for the planner's terrain.
    ``walled``: the same, on six other layouts each, walled in as the navigation trials are."""
    if name == "paper":
        return (plan("rocks", 30, seed, 5.0, map_config, prefix=f"paper_rocks_s{seed}")
                + plan("planar", 30, seed, 5.0, map_config, prefix=f"paper_planar_s{seed}"))
    if name in ("courses", "walled"):
        return [s for level in terrain_mod.COURSES
                for s in plan(level, 30, seed, 5.0, map_config, prefix=f"{name}_{level}_s{seed}",
                              walls=name == "walled")]
    raise ValueError(f"unknown preset {name!r}; choose from {', '.join(PRESETS)}")


def make_terrain(spec: BagSpec) -> terrain_mod.Terrain:
    # Course layouts are recorded without the navigation walls unless asked: the `courses`
    # preset (the shipped models' course data) let the driver roam the whole world.
    if spec.terrain in terrain_mod.COURSES:
        return terrain_mod.course(spec.terrain_seed, spec.terrain, walls=spec.walls)
    return terrain_mod.make(spec.terrain, spec.terrain_seed)


def record_bag(spec: BagSpec, path: str, progress: Callable[[float], None] | None = None) -> dict:
    """Drive ``spec.duration_s`` seconds and write the bag to ``path``. Returns run statistics."""
    ter = make_terrain(spec)
    sim = Simulator(ter, spec.vehicle, spec.timestep)
    rng = np.random.default_rng(spec.seed)
    driver = Driver(ter, np.random.default_rng(rng.integers(2**63)), spec.driver)
    mapper = ElevationMapper(ter, spec.map, np.random.default_rng(rng.integers(2**63)))
    monitor = Monitor(spec.monitor)
    dt_ctrl = 1.0 / CONTROL_RATE_HZ
    steps_per_odom = int(round(1.0 / (spec.odom_rate_hz * spec.timestep)))
    odom_per_ctrl = int(round(dt_ctrl * spec.odom_rate_hz))
    ticks_per_map = int(round(CONTROL_RATE_HZ / spec.map.rate_hz))
    if steps_per_odom * odom_per_ctrl * spec.timestep - dt_ctrl > 1e-9 or steps_per_odom < 1:
        raise ValueError("odometry rate and timestep must divide the 0.1 s control period")
    n_ticks = int(round(spec.duration_s * CONTROL_RATE_HZ))
    stats = {"resets": 0, "rollover": 0, "stuck": 0, "out_of_bounds": 0, "numerical": 0,
             "max_penetration_m": 0.0, "distance_m": 0.0, "on_testbed_fraction": 0.0}
    tb = ter.params.get("testbed")
    on_testbed = 0
    meta = {"spec": spec.to_json(), "terrain_params": ter.params, "topics": dataclasses.asdict(SIM_TOPICS),
            "format": "taljax-sim-bag/1"}

    def reset():
        x, y, yaw = driver.start_pose()
        st = sim.reset(x, y, yaw)
        driver.reset(sim.time)
        monitor.reset(sim.time)
        mapper.reset()
        return st

    with BagWriter(path, SIM_TOPICS, metadata=meta) as w:
        w.terrain(0.0, ter)
        state = reset()
        w.event(sim.time, "start", pose=[round(float(v), 6) for v in state.pose])
        w.odometry(sim.time, state)
        last_reported = 0
        for tick in range(n_ticks):
            t = sim.time
            if tick % ticks_per_map == 0:
                w.elevation_map(mapper.observe(state.pose, t))
            throttle, steering = driver.act(t, state.pose, dt_ctrl)
            sim.set_control(throttle, steering)
            w.command(t, throttle, steering)
            prev = state.pose[:2].copy()
            for _ in range(odom_per_ctrl):
                sim.step(steps_per_odom)
                if not sim.is_finite():
                    break
                state = sim.state()
                w.odometry(sim.time, state)
                stats["max_penetration_m"] = max(stats["max_penetration_m"], sim.wheel_penetration())
            if tb is not None and tb[0] <= state.pose[0] <= tb[1] and tb[2] <= state.pose[1] <= tb[3]:
                on_testbed += 1
            reason = None
            if not sim.is_finite():
                reason = "numerical"
            else:
                stats["distance_m"] += float(np.hypot(*(state.pose[:2] - prev)))
                if not sim.in_bounds(margin=0.4):
                    reason = "out_of_bounds"
                else:
                    reason = monitor.update(sim.time, state.pose)
            if reason is not None:
                stats[reason] += 1
                stats["resets"] += 1
                w.event(sim.time, reason, pose=[round(float(v), 6) for v in np.nan_to_num(state.pose)])
                state = reset()
                w.event(sim.time, "reset", reason=reason, pose=[round(float(v), 6) for v in state.pose])
                w.odometry(sim.time, state)
            if progress is not None and (tick + 1 - last_reported >= 50 or tick + 1 == n_ticks):
                progress((tick + 1 - last_reported) * dt_ctrl)
                last_reported = tick + 1
    stats["duration_s"] = spec.duration_s
    stats["on_testbed_fraction"] = round(on_testbed / max(n_ticks, 1), 4) if tb is not None else 0.0
    return stats


# -- parallel recording -------------------------------------------------------------------

_queue = None


def _init_worker(q):
    global _queue
    _queue = q


def _work(spec: BagSpec, path: str) -> tuple[str, dict, float]:
    t0 = time.perf_counter()
    stats = record_bag(spec, path, progress=_queue.put if _queue is not None else None)
    return spec.name, stats, time.perf_counter() - t0


def check_out_dir(out: str) -> str:
    """Create ``out`` if needed and make sure we can write there; raises OSError with a reason."""
    out = os.path.abspath(out)
    if os.path.exists(out) and not os.path.isdir(out):
        raise OSError(f"--out {out} exists and is not a directory")
    try:
        os.makedirs(out, exist_ok=True)
    except OSError as e:
        raise OSError(f"cannot create --out {out} ({e.strerror})") from None
    try:
        fd, p = tempfile.mkstemp(dir=out, prefix=".write-test-")
        os.close(fd)
        os.unlink(p)
    except OSError as e:
        raise OSError(f"--out {out} is not writable ({e.strerror})") from None
    return out


def _valid_bag(path: str) -> bool:
    try:
        bag_info(path)
        return True
    except BagError:
        return False


def record(specs: list[BagSpec], out: str, jobs: int | None = None, show_progress: bool = True) -> dict:
    """Record all ``specs`` into ``out`` with ``jobs`` processes; returns the manifest."""
    from tqdm import tqdm

    out = check_out_dir(out)
    names = [s.name for s in specs]
    if len(set(names)) != len(names):
        raise ValueError("bag names must be unique")
    jobs = max(1, min(jobs or os.cpu_count() or 1, len(specs)))
    paths = {s.name: os.path.join(out, s.name + ".mcap") for s in specs}
    todo = [s for s in specs if not (os.path.exists(paths[s.name]) and _valid_bag(paths[s.name]))]
    results = {}
    t0 = time.perf_counter()
    total = sum(s.duration_s for s in todo)
    bar = tqdm(total=total, unit="sim-s", desc=f"recording {len(todo)} bag(s) on {jobs} process(es)",
               disable=not show_progress or not todo, dynamic_ncols=True)
    try:
        _run_pool(todo, paths, jobs, results, bar, show_progress)
    finally:  # also on interruption: the finished bags keep their statistics
        bar.close()
        manifest = _write_manifest(out, specs, todo, results, time.perf_counter() - t0, jobs)
    return manifest


def _run_pool(todo, paths, jobs, results, bar, show_progress):
    """Record ``todo`` in ``jobs`` spawned processes, filling ``results`` as bags finish."""
    if not todo:
        return
    ctx = mp.get_context("spawn")
    manager = ctx.Manager() if show_progress else None
    q = manager.Queue() if manager is not None else None
    pool = ctx.Pool(jobs, initializer=_init_worker, initargs=(q,))
    try:
        pending = [pool.apply_async(_work, (s, paths[s.name])) for s in todo]
        while pending:
            still = []
            for r in pending:
                if r.ready():
                    name, stats, wall = r.get()  # re-raises a worker's exception
                    results[name] = {**stats, "wall_s": round(wall, 3)}
                else:
                    still.append(r)
            pending = still
            while q is not None and not q.empty():
                bar.update(q.get())
            if pending:
                pending[0].wait(0.25)
        pool.close()
    except BaseException:
        # Interrupted or failed: stop the workers now (not after their current bag)
        # and remove what they were writing, so nothing partial is left behind.
        pool.terminate()
        pool.join()
        for s in todo:
            if s.name not in results:
                tmp = BagWriter(paths[s.name]).tmp_path
                if os.path.exists(tmp):
                    os.unlink(tmp)
        raise
    finally:
        pool.join()
        if manager is not None:
            while not q.empty():
                bar.update(q.get())
            manager.shutdown()


def _write_manifest(out, specs, todo, results, wall, jobs) -> dict:
    """``manifest.json``: every finished bag with its spec and statistics (atomic write)."""
    old = _read_manifest(out)
    manifest = {"format": "taljax-recording/1", "bags": []}
    for s in specs:
        path = os.path.join(out, s.name + ".mcap")
        if not os.path.exists(path):
            continue
        entry = {"file": s.name + ".mcap", "spec": s.to_json()}
        if s.name in results:
            entry["stats"] = results[s.name]
        elif "stats" in old.get(s.name, {}):
            entry["stats"] = old[s.name]["stats"]
        manifest["bags"].append(entry)
    sim_s = sum(s.duration_s for s in todo if s.name in results)
    manifest["last_run"] = {"jobs": jobs, "wall_s": round(wall, 3), "recorded_sim_s": sim_s,
                            "real_time_factor": round(sim_s / wall, 2) if sim_s and wall > 0 else None,
                            "complete": all(os.path.exists(os.path.join(out, s.name + ".mcap")) for s in specs)}
    tmp = os.path.join(out, ".manifest.json.partial")
    with open(tmp, "w") as f:
        json.dump(manifest, f, indent=1, sort_keys=True)
    os.replace(tmp, os.path.join(out, "manifest.json"))
    return manifest


def _read_manifest(out: str) -> dict:
    try:
        with open(os.path.join(out, "manifest.json")) as f:
            return {os.path.splitext(b["file"])[0]: b for b in json.load(f)["bags"]}
    except (OSError, ValueError, KeyError):
        return {}
