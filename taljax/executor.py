"""Where the work units run: a local process pool (the default) or a Ray cluster.

The parallel commands split their work into independent, deterministic units (one bag
of :mod:`taljax.record`, one trial of :mod:`taljax.navigate`) and hand them to an
executor, which calls a module-level function on each and yields ``(index, result)``
as each unit finishes, in any order:

* :class:`LocalPool`: ``jobs`` spawned processes on this machine (nothing to install);
  a unit may report progress with :func:`report` (the recording's simulated seconds).
* :class:`RayExecutor`: tasks on a Ray cluster (``pip install 'taljax[cluster]'``), one
  CPU each, so a cluster runs as many at once as it has CPUs. A task whose worker
  process or node is lost is run again (:data:`MAX_RETRIES` times), an exception raised
  by the unit itself is not (the same seed would raise it again) and ends the run. The
  results travel back to the driver, which writes every file: no shared file system is
  needed, and ``--out`` is a path on the machine that runs the command.

Choosing: :func:`make` (``ray=None`` local, ``"auto"`` the cluster this machine belongs
to, ``"HOST:PORT"`` a head node's address). An address where no Ray answers fails within
:data:`PROBE_TIMEOUT_S` plus :data:`JOIN_ATTEMPTS` seconds, with a one-line
:class:`ExecutorError`.
"""

from __future__ import annotations

import contextlib
import hashlib
import multiprocessing as mp
import os
import signal
import socket
import sys
import tempfile
import threading
from typing import Any, Callable, Iterator, NamedTuple, Sequence

INSTALL = "pip install 'taljax[cluster]' (or: pip install 'ray>=2.9')"
MAX_RETRIES = 3             # runs of a task whose worker process or node died, after the first
PROBE_TIMEOUT_S = 5.0       # s: reaching the head node's port at all
JOIN_ATTEMPTS = 8           # Ray's attempts (about 1 s each) to join through a port that answers
POLL_S = 0.25               # s between looks at the running units (an interrupt lands within it)


class ExecutorError(RuntimeError):
    """No back end to run on (Ray missing, cluster unreachable) or a unit lost for good."""


# -- progress from inside a unit ----------------------------------------------------------

_progress = None    # in a LocalPool worker: the parent's queue


def report(amount: float) -> None:
    """Progress of the running unit (units of the caller's bar), shown as it comes on a
    local pool; elsewhere ignored (Ray's bar moves by whole units)."""
    if _progress is not None:
        _progress.put(amount)


@contextlib.contextmanager
def starting_children():
    """Around starting processes (``multiprocessing``'s spawn: fork + exec) that leave
    Ctrl-C to this one: they begin with SIGINT blocked, from their first instruction,
    and this process acts on an interrupt once they all started.

    A terminal's Ctrl-C reaches the whole process group. A child still bootstrapping
    (starting Python, importing the main module and its unit's: up to a second) would
    print a ``KeyboardInterrupt`` traceback; blocked, the signal stays pending there until
    the child ignores SIGINT (:func:`_init_local`), which discards it. A child inherits
    the blocking thread's mask across fork and exec. This process: a SIGINT or SIGTERM
    meanwhile is held and its handler (:mod:`taljax._interrupt`'s) called when the
    block ends: an interrupt in the middle of starting a child would leave that child
    without its start-up data (an ``EOFError`` traceback) or a server process without
    its parent. The wait is the children's start (the progress queue's server answering:
    a fraction of a second); a second signal meanwhile is acted on at once.

    Not SIG_IGN in this process (a Ctrl-C landing meanwhile would be lost), nor a session
    of their own for the children (a parent killed outright would leave them running).
    SIGTERM is never blocked: the pool's terminate sends it, and it stops a child at any
    moment."""
    if threading.current_thread() is not threading.main_thread():
        yield           # signal handlers and the mask that children inherit: main thread only
        return
    # multiprocessing starts its resource tracker with the first spawned process, and
    # unblocks SIGINT and SIGTERM after it, whatever the mask was: start it first.
    from multiprocessing import resource_tracker

    resource_tracker.ensure_running()
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    handlers = {s: h for s, h in handlers.items() if callable(h)}   # SIG_IGN / SIG_DFL: left as they are
    state = {"holding": True, "held": None}

    def hold(signum, frame):
        if state["holding"] and state["held"] is None:
            state["held"] = signum
            return
        handlers[signum](signum, frame)     # a second one (the start takes too long), or after the hold

    for s in handlers:
        signal.signal(s, hold)
    mask = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        try:
            if signal.SIGINT not in mask:
                signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})   # a pending one: to `hold`
            for s, h in handlers.items():
                signal.signal(s, h)
        finally:
            state["holding"] = False        # a `hold` left in place (a signal cut this short) passes on
        if state["held"] is not None:
            handlers[state["held"]](state["held"], sys._getframe())   # the interrupt, the children started


