"""Bad input that must end a command early with a one-line reason (exit 2), before any
work: absurd counts, seeds past the generators' range, output paths that cannot be
written, ports that cannot be served, a closed pipe."""

import errno
import os
import shutil
import socket
import subprocess
import sys

import pytest

from taljax import cli, navigate, viewer
from taljax import terrain as T

# A command refused at its arguments returns before importing JAX or starting a trial:
# well within this on a loaded 2-core machine (it guards against hangs, not for speed).
HANG_GUARD_S = 60


def _err(capsys):
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err     # one line, no traceback
    return err


@pytest.mark.parametrize("argv, message", [
    (["navigate", "--planner", "tal", "--trials", "1000000000"], "--trials: must be in [1, 100000]"),
    (["navigate", "--planner", "tal", "--seed", "99999999999999999999"], "--seed: must be in [0, 4294967295]"),
    (["navigate", "--planner", "tal", "--seed", "4294967290", "--trials", "10"], "runs past the last seed"),
    (["navigate", "--planner", "tal", "--samples", "1"], "--samples: must be in [2, 1000000]"),
    (["navigate", "--planner", "tal", "--workers", "0"], "--workers: must be in [1, 256]"),
    (["navigate", "--planner", "rb", "--workers", "2"], "workers=2: rb is not an MPPI planner"),
    (["demo", "--headless", "--planner", "rb", "--workers", "2"], "workers=2: rb is not an MPPI planner"),
    (["ros1", "drive", "--workers", "0"], "--workers: must be in [1, 256]"),
    (["simulate", "--minutes", "1e9"], "--minutes: must be in (0, 6000.0]"),
    (["simulate", "--seed", "-1"], "--seed: must be in [0, 4294967295]"),
    (["dataset", "build", "x", "--out", "y", "--rate", "1e6"], "--rate: must be in (0, 1000.0]"),
    (["dataset", "build", "x", "--out", "y", "--seed", str(2**32)], "--seed: must be in [0, 4294967295]"),
    (["train", "tal", "--data", "x", "--out", "y", "--seed", str(2**40)], "--seed: must be in [0, 4294967295]"),
    (["demo", "--port", "70000"], "--port: must be in [1, 65535], got 70000"),
    (["demo", "--port", "0"], "--port: must be in [1, 65535], got 0"),
    (["view", "--terrain", "t.npz", "--port", "65536"], "--port: must be in [1, 65535]"),
    (["navigate", "--planner", "tal", "--time-limit", "1e12"], "--time-limit: must be in (0, 86400.0]"),
])
def test_absurd_values_are_refused_with_the_limit(argv, message, capsys):
    try:
        code = cli.main(argv)
    except SystemExit as e:   # argparse's own exit, for the values one argument can check
        code = e.code
    assert code == 2
    assert message in _err(capsys)


def test_seed_plus_trials_in_range_is_accepted_up_to_the_last_seed(monkeypatch, capsys):
    calls = []

    def fake_run_trials(planner, trials, seed, *a, **k):
        calls.append((trials, seed))
        raise navigate.NavigationError("stop here")

    monkeypatch.setattr(navigate, "run_trials", fake_run_trials)
    assert cli.main(["navigate", "--planner", "tal", "--seed", str(2**32 - 10), "--trials", "10"]) == 2
    assert calls == [(10, 2**32 - 10)] and "stop here" in _err(capsys)


def test_library_refuses_absurd_trial_counts():
    with pytest.raises(navigate.NavigationError, match=r"trials must be in 1\.\.100000, got 100001"):
        navigate.run_trials("tal", navigate.MAX_TRIALS + 1)


@pytest.fixture
def no_trials(monkeypatch):
    """Fail the test if a trial would start: the path checks come first."""
    def forbidden(*a, **k):
        raise AssertionError("trials ran before the --json path was checked")

    monkeypatch.setattr(navigate, "run_trials", forbidden)


def test_navigate_json_checked_before_the_trials(tmp_path, no_trials, capsys):
    assert cli.main(["navigate", "--planner", "tal", "--json", str(tmp_path)]) == 2
    assert "is a directory" in _err(capsys)
    old = tmp_path / "old.json"
    old.write_text('{"kept": true}')
    assert cli.main(["navigate", "--planner", "tal", "--json", str(old)]) == 2
    assert "already exists (use --overwrite" in _err(capsys)
    assert old.read_text() == '{"kept": true}'
    blocked = tmp_path / "ro"
    blocked.mkdir()
    blocked.chmod(0o500)
    try:
        if os.access(blocked, os.W_OK):   # root ignores permission bits: a file in the way instead
            (tmp_path / "f").write_text("")
            target = tmp_path / "f" / "r.json"
            reason = "is not a directory"
        else:
            target, reason = blocked / "r.json", "is not writable"
        assert cli.main(["navigate", "--planner", "tal", "--json", str(target)]) == 2
        assert reason in _err(capsys)
    finally:
        blocked.chmod(0o700)


def test_navigate_overwrite_lets_an_existing_json_be_replaced(tmp_path, monkeypatch, capsys):
    old = tmp_path / "old.json"
    old.write_text("{}")
    seen = []
    monkeypatch.setattr(navigate, "run_trials", lambda *a, **k: seen.append(1) or (_ for _ in ()).throw(
        navigate.NavigationError("reached the trials")))
    assert cli.main(["navigate", "--planner", "tal", "--json", str(old), "--overwrite"]) == 2
    assert seen == [1] and "reached the trials" in _err(capsys)


