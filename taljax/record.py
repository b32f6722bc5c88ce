"""Recording simulated driving into ROS 2 bags: one bag per rock layout (or planar run).

A recording is a list of :class:`BagSpec`; :func:`record` runs them in worker processes
(one per core) or as tasks on a Ray cluster (:mod:`taljax.executor`) and writes ``manifest.json`` beside the bags. Every bag is written under a
hidden temporary name and renamed when complete, so an interrupted recording leaves only
finished bags under ``*.mcap`` names; bags already present are kept, not redone (the same
spec always gives the same bag). A folder receives only recordings: recording into one
that holds bags adds to it (the manifest lists them all), and a bag there of the same name
but another spec is refused, never silently taken for this run's.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import shutil
import tempfile
import time
from typing import Any, Callable, Sequence

import numpy as np

from taljax import _fs, executor
from taljax import terrain as terrain_mod
from taljax._fs import atomic_file
from taljax.bag import SIM_TOPICS, BagError, BagWriter, bag_info, read_metadata
from taljax.sim.driver import Driver, DriverConfig, Monitor, MonitorConfig
from taljax.sim.perception import ElevationMapper, MapConfig
from taljax.sim.vehicle import VehicleParams
from taljax.sim.world import CONTROL_RATE_HZ, Simulator

PRESETS = ("paper", "courses", "walled")
# A bag of less than 6 s holds one elevation map and a few commands: no data set can cut a
# segment from it, while every bag costs a process start and a manifest entry.
MIN_BAG_MINUTES = 0.1
# 100 hours (the CLI's most) in 3-minute bags; the paper's recording is 12.
MAX_BAGS = 2000
FORMAT = "taljax-recording/1"     # the manifest's "format"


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
    if not (bag_minutes >= MIN_BAG_MINUTES and math.isfinite(bag_minutes)):
        raise ValueError(f"bag minutes must be at least {MIN_BAG_MINUTES:g} ({MIN_BAG_MINUTES * 60:g} s), "
                         f"got {bag_minutes:g}")
    n = max(1, math.ceil(minutes / bag_minutes - 1e-9))
    if n > MAX_BAGS:
        raise ValueError(f"{minutes:g} minutes in bags of {bag_minutes:g} minutes are {n} bags, more than "
                         f"{MAX_BAGS} in one recording: use longer bags (--bag-minutes)")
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


def record_bag(spec: BagSpec, path: str, progress: Callable[[float], None] | None = None, driver=None) -> dict:
    """Drive ``spec.duration_s`` seconds and write the bag to ``path``. Returns run statistics.

    ``driver``: who drives, anything with the :class:`taljax.sim.driver.Driver` methods
    ``start_pose() -> (x, y, yaw)``, ``reset(t)`` and ``act(t, pose, dt) -> (throttle,
    steering)``; default the spec's data-collection driver."""
    ter = make_terrain(spec)
    sim = Simulator(ter, spec.vehicle, spec.timestep)
    rng = np.random.default_rng(spec.seed)
    seeded = Driver(ter, np.random.default_rng(rng.integers(2**63)), spec.driver)   # its draw keeps the mapper's seed
    driver = seeded if driver is None else driver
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

def _work(spec: BagSpec, path: str) -> tuple[str, dict, float, None]:
    """One bag, written to ``path`` by the worker (a local pool: the driver's disk)."""
    t0 = time.perf_counter()
    stats = record_bag(spec, path, progress=executor.report)
    return spec.name, stats, time.perf_counter() - t0, None


def _work_remote(spec: BagSpec) -> tuple[str, dict, float, bytes]:
    """One bag recorded on whatever machine runs the unit; its bytes go back to the
    driver, which writes the file (no shared disk needed)."""
    t0 = time.perf_counter()
    d = tempfile.mkdtemp(prefix="taljax-bag-")
    try:
        path = os.path.join(d, spec.name + ".mcap")
        stats = record_bag(spec, path)
        with open(path, "rb") as f:
            data = f.read()
    finally:
        shutil.rmtree(d, ignore_errors=True)
    return spec.name, stats, time.perf_counter() - t0, data


