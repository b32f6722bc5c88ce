"""The Ray back end (taljax.executor) on a real local Ray instance with 2 CPUs, started
once for the module: the same bags (byte for byte) and trial records as the local pool,
a task whose worker is killed mid-run retried, an interrupted run resumed without
redoing finished work; bad --ray input answered with one line.

Ray is an optional extra (``pip install '.[cluster]'``): without it these tests skip
with the reason, except in CI (``TALJAX_REQUIRE_RAY=1``, set by .ci/run), where they
must run."""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
import warnings

import numpy as np
import pytest

from taljax import navigate, record
from taljax import terrain as T

try:
    import ray
except ImportError:
    ray = None

needs_ray = pytest.mark.skipif(ray is None and not os.environ.get("TALJAX_REQUIRE_RAY"),
                               reason="Ray is not installed (pip install '.[cluster]')")
CPUS = 2
# Three 12 s planar bags (about 2 s of wall time each): two run at once, the third waits,
# so a kill or an interrupt always lands while one is unfinished.
SPECS = record.plan("planar", 0.6, seed=3, bag_minutes=0.2)
TRIAL_CFG = navigate.TrialConfig(time_limit_s=3.0)
TRIALS, TRIAL_SEED = 2, 1000


@pytest.fixture(scope="module")
def cluster():
    """A local Ray instance of 2 CPUs for the module; its address (for other processes)."""
    if ray is None:
        pytest.fail("TALJAX_REQUIRE_RAY is set but Ray is not installed")
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    with warnings.catch_warnings():
        # Ray starts its services (GCS, raylet) with a preexec_fn, which runs Python's fork
        # hooks in this test process, where JAX warns of a fork; each child execs at once,
        # running nothing of JAX's. taljax itself only joins a running cluster (no fork).
        warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called", category=RuntimeWarning)
        ray.init(num_cpus=CPUS, include_dashboard=False, log_to_driver=False)
    try:
        yield ray.get_runtime_context().gcs_address
    finally:
        ray.shutdown()
        for s, h in handlers.items():
            signal.signal(s, h)


def _digests(folder) -> dict[str, str]:
    return {f: hashlib.sha256(open(os.path.join(folder, f), "rb").read()).hexdigest()
            for f in sorted(os.listdir(folder)) if f.endswith(".mcap")}


def _stats(manifest) -> dict:
    return {b["file"]: {k: v for k, v in b["stats"].items() if k != "wall_s"} for b in manifest["bags"]}


@pytest.fixture(scope="module")
def local_bags(tmp_path_factory):
    out = tmp_path_factory.mktemp("local") / "bags"
    m = record.record(SPECS, str(out), jobs=CPUS, show_progress=False)
    return _digests(out), _stats(m)