def test_demo_json_checked_before_the_episode(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(viewer, "run_demo", lambda **k: pytest.fail("the episode ran before the path check"))
    assert cli.main(["demo", "--headless", "--json", str(tmp_path)]) == 2
    assert "is a directory" in _err(capsys)


def test_model_export_keeps_existing_outputs(tmp_path, capsys):
    from taljax import checkpoint as ckpt

    src = ckpt.default_path("wmvct")
    assert cli.main(["model", "export", src, str(tmp_path)]) == 2
    assert "is a directory" in _err(capsys)
    dst = tmp_path / "m.msgpack"
    dst.write_bytes(b"precious")
    assert cli.main(["model", "export", src, str(dst)]) == 2
    assert "already exists (use --overwrite" in _err(capsys)
    assert dst.read_bytes() == b"precious"
    # --overwrite replaces a checkpoint only, never another kind's file.
    assert cli.main(["model", "export", src, str(dst), "--overwrite"]) == 2
    assert "is not a taljax checkpoint; --overwrite replaces only a taljax checkpoint" in _err(capsys)
    assert dst.read_bytes() == b"precious"
    shutil.copyfile(ckpt.default_path("explicit"), dst)
    assert cli.main(["model", "export", src, str(dst), "--overwrite"]) == 0
    assert ckpt.load(dst).kind == "wmvct"


def test_dataset_info_of_a_file_or_nothing(tmp_path, capsys):
    f = tmp_path / "f.txt"
    f.write_text("x")
    assert cli.main(["dataset", "info", str(f)]) == 2
    assert "not a data set directory" in _err(capsys)
    assert cli.main(["dataset", "info", str(tmp_path / "missing")]) == 2
    assert "no such data set" in _err(capsys)


def test_busy_port_moves_on_within_the_limit():
    socks = []
    try:
        s = socket.socket()
        s.bind(("127.0.0.1", 0))
        s.listen()
        socks.append(s)
        busy = s.getsockname()[1]
        got = viewer.free_port("127.0.0.1", busy)
        assert got != busy and busy < got < busy + viewer.PORT_TRIES
        with pytest.raises(viewer.ViewerError, match=rf"ports {busy}-{busy} on 127.0.0.1 are all busy"):
            viewer.free_port("127.0.0.1", busy, tries=1)
    finally:
        for s in socks:
            s.close()
    with pytest.raises(viewer.ViewerError, match="outside 1-65535"):
        viewer.free_port("127.0.0.1", 70000)


@pytest.mark.skipif(shutil.which("setpriv") is None, reason="needs util-linux's setpriv")
def test_privileged_port_without_the_right_exits_with_the_reason(tmp_path):
    """viser retries an unbindable port forever; the view must exit 2 at once, saying why."""
    with open("/proc/sys/net/ipv4/ip_unprivileged_port_start") as f:
        if int(f.read()) <= 80:
            pytest.skip("port 80 is unprivileged on this machine")
    ter = tmp_path / "t.npz"
    T.course(1000).save(ter)
    r = subprocess.run(["setpriv", "--inh-caps=-net_bind_service", "--bounding-set=-net_bind_service",
                        sys.executable, "-m", "taljax", "view", "--terrain", str(ter), "--port", "80"],
                       capture_output=True, text=True, timeout=HANG_GUARD_S)
    assert r.returncode == 2, r.stderr
    assert r.stderr.strip() == ("taljax: error: cannot bind port 80 on 127.0.0.1: Permission denied "
                                "(ports below 1024 need privileges)")
    assert errno.EACCES  # the reason above is EACCES's strerror


def test_closed_pipe_ends_quietly():
    """`taljax model info fast | head -1`: the reader goes away; no traceback."""
    p = subprocess.Popen([sys.executable, "-m", "taljax", "model", "info", "fast"], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE)
    p.stdout.close()                 # the reader is gone before anything is written
    err = p.stderr.read().decode()
    assert p.wait(timeout=HANG_GUARD_S) == 141, err
    assert "Traceback" not in err and "Exception ignored" not in err


def test_a_command_run_in_process_leaves_the_callers_handlers():
    """cli.main installs its SIGINT / SIGTERM handling for the command only."""
    import signal

    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    hook = sys.unraisablehook
    with pytest.raises(SystemExit):
        cli.main(["demo", "--port", "0"])
    assert cli.main(["dataset", "info", "/nonexistent"]) == 2
    assert {s: signal.getsignal(s) for s in before} == before and sys.unraisablehook is hook


def test_demo_waits_for_a_browser_only_when_a_person_runs_it(monkeypatch):
    """In a terminal the demo waits (bounded) for the address it printed to be opened;
    scripts, tests and --headless drive at once; --wait-client says otherwise."""
    import argparse
    import io

    from taljax.cli import drive

    class Tty(io.StringIO):
        def isatty(self):
            return True

    ask = lambda **k: drive._demo_wait(argparse.Namespace(**{"wait_client": None, "headless": False, **k}))  # noqa: E731
    assert ask() == 0.0                                   # pytest's streams are no terminal
    monkeypatch.setattr(sys, "stdin", Tty())
    monkeypatch.setattr(sys, "stdout", Tty())
    assert ask() == drive.DEMO_WAIT_S
    assert ask(headless=True) == 0.0 and ask(wait_client=0.0) == 0.0 and ask(wait_client=5.0) == 5.0
