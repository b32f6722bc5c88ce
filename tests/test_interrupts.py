"""SIGINT / SIGTERM at any moment end a command with exit 130, a one-line message, the
previous output intact and nothing partial: from 0.2 s after start (imports, before the
first JAX computation) to seconds into the work. The commands run as subprocesses: the
signal, the exit code and the files left behind are what is tested."""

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

# Moments after the start at which the signal is sent (s): during the imports, before and
# while JAX compiles, and into the work. Each command below is given far more work than
# the last moment takes on a loaded 2-core machine, so the signal always lands mid-run.
MOMENTS = (0.2, 0.5, 1.0, 2.0, 4.0)
# Guards against a hang only (an interrupted command exits within a second or two).
EXIT_GUARD_S = 90


def _default_sigint():
    # A test run started in the background of a non-interactive shell inherits SIGINT
    # ignored, and so would the CLI: give it the default, as a terminal does.
    signal.signal(signal.SIGINT, signal.SIG_DFL)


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
    p = subprocess.Popen([sys.executable, "-m", "taljax", *argv], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, preexec_fn=_default_sigint)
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
    plain = subprocess.run([sys.executable, "-c", SWALLOW, "plain"], capture_output=True, text=True,
                           timeout=EXIT_GUARD_S, preexec_fn=_default_sigint)
    # Python's own handler: the KeyboardInterrupt is "ignored" and the program runs on.
    assert plain.stdout.strip() == "ran on" and "Exception ignored" in plain.stderr
    ours = subprocess.run([sys.executable, "-c", SWALLOW, "ours"], capture_output=True, text=True,
                          timeout=EXIT_GUARD_S, preexec_fn=_default_sigint)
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