@needs_ray
def test_simulate_through_ray_gives_the_local_pools_bags(cluster, local_bags, tmp_path):
    """`taljax simulate --ray ADDRESS` in another process, joining the cluster by address:
    the same bytes and statistics as the local pool, all written by the driver."""
    out = tmp_path / "bags"
    p = subprocess.run([sys.executable, "-m", "taljax", "simulate", "--terrain", "planar", "--minutes", "0.6",
                        "--bag-minutes", "0.2", "--seed", "3", "--out", str(out), "--ray", cluster, "--no-progress",
                        "--json"], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    m = json.loads(p.stdout)
    assert m["last_run"]["executor"] == "ray" and m["last_run"]["jobs"] == CPUS
    assert _digests(out) == local_bags[0] and len(local_bags[0]) == len(SPECS)
    assert _stats(m) == local_bags[1]
    assert not [f for f in os.listdir(out) if f.startswith(".")]


def _ray_unit_pids(prefix: str) -> list[int]:
    """Ray workers running a unit whose task name starts with ``prefix`` (Ray titles a
    worker process ``ray::TASK NAME`` while it runs the task)."""
    pids = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/cmdline", "rb") as f:
                    cmd = f.read().decode(errors="replace")
            except OSError:
                continue
            if cmd.startswith("ray::" + prefix):
                pids.append(int(d))
    return pids


@needs_ray
def test_a_task_killed_mid_run_is_retried(cluster, local_bags, tmp_path):
    """SIGKILL to the worker recording a bag (as if its node went away): Ray runs the
    task again and the recording ends complete, byte for byte the local pool's."""
    out = tmp_path / "bags"
    done = {}
    t = threading.Thread(target=lambda: done.update(m=record.record(SPECS, str(out), ray="auto",
                                                                     show_progress=False)))
    t.start()
    killed = None
    deadline = time.monotonic() + 120
    while killed is None and time.monotonic() < deadline and t.is_alive():
        pids = _ray_unit_pids("taljax.record._work_remote[")
        if pids:
            os.kill(pids[0], signal.SIGKILL)
            killed = pids[0]
        time.sleep(0.05)
    t.join(300)
    assert killed is not None, "no recording worker seen to kill"
    assert done["m"]["last_run"]["complete"]
    assert _digests(out) == local_bags[0]
    assert _stats(done["m"]) == local_bags[1]


@needs_ray
def test_interrupted_ray_recording_resumes_without_redoing_bags(cluster, local_bags, tmp_path, monkeypatch):
    """Ctrl-C (KeyboardInterrupt in the driver) right after the first bag is written: the
    tasks are cancelled, nothing partial is left; the rerun records only the missing bags.
    The interrupt is raised where the driver commits that bag (a timer thread's could come
    too late, once every bag was in)."""
    out = tmp_path / "bags"
    os.makedirs(out)
    real = record.atomic_file

    @contextlib.contextmanager
    def commit_then_interrupt(path, mode="wb", **kw):
        with real(path, mode, **kw) as f:
            yield f
        raise KeyboardInterrupt

    monkeypatch.setattr(record, "atomic_file", commit_then_interrupt)
    with pytest.raises(KeyboardInterrupt):
        record.record(SPECS, str(out), ray="auto", show_progress=False)
    monkeypatch.setattr(record, "atomic_file", real)
    kept = _digests(out)
    assert 1 <= len(kept) < len(SPECS)
    assert not [f for f in os.listdir(out) if f.startswith(".")]
    mtimes = {f: os.stat(out / f).st_mtime_ns for f in kept}
    m = record.record(SPECS, str(out), ray="auto", show_progress=False)
    assert m["last_run"]["already_present"] == len(kept)
    assert sorted(m["last_run"]["recorded"]) == sorted(set(local_bags[0]) - set(kept))
    assert {f: os.stat(out / f).st_mtime_ns for f in kept} == mtimes     # not rewritten
    assert _digests(out) == local_bags[0]


def _simulated(r) -> list[dict]:
    """Trial records without the fields that time the planner's compute."""
    return [{k: v for k, v in t.items() if k not in navigate.MEASURED} for t in r["trials"]]


@needs_ray
def test_navigate_through_ray_gives_the_local_pools_trials_and_resumes(cluster, tmp_path):
    """Two trials on a terrain file (sent to the workers with the tasks): the same records
    and trial bags (``navigate --bags``: written here from the bytes the tasks send back)
    as the local pool; an interrupted run's finished trials are kept and not run again."""
    from taljax.bag import read_bag
    from taljax.trial_outputs import TrialOutputs, file_name

    ter = str(tmp_path / "course.npz")
    T.course(7, "tricky").save(ter)
    args = ("rb", TRIALS, TRIAL_SEED, TRIAL_CFG)
    local = navigate.run_trials(*args, terrain_path=ter, jobs=CPUS, show_progress=False,
                                outputs=TrialOutputs(bags=str(tmp_path / "local_bags")))
    journal = str(tmp_path / "trials.jsonl")
    remote = navigate.run_trials(*args, terrain_path=ter, ray="auto", show_progress=False, journal=journal,
                                 outputs=TrialOutputs(bags=str(tmp_path / "ray_bags")))
    assert _simulated(remote) == _simulated(local)
    for s in range(TRIAL_SEED, TRIAL_SEED + TRIALS):
        a, b = (read_bag(str(tmp_path / d / file_name("rb", s, "bags"))) for d in ("local_bags", "ray_bags"))
        for f in ("odom_t", "odom_position", "odom_quat", "cmd_t", "cmd", "map_t", "maps"):
            np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)
        assert a.events == b.events and a.metadata == b.metadata and len(a.cmd) > 0
    assert [t["seed"] for t in remote["trials"]] == [TRIAL_SEED, TRIAL_SEED + 1]
    with open(journal) as f:
        assert len(f.readlines()) == TRIALS
    # A rerun finds every trial finished: nothing runs (the journal gains no line).
    again = navigate.run_trials(*args, terrain_path=ter, ray="auto", show_progress=False, journal=journal)
    assert _simulated(again) == _simulated(local)
    with open(journal) as f:
        assert len(f.readlines()) == TRIALS
    # One more trial asked for: only it runs.
    more = navigate.run_trials("rb", TRIALS + 1, TRIAL_SEED, TRIAL_CFG, terrain_path=ter, ray="auto",
                               show_progress=False, journal=journal)
    assert _simulated(more)[:TRIALS] == _simulated(local)
    with open(journal) as f:
        assert [json.loads(line)["record"]["seed"] for line in f][TRIALS:] == [TRIAL_SEED + TRIALS]


