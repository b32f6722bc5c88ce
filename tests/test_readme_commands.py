"""Every shell command in README.md's code blocks, pasted as a newcomer would, on a fresh
copy of the checkout (the files git tracks or would track, nothing ignored: no runs, data
or bags), with its own home folder: the two set-up commands excepted (CI runs them), each
must exit 0 and make what the README says it makes.

The names the README writes in capitals for machines (``HEAD``, ``HOST0``, ``HOST1``) are
this machine, 127.0.0.1: the cluster block starts a real two-node Ray cluster here, token
and all. Two of its commands are hours of work (the paper's recording on a cluster, the
whole navigation experiment): each runs until it has finished work through Ray (a bag, a
trial), then gets a Ctrl-C, which must end it with exit 130 and the line saying what was
kept. The multi-host training block presupposes a data set and a stage-1 run (``data``,
``runs/tal``, as docs/pipeline.md makes them); this test makes small ones first.

These run for about ten minutes, so they stay out of the README's test command: ``.ci/run``
runs them as a step of their own (``TALJAX_README_COMMANDS=1``); elsewhere they skip.
``test_every_readme_command_is_run_here`` (always on) fails when the README gains a
command none of them runs."""

from __future__ import annotations

import os
import pathlib
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
REQUIRED = os.environ.get("TALJAX_README_COMMANDS") == "1"
needs_env = pytest.mark.skipif(not REQUIRED, reason="the README's commands run for ~10 min: TALJAX_README_COMMANDS=1 "
                                                    "(.ci/run sets it in a step of its own)")
HERE = "127.0.0.1"
# Guards against hangs only (each bounds a command that finishes in a fraction of it on the
# 2-core machine): the demo and three recorded trials take 1-3 min, the ROS 1 trial 1-2 min
# after the planner compiled, a bag of the paper preset about 1 min, a trial through Ray
# under 2 min, the small stage-2 run under 3 min.
COMMAND_GUARD_S = 900
INTERRUPT_GUARD_S = 120    # s from a Ctrl-C to the exit: the finished work is committed, then it ends


def code_blocks(text: str) -> list[tuple[str, str]]:
    """``(language, body)`` of each fenced block of ``text``, in order."""
    return re.findall(r"^```(\w*)\n(.*?)^```", text, flags=re.S | re.M)


def commands(block: str) -> list[str]:
    """The shell commands of a block: one a line, blank lines and whole-line comments left out."""
    return [ln.strip() for ln in block.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]


def _readme() -> str:
    return (ROOT / "README.md").read_text()


def _quick_start() -> str:
    return _readme().split("## Quick start", 1)[1].split("\n## ", 1)[0]


def _blocks() -> dict[str, list[str]]:
    """The README's shell blocks after the quick start, by what they do (the key is what the
    tests below look up); a block none of the patterns names is ``unclaimed``."""
    claims = (("cluster", "ray start"), ("training", "--coordinator"), ("ros1", "roscore"), ("recording", "--record"))
    quick = {b for _, b in code_blocks(_quick_start())}
    out: dict[str, list[str]] = {}
    for lang, body in code_blocks(_readme()):
        if lang == "python" or body in quick:
            continue
        key = next((k for k, pat in claims if pat in body), "unclaimed")
        assert key not in out, f"two README blocks are {key!r}: this test runs one"
        out[key] = commands(body)
    return out


def _python_snippet() -> str:
    snippets = [b for lang, b in code_blocks(_readme()) if lang == "python"]
    assert len(snippets) == 1, "the README's Python example: one block"
    return snippets[0]


def _local(cmd: str) -> str:
    """The command with the README's machine names for this machine."""
    return re.sub(r"\b(HEAD|HOST\d+)\b", HERE, cmd)


def test_every_readme_command_is_run_here():
    """Each shell block after the quick start is one the tests below run (a new block, or a
    command the README gains, must be added to them), and the quick start is the two
    set-up commands only."""
    blocks = _blocks()
    assert "unclaimed" not in blocks, f"a README block no test runs: {blocks.get('unclaimed')}"
    assert set(blocks) == {"cluster", "training", "ros1", "recording"}
    assert [commands(b) for _, b in code_blocks(_quick_start())] == [[c] for c in _two_setup_commands()]
    assert len(_python_snippet().strip().splitlines()) > 3


def _two_setup_commands() -> list[str]:
    return [ln for _, b in code_blocks(_quick_start()) for ln in commands(b)]


@pytest.fixture(scope="module")
def copy(tmp_path_factory):
    """A fresh copy of the checkout: the files git tracks or would track (the working tree,
    uncommitted changes included, nothing ignored), and a home folder of its own (Ray's
    token, ROS's logs)."""
    if not REQUIRED:
        pytest.skip("TALJAX_README_COMMANDS=1 not set")
    base = tmp_path_factory.mktemp("readme")
    dst = base / "taljax"
    files = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=ROOT,
                           capture_output=True, check=True).stdout.decode().split("\0")
    for f in filter(None, files):
        if (ROOT / f).is_file():             # a tracked file deleted in the working tree is not copied
            (dst / f).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / f, dst / f)
    (base / "home").mkdir()
    return dst