def _init_local(queue, initializer, initargs):
    global _progress
    _progress = queue
    # A terminal's Ctrl-C reaches the whole process group: the parent alone handles it
    # (stops the pool, removes what was being written); workers print no traceback.
    # Started with SIGINT blocked (starting_children): ignoring it discards one that came
    # while this process bootstrapped; then it need not be blocked any more.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
    if initializer is not None:
        initializer(*initargs)


class LocalPool:
    """``jobs`` spawned worker processes; ``initializer(*initargs)`` runs in each first."""

    name = "local"
    remote = False     # units write their files themselves, into the driver's folders

    def __init__(self, jobs: int, initializer: Callable | None = None, initargs: tuple = ()):
        self.workers = max(1, int(jobs))
        self._init = (initializer, initargs)

    def describe(self) -> str:
        return f"{self.workers} process(es)"

    def run(self, fn: Callable, items: Sequence[tuple], shared: tuple = (),
            progress: Callable[[float], None] | None = None) -> Iterator[tuple[int, Any]]:
        """``fn(*shared, *item)`` for every item in the pool; yields ``(index, result)`` as
        each finishes. An exception in a unit, or in the caller while it consumes the
        results (an interrupt), terminates the workers at once and propagates."""
        if not items:
            return
        ctx = mp.get_context("spawn")
        manager = pool = q = None

        def drain():
            while q is not None and not q.empty():
                progress(q.get())

        try:
            # The progress queue's server process and the workers start with SIGINT blocked
            # (starting_children): a Ctrl-C while they bootstrap is this process's alone.
            with starting_children():
                if progress is not None:
                    manager = _start_manager(ctx)
                    q = manager.Queue()
                pool = ctx.Pool(min(self.workers, len(items)), initializer=_init_local, initargs=(q, *self._init))
            pending = {i: pool.apply_async(fn, (*shared, *it)) for i, it in enumerate(items)}
            while pending:
                for i in [i for i, r in pending.items() if r.ready()]:
                    result = pending.pop(i).get()  # re-raises a worker's exception
                    drain()
                    yield i, result
                drain()
                if pending:
                    next(iter(pending.values())).wait(POLL_S)
            pool.close()
        except BaseException:
            if pool is not None:
                pool.terminate()
            raise
        finally:
            if pool is not None:
                pool.join()
            if manager is not None:
                if pool is not None:
                    drain()
                manager.shutdown()


def _start_manager(ctx):
    """A started ``SyncManager`` (its server process holds the progress queue); if the
    start fails or is cut short (a second Ctrl-C while it waits for the server's address,
    :func:`starting_children`), its server process is ended, not left behind."""
    from multiprocessing.managers import SyncManager

    manager = SyncManager(ctx=ctx)
    try:
        manager.start()
    except BaseException:
        proc = getattr(manager, "_process", None)
        if proc is not None and proc.is_alive():
            proc.terminate()
            proc.join()
        raise
    return manager


# -- Ray ----------------------------------------------------------------------------------

def _import_ray():
    try:
        import ray
    except ImportError:
        raise ExecutorError(f"--ray needs Ray, which is not installed: {INSTALL}") from None
    return ray


def _probe(address: str, timeout: float) -> None:
    """Fail fast, with the reason, when nothing listens at ``HOST:PORT`` (Ray itself
    would retry for minutes)."""
    hostport = address.split("://", 1)[-1]
    host, sep, port = hostport.rpartition(":")
    if not sep or not host or not port.isdigit():
        raise ExecutorError(f"--ray {address}: not HOST:PORT (a Ray head node's address, e.g. 10.0.0.1:6379) "
                            f"or 'auto'")
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout):
            pass
    except OSError as e:
        why = "timed out" if isinstance(e, socket.timeout) else (e.strerror or str(e))
        raise ExecutorError(f"--ray {address}: cannot reach a Ray head node there ({why}); start one with "
                            f"`ray start --head` and give its address") from None


@contextlib.contextmanager
def _quiet_stderr():
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 2)
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


def connect(address: str) -> None:
    """Join the Ray cluster at ``address`` (``auto``: the one this machine belongs to),
    unless this process is connected already (a caller's own ``ray.init``)."""
    ray = _import_ray()
    if ray.is_initialized():
        return
    if address != "auto":
        _probe(address, PROBE_TIMEOUT_S)
    # ray.init installs signal handlers of its own; the command's (taljax._interrupt) stay.
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    # Something may answer at the port and not be Ray (a proxy, another service): Ray's
    # own attempts then go on for ~20 s, printing a warning each; bound and quiet them.
    os.environ.setdefault("RAY_gcs_server_port_wait_time_s", str(JOIN_ATTEMPTS))
    try:
        with _quiet_stderr():   # Ray's C++ client logs every failed attempt on file descriptor 2
            ray.init(address=address, log_to_driver=False, logging_level="ERROR", configure_logging=True)
    except (ConnectionError, RuntimeError, ValueError, TimeoutError) as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        hint = " (none is running here: start one with `ray start --head`)" if address == "auto" else ""
        raise ExecutorError(f"--ray {address}: cannot join the Ray cluster{hint}: {first}") from None
    finally:
        for s, h in handlers.items():
            if h is not None:
                signal.signal(s, h)