def _taljax(*argv, env=None):
    return subprocess.run([sys.executable, "-m", "taljax", *argv], capture_output=True, text=True, timeout=30,
                          env=env)


@needs_ray
def test_unreachable_ray_address_is_one_line_within_30s(tmp_path):
    import socket

    from taljax import executor

    with socket.socket() as s:    # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    p = _taljax("simulate", "--minutes", "0.05", "--out", str(tmp_path / "b"), "--ray", f"127.0.0.1:{port}")
    assert p.returncode == 2      # within _taljax's timeout, 30 s
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and f"--ray 127.0.0.1:{port}: cannot reach a Ray head node" in lines[0], p.stderr
    assert not os.path.exists(tmp_path / "b")       # nothing created
    for bad in ("no-port-here", "host:", ":6379", "host:port"):
        with pytest.raises(executor.ExecutorError, match="not HOST:PORT"):
            executor._probe(bad, executor.PROBE_TIMEOUT_S)


def test_ray_not_installed_gives_the_install_command(tmp_path):
    """With Ray absent (an import of it fails, as where it is not installed)."""
    code = ("import sys; sys.modules['ray'] = None; from taljax.cli import main; "
            f"sys.exit(main(['simulate', '--minutes', '0.05', '--out', {str(tmp_path / 'b')!r}, '--ray', 'auto']))")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2
    assert p.stderr.strip() == ("taljax: error: --ray needs Ray, which is not installed: pip install "
                                "'taljax[cluster]' (or: pip install 'ray>=2.9')"), p.stderr


@needs_ray
def test_tune_through_ray_gives_the_local_pools_study(cluster, tmp_path):
    """taljax tune's evaluations as Ray tasks: the same candidates and scores as on a
    local pool of as many processes (the sampler sees only finished evaluations)."""
    from taljax import tune

    space = (tune.Param("goal_weight", 1.0, 40.0, log=True), tune.Param("u_min[0]", 0.2, 0.6))
    optimum = {"goal_weight": 12.0, "u_min[0]": 0.3}

    def study(where, **kw):
        obj = tune.SyntheticObjective(space, optimum, range(0, 20), **kw)
        s = tune.tune(obj, str(tmp_path / where), 8, seed=1, space=space, startup=4, show_progress=False)
        return [(e["params"], e["score"], e["layouts"]) for e in s["evaluations"]]

    local = study("local", jobs=CPUS)
    assert study("ray", ray="auto") == local
    assert len({json.dumps(p, sort_keys=True) for p, _, _ in local}) == 8     # eight distinct candidates