def _is_partial(name: str) -> bool:
    """Hidden leftovers of an interrupted run: a bag or manifest being written, a write test."""
    return name.startswith(".") and (name.endswith(".partial") or name.startswith(".write-test-"))


def _spec_data(spec: BagSpec) -> dict:
    """``spec.to_json()`` as it reads back from JSON (lists for tuples): what manifests hold."""
    return json.loads(json.dumps(spec.to_json()))


def _spec_defaults() -> dict:
    """Spec JSON of the fields with defaults: a field a manifest lacks was recorded before it
    existed, with the behaviour its default keeps."""
    d = _spec_data(BagSpec("", "", 0, 0, 0.0))
    required = {f.name for f in dataclasses.fields(BagSpec)
                if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING}
    return {k: v for k, v in d.items() if k not in required}


def _spec_differences(old: dict, new: dict, defaults: dict, prefix: str = "") -> list[tuple[str, Any, Any]]:
    """``(field, old value, new value)`` where spec JSON ``old`` differs from ``new``;
    nested fields as ``map.resolution``. Fields ``old`` lacks compare as their ``defaults``."""
    diff = []
    for k, v in new.items():
        o = old.get(k, defaults.get(k))
        if isinstance(v, dict) and isinstance(o, dict):
            sub = defaults.get(k)
            diff += _spec_differences(o, v, sub if isinstance(sub, dict) else {}, prefix + k + ".")
        elif o != v:
            diff.append((prefix + k, o, v))
    return diff


def _existing_bags(out: str) -> dict[str, dict]:
    """The recording in directory ``out``: ``{name: manifest entry}`` for every ``*.mcap``
    there (``{"file", "spec"}`` and ``"stats"`` where the manifest has them), in manifest
    order, then by name. A bag the manifest lacks (a run killed before writing it) gives the
    spec stored in the bag. Raises ValueError with a one-line reason if ``out`` holds
    anything else: a data set, other files or folders, a bag without a taljax spec."""
    names = sorted(os.listdir(out))
    old = {}
    if "manifest.json" in names:
        mpath = os.path.join(out, "manifest.json")
        try:
            with open(mpath) as f:
                m = json.load(f)
        except (OSError, ValueError) as e:
            raise ValueError(f"--out {out}: unreadable manifest.json ({e}); record into another --out") from None
        fmt = m.get("format") if isinstance(m, dict) else None
        if fmt == "taljax-dataset":
            raise ValueError(f"--out {out} is a taljax data set, not a recording: record into another --out")
        if fmt != FORMAT:
            raise ValueError(f"--out {out} has a manifest.json that is not a taljax recording's "
                             f"(format {fmt!r}): record into another --out")
        old = {b["file"]: b for b in m.get("bags", []) if isinstance(b, dict) and "file" in b}
    for n in names:
        if n == "manifest.json" or _is_partial(n):
            continue
        if not (n.endswith(".mcap") and not n.startswith(".") and os.path.isfile(os.path.join(out, n))):
            raise ValueError(f"--out {out} holds {n}, which is not part of a taljax recording (only its .mcap "
                             f"bags and manifest.json): record into an empty or new directory")
    bags = [n for n in names if n.endswith(".mcap") and not n.startswith(".")]
    order = {f: i for i, f in enumerate(old)}
    found = {}
    for n in sorted(bags, key=lambda n: (order.get(n, len(order)), n)):
        if n in old and isinstance(old[n].get("spec"), dict):
            entry = {k: old[n][k] for k in ("file", "spec", "stats") if k in old[n]}
        else:
            try:
                spec = read_metadata(os.path.join(out, n)).get("spec")
            except (BagError, OSError):
                spec = None
            if not isinstance(spec, dict):
                raise ValueError(f"{os.path.join(out, n)} is not in the recording's manifest and holds no taljax "
                                 f"spec (not recorded by taljax simulate): record into another --out")
            entry = {"file": n, "spec": spec}
        found[n[:-len(".mcap")]] = entry
    return found


