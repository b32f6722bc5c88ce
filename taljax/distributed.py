"""Training over several processes or hosts with ``jax.distributed``.

Every process runs the same ``taljax train`` command with ``--coordinator HOST:PORT
--num-processes N --process-id I`` (process 0 serves the coordinator at that address,
the others connect to it). After :func:`initialize`, ``jax.devices()`` lists the devices
of all processes, so the training's one data-parallel mesh spans them; each process
builds and feeds only its own rows of every global batch (:func:`global_batch`), the
rows a single process would put on those devices, so N processes train the same
parameters as one process with as many devices. On CPUs the processes exchange
gradients through JAX's CPU collectives (gloo).

Files: process 0 alone writes checkpoints and metrics (:func:`is_writer`); the others
write nothing. ``--resume`` reads the checkpoint in every process, so on several hosts
``--out`` must be on a file system they share (each checks that it sees the same step).
"""

from __future__ import annotations

import errno
import os
import socket
import time

import numpy as np

PROBE_TIMEOUT_S = 20.0      # s: a non-zero process waits this long for process 0's port
JOIN_TIMEOUT_S = 120.0      # s: process 0 waits this long for all the others (hosts started by hand)
HELLO_TIMEOUT_S = 5.0       # s: a connection to process 0 says who it is within this, or is dropped
# s: JAX's own handshake (jax.distributed.initialize's initialization_timeout), once every
# process has checked in with process 0: each then imports JAX (seconds; tens on a loaded
# machine) and registers (its client retries with a back-off). Only a process that died in
# between makes process 0 wait this long, and then JAX aborts it.
HANDSHAKE_TIMEOUT_S = 120
HELLO = "taljax-join 1"     # a non-zero process's first words: HELLO NUM_PROCESSES PROCESS_ID
GO = "go"                   # process 0's answer once all have joined; else "refused REASON"


class DistributedError(RuntimeError):
    """Bad --coordinator / --num-processes / --process-id, or processes that did not meet."""


def parse_address(address: str) -> tuple[str, int]:
    host, sep, port = address.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise DistributedError(f"--coordinator {address}: not HOST:PORT (process 0's address, e.g. 10.0.0.1:5432)")
    return host.strip("[]"), int(port)


# -- the check-in: every process meets process 0 before JAX's coordination service ---------
#
# JAX's service, once called, aborts the process (SIGABRT, a C++ stack trace) when not
# all processes register within its timeout: nothing Python can catch. So the processes
# meet first over a plain TCP connection to the same address: process 0 listens there
# until every other process has said who it is (HELLO), answers GO to all, closes, and
# only then do they all call jax.distributed.initialize, whose service binds the port
# next (the others' clients retry until it does). Process 0 alone, or a process given
# another --num-processes, fails here with one line.

def _listen(address: str) -> socket.socket:
    """A listening socket where JAX's service binds next: every address at ``address``'s
    port (its ``[::]:PORT``), or ``JAX_COORDINATOR_BIND_ADDRESS`` when set."""
    port = parse_address(address)[1]
    bind = os.environ.get("JAX_COORDINATOR_BIND_ADDRESS")
    try:
        host, p = ("::", port) if not bind else (bind.rpartition(":")[0].strip("[]"), int(bind.rpartition(":")[2]))
        if host in ("::", "") and socket.has_dualstack_ipv6():
            try:
                return socket.create_server(("::", p), family=socket.AF_INET6, dualstack_ipv6=True)
            except OSError as e:
                if e.errno == errno.EADDRINUSE:
                    raise
        if host in ("::", ""):
            return socket.create_server(("", p))                # no IPv6 here: every IPv4 address
        return socket.create_server((host, p), family=socket.AF_INET6 if ":" in host else socket.AF_INET)
    except (OSError, ValueError) as e:
        why = os.strerror(e.errno) if getattr(e, "errno", None) else str(e)
        raise DistributedError(f"--coordinator {address}: process 0 cannot listen on "
                               f"{'JAX_COORDINATOR_BIND_ADDRESS ' + bind if bind else f'port {port}'} ({why}); "
                               "give a free port") from None


def _read_line(conn: socket.socket, timeout: float, limit: int = 512) -> str | None:
    """One line from ``conn`` within ``timeout`` s (None: closed, silent, or not a line)."""
    conn.settimeout(timeout)
    data = b""
    deadline = time.monotonic() + timeout
    try:
        while b"\n" not in data and len(data) < limit:
            conn.settimeout(max(0.01, deadline - time.monotonic()))
            chunk = conn.recv(limit)
            if not chunk:
                return None
            data += chunk
    except OSError:         # timed out, reset
        return None
    if b"\n" not in data:
        return None
    try:
        return data.split(b"\n", 1)[0].decode("ascii").strip()
    except UnicodeDecodeError:
        return None


