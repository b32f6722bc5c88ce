"""SIGINT / SIGTERM at any moment end a command with exit 130, a one-line message, the
previous output intact and nothing partial: from 0.2 s after start (imports, before the
first JAX computation) to seconds into the work. The commands run as subprocesses: the
signal, the exit code and the files left behind are what is tested."""

import contextlib
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time

import pytest

from taljax import checkpoint as ckpt

from _signals import sigint_not_ignored

# Moments after the start at which the signal is sent (s): during the imports, before and
# while JAX compiles, and into the work. Each command below is given far more work than
# the last moment takes on a loaded 2-core machine, so the signal always lands mid-run.
MOMENTS = (0.2, 0.5, 1.0, 2.0, 4.0)
# Guards against a hang only (an interrupted command exits within a second or two).
EXIT_GUARD_S = 90


def _run(argv) -> subprocess.CompletedProcess:
    with sigint_not_ignored():
        p = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    out, err = p.communicate(timeout=EXIT_GUARD_S)
    return subprocess.CompletedProcess(argv, p.returncode, out, err)


def _tree_digest(path) -> str:
    """sha256 over every file's relative path and bytes under ``path`` (or of one file)."""
    h = hashlib.sha256()
    if os.path.isfile(path):
        h.update(open(path, "rb").read())
        return h.hexdigest()
    for root, dirs, files in os.walk(path):
        dirs.sort()
        for f in sorted(files):
            p = os.path.join(root, f)
            h.update(os.path.relpath(p, path).encode())
            h.update(open(p, "rb").read())
    return h.hexdigest()


def _interrupt_at(argv, moment, sig=signal.SIGINT):
    """Run ``taljax argv``, send ``sig`` after ``moment`` s; returns (returncode, stderr)."""
    with sigint_not_ignored():
        p = subprocess.Popen([sys.executable, "-m", "taljax", *argv], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             text=True)
    time.sleep(moment)
    assert p.poll() is None, f"finished before the signal at {moment} s: {p.communicate()}"
    p.send_signal(sig)
    _out, err = p.communicate(timeout=EXIT_GUARD_S)
    return p.returncode, err


def _strays(folder):
    return sorted(f for f in os.listdir(folder) if ".partial" in f or ".old-" in f or f.startswith(".tmp"))


def _check_interrupted(code, err, message):
    assert code == 130, err
    lines = err.strip().splitlines()
    assert lines[-1].startswith("taljax: interrupted (SIG"), err
    assert message in lines[-1], err
    assert "Traceback" not in err and "Exception ignored" not in err, err


SWALLOW = textwrap.dedent("""
    import contextlib, gc, os, signal, sys, threading, time
    handling = contextlib.nullcontext()
    if sys.argv[1] == "ours":
        from taljax import _interrupt
        handling = _interrupt.handling()
    def slow(phase, info):              # a gc callback, as JAX registers one
        if phase == "start":
            time.sleep(0.5)
    gc.callbacks.append(slow)
    threading.Timer(0.1, os.kill, (os.getpid(), signal.SIGINT)).start()
    with handling:
        try:
            gc.collect()                # the signal lands inside the callback
            t = time.monotonic()
            while time.monotonic() - t < 3:
                sum(range(1000))
            print("ran on")
        except KeyboardInterrupt:
            print("interrupted")
""")


def test_an_interrupt_swallowed_by_a_gc_callback_is_raised_again():
    plain = _run([sys.executable, "-c", SWALLOW, "plain"])
    # Python's own handler: the KeyboardInterrupt is "ignored" and the program runs on.
    assert plain.stdout.strip() == "ran on" and "Exception ignored" in plain.stderr
    ours = _run([sys.executable, "-c", SWALLOW, "ours"])
    assert ours.stdout.strip() == "interrupted", ours.stderr
    assert "Exception ignored" not in ours.stderr


@pytest.fixture(scope="module")
def old_dataset(small_data, tmp_path_factory):
    """A built data set (the output an interrupted rebuild must leave as it was)."""
    d = tmp_path_factory.mktemp("intr") / "ds"
    shutil.copytree(small_data / "data", d)
    return d


@pytest.mark.parametrize("moment", MOMENTS)
def test_dataset_build_interrupted_keeps_the_old_data_set(small_data, old_dataset, moment):
    before = _tree_digest(old_dataset)
    # 2048 patches per map: a build of minutes, so every moment lands mid-run.
    code, err = _interrupt_at(["dataset", "build", str(small_data / "bags"), "--out", str(old_dataset),
                               "--overwrite", "--patches-per-map", "2048", "--jobs", "1", "--no-progress"], moment)
    _check_interrupted(code, err, "")
    assert _tree_digest(old_dataset) == before
    assert _strays(old_dataset.parent) == []


@pytest.mark.parametrize("moment", MOMENTS)
def test_navigate_interrupted_keeps_the_old_results(tmp_path, moment):
    old = tmp_path / "results.json"
    old.write_text(json.dumps({"old": True}))
    code, err = _interrupt_at(["navigate", "--planner", "tal", "--trials", "3", "--jobs", "1", "--no-progress",
                               "--json", str(old), "--overwrite"], moment)
    _check_interrupted(code, err, "no trials written")
    assert json.loads(old.read_text()) == {"old": True}
    assert _strays(tmp_path) == []