def _cluster_cpus(ray) -> int:
    return int(ray.cluster_resources().get("CPU", 0))


class RayExecutor:
    """Units as Ray tasks, one CPU each, retried when their worker or node is lost."""

    name = "ray"
    remote = True      # units may run on other machines: results (file bytes) come back

    def __init__(self, address: str = "auto", initializer: Callable | None = None, initargs: tuple = ()):
        connect(address)
        self._ray = _import_ray()
        self.address = address
        self.workers = _cluster_cpus(self._ray)
        if self.workers < 1:
            raise ExecutorError(f"--ray {address}: the cluster has no CPUs to run tasks on")
        self._init = (initializer, initargs)

    def describe(self) -> str:
        nodes = sum(n.get("Alive", False) for n in self._ray.nodes())
        return f"Ray, {self.workers} CPU(s) on {nodes} node(s)"

    def run(self, fn: Callable, items: Sequence[tuple], shared: tuple = (),
            progress: Callable[[float], None] | None = None) -> Iterator[tuple[int, Any]]:
        """``fn(*shared, *item)`` as one task an item (``shared`` stored in the cluster
        once, not sent with every task); yields ``(index, result)`` as each finishes. A
        unit lost more than :data:`MAX_RETRIES` times raises :class:`ExecutorError`; on
        any exception (an interrupt included) the unfinished tasks are cancelled."""
        if not items:
            return
        ray = self._ray
        remote = ray.remote(num_cpus=1, max_retries=MAX_RETRIES, retry_exceptions=False)(_ray_unit)
        common = ray.put((self._init, fn, tuple(shared)))
        # Named after the unit: Ray's process title, dashboard and error messages show it.
        refs = {remote.options(name=f"{fn.__module__}.{fn.__name__}[{i}]").remote(common, tuple(it)): i
                for i, it in enumerate(items)}
        try:
            while refs:
                done, _ = ray.wait(list(refs), num_returns=1, timeout=POLL_S)
                for ref in done:
                    i = refs.pop(ref)
                    try:
                        result = ray.get(ref)
                    except (ray.exceptions.WorkerCrashedError, ray.exceptions.NodeDiedError,
                            ray.exceptions.ObjectLostError, ray.exceptions.TaskUnschedulableError) as e:
                        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
                        raise ExecutorError(f"unit {i} was lost {MAX_RETRIES + 1} times on the Ray cluster, "
                                            f"giving up: {type(e).__name__}: {first}") from None
                    yield i, result
        except BaseException:
            for ref in refs:
                ray.cancel(ref, force=True)
            raise


_ray_ready: set = set()    # in a Ray worker: the initialisers run already


def _ray_unit(common, args):
    (initializer, initargs), fn, shared = common
    key = (getattr(initializer, "__qualname__", None), initargs)
    if initializer is not None and key not in _ray_ready:
        initializer(*initargs)
        _ray_ready.add(key)
    return fn(*shared, *args)


def make(ray: str | None, jobs: int | None, n_units: int, initializer: Callable | None = None,
         initargs: tuple = ()) -> LocalPool | RayExecutor:
    """The executor a command's ``--ray`` / ``--jobs`` ask for: Ray at ``ray`` when given
    (``--jobs`` then ignored: one task a CPU), else a local pool of ``jobs`` processes
    (default one a core, at most one a unit)."""
    if ray:
        return RayExecutor(ray, initializer, initargs)
    return LocalPool(max(1, min(jobs or os.cpu_count() or 1, n_units)), initializer, initargs)


# -- files a unit needs, on machines that do not share the driver's disk ------------------

class FileBlob(NamedTuple):
    """A file's bytes, sent along with the units that read it (a terrain, a checkpoint)."""

    name: str
    data: bytes
    digest: str

    @classmethod
    def read(cls, path: str) -> "FileBlob":
        with open(path, "rb") as f:
            data = f.read()
        return cls(os.path.basename(path), data, hashlib.sha256(data).hexdigest())


_landed: dict[str, str] = {}


def land(blob: FileBlob) -> str:
    """A local path holding ``blob`` (written once a process, removed when it ends)."""
    path = _landed.get(blob.digest)
    if path is None or not os.path.exists(path):
        d = tempfile.mkdtemp(prefix="taljax-unit-")
        path = os.path.join(d, blob.name)
        with open(path, "wb") as f:
            f.write(blob.data)
        import atexit
        import shutil

        atexit.register(shutil.rmtree, d, True)
        _landed[blob.digest] = path
    return path