def _check_bags(out: str, specs: Sequence[BagSpec], found: dict[str, dict]) -> None:
    """Raise ValueError if a bag in ``out`` (``found``: :func:`_existing_bags`) has the name
    of one of ``specs`` but was recorded with another spec; it names the bag and the fields."""
    defaults = _spec_defaults()
    for s in specs:
        if s.name not in found:
            continue
        diff = _spec_differences(found[s.name]["spec"], _spec_data(s), defaults)
        if diff:
            shown = diff[:3]
            more = f" (and {len(diff) - 3} more)" if len(diff) > 3 else ""
            was = ", ".join(f"{k} {json.dumps(o)}" for k, o, _ in shown)
            now = ", ".join(f"{k} {json.dumps(v)}" for k, _, v in shown)
            raise ValueError(f"{os.path.join(out, found[s.name]['file'])} was recorded with {was}; this run's "
                             f"{s.name} has {now}{more}: record into another --out")


def check_out_dir(out: str, specs: Sequence[BagSpec] = ()) -> str:
    """Before anything is written: we can create or write ``out``, and it holds nothing but
    a taljax recording whose bags of the names of ``specs`` were recorded with those specs.
    Creates nothing (:func:`record` makes ``out`` when it starts recording). Returns its
    absolute path; raises OSError (cannot create or write) or ValueError (what it holds)
    with a one-line reason."""
    out = os.path.abspath(out)
    if os.path.exists(out) and not os.path.isdir(out):
        raise OSError(f"--out {out} exists and is not a directory")
    if os.path.isdir(out):
        try:
            _check_bags(out, specs, _existing_bags(out))
        except PermissionError as e:
            raise OSError(f"--out {out} is not readable ({e.strerror})") from None
        where = out
    else:
        where = os.path.dirname(out)
        while not os.path.isdir(where):
            if os.path.lexists(where):
                raise OSError(f"cannot create --out {out}: {where} is not a directory")
            where = os.path.dirname(where)
    if not os.access(where, os.W_OK | os.X_OK):
        raise OSError(f"--out {out} is not writable ({where}: permission denied)")
    return out


def _valid_bag(path: str) -> bool:
    try:
        bag_info(path)
        return True
    except BagError:
        return False


def record(specs: list[BagSpec], out: str, jobs: int | None = None, show_progress: bool = True,
           ray: str | None = None) -> dict:
    """Record all ``specs`` into ``out`` with ``jobs`` processes, or as tasks on the Ray
    cluster at ``ray`` (``"auto"`` or ``HOST:PORT``, :mod:`taljax.executor`; the driver
    writes the bags, ``out`` is local to it); returns the manifest.

    ``out`` (checked first, :func:`check_out_dir`) is new, empty or holds a recording: its
    bags are kept, those of ``specs`` already there (same spec) are not recorded again, and
    the manifest lists every bag in ``out``; its ``last_run`` describes this run only.
    Raises :class:`taljax.executor.ExecutorError` (before writing anything) when Ray is
    missing or its cluster unreachable, :class:`taljax._fs.OutputBusy` when another
    process is recording into ``out``."""
    names = [s.name for s in specs]
    if len(set(names)) != len(names):
        raise ValueError("bag names must be unique")
    # One recorder a folder: a second one into the same --out is refused, naming this one.
    with _fs.exclusive(out, "--out"):
        out = check_out_dir(out, specs)
        made = not os.path.isdir(out)
        try:
            os.makedirs(out, exist_ok=True)
            return _record(specs, out, jobs, show_progress, ray)
        except BaseException:
            if made and not any(n.endswith(".mcap") for n in os.listdir(out)):
                shutil.rmtree(out, ignore_errors=True)   # nothing recorded: no empty recording left
            raise