def _send(conn: socket.socket, line: str) -> None:
    try:
        conn.sendall((line + "\n").encode("ascii", "replace"))
    except OSError:
        pass                # gone already: it will fail on its own


def _names(ids) -> str:
    ids = sorted(ids)
    return ("process " if len(ids) == 1 else "processes ") + ", ".join(map(str, ids))


def _gather(address: str, num_processes: int, timeout: float) -> None:
    """Process 0: wait up to ``timeout`` s for processes 1 .. N-1 to check in at
    ``address``'s port, then tell them all to go on; raise :class:`DistributedError` (and
    tell those that came why) when they do not all come, or disagree on the number."""
    srv = _listen(address)
    joined: dict[int, socket.socket] = {}
    why = None
    try:
        deadline = time.monotonic() + timeout
        while len(joined) < num_processes - 1:
            left = deadline - time.monotonic()
            if left <= 0:
                missing = set(range(1, num_processes)) - set(joined)
                why = (f"process 0 waited {timeout:g} s for the other processes, {_names(missing)} did not join "
                       f"({len(joined)} of {num_processes - 1} did): start each with the same --coordinator and "
                       f"--num-processes {num_processes}, and its own --process-id")
                raise DistributedError(f"--coordinator {address}: {why}")
            srv.settimeout(left)
            try:
                conn, _peer = srv.accept()
            except socket.timeout:
                continue
            words = (_read_line(conn, HELLO_TIMEOUT_S) or "").split()
            if words[:2] != HELLO.split() or len(words) != 4 or not all(w.isdigit() for w in words[2:]):
                conn.close()            # not a taljax process (a port probe, a health check): not ours
                continue
            n, pid = int(words[2]), int(words[3])
            if n != num_processes:
                why = f"process {pid} was started with --num-processes {n}, process 0 with {num_processes}"
                _send(conn, f"refused {why}; give every process the same")
                conn.close()
                raise DistributedError(f"--coordinator {address}: {why}; give every process the same")
            if pid in joined or not 0 < pid < num_processes:
                _send(conn, f"refused --process-id {pid} " + ("has joined already: give each process its own"
                                                              if pid in joined else "is process 0's"))
                conn.close()
                continue
            joined[pid] = conn
        for conn in joined.values():
            _send(conn, GO)
        for conn in joined.values():    # each closes first: the port is free for JAX's service at once
            _read_line(conn, HELLO_TIMEOUT_S)
    except BaseException:
        for conn in joined.values():    # those that came learn why, or see the connection close
            if why is not None:
                _send(conn, f"refused {why}")
        raise
    finally:
        for conn in joined.values():
            conn.close()
        srv.close()


def _connect(address: str, timeout: float) -> socket.socket:
    """A non-zero process: a connection to process 0, once it listens, else fail with the
    reason (JAX's own client would wait its full timeout and end in a long traceback)."""
    host, port = parse_address(address)
    deadline, why = time.monotonic() + timeout, "no answer"
    while time.monotonic() < deadline:
        try:
            return socket.create_connection((host, port), timeout=max(0.1, min(2.0, deadline - time.monotonic())))
        except OSError as e:
            why = "timed out" if isinstance(e, socket.timeout) else (e.strerror or str(e))
        time.sleep(0.2)
    raise DistributedError(f"--coordinator {address}: cannot reach process 0 there within {timeout:.0f} s ({why}); "
                           f"start process 0 (--process-id 0) on that host first, or give its address")


def _check_in(address: str, num_processes: int, process_id: int, probe_timeout: float, join_timeout: float) -> None:
    """A non-zero process: say who it is to process 0 and wait for its word (it answers
    within its ``join_timeout``, counted from before this one came)."""
    with _connect(address, probe_timeout) as conn:
        _send(conn, f"{HELLO} {num_processes} {process_id}")
        line = _read_line(conn, join_timeout + HELLO_TIMEOUT_S)
    if line == GO:
        return
    if line is not None and line.startswith("refused "):
        raise DistributedError(f"--coordinator {address}: {line[len('refused '):]}")
    raise DistributedError(f"--coordinator {address}: process 0 " + (
        "closed the connection before all the processes joined (it stopped, or this is not a taljax run's "
        "process 0)" if line is None else f"answered {line[:60]!r}: not a taljax run's process 0"))


