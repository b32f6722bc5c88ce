"""Nothing lost, nothing trusted blindly: one writer per output (``dataset build``, ``bag
convert``), writes the file system refuses (a full disk on a small tmpfs, other errors
injected), corrupt inputs and interrupts leaving nothing partial, data no data set may hold
(zero quaternions, sentinel heights), and data sets whose indices or file names were
tampered with. Exit codes and what is left on disk are tested through real processes
(``python -m taljax``) where they matter."""

import dataclasses
import errno
import json
import math
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from taljax import _fs, bag, dataset as D
from taljax.bag import messages

from _files import mounted_tmpfs, tree
from test_dataset import _write_synthetic

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "benchmarks"))
import _rosbag_drive as RD  # noqa: E402

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# Guards against a hang only: a refused command ends in 2-3 s (its imports).
CLI_GUARD_S = 120
# The small disk of the full-disk cases, and what is left free on it before the command
# runs: far less than the output needs (a 2 s recording's data set is ~300 kB, its bag
# converted to MCAP ~300 kB), more than the lock file and folder entries take.
DISK_BYTES = 3 << 20
LEAVE_FREE = 64 << 10
# A short real-robot-like drive (ROS 1): 100 odometry messages, 40 commands, 10 maps.
SHORT = RD.Drive(duration=2.0, map_cells=72, map_resolution=0.04)
TOPICS = bag.Topics(**RD.TOPICS)
FIRST_ODOM_STAMP = "stamp 1600000000.013 s"      # RD's first odometry message: 0.013 s after its epoch
# Orientations scaled off unit (|q|^2 = 1.004) against unit ones: slerp sees a dot product
# above 1, clipped, and falls back to normalised lerp over the 0.006 rad (quaternion angle)
# between 50 Hz samples, whose error is of order that angle cubed (2e-7) over ten (5e-9 seen).
NLERP_TOL = 1e-7