def _env(copy: pathlib.Path) -> dict:
    """A shell as a newcomer's: this environment's programs first on PATH (``taljax``,
    ``python``, ``ray``), a home of the copy's own, no PYTHONPATH (the installed package)."""
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "ROS_MASTER_URI", "ROS_HOME", "ROS_IP")}
    env.update(HOME=str(copy.parent / "home"), MPLBACKEND="Agg",
               PATH=os.path.dirname(sys.executable) + os.pathsep + env.get("PATH", ""))
    return env


def _run(copy, cmd: str, timeout: float = COMMAND_GUARD_S) -> str:
    r = subprocess.run(["bash", "-c", _local(cmd)], cwd=copy, env=_env(copy), capture_output=True, text=True,
                       timeout=timeout)
    assert r.returncode == 0, f"{cmd!r} exited {r.returncode}:\n{(r.stdout + r.stderr)[-3000:]}"
    return r.stdout + r.stderr


class _Shell:
    """A README line running in a shell of its own (its own process group), its output
    collected as it comes."""

    def __init__(self, copy, cmd: str):
        self.cmd = cmd
        self.proc = subprocess.Popen(["bash", "-c", _local(cmd)], cwd=copy, env=_env(copy), stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True, start_new_session=True)
        self.lines: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self):
        for ln in self.proc.stdout:
            self.lines.append(ln)

    @property
    def output(self) -> str:
        return "".join(self.lines)

    def wait_for(self, done, timeout: float = COMMAND_GUARD_S, what: str = "") -> None:
        """Until ``done()`` is true; fails if the command ends first or the guard runs out."""
        end = time.monotonic() + timeout
        while not done():
            if self.proc.poll() is not None:
                self._reader.join(5)
                if done():
                    return
                raise AssertionError(f"{self.cmd!r} exited {self.proc.returncode} before {what}:\n{self.output[-3000:]}")
            if time.monotonic() > end:
                raise AssertionError(f"{self.cmd!r}: no {what} in {timeout:.0f} s:\n{self.output[-3000:]}")
            time.sleep(0.5)

    def ctrl_c(self) -> int:
        """What a Ctrl-C in the terminal does: SIGINT to the foreground command (a shell's
        background jobs ignore it); returns the shell's exit code."""
        os.killpg(self.proc.pid, signal.SIGINT)
        rc = self.proc.wait(INTERRUPT_GUARD_S)
        self._reader.join(10)
        return rc

    def end(self) -> None:
        """Whatever is left of the shell's group (background jobs), ended."""
        for sig in (signal.SIGTERM, signal.SIGKILL):
            try:
                os.killpg(self.proc.pid, sig)
            except ProcessLookupError:
                return
            deadline = time.monotonic() + 15
            while time.monotonic() < deadline:
                try:
                    os.killpg(self.proc.pid, 0)
                except ProcessLookupError:
                    return
                time.sleep(0.2)


@needs_env
def test_the_recording_commands_write_their_replays(copy):
    """``taljax demo --headless --record run.html`` and ``taljax navigate ... --record
    runs/`` (a folder a fresh copy does not have): both exit 0 and leave their HTML files."""
    cmds = _blocks()["recording"]
    for cmd in cmds:
        _run(copy, cmd)
    demo = copy / re.search(r"--record (\S+)", cmds[0]).group(1)
    assert demo.is_file() and demo.read_text(errors="replace").lstrip().lower().startswith("<!doctype html")
    trials = int(re.search(r"--trials (\d+)", cmds[1]).group(1))
    replays = sorted((copy / re.search(r"--record (\S+)", cmds[1]).group(1)).glob("*.html"))
    assert len(replays) == trials, replays


@needs_env
def test_the_python_example_runs_and_its_shapes_are_as_commented(copy):
    """The README's Python block as a script, then its last line's shapes printed: those
    its comment states."""
    code = _python_snippet()
    last = code.strip().splitlines()[-1]
    names, comment = last.split("#", 1)
    shown = ", ".join(f"{n.strip()}.shape" for n in names.split(","))
    script = copy / "readme_example.py"
    script.write_text(code + f"\nprint(*[tuple(s) for s in ({shown},)])\n")
    out = _run(copy, f"python {script.name}").strip().splitlines()[-1]
    want = [tuple(int(v) for v in re.findall(r"\d+", s)) for s in re.findall(r"\[[^\]]*\]", comment)]
    assert out == " ".join(str(w) for w in want), (out, comment)


