"""Training over several processes (jax.distributed, JAX's CPU collectives): two local
processes of one CPU device each train stage 2 to the same parameters as one process
with two devices on the same data; process 0 alone writes; --resume continues the run;
an unreachable coordinator is one line within 30 s."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys

import jax
import numpy as np
import pytest

from taljax import checkpoint as ckpt

SHIPPED_TAL = os.path.join(os.path.dirname(ckpt.__file__), "checkpoints", "tal_fast.msgpack")
# float32 gradients summed over two devices in another order (gloo between processes,
# XLA within one): a few ulps of the 1e-3 updates, far below one step's change.
PROCESS_TOL = 1e-5
STEPS = ("--batch", "32", "--epochs", "1")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _train(data, out, *extra, devices: int = 1) -> subprocess.Popen:
    env = dict(os.environ, JAX_PLATFORMS="cpu", JAX_NUM_CPU_DEVICES=str(devices))
    return subprocess.Popen([sys.executable, "-m", "taljax", "train", "kd", "--data", str(data), "--tal", SHIPPED_TAL,
                             "--out", str(out), "--no-progress", *STEPS, *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)


def _listening(port: int, proc: subprocess.Popen, timeout: float = 300.0) -> None:
    """Until process 0 serves the coordinator (on a loaded machine its start can take
    longer than the others' PROBE_TIMEOUT_S wait for it)."""
    import time

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and proc.poll() is None:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=1.0):
                return
        except OSError:
            time.sleep(0.2)
    raise AssertionError(f"process 0 never served 127.0.0.1:{port}: {proc.communicate()[1][-2000:]}")


def _wait(*procs, timeout=600):
    outs = [p.communicate(timeout=timeout) for p in procs]
    for p, (_o, err) in zip(procs, outs):
        assert p.returncode == 0, err[-2000:]
    return outs


def _params(run):
    return jax.tree_util.tree_leaves(ckpt.load(os.path.join(run, "checkpoint.msgpack")).variables["params"])


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    """One minute of driving (rocks + planar), 10 s blocks: small enough that each of the
    processes below spends its time on JAX, not on embedding and evaluating maps."""
    from taljax import dataset as D
    from taljax import record

    d = tmp_path_factory.mktemp("tiny")
    record.record(record.plan("rocks", 0.5, seed=5) + record.plan("planar", 0.5, seed=5), str(d / "bags"), jobs=2,
                  show_progress=False)
    D.build([str(d / "bags")], str(d / "data"), cfg=D.DatasetConfig(block_s=10.0), show_progress=False)
    return d / "data"


def test_two_processes_train_as_one_process_with_two_devices(tiny_data, tmp_path):
    """Stage 2, 3 steps: one process with two devices straight through; two processes of
    one device each, cut after 2 steps and resumed (--resume, both reading the run that
    process 0 wrote: one disk here) to 3. The same parameters, to PROCESS_TOL."""
    def pair(out0, out1, *more):
        port = _free_port()
        c = ("--coordinator", f"127.0.0.1:{port}", "--num-processes", "2", *more)
        p0 = _train(tiny_data, out0, *c, "--process-id", "0")
        _listening(port, p0)
        return p0, _train(tiny_data, out1, *c, "--process-id", "1")

    one = _train(tiny_data, tmp_path / "one", "--max-steps", "3", devices=2)
    _wait(*pair(tmp_path / "p0", tmp_path / "p1", "--max-steps", "2"))
    assert not (tmp_path / "p1").exists()                       # process 0 alone writes
    assert ckpt.read_meta(str(tmp_path / "p0"))["steps"] == 2
    _wait(one, *pair(tmp_path / "p0", tmp_path / "p0", "--max-steps", "3", "--resume"))
    meta = ckpt.read_meta(str(tmp_path / "p0"))
    assert meta["devices"] == 2 and meta["steps"] == 3
    with open(tmp_path / "p0" / "metrics.json") as f:
        assert json.load(f)["steps"] == 3
    for x, y in zip(_params(str(tmp_path / "one")), _params(str(tmp_path / "p0")), strict=True):
        np.testing.assert_allclose(x, y, rtol=PROCESS_TOL, atol=PROCESS_TOL)
    # Not a run that did nothing: the heads moved from the shipped checkpoint's.
    shipped = jax.tree_util.tree_leaves(ckpt.load(SHIPPED_TAL).variables["params"])
    assert any(not np.allclose(a, b) for a, b in zip(shipped, _params(str(tmp_path / "p0"))))


def test_unreachable_coordinator_is_one_line_within_30s(tmp_path, capsys, monkeypatch):
    """In this process, with the wait cut to a second (the command's own is PROBE_TIMEOUT_S):
    the probe runs before JAX's distributed client, so nothing of JAX is left half set up."""
    from taljax import distributed
    from taljax.cli import main

    assert distributed.PROBE_TIMEOUT_S <= 25.0          # the command's bound, with start-up, under 30 s
    monkeypatch.setattr(distributed, "PROBE_TIMEOUT_S", 1.0)
    code = main(["train", "kd", "--data", str(tmp_path / "data"), "--tal", SHIPPED_TAL, "--out", str(tmp_path / "x"),
                 "--no-progress", *STEPS, "--coordinator", f"127.0.0.1:{_free_port()}", "--num-processes", "2",
                 "--process-id", "1"])
    assert code == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "cannot reach process 0" in lines[0], lines
    assert not (tmp_path / "x").exists()