def _record(specs, out, jobs, show_progress, ray) -> dict:
    from tqdm import tqdm

    found = _existing_bags(out)
    paths = {s.name: os.path.join(out, s.name + ".mcap") for s in specs}
    todo = [s for s in specs if not (os.path.exists(paths[s.name]) and _valid_bag(paths[s.name]))]
    ex = executor.make(ray, jobs, max(1, len(todo)))
    results = {}
    t0 = time.perf_counter()
    total = sum(s.duration_s for s in todo)
    bar = tqdm(total=total, unit="sim-s", desc=f"recording {len(todo)} bag(s) on {ex.describe()}",
               disable=not show_progress or not todo, dynamic_ncols=True)
    try:
        _run_units(ex, todo, paths, results, bar, show_progress)
    except BaseException:
        # Interrupted or failed: the finished bags keep their statistics, if the disk lets
        # the manifest be written (a full one may be why it failed: that error is the one
        # to tell, and the bags left without an entry read their spec from themselves).
        bar.close()
        with contextlib.suppress(OSError):
            _write_manifest(out, specs, found, todo, results, time.perf_counter() - t0, ex)
        raise
    bar.close()
    return _write_manifest(out, specs, found, todo, results, time.perf_counter() - t0, ex)


def _run_units(ex, todo, paths, results, bar, show_progress):
    """Record ``todo`` on executor ``ex``, filling ``results`` as bags finish: a local
    pool's workers write into ``out`` themselves, a remote unit's bag is written here."""
    if not todo:
        return
    by_name = {s.name: s for s in todo}
    if ex.remote:
        units = ex.run(_work_remote, [(s,) for s in todo])
    else:
        units = ex.run(_work, [(s, paths[s.name]) for s in todo], progress=bar.update if show_progress else None)
    try:
        with contextlib.closing(units):   # an exception here stops the workers first
            for _i, (name, stats, wall, data) in units:
                if data is not None:
                    with atomic_file(paths[name], "wb") as f:
                        f.write(data)
                    bar.update(by_name[name].duration_s)
                results[name] = {**stats, "wall_s": round(wall, 3)}
    except BaseException:
        # Interrupted or failed: the executor has stopped the workers; remove what they
        # were writing, so nothing partial is left behind.
        for s in todo:
            if s.name not in results:
                tmp = BagWriter(paths[s.name]).tmp_path
                if os.path.exists(tmp):
                    os.unlink(tmp)
        raise


def _write_manifest(out, specs, found, todo, results, wall, ex) -> dict:
    """``manifest.json`` (atomic write): every bag in ``out`` with its spec and statistics,
    those found before (``found``, in their order) and then this run's (``specs``).

    ``total_sim_s``: driving in all listed bags. ``last_run``: this run only, ``planned``
    (this run's bags), ``recorded`` (files recorded now; ``recorded_sim_s`` their driving),
    ``already_present`` (this run's bags found recorded and kept), ``complete`` (all of
    this run's bags exist)."""
    def present(name):
        return os.path.exists(os.path.join(out, name + ".mcap"))

    entries = {name: dict(e) for name, e in found.items() if present(name)}
    for s in specs:
        if not present(s.name):
            continue
        entry = entries.setdefault(s.name, {"file": s.name + ".mcap"})
        entry["spec"] = _spec_data(s)
        if s.name in results:
            entry["stats"] = results[s.name]
    recorded = [s for s in todo if s.name in results]
    sim_s = sum(s.duration_s for s in recorded)
    manifest = {"format": FORMAT, "bags": list(entries.values()),
                "total_sim_s": round(sum(float(e["spec"].get("duration_s", 0.0)) for e in entries.values()), 6)}
    manifest["last_run"] = {"jobs": ex.workers, "executor": ex.name, "wall_s": round(wall, 3), "planned": len(specs),
                            "recorded": [s.name + ".mcap" for s in recorded], "recorded_sim_s": sim_s,
                            "already_present": len(specs) - len(todo),
                            "real_time_factor": round(sim_s / wall, 2) if sim_s and wall > 0 else None,
                            "complete": all(present(s.name) for s in specs)}
    # Written after an interrupt too: it lists the bags that finished before it.
    with atomic_file(os.path.join(out, "manifest.json"), "w", on_interrupt=True) as f:
        json.dump(manifest, f, indent=1, sort_keys=True)
    return manifest
