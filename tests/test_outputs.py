"""Nothing lost, part two: one writer an output (a second is refused naming the first),
outputs that are one another or an input, ``--overwrite`` of what is not the command's
kind of file, and a full disk: each ends with one line and a non-zero exit, the old
output byte-identical and nothing partial or empty left behind.

The full-disk cases write onto a real small file system the test mounts (tmpfs, as root:
CI's and the development machines' case); where mounting is not permitted they skip."""

import contextlib
import json
import os
import shutil
import stat
import subprocess
import sys

import pytest

from taljax import _fs, checkpoint, cli, navigate, record

from _files import mounted_tmpfs, tree

# A CLI process that is refused before its work imports the stages and ends: well within
# this on a loaded 2-core machine (a guard against hangs, not a timing).
HANG_GUARD_S = 120
# The tmpfs of the full-disk cases: big enough for a file system's own bookkeeping and
# the old outputs, then filled up to the last byte by the test.
SMALL_FS = "2m"


def _err(capsys):
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err     # one line, no traceback
    return err


def _taljax(*args, cwd):
    return subprocess.Popen([sys.executable, "-m", "taljax", *args], cwd=cwd, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


# -- one writer an output ---------------------------------------------------------------------

def test_the_lock_names_its_holder_and_a_dead_holders_lock_is_taken_over(tmp_path):
    out = tmp_path / "a" / "b" / "ds"
    with _fs.exclusive(str(out), "--out"):
        assert os.listdir(tmp_path / "a" / "b") == [".ds.lock"]
        with pytest.raises(_fs.OutputBusy, match=rf"--out {out} is being written by another process "
                                                 rf"\(PID {os.getpid()}\)"):
            with _fs.exclusive(str(out), "--out"):
                pass
    assert os.listdir(tmp_path) == []      # released: the lock file goes, and the folders it needed
    # A holder killed with SIGKILL leaves its lock file; the kernel released the lock.
    code = f"import os; from taljax import _fs; c = _fs.exclusive({str(out)!r}); c.__enter__(); os._exit(0)"
    subprocess.run([sys.executable, "-c", code], check=True, timeout=HANG_GUARD_S)
    assert os.path.exists(_fs.lock_path(str(out)))
    with _fs.exclusive(str(out)):
        pass
    # A block that fails leaves no parent folder it made.
    with pytest.raises(RuntimeError):
        with _fs.exclusive(str(tmp_path / "x" / "y" / "z")):
            raise RuntimeError
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize("argv, flag", [
    (["navigate", "--planner", "ol", "--trials", "1", "--json", "{d}/nav.json"], "--json"),
    (["navigate", "--planner", "ol", "--trials", "1", "--record", "{d}/recs"], "--record"),
    (["demo", "--headless", "--json", "{d}/demo.json"], "--json"),
    (["demo", "--headless", "--record", "{d}/demo.html"], "--record"),
    (["model", "export", checkpoint.default_path("wmvct"), "{d}/m.msgpack"], "output"),
    (["train", "wmvct", "--data", "{d}/data", "--out", "{d}/run"], "--out"),
    (["simulate", "--minutes", "0.05", "--out", "{d}/bags"], "--out"),
], ids=lambda v: " ".join(v[:2]) if isinstance(v, list) else v)
def test_a_second_writer_is_refused_naming_the_first(tmp_path, argv, flag, capsys, monkeypatch):
    """Another process holds the output: the command ends at once, exit 2, one line naming
    that process; nothing is written."""
    (tmp_path / "recs").mkdir()
    argv = [a.format(d=tmp_path) for a in argv]
    target = argv[argv.index(flag) + 1] if flag != "output" else argv[-1]
    monkeypatch.setattr(navigate, "run_trials", lambda *a, **k: pytest.fail("the trials ran"))
    before = tree(tmp_path)
    with _fs.exclusive(target, flag):
        assert cli.main(argv) == 2
        err = _err(capsys)
    assert f"{flag} {target} is being written by another process (PID {os.getpid()})" in err
    assert tree(tmp_path) == before


def test_two_recordings_into_one_folder_at_once_leave_every_bag_listed(tmp_path):
    """Two real ``simulate`` processes started together into one new folder: each either
    records or is refused naming the other, and the manifest lists every bag there (on
    main before the lock, both exited 0 and the manifest listed one of the two bags)."""
    procs = [_taljax("simulate", "--terrain", "rocks", "--minutes", "0.1", "--seed", str(s), "--out", "bags",
                     "--no-progress", cwd=tmp_path) for s in (1, 2)]
    results = [(p.wait(HANG_GUARD_S), *p.communicate()) for p in procs]
    codes = sorted(r[0] for r in results)
    assert codes in ([0, 0], [0, 2]), results
    for rc, _out, err in results:
        if rc == 2:
            assert "being written by another process (PID" in err and len(err.strip().splitlines()) == 1, err
    bags = sorted(n for n in os.listdir(tmp_path / "bags") if n.endswith(".mcap"))
    listed = sorted(b["file"] for b in json.loads((tmp_path / "bags" / "manifest.json").read_text())["bags"])
    assert listed == bags and len(bags) == codes.count(0)
    assert not [n for n in os.listdir(tmp_path) if n.endswith(".lock")]


# -- outputs that are one another, or an input -----------------------------------------------

def test_outputs_naming_one_file_are_refused(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(navigate, "run_trials", lambda *a, **k: pytest.fail("the trials ran"))
    same = tmp_path / "same.html"
    assert cli.main(["demo", "--headless", "--record", str(same), "--json", str(same)]) == 2
    assert "--json and --record are the same path" in _err(capsys)
    (tmp_path / "recs").mkdir()
    argv = ["navigate", "--planner", "ol", "--trials", "2", "--seed", "1000", "--record", str(tmp_path / "recs")]
    assert cli.main(argv + ["--json", str(tmp_path / "recs" / "ol_1001.html")]) == 2
    assert "--json" in (e := _err(capsys)) and "is one of --record's replays (ol_1001.html)" in e
    ck = tmp_path / "ck.msgpack"
    shutil.copyfile(checkpoint.default_path("wmvct"), ck)
    assert cli.main(["navigate", "--planner", "mppi_wmvct", "--checkpoint", str(ck), "--json", str(ck),
                     "--overwrite"]) == 2
    assert f"--json {ck} is the input --checkpoint {ck}" in _err(capsys)
    assert not any(n.endswith(".lock") for n in os.listdir(tmp_path))


def test_model_export_never_writes_over_its_input_or_another_kinds_file(tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    shutil.copyfile(checkpoint.default_path("wmvct"), run / "checkpoint.msgpack")
    (tmp_path / "ds").mkdir()
    (tmp_path / "ds" / "manifest.json").write_text('{"format": "taljax-dataset"}')
    before = tree(tmp_path)
    assert cli.main(["model", "export", str(run), str(run / "checkpoint.msgpack"), "--overwrite"]) == 2
    assert "is the input RUN" in _err(capsys)
    link = tmp_path / "link.msgpack"
    link.symlink_to(run / "checkpoint.msgpack")
    assert cli.main(["model", "export", str(run), str(link), "--overwrite"]) == 2   # through a link too
    assert "is the input RUN" in _err(capsys)
    link.unlink()
    assert cli.main(["model", "export", str(run), str(tmp_path / "ds" / "manifest.json"), "--overwrite"]) == 2
    assert "is not a taljax checkpoint; --overwrite replaces only a taljax checkpoint" in _err(capsys)
    assert tree(tmp_path) == before


def test_overwrite_never_replaces_a_device_or_a_fifo(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(navigate, "run_trials", lambda *a, **k: pytest.fail("the trials ran"))
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    targets = [(fifo, "a FIFO")]
    null = tmp_path / "fakenull"
    with contextlib.suppress(PermissionError):    # as root (CI): the real /dev/null's node
        os.mknod(null, 0o666 | stat.S_IFCHR, os.makedev(1, 3))
        targets.append((null, "a character device"))
    for path, kind in targets:
        for argv in (["navigate", "--planner", "ol", "--json", str(path), "--overwrite"],
                     ["demo", "--headless", "--json", str(path), "--overwrite"],
                     ["model", "export", checkpoint.default_path("wmvct"), str(path), "--overwrite"]):
            assert cli.main(argv) == 2
            assert f"{path} is {kind}; --overwrite replaces only" in _err(capsys)
        mode = os.lstat(path).st_mode
        assert stat.S_ISFIFO(mode) or stat.S_ISCHR(mode)
    page = tmp_path / "page.html"
    page.write_text("not a replay")
    assert cli.main(["demo", "--headless", "--record", str(page), "--overwrite"]) == 2
    assert f"--record {page} is not an HTML replay; --overwrite replaces only an HTML replay" in _err(capsys)
    assert page.read_text() == "not a replay"
    # A --json that is not JSON is another kind's file: kept.
    notes = tmp_path / "notes.json"
    notes.write_text("my notes")
    assert cli.main(["navigate", "--planner", "ol", "--json", str(notes), "--overwrite"]) == 2
    assert "is not a JSON file" in _err(capsys)
    assert notes.read_text() == "my notes"


def test_train_data_that_is_a_file_is_one_line(tmp_path, capsys):
    f = tmp_path / "afile"
    f.write_text("x")
    assert cli.main(["train", "wmvct", "--data", str(f), "--out", str(tmp_path / "run")]) == 2
    assert f"--data {f} is a file, not a data set directory" in _err(capsys)
    assert not (tmp_path / "run").exists()


# -- a full disk ----------------------------------------------------------------------------------

@pytest.fixture
def small_fs(tmp_path):
    """A real file system of :data:`SMALL_FS`, mounted for the test (root only)."""
    d = tmp_path / "fs"
    d.mkdir()
    with mounted_tmpfs(d, SMALL_FS):
        yield d


def _fill(d):
    """Fill the file system of ``d`` to the last byte (a hidden filler file)."""
    with open(d / ".filler", "wb", buffering=0) as f:
        for size in (65536, 1):
            with contextlib.suppress(OSError):
                while True:
                    f.write(b"\0" * size)


def test_full_disk_simulate_is_one_line_and_leaves_nothing(small_fs):
    _fill(small_fs)
    r = subprocess.run([sys.executable, "-m", "taljax", "simulate", "--minutes", "0.3", "--out", "bags",
                        "--no-progress", "--jobs", "1"], cwd=small_fs, capture_output=True, text=True,
                       timeout=HANG_GUARD_S)
    assert r.returncode == 1, r.stderr
    err = r.stderr.strip()
    assert len(err.splitlines()) == 1 and "No space left on device" in err, err
    assert sorted(os.listdir(small_fs)) == [".filler"]       # no empty recording, no partial bag


def test_full_disk_keeps_old_outputs_and_says_so(small_fs, capsys):
    """``navigate --json`` and ``model export`` onto a full disk: exit 1, one line naming the
    cause, the old files byte-identical, no partial file."""
    old_json = small_fs / "nav.json"
    old_json.write_text('{"old": true}')
    old_ck = small_fs / "m.msgpack"
    shutil.copyfile(checkpoint.default_path("bc"), old_ck)
    _fill(small_fs)
    before = tree(small_fs)
    assert cli.main(["model", "export", checkpoint.default_path("wmvct"), str(old_ck), "--overwrite"]) == 1
    assert "No space left on device" in _err(capsys)
    cfg = navigate.TrialConfig(time_limit_s=0.5)
    assert cli.main(["navigate", "--planner", "ol", "--trials", "1", "--time-limit", str(cfg.time_limit_s),
                     "--json", str(old_json), "--overwrite", "--no-progress", "--jobs", "1"]) == 1
    assert "No space left on device" in (e := _err(capsys)) and "no trials written to" in e
    assert tree(small_fs) == before


def test_full_disk_recording_keeps_the_bags_it_had(small_fs, tmp_path):
    """Appending to a recording on a full disk: the bags and manifest there stay as they were."""
    specs = record.plan("rocks", 0.05, seed=3)
    record.record(specs, str(small_fs / "bags"), jobs=1, show_progress=False)
    _fill(small_fs)
    before = tree(small_fs)
    r = subprocess.run([sys.executable, "-m", "taljax", "simulate", "--minutes", "0.2", "--seed", "4", "--out",
                        "bags", "--no-progress", "--jobs", "1"], cwd=small_fs, capture_output=True, text=True,
                       timeout=HANG_GUARD_S)
    assert r.returncode == 1 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert tree(small_fs) == before


def test_bag_counts_that_cannot_be_useful_are_refused_before_work(tmp_path, capsys):
    assert cli.main(["simulate", "--bag-minutes", "0.0001", "--out", str(tmp_path / "b")]) == 2
    assert "bag minutes must be at least 0.1" in _err(capsys)
    assert cli.main(["simulate", "--minutes", "6000", "--bag-minutes", "0.1", "--out", str(tmp_path / "b")]) == 2
    assert f"more than {record.MAX_BAGS} in one recording" in _err(capsys)
    assert not (tmp_path / "b").exists()


def test_full_disk_training_leaves_no_run_folder(small_fs, small_data, capsys):
    """A new run onto a full disk: exit 1, one line, and no empty run folder (on main the
    folder stayed, holding nothing)."""
    _fill(small_fs)
    argv = ["train", "wmvct", "--data", str(small_data / "data"), "--out", str(small_fs / "run"), "--epochs", "1",
            "--no-progress"]
    assert cli.main(argv) == 1
    assert "No space left on device" in (e := _err(capsys)) and f"no checkpoint written to {small_fs / 'run'}" in e
    assert sorted(os.listdir(small_fs)) == [".filler"]


def test_navigate_record_makes_its_folder_and_removes_it_if_left_empty(tmp_path, capsys, monkeypatch):
    recs = tmp_path / "new" / "recs"
    seen = []

    def trials(*a, **k):
        seen.append(os.path.isdir(k["outputs"].replays))
        raise navigate.NavigationError("stopped before the first trial")

    monkeypatch.setattr(navigate, "run_trials", trials)
    assert cli.main(["navigate", "--planner", "ol", "--trials", "1", "--record", str(recs)]) == 2
    assert "stopped before the first trial" in _err(capsys)
    assert seen == [True] and os.listdir(tmp_path) == []      # made for the trials, gone when left empty