@pytest.fixture(scope="module")
def old_run(tmp_path_factory):
    """A finished run's folder (the shipped checkpoint and its metrics)."""
    d = tmp_path_factory.mktemp("intr") / "run"
    d.mkdir()
    shutil.copy(ckpt.default_path("tal_fast"), d / "checkpoint.msgpack")
    (d / "metrics.json").write_text(json.dumps({"steps": 1, "old": True}))
    return d


@pytest.mark.parametrize("moment", MOMENTS)
def test_train_interrupted_keeps_the_old_run(small_data, old_run, moment):
    before = _tree_digest(old_run)
    # Many epochs and no checkpoint before step 1000: the new run never reaches its first
    # checkpoint before the signal, and until then the old run must stay as it was.
    code, err = _interrupt_at(["train", "tal", "--data", str(small_data / "data"), "--out", str(old_run),
                               "--overwrite", "--epochs", "100", "--checkpoint-every", "1000", "--no-progress"],
                              moment)
    _check_interrupted(code, err, "")
    # Before the arguments are parsed (the first fraction of a second) nothing is known yet.
    last = err.strip().splitlines()[-1]
    assert f"the last complete checkpoint in {old_run} is kept" in last or last.endswith("; nothing written"), last
    assert _tree_digest(old_run) == before
    assert _strays(old_run) == []


def test_sigterm_ends_a_command_like_sigint(small_data, old_dataset):
    before = _tree_digest(old_dataset)
    code, err = _interrupt_at(["dataset", "build", str(small_data / "bags"), "--out", str(old_dataset),
                               "--overwrite", "--patches-per-map", "2048", "--jobs", "1", "--no-progress"],
                              2.0, sig=signal.SIGTERM)
    _check_interrupted(code, err, "an existing --out is unchanged")
    assert err.strip().splitlines()[-1].startswith("taljax: interrupted (SIGTERM)")
    assert _tree_digest(old_dataset) == before


def test_every_command_names_what_an_interrupt_before_parsing_kept(capsys, monkeypatch):
    """Before the arguments are parsed (args None) each command's line is one that needs
    none of them: a message that reads them would raise and lose the exit code."""
    from taljax import _interrupt, cli

    # end() ignores SIGINT and SIGTERM from then on: right for a command, not for pytest
    # (and every subprocess after it would inherit the ignored signals).
    monkeypatch.setattr(_interrupt, "end", lambda: None)

    for command in ("simulate", "dataset", "bag", "train", "model", "navigate", "demo", "view", "ros1", None):
        assert cli._interrupted(command, None) == 130
        lines = capsys.readouterr().err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("taljax: interrupted (SIG"), (command, lines)
    cli._interrupted("ros1", None)
    assert "stopped while starting" in capsys.readouterr().err


# -- Ctrl-C while a local pool's workers start ----------------------------------------------

# A parent with a LocalPool (progress on: its queue's server process too) handling
# interrupts as the CLI does. Each spawned child imports the script first ("__mp_main__"):
# here that import is a sleep of POOL_BOOT_S, a bootstrap as slow as taljax's (a unit's
# module, taljax.record with MuJoCo, takes 0.8 s to import on the 2-core machine).
POOL_SCRIPT = textwrap.dedent("""
    import os, sys, time
    if __name__ == "__mp_main__":
        time.sleep(float(os.environ["POOL_BOOT_S"]))

    def unit(i):
        time.sleep(float(os.environ["POOL_UNIT_S"]))
        return i * i

    if __name__ == "__main__":
        from taljax import _interrupt, executor
        with _interrupt.handling():
            try:
                got = sorted(executor.LocalPool(2).run(unit, [(i,) for i in range(4)], progress=lambda x: None))
            except KeyboardInterrupt:
                print(f"taljax: interrupted ({_interrupt.received()})", file=sys.stderr)
                sys.exit(130)
        print(got)
""")
POOL_BOOT_S = 0.6
# A unit's time in the runs that are to be interrupted: a signal sent late (a loaded test
# machine) still lands mid-run. The runs whose children alone get the signal complete.
POOL_UNIT_S = {"group": 30.0, "sigterm": 30.0, "children": 0.0}
# When the signal goes, after a spawned child first shows (s): as its Python starts, and
# twice into its bootstrap (each under POOL_BOOT_S: the child is still importing).
POOL_MOMENTS = (0.02, 0.2, 0.45)
POLL_S = 0.005            # s between looks at the processes' children
LEFTOVER_GUARD_S = 10.0   # s for a terminated child to be gone after its parent exited (ms normally)


def _spawned_children(pid) -> list[int]:
    """The children of ``pid`` (any of its threads') that run multiprocessing's spawn_main."""
    kids = []
    try:
        tasks = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return kids
    for t in tasks:
        try:
            with open(f"/proc/{pid}/task/{t}/children") as f:
                kids += [int(k) for k in f.read().split()]
        except OSError:
            pass
    out = []
    for k in kids:
        try:
            with open(f"/proc/{k}/cmdline", "rb") as f:
                if b"spawn_main" in f.read():
                    out.append(k)
        except OSError:
            pass
    return out