def initialize(coordinator: str, num_processes: int, process_id: int) -> None:
    """Join the run: before anything else touches JAX's devices. Raises
    :class:`DistributedError` with a one-line reason: in a non-zero process within
    :data:`PROBE_TIMEOUT_S` when nothing listens at ``coordinator``; in process 0 within
    :data:`JOIN_TIMEOUT_S` when not all ``num_processes`` checked in (and in those that
    did, then); in any process when they disagree on ``num_processes``. Only once all
    have checked in is JAX's coordination service called (:data:`HANDSHAKE_TIMEOUT_S`):
    a process that dies in that second is the one case JAX's abort is left to."""
    parse_address(coordinator)
    if num_processes < 1 or not 0 <= process_id < num_processes:
        raise DistributedError(f"--process-id {process_id} with --num-processes {num_processes}: need "
                               f"0 <= process id < number of processes")
    if num_processes > 1:           # before JAX loads: a missing process is told in seconds
        if process_id == 0:
            _gather(coordinator, num_processes, JOIN_TIMEOUT_S)
        else:
            _check_in(coordinator, num_processes, process_id, PROBE_TIMEOUT_S, JOIN_TIMEOUT_S)
    import jax

    try:
        jax.distributed.initialize(coordinator_address=coordinator, num_processes=num_processes,
                                   process_id=process_id, initialization_timeout=HANDSHAKE_TIMEOUT_S)
    except Exception as e:  # XlaRuntimeError, RuntimeError, ValueError: each with pages of detail
        first = next((line.strip() for line in str(e).splitlines() if line.strip()), type(e).__name__)
        raise DistributedError(f"--coordinator {coordinator}: the {num_processes} processes checked in, but JAX's "
                               f"handshake failed within {HANDSHAKE_TIMEOUT_S} s ({first[:160]})") from None


def process_index() -> int:
    import jax

    return jax.process_index()


def process_count() -> int:
    import jax

    return jax.process_count()


def is_writer() -> bool:
    """Whether this process writes the run's files (process 0; the only one when alone)."""
    return process_index() == 0


def local_rows(n: int, mesh) -> slice:
    """The rows of a batch of ``n`` sharded over ``mesh``'s ``data`` axis that live on this
    process's devices (contiguous: the mesh lists each process's devices together)."""
    devs = list(mesh.devices.flat)
    per = n // len(devs)
    mine = [k for k, d in enumerate(devs) if d.process_index == process_index()]
    if mine != list(range(mine[0], mine[-1] + 1)):
        raise DistributedError("this process's devices are not contiguous in the mesh")
    return slice(mine[0] * per, (mine[-1] + 1) * per)


def global_batch(host, sharding, n: int):
    """One global batch of ``n`` rows, sharded over the mesh: ``host`` (a pytree of
    arrays, a dict or a batch NamedTuple) holds this process's rows only
    (:func:`local_rows`), in order."""
    import jax

    return jax.tree_util.tree_map(
        lambda v: jax.make_array_from_process_local_data(sharding, np.asarray(v), (n, *np.shape(v)[1:])), host)


def replicate(tree, sharding):
    """A pytree of host or device values, the same in every process, replicated on every
    device of the mesh (the devices of other processes included)."""
    import jax

    def put(x):
        x = np.asarray(x)
        return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])

    return jax.tree_util.tree_map(put, tree)


def same_everywhere(value: int, what: str) -> None:
    """Raise :class:`DistributedError` unless every process has the same ``value`` (an
    integer: a step count, a data-set size)."""
    if process_count() == 1:
        return
    from jax.experimental import multihost_utils

    got = np.asarray(multihost_utils.process_allgather(np.asarray(value, np.int64)))
    if len(set(got.ravel().tolist())) != 1:
        raise DistributedError(f"the processes disagree on {what}: {got.ravel().tolist()} (process {process_index()}"
                               f" sees {value}); on several hosts the data and --out must be the same on each")


# -- what the training loop calls: the single-process path is jax's own, unchanged ---------

def put_replicated(tree, sharding):
    """``jax.device_put(tree, sharding)``, or :func:`replicate` over several processes."""
    import jax

    return jax.device_put(tree, sharding) if process_count() == 1 else replicate(tree, sharding)


def put_batch(host, sharding, n: int):
    """A batch of ``n`` rows on the mesh: ``host`` holds all of them (one process, as
    ``jax.device_put``) or this process's :func:`local_rows` only."""
    import jax

    return jax.device_put(host, sharding) if process_count() == 1 else global_batch(host, sharding, n)


def local(tree):
    """``tree`` as this process alone can use it (host copies of arrays spanning other
    processes' devices, for evaluation); unchanged in a single process."""
    import jax

    return tree if process_count() == 1 else jax.device_get(tree)