def _cli(*args, timeout=CLI_GUARD_S):
    return subprocess.run([sys.executable, "-m", "taljax", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, cwd=REPO)


def _refused(r, *parts) -> str:
    """A command refused with exit 2, one line on stderr, no traceback, naming ``parts``."""
    err = r.stderr.strip()
    assert r.returncode == 2 and len(err.splitlines()) == 1 and err.startswith("taljax: error: "), r.stderr
    assert "Traceback" not in r.stderr
    for p in parts:
        assert str(p) in err, (p, err)
    return err


def _strays(d) -> list[str]:
    """Temporary folders, lock files, half-moved outputs anywhere under ``d``."""
    out = []
    for root, dirs, files in os.walk(d):
        out += [os.path.join(root, f) for f in dirs + files if ".partial" in f or f.endswith(".lock") or ".old-" in f]
    return out


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    """Two simulator-like bags (2 s and 4 s; data sets of ~300 and ~600 kB) and the 2 s one's data set."""
    d = tmp_path_factory.mktemp("synth")
    _write_synthetic(str(d / "short.mcap"), duration=2.0)
    _write_synthetic(str(d / "long.mcap"), duration=4.0)
    D.build([str(d / "short.mcap")], str(d / "ds"), show_progress=False, jobs=1)
    return d


# ---------------------------------------------------------------------------------------
# ROS 1 bags written by rosbags, with what a robot's driver may get wrong

def _ros1(path, drive=SHORT, quat=None, heights=None, xyz=None, cmd=None,
          roles=("odometry", "elevation_map", "command")):
    """A ROS 1 bag of ``drive``; ``quat(k, xyzw) -> xyzw`` rewrites the k-th odometry orientation,
    ``xyz(k, xyz) -> xyz`` its position, ``heights(k, h) -> h`` the k-th map's heights,
    ``cmd(k, (throttle, steering)) -> (throttle, steering)`` the k-th command."""
    from rosbags.rosbag1 import Writer

    store = messages.ros1_typestore()
    with Writer(path) as w:
        conns = {role: w.add_connection(RD.TOPICS[role], RD._TYPES[role], typestore=store) for role in roles}
        k_odom = k_map = k_cmd = 0
        for seq, (role, ns, msg) in enumerate(RD.drive_messages(drive, store)):
            if role not in conns:
                continue
            t = (ns - RD.EPOCH_NS) * 1e-9
            if role == "odometry" and (quat is not None or xyz is not None):
                p, o = msg.pose.pose.position, msg.pose.pose.orientation
                lin, ang = msg.twist.twist.linear, msg.twist.twist.angular
                q = (o.x, o.y, o.z, o.w) if quat is None else quat(k_odom, (o.x, o.y, o.z, o.w))
                position = (p.x, p.y, p.z) if xyz is None else xyz(k_odom, (p.x, p.y, p.z))
                msg = RD.odometry(store, ns, position, q, (lin.x, lin.y, lin.z), (ang.x, ang.y, ang.z), seq=seq)
            if role == "command" and cmd is not None:
                throttle, steering = cmd(k_cmd, (msg.linear.x, msg.angular.z))
                msg = RD.twist(store, (throttle, 0, 0), (0, 0, steering))
            if role == "elevation_map" and heights is not None:
                x, y, _ = RD.circle(t)
                msg = RD.grid_map(store, ns, heights(k_map, drive.map_heights(x, y)), drive.map_resolution, (x, y),
                                  seq=seq)
            k_odom += role == "odometry"
            k_map += role == "elevation_map"
            k_cmd += role == "command"
            w.write(conns[role], ns, store.serialize_ros1(msg, RD._TYPES[role]))
    return str(path)


def _build(inputs, out, **kw):
    return D.build([str(p) for p in inputs], str(out), topics=TOPICS, kind="rocks", show_progress=False, jobs=1, **kw)


# ---------------------------------------------------------------------------------------
# 1. One writer per output

def test_an_output_being_written_is_refused_at_once(synth, tmp_path):
    """While another process holds ``--out``'s lock (this one, deterministically), a build or
    conversion into it is refused before any work, naming the holder, and what is there is
    left byte for byte."""
    out = tmp_path / "ds"
    shutil.copytree(synth / "ds", out)
    before = tree(tmp_path)
    with _fs.exclusive(str(out), "--out"):
        r = _cli("dataset", "build", synth / "long.mcap", "--out", out, "--overwrite", "--no-progress", "--jobs", "1")
        _refused(r, f"--out {out} is being written by another process (PID {os.getpid()})")
        with pytest.raises(D.DatasetError, match=f"^--out {out} is being written by another process"):
            D.build([str(synth / "long.mcap")], str(out), overwrite=True, show_progress=False, jobs=1)
    assert tree(tmp_path) == before and not _strays(tmp_path)
    (tmp_path / "in").mkdir()
    src = _ros1(tmp_path / "in" / "a.bag")
    conv = tmp_path / "a.mcap"
    with _fs.exclusive(str(conv), "OUT"):
        _refused(_cli("bag", "convert", src, conv), f"OUT {conv} is being written by another process")
        with pytest.raises(bag.BagError, match="is being written by another process"):
            bag.convert(src, str(conv))
    assert not conv.exists() and not _strays(tmp_path)


def test_two_builds_of_one_out_started_together(small_data, tmp_path):
    """Two real ``taljax dataset build`` processes of different bags into one ``--out``, let go
    at the same moment (their imports done, a start file releases both): exactly one builds,
    the other is refused in one line, as the output is being written or, where the winner
    had finished before the other looked (a small bag on an idle machine), as it exists;
    the data set is the winner's, whole."""
    bags = sorted(str(p) for p in (small_data / "bags").rglob("*.mcap"))
    assert len(bags) == 2
    out, go = tmp_path / "ds", tmp_path / "go"
    wait = ("import os, sys, time\nimport taljax.cli.data, taljax.dataset, taljax.record, tqdm\n"
            f"while not os.path.exists({str(go)!r}):\n    time.sleep(0.002)\n"
            "sys.argv[0] = 'taljax'\nfrom taljax.cli import entry\nentry()\n")
    procs = [subprocess.Popen([sys.executable, "-c", wait, "dataset", "build", b, "--out", str(out), "--no-progress",
                               "--jobs", "1"], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for b in bags]
    go.touch()
    results = [p.communicate(timeout=CLI_GUARD_S) for p in procs]
    codes = [p.returncode for p in procs]
    assert sorted(codes) == [0, 2], results
    winner, loser = (0, 1) if codes[0] == 0 else (1, 0)
    err = results[loser][1].strip()
    assert len(err.splitlines()) == 1, err
    assert (f"--out {out} is being written by another process" in err
            or f"--out {out} already exists (use --overwrite to replace it)" in err), err
    ds = D.Dataset.load(str(out))
    assert [s["path"] for s in ds.manifest["sources"]] == [bags[winner]]
    assert sorted(os.listdir(tmp_path)) == ["ds", "go"]


# ---------------------------------------------------------------------------------------
# 2. Writes the file system refuses; corrupt inputs; interrupts

@pytest.fixture
def small_disk(tmp_path):
    """A tmpfs of :data:`DISK_BYTES` (``mount`` needs root, as here and in CI; skipped where it is not permitted)."""
    d = tmp_path / "disk"
    d.mkdir()
    with mounted_tmpfs(d, str(DISK_BYTES)):
        yield d


def _fill(d, leave=LEAVE_FREE):
    """Fill disk ``d`` up to ``leave`` free bytes (file ``d/filler``, real pages: tmpfs counts written ones)."""
    st = os.statvfs(d)
    with open(os.path.join(d, "filler"), "wb") as f:
        f.write(b"\0" * max(0, st.f_bavail * st.f_frsize - leave))


def test_full_disk_build_keeps_what_was_there(synth, small_disk):
    """ENOSPC on a real (small) disk while the data set is written: exit 2, one line naming
    ``--out`` and the reason, no partial folder, no lock; with ``--overwrite`` the old data
    set byte for byte."""
    out = small_disk / "ds"
    _fill(small_disk)
    r = _cli("dataset", "build", synth / "short.mcap", "--out", out, "--no-progress", "--jobs", "1")
    _refused(r, f"cannot write the data set {out}: No space left on device", "nothing written",
             "no partial data set left")
    assert os.listdir(small_disk) == ["filler"]
    os.unlink(small_disk / "filler")
    shutil.copytree(synth / "ds", out)
    before = tree(out)
    _fill(small_disk)
    r = _cli("dataset", "build", synth / "long.mcap", "--out", out, "--overwrite", "--no-progress", "--jobs", "1")
    _refused(r, f"cannot write the data set {out}: No space left on device", "the data set there before is unchanged")
    assert sorted(os.listdir(small_disk)) == ["ds", "filler"] and tree(out) == before


def test_full_disk_convert_keeps_what_was_there(tmp_path, small_disk):
    src = _ros1(tmp_path / "a.bag")
    out = small_disk / "a.mcap"
    _fill(small_disk)
    _refused(_cli("bag", "convert", src, out), f"cannot write {out}: No space left on device", "nothing written")
    assert os.listdir(small_disk) == ["filler"]
    os.unlink(small_disk / "filler")
    bag.convert(src, str(out))
    folder = small_disk / "folder"
    bag.convert(src, str(folder))
    before = {"a.mcap": out.read_bytes(), **tree(folder)}
    _fill(small_disk)
    for o in (out, folder):     # a file and a ROS 2 bag folder, each kept whole
        with pytest.raises(bag.BagError, match=f"^cannot write {o}: No space left on device; {o} is as it was"):
            bag.convert(src, str(o), overwrite=True)
    assert {"a.mcap": out.read_bytes(), **tree(folder)} == before and not _strays(small_disk)
    assert sorted(os.listdir(small_disk)) == ["a.mcap", "filler", "folder"]


# Write errors other than a full disk, injected into the first array written after the
# first: a quota, a read-only remount, the folder removed or replaced under the build.
WRITE_ERRNOS = (errno.EDQUOT, errno.EROFS, errno.ENOENT, errno.ENOTDIR, errno.ENOSPC)


@pytest.mark.parametrize("code", WRITE_ERRNOS, ids=errno.errorcode.get)
def test_write_errors_of_a_build_are_one_line(synth, tmp_path, monkeypatch, code):
    real_save = np.save
    calls = []

    def save(path, a, *k, **kw):
        calls.append(path)
        if len(calls) == 2:
            raise OSError(code, os.strerror(code))
        real_save(path, a, *k, **kw)

    monkeypatch.setattr(np, "save", save)
    out = tmp_path / "ds"
    with pytest.raises(D.DatasetError) as e:
        D.build([str(synth / "short.mcap")], str(out), show_progress=False, jobs=1)
    msg = str(e.value)
    name = os.path.basename(calls[1])
    assert "\n" not in msg and msg == (f"cannot write the data set {out}: {os.strerror(code)} ({name}); "
                                       f"nothing written, no partial data set left")
    assert not out.exists() and not _strays(tmp_path)
    shutil.copytree(synth / "ds", out)
    before = tree(out)
    calls.clear()
    with pytest.raises(D.DatasetError, match=f"{os.strerror(code)} .*; the data set there before is unchanged"):
        D.build([str(synth / "long.mcap")], str(out), overwrite=True, show_progress=False, jobs=1)
    assert tree(out) == before and sorted(os.listdir(tmp_path)) == ["ds"]


@pytest.mark.parametrize("code", WRITE_ERRNOS, ids=errno.errorcode.get)
def test_write_errors_of_a_conversion_are_one_line(tmp_path, monkeypatch, code):
    from rosbags.rosbag2 import Writer

    src = _ros1(tmp_path / "a.bag")
    real_write = Writer.write

    def write(self, conn, ts, data):
        if self.counts.get(conn.id, 0) > 5:
            raise OSError(code, os.strerror(code))
        real_write(self, conn, ts, data)

    monkeypatch.setattr(Writer, "write", write)
    out = tmp_path / "a.mcap"
    with pytest.raises(bag.BagError) as e:
        bag.convert(src, str(out))
    assert str(e.value) == f"cannot write {out}: {os.strerror(code)}; nothing written, no partial bag left"
    assert sorted(os.listdir(tmp_path)) == ["a.bag"]


def test_convert_makes_missing_folders_and_leaves_none_on_failure(tmp_path):
    """``bag convert X.bag nodir/sub/x.mcap`` makes ``nodir/sub`` (as every ``--out`` does);
    a failed conversion removes them again; a file where a folder should be is one line."""
    src = _ros1(tmp_path / "a.bag")
    r = bag.convert(src, str(tmp_path / "nodir" / "sub" / "x.mcap"))
    assert r["messages"] == 150 and bag.bag_info(str(tmp_path / "nodir" / "sub" / "x.mcap"))["format"] == "mcap"
    bad = tmp_path / "bad.bag"
    bad.write_bytes((tmp_path / "a.bag").read_bytes()[:4000])
    with pytest.raises(bag.BagError, match="not a readable ROS 1 bag"):
        bag.convert(str(bad), str(tmp_path / "other" / "sub" / "x.mcap"))
    assert not (tmp_path / "other").exists()
    with pytest.raises(bag.BagError, match=f"^OUT {bad}/x.mcap: {bad} is not a folder$"):
        bag.convert(src, str(bad / "x.mcap"))


# Where the corrupt copies are cut (fractions of the bag) and which bytes are flipped.
CUTS = (0.05, 0.15, 0.25, 0.35, 0.45, 0.55, 0.65, 0.75, 0.85, 0.95)


def test_corrupt_inputs_leave_nothing_behind(tmp_path):
    """Ten truncated copies of a ROS 1 bag and ten with bytes flipped: each conversion fails
    with one line or (a flipped payload byte nobody can detect) succeeds; either way no
    temporary folder, lock or partial output is left."""
    _ros1(tmp_path / "a.bag")
    data = (tmp_path / "a.bag").read_bytes()
    d = tmp_path / "corrupt"
    d.mkdir()
    rng = np.random.default_rng(0)
    failed = 0
    for k, cut in enumerate(CUTS):
        (d / f"t{k}.bag").write_bytes(data[:int(cut * len(data))])
        flipped = bytearray(data)
        for i in rng.integers(13, len(data), 20):
            flipped[i] ^= 0xFF
        (d / f"f{k}.bag").write_bytes(bytes(flipped))
    for name in sorted(os.listdir(d)):
        out = d / (name[:-4] + ".mcap")
        try:
            bag.convert(str(d / name), str(out))
        except bag.BagError as e:
            failed += 1
            assert "\n" not in str(e) and str(d / name) in str(e) and not out.exists()
    assert failed >= len(CUTS)       # every truncated one at least
    assert not _strays(d) and not _strays(tmp_path)
    r = _cli("bag", "convert", d / "t3.bag", d / "t3.mcap")
    _refused(r, f"{d / 't3.bag'}: not a readable ROS 1 bag")
    assert not _strays(d)


def test_interrupted_conversion_keeps_what_was_there(tmp_path, monkeypatch):
    from rosbags.rosbag2 import Writer

    src = _ros1(tmp_path / "a.bag")
    out, folder = tmp_path / "a.mcap", tmp_path / "folder"
    bag.convert(src, str(out))
    bag.convert(src, str(folder))
    before = tree(tmp_path)

    def write(self, conn, ts, data):
        raise KeyboardInterrupt

    with monkeypatch.context() as m:
        m.setattr(Writer, "write", write)
        for o in (out, folder, tmp_path / "new.mcap", tmp_path / "sub" / "new"):
            with pytest.raises(KeyboardInterrupt):
                bag.convert(src, str(o), overwrite=True)
    assert tree(tmp_path) == before and sorted(os.listdir(tmp_path)) == ["a.bag", "a.mcap", "folder"]
    real_replace = os.replace

    def replace(a, b):      # the finished bag's rename into place is interrupted; moving the old one is not
        if ".partial-" in os.path.dirname(os.fspath(a)) and os.path.basename(os.fspath(a)) != ".old":
            raise KeyboardInterrupt
        real_replace(a, b)

    monkeypatch.setattr(os, "replace", replace)
    for o in (out, folder):
        with pytest.raises(KeyboardInterrupt):
            bag.convert(src, str(o), overwrite=True)
    assert tree(tmp_path) == before and sorted(os.listdir(tmp_path)) == ["a.bag", "a.mcap", "folder"]


# ---------------------------------------------------------------------------------------
# 4. Data a data set may not hold

def test_zero_quaternions_are_refused_with_bag_and_stamp(tmp_path):
    """A ROS 1 bag whose orientations are all zeros built a data set of NaN poses (and NaN
    statistics), exit 0: now exit 2, one line naming the bag and the first bad message."""
    p = _ros1(tmp_path / "zero.bag", quat=lambda k, q: (0.0, 0.0, 0.0, 0.0))
    r = _cli("dataset", "build", p, "--out", tmp_path / "ds", "--topics", _topics_file(tmp_path), "--kind", "rocks",
             "--no-progress", "--jobs", "1")
    _refused(r, f"{p}: odometry on /dlio/odom_node/odom at {FIRST_ODOM_STAMP} has orientation (x, y, z, w) = "
                "(0, 0, 0, 0), not a unit quaternion (and 99 more of 100)")
    assert sorted(os.listdir(tmp_path)) == ["topics.json", "zero.bag"]


def test_one_bad_quaternion_is_named_and_near_unit_ones_pass(tmp_path):
    nan = _ros1(tmp_path / "nan.bag", quat=lambda k, q: (math.nan, 0.0, 0.0, 1.0) if k == 37 else q)
    with pytest.raises(D.DatasetError, match=r"nan.bag: odometry .* at stamp 1600000000.753 s has orientation "
                                             r"\(x, y, z, w\) = \(nan, 0, 0, 1\), not a unit quaternion \(of 100\)"):
        _build([nan], tmp_path / "ds")
    # Off unit by 0.4% in the squared norm (inside tf's tolerance, D.QUAT_NORM2_TOL): normalised, built.
    s = math.sqrt(1.004)
    near = _ros1(tmp_path / "near.bag", quat=lambda k, q: tuple(s * c for c in q))
    exact = _ros1(tmp_path / "exact.bag")
    a, b = _build([near], tmp_path / "near"), _build([exact], tmp_path / "exact")
    pa, pb = (np.load(tmp_path / n / "tick_pose.npy") for n in ("near", "exact"))
    assert a["split"] == b["split"] and np.allclose(pa, pb, rtol=0, atol=NLERP_TOL)
    m = _build([nan, exact], tmp_path / "skip", skip_bad=True)
    assert [os.path.basename(s["path"]) for s in m["skipped"]] == ["nan.bag"]
    assert "not a unit quaternion" in m["skipped"][0]["reason"]


def test_non_finite_positions_and_commands_are_refused(tmp_path):
    p = _ros1(tmp_path / "pos.bag", xyz=lambda k, v: (math.inf, v[1], v[2]) if k == 0 else v)
    with pytest.raises(D.DatasetError, match=rf"pos.bag: odometry on .* at {FIRST_ODOM_STAMP} has position "
                                             r"\[inf, .*\], not finite \(1 of 100 messages\)"):
        _build([p], tmp_path / "ds")
    p = _ros1(tmp_path / "cmd.bag", cmd=lambda k, c: (math.nan, c[1]) if k == 2 else c)
    with pytest.raises(D.DatasetError, match=r"cmd.bag: command on /cmd_vel at stamp 1600000000.150 s is "
                                             r"\(throttle, steering\) = \(nan, -0.5\), not finite"):
        _build([p], tmp_path / "ds")
    assert sorted(os.listdir(tmp_path)) == ["cmd.bag", "pos.bag"]


def test_absurd_map_heights_are_refused(tmp_path):
    """Cells of -1e30 m (a driver's sentinel) were taken as heights; -9999 among real cells too.
    Unknown cells are NaN, and stay legitimate."""
    def sentinel(k, h):
        if k == 3:
            h[10:20, 5:9] = -1e30
        return h

    def no_data(k, h):
        h[:4] = -9999.0
        return h

    def holes(k, h):
        h[::3, ::2] = np.nan
        return h

    p = _ros1(tmp_path / "sentinel.bag", heights=sentinel)
    with pytest.raises(D.DatasetError) as e:
        _build([p], tmp_path / "ds")
    assert str(e.value) == (f"{p}: elevation map 4 on /elevation_mapping/elevation_map_raw (stamp 1600000000.670 s) "
                            f"has 40 cell(s) at heights like -1e+30 m, beyond +-10000 m (unknown cells must be NaN)")
    p = _ros1(tmp_path / "nodata.bag", heights=no_data)
    with pytest.raises(D.DatasetError, match=r"nodata.bag: elevation map 1 .* has heights from -9999 m to "
                                             r"[0-9.]+ m, more than 1000 m apart within one map"):
        _build([p], tmp_path / "ds")
    assert not (tmp_path / "ds").exists() and not _strays(tmp_path)
    m = _build([_ros1(tmp_path / "holes.bag", heights=holes)], tmp_path / "ds")
    stats = json.loads((tmp_path / "ds" / "stats.json").read_text())
    assert m["split"]["train"]["transitions"] > 0 and np.isfinite(stats["map_height"]["mean"]).all()


def _topics_file(d):
    p = d / "topics.json"
    p.write_text(json.dumps(RD.TOPICS))
    return p


# ---------------------------------------------------------------------------------------
# 5. A data set is checked when it is loaded

def _tamper_index(name, value):
    def f(d):
        a = np.load(d / f"{name}.npy")
        a[len(a) // 2] = value(a, d)
        np.save(d / f"{name}.npy", a)
    return f


def _n(d, name):
    return len(np.load(d / f"{name}.npy"))


def _manifest_array(name, spec):
    def f(d):
        m = json.loads((d / "manifest.json").read_text())
        m["arrays"][name] = spec
        (d / "manifest.json").write_text(json.dumps(m))
    return f


def _link_out(d):
    os.unlink(d / "patch_map.npy")
    os.symlink(d.parent / "outside.npy", d / "patch_map.npy")


def _short_group(d):
    a = np.load(d / "trans_split.npy")[:-1]
    np.save(d / "trans_split.npy", a)
    _manifest_array("trans_split", {"shape": list(a.shape), "dtype": str(a.dtype)})(d)


TAMPERED = {
    "trans_tick past the end": (_tamper_index("trans_tick", lambda a, d: _n(d, "tick_time") + 5),
                                r"trans_tick.npy holds \d+, outside \[0, \d+\) \(the data set has \d+ ticks\)"),
    "trans_tick at the last tick": (_tamper_index("trans_tick", lambda a, d: _n(d, "tick_time") - 1),
                                    r"trans_tick.npy holds \d+, outside \[0, \d+\)"),
    "tick_map negative": (_tamper_index("tick_map", lambda a, d: -1), r"tick_map.npy holds -1, outside \[0, \d+\)"),
    "patch_map past the end": (_tamper_index("patch_map", lambda a, d: _n(d, "map_time")),
                               r"patch_map.npy holds \d+, outside \[0, \d+\) \(the data set has \d+ maps\)"),
    "tick_bag of no source": (_tamper_index("tick_bag", lambda a, d: 1),
                              r"tick_bag.npy holds 1, outside \[0, 1\) \(the data set has 1 source bag\(s\)\)"),
    "a split label": (_tamper_index("trans_split", lambda a, d: 7), r"trans_split.npy holds 7, outside \[-1, 2\)"),
    "a manifest path out": (_manifest_array("../outside", {"shape": [3], "dtype": "int64"}),
                            r"manifest.json names an array '../outside', not a file of the data set"),
    "an array linked out": (_link_out, r"patch_map.npy leads outside the data set"),
    "a short group": (_short_group, r"trans_split.npy: \d+ rows, trans_tick.npy has \d+"),
}


@pytest.mark.parametrize("case", TAMPERED)
def test_tampered_data_sets_are_refused_on_load(synth, tmp_path, monkeypatch, case):
    tamper, message = TAMPERED[case]
    d = tmp_path / "ds"
    shutil.copytree(synth / "ds", d)
    shutil.copy(d / "patch_map.npy", tmp_path / "outside.npy")
    tamper(d)
    read = []
    real_load = np.load
    monkeypatch.setattr(np, "load", lambda f, *a, **k: read.append(os.path.realpath(f)) or real_load(f, *a, **k))
    for mmap in (True, False):
        with pytest.raises(D.DatasetError, match=message) as e:
            D.Dataset.load(str(d), mmap=mmap)
        assert "\n" not in str(e.value)
    assert all(_fs.within(f, d) for f in read)          # nothing outside the data set was read


def test_dataset_info_runs_the_checks(synth, tmp_path):
    d = tmp_path / "ds"
    shutil.copytree(synth / "ds", d)
    assert _cli("dataset", "info", d).returncode == 0
    _tamper_index("tick_map", lambda a, d: -3)(d)
    _refused(_cli("dataset", "info", d), f"{d / 'tick_map.npy'} holds -3, outside [0, ")


def test_untampered_data_set_loads_as_before(synth):
    ds = D.Dataset.load(str(synth / "ds"))
    assert len(ds.train) > 0 and set(D.store.ARRAYS) == set(ds.arrays)
    t = ds.train.transition_arrays(ds.train.transitions)
    assert np.isfinite(t["pose_next"]).all()
    assert dataclasses.asdict(ds.config)["map_cells"] == 64


def test_a_split_far_from_the_fraction_asked_is_warned_of():
    """One minute of driving is two 30 s blocks: 1:1, not 9:1, and the build says so;
    enough blocks split as asked say nothing."""
    from taljax.dataset import DatasetConfig
    from taljax.dataset.split import split_warnings

    cfg = DatasetConfig()
    counts = {"train": {"by_kind": {"rocks": 298, "planar": 2700}}, "test": {"by_kind": {"rocks": 299, "planar": 300}}}
    warned = split_warnings(counts, ["planar", "rocks"], cfg)
    assert warned == ["rocks: 298 train / 299 test transitions, not the 90% / 10% asked: the split is by blocks of "
                      "30 s, and a kind needs about 5 minutes of driving for it"]
    counts["test"]["by_kind"]["planar"] = 0
    assert [w.split(":")[0] for w in split_warnings(counts, ["planar", "rocks"], cfg)] == ["planar", "rocks"]