def _alive(pid) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.skipif(not os.path.exists(f"/proc/{os.getpid()}/task/{os.getpid()}/children"),
                    reason="needs Linux's /proc/PID/task/TID/children to see the pool's children start")
def test_ctrl_c_while_pool_workers_start_prints_no_worker_traceback(tmp_path):
    """SIGINT at several moments of a LocalPool's start-up, while its children (the
    progress queue's server, the workers) are still bootstrapping: to the whole process
    group, as a terminal's Ctrl-C, the parent ends with exit 130 and its one line; to the
    children alone, they carry on and the run completes. No child prints a
    KeyboardInterrupt traceback, and none is left running. SIGTERM to the parent alone
    still stops everything."""
    script = tmp_path / "pool_script.py"
    script.write_text(POOL_SCRIPT)
    env = dict(os.environ, POOL_BOOT_S=str(POOL_BOOT_S),
               PYTHONPATH=os.pathsep.join([os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                                           os.environ.get("PYTHONPATH", "")]))
    plans = [("group", m) for m in POOL_MOMENTS] + [("children", m) for m in POOL_MOMENTS] + [("sigterm", 0.2)]
    runs = []
    for target, moment in plans:
        with sigint_not_ignored():
            p = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                 text=True, env=dict(env, POOL_UNIT_S=str(POOL_UNIT_S[target])),
                                 start_new_session=True)   # its own group, as a terminal's job
        runs.append({"target": target, "moment": moment, "p": p, "seen": {}, "signalled": set()})
    deadline = time.monotonic() + EXIT_GUARD_S
    while any(r["p"].poll() is None for r in runs) and time.monotonic() < deadline:
        now = time.monotonic()
        for r in runs:
            p = r["p"]
            if p.poll() is not None:
                continue
            for k in _spawned_children(p.pid):
                r["seen"].setdefault(k, now)
            if r["target"] == "children":           # each child, its moment after it showed
                for k, t in r["seen"].items():
                    if k not in r["signalled"] and now - t >= r["moment"]:
                        r["signalled"].add(k)
                        with contextlib.suppress(ProcessLookupError):
                            os.kill(k, signal.SIGINT)
            elif r["seen"] and not r["signalled"] and now - min(r["seen"].values()) >= r["moment"]:
                r["signalled"].add(p.pid)
                if r["target"] == "group":
                    os.killpg(p.pid, signal.SIGINT)
                else:
                    p.send_signal(signal.SIGTERM)
        time.sleep(POLL_S)
    failed = []
    for r in runs:
        p = r["p"]
        out, err = p.communicate(timeout=EXIT_GUARD_S)
        what = f"{r['target']} at {r['moment']} s: exit {p.returncode}: {err[-1500:]}"
        sig = "SIGINT" if r["target"] == "group" else "SIGTERM"
        ok = (bool(r["signalled"]) and "Traceback" not in err and "KeyboardInterrupt" not in err
              and ((p.returncode == 0 and out.strip() == "[(0, 0), (1, 1), (2, 4), (3, 9)]")
                   if r["target"] == "children"
                   else (p.returncode == 130 and err.strip().splitlines() == [f"taljax: interrupted ({sig})"])))
        t_end = time.monotonic() + LEFTOVER_GUARD_S
        while any(_alive(k) for k in r["seen"]) and time.monotonic() < t_end:
            time.sleep(POLL_S)
        left = [k for k in r["seen"] if _alive(k)]
        for k in left:                              # not to outlive the test
            with contextlib.suppress(ProcessLookupError):
                os.kill(k, signal.SIGKILL)
        if not ok or left:
            failed.append(what + (f" (children left running: {left})" if left else ""))
    assert not failed, "\n\n".join(failed)


def test_an_interrupt_while_the_handlers_module_loads_ends_in_one_line(monkeypatch, capsys):
    """A signal before the handlers are installed (the interpreter's default SIGINT handler
    raising KeyboardInterrupt inside ``main``'s first import: seen 0.2 s after start on a
    loaded machine) ends the command as one after: exit 130 and the one-line message."""
    import builtins

    from taljax import cli

    real = builtins.__import__
    raised = []

    def interrupting(name, globals=None, locals=None, fromlist=(), level=0):
        if name == "taljax" and "_interrupt" in (fromlist or ()) and not raised:
            raised.append(name)
            raise KeyboardInterrupt
        return real(name, globals, locals, fromlist, level)

    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    monkeypatch.setattr(builtins, "__import__", interrupting)
    assert cli.main(["model", "info", "nothing.msgpack"]) == 130
    assert raised
    err = capsys.readouterr().err.strip()
    assert err == "taljax: interrupted (SIGINT); nothing written"
    # The caller's handlers as they were: SIGINT left ignored here was inherited by every
    # process the test worker started after it (the ROS 1 nodes' Ctrl-C tests then hung).
    assert {s: signal.getsignal(s) for s in before} == before