@needs_env
def test_the_ros1_line_reaches_the_goal(copy):
    """``roscore & taljax ros1 sim --seed 1001 & taljax ros1 drive --topics sim`` as one
    line: the three start at once (the nodes wait for the master), the simulated robot
    reaches the goal, then Ctrl-C stops the drive node (exit 0, a final zero command)."""
    from taljax import ros1

    why = ros1.available()
    if why is not None:
        assert os.environ.get("TALJAX_REQUIRE_ROS") != "1", f"CI must install ROS 1: {why}"
        pytest.skip(f"ROS 1 not available: {why}")
    (cmd,) = _blocks()["ros1"]
    seed = re.search(r"--seed (\d+)", cmd).group(1)
    sh = _Shell(copy, cmd)
    try:
        trial = re.compile(rf"^seed {seed}: (\w+)", re.M)
        sh.wait_for(lambda: trial.search(sh.output), what="the simulator's trial line")
        assert trial.search(sh.output).group(1) == "success", sh.output[-3000:]
        time.sleep(1.0)                   # the node notices the stale odometry, as a user would see
        rc = sh.ctrl_c()
    finally:
        sh.end()
    assert rc == 0, sh.output[-3000:]
    assert "zero command published" in sh.output, sh.output[-3000:]


def _bags(folder: pathlib.Path) -> list[pathlib.Path]:
    return sorted(folder.rglob("*.mcap")) if folder.is_dir() else []


@needs_env
def test_the_cluster_block_runs_on_a_two_node_ray_cluster_with_its_token(copy):
    """The token, a head and a second node (both here), then the recording and the
    experiment on that cluster: each long command is interrupted once Ray has done some of
    its work (a bag written, a trial kept), and says what it kept."""
    pytest.importorskip("ray", reason="pip install '.[cluster]'")
    cmds = _blocks()["cluster"]
    setup = [c for c in cmds if c.startswith("ray ")]
    work = [c for c in cmds if not c.startswith("ray ")]
    assert len(work) == 2 and "simulate" in work[0] and "experiments/navigation.py" in work[1], cmds
    try:
        for c in setup:
            _run(copy, c, timeout=180)
        assert (copy.parent / "home" / ".ray" / "auth_token").is_file()
        bags = copy / re.search(r"--out (\S+)", work[0]).group(1)
        sh = _Shell(copy, work[0])
        sh.wait_for(lambda: _bags(bags), what="a bag")
        assert sh.ctrl_c() == 130, sh.output[-3000:]
        assert _bags(bags) and not list(bags.rglob(".*.partial")), sh.output[-3000:]   # whole bags only
        out = copy / re.search(r"--out (\S+)", work[1]).group(1)
        journal = out / ".navigation.trials.jsonl"
        sh = _Shell(copy, work[1])
        sh.wait_for(lambda: journal.is_file() and journal.read_text().strip(), what="a finished trial")
        assert sh.ctrl_c() == 130, sh.output[-3000:]
        assert "kept" in sh.output.strip().splitlines()[-1], sh.output[-3000:]
        assert journal.read_text().strip()
        head = next(c for c in setup if "--head" in c)
        assert not (copy / "experiments" / "results" / ".navigation.trials.jsonl").exists()
        assert "6379" in head
    finally:
        subprocess.run(["ray", "stop", "--force"], env=_env(copy), capture_output=True, timeout=120)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind((HERE, 0))
        return s.getsockname()[1]


@needs_env
def test_the_training_block_trains_over_two_processes(copy):
    """The two ``train kd --coordinator`` lines, on this machine, after a small data set
    and a stage-1 run where the lines expect them: both exit 0; process 0 wrote the run."""
    cmds = _blocks()["training"]
    assert len(cmds) == 2
    data = re.search(r"--data (\S+)", cmds[0]).group(1)
    tal = re.search(r"--tal (\S+)", cmds[0]).group(1)
    out = re.search(r"--out (\S+)", cmds[0]).group(1)
    _run(copy, f"taljax simulate --terrain rocks --minutes 1 --bag-minutes 1 --seed 0 --out bags_small"
               f" && taljax dataset build bags_small --out {data} && taljax train tal --data {data} --preset fast"
               f" --out {tal} --max-steps 2 --no-progress")
    port = re.search(r"--coordinator \S+:(\d+)", cmds[0]).group(1)
    with socket.socket() as s:            # the README's port, free here (else the test cannot run it as written)
        s.bind((HERE, int(port)))
    p0 = p1 = _Shell(copy, cmds[0])
    try:
        deadline = time.monotonic() + COMMAND_GUARD_S
        while True:                           # process 1 starts once process 0 serves, as on two hosts
            try:
                with socket.create_connection((HERE, int(port)), timeout=1.0):
                    break
            except OSError:
                assert p0.proc.poll() is None and time.monotonic() < deadline, p0.output[-3000:]
                time.sleep(0.2)
        p1 = _Shell(copy, cmds[1])
        for p in (p0, p1):
            p.wait_for(lambda p=p: p.proc.poll() is not None, what="the end")
            p._reader.join(10)
            assert p.proc.returncode == 0, p.output[-3000:]
    finally:
        for p in (p0, p1):
            p.end()
    assert (copy / out / "checkpoint.msgpack").is_file()