# Process 0's wait for the others, cut from JOIN_TIMEOUT_S for the test; and a bound on the
# whole command around it, a hang guard (a Python start and taljax's CLI imports: JAX is not loaded
# before the others have joined).
TEST_JOIN_S = 2
ALONE_BOUND_S = 30.0
# Guards against a hang only, in the check-in's test (its threads meet in milliseconds).
CHECK_IN_GUARD_S = 20.0


def test_process_0_without_its_peers_is_one_line_within_its_timeout(tmp_path):
    """Process 0 whose peers never come: one line naming the missing process after its
    wait (JOIN_TIMEOUT_S, cut to TEST_JOIN_S), exit 2, the port free again; not JAX's
    abort (exit 134 and a C++ stack trace from its coordination service). A subprocess:
    that abort would end this one."""
    port = _free_port()
    code = ("import sys; from taljax import distributed; from taljax.cli import main; "
            f"distributed.JOIN_TIMEOUT_S = {TEST_JOIN_S}; sys.exit(main(sys.argv[1:]))")
    r = subprocess.run([sys.executable, "-c", code, "train", "kd", "--data", str(tmp_path / "data"), "--tal",
                        SHIPPED_TAL, "--out", str(tmp_path / "x"), "--no-progress", *STEPS, "--coordinator",
                        f"127.0.0.1:{port}", "--num-processes", "2", "--process-id", "0"],
                       capture_output=True, text=True, timeout=ALONE_BOUND_S, env=dict(os.environ, JAX_PLATFORMS="cpu"))
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1, r.stderr[-3000:]
    assert lines[0].startswith(f"taljax: error: --coordinator 127.0.0.1:{port}: process 0 waited 2 s for the other "
                               "processes, process 1 did not join (0 of 1 did)"), lines
    assert not (tmp_path / "x").exists()
    with socket.socket() as s:                       # process 0 let go of the port
        s.bind(("127.0.0.1", port))


def test_the_check_in_names_a_mismatch_and_ignores_strangers():
    """The meeting before JAX (threads, no JAX): connections that say nothing or something
    else are no process; a second process 1 is refused and the run goes on; once all are
    there each process hears go. A process given another --num-processes ends both with
    the same line."""
    import threading
    import time

    from taljax import distributed as dist

    def run(box, f, *args):
        def target():
            try:
                f(*args)
                box.append("go")
            except dist.DistributedError as e:
                box.append(str(e))
        t = threading.Thread(target=target)
        t.start()
        return t

    address = f"127.0.0.1:{_free_port()}"
    got = {k: [] for k in ("p0", "p1", "p1 again", "p2")}
    threads = [run(got["p0"], dist._gather, address, 3, CHECK_IN_GUARD_S)]
    dist._connect(address, CHECK_IN_GUARD_S).close()                 # a port probe
    with dist._connect(address, CHECK_IN_GUARD_S) as s:              # something else, talking
        s.sendall(b"GET / HTTP/1.1\r\n\r\n")
    threads += [run(got[k], dist._check_in, address, 3, 1, CHECK_IN_GUARD_S, CHECK_IN_GUARD_S)
                for k in ("p1", "p1 again")]
    deadline = time.monotonic() + CHECK_IN_GUARD_S
    while not (got["p1"] or got["p1 again"]) and time.monotonic() < deadline:   # one is refused at once
        time.sleep(0.02)
    threads.append(run(got["p2"], dist._check_in, address, 3, 2, CHECK_IN_GUARD_S, CHECK_IN_GUARD_S))
    for t in threads:
        t.join(2 * CHECK_IN_GUARD_S)
    refused = f"--coordinator {address}: --process-id 1 has joined already: give each process its own"
    assert got["p0"] == got["p2"] == ["go"] and sorted(got["p1"] + got["p1 again"]) == sorted(["go", refused]), got

    address = f"127.0.0.1:{_free_port()}"
    got = {k: [] for k in ("p0", "p1")}
    threads = [run(got["p0"], dist._gather, address, 2, CHECK_IN_GUARD_S)]
    threads.append(run(got["p1"], dist._check_in, address, 3, 1, CHECK_IN_GUARD_S, CHECK_IN_GUARD_S))
    for t in threads:
        t.join(2 * CHECK_IN_GUARD_S)
    want = (f"--coordinator {address}: process 1 was started with --num-processes 3, process 0 with 2; give every "
            "process the same")
    assert got == {"p0": [want], "p1": [want]}


@pytest.mark.parametrize("argv, message", [
    (["--coordinator", "nowhere", "--num-processes", "2", "--process-id", "0"], "not HOST:PORT"),
    (["--coordinator", "127.0.0.1:1", "--num-processes", "2", "--process-id", "2"], "--process-id 2"),
    (["--coordinator", "127.0.0.1:1"], "--coordinator needs --num-processes and --process-id"),
    (["--num-processes", "2", "--process-id", "1"], "need --coordinator"),
])
def test_bad_process_arguments_are_refused(tmp_path, capsys, argv, message):
    from taljax.cli import main

    assert main(["train", "kd", "--data", str(tmp_path / "data"), "--tal", SHIPPED_TAL, "--out",
                 str(tmp_path / "x"), *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err
    assert not (tmp_path / "x").exists()
