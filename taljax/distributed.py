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

import socket
import time
import numpy as np

PROBE_TIMEOUT_S = 20.0      # s: a non-zero process waits this long for process 0's port
JOIN_TIMEOUT_S = 120        # s: then all processes have joined (hosts started by hand), or each exits


class DistributedError(RuntimeError):
    """Bad --coordinator / --num-processes / --process-id, or processes that did not meet."""


def parse_address(address: str) -> tuple[str, int]:
    host, sep, port = address.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise DistributedError(f"--coordinator {address}: not HOST:PORT (process 0's address, e.g. 10.0.0.1:5432)")
    return host.strip("[]"), int(port)


def _wait_for_port(address: str, timeout: float) -> None:
    """A non-zero process: wait until process 0 listens, else fail with the reason
    (JAX's own client would wait its full timeout and end in a long traceback)."""
    host, port = parse_address(address)
    deadline, why = time.monotonic() + timeout, "no answer"
    while time.monotonic() < deadline:
        try:
            with socket.create_connection((host, port), timeout=max(0.1, min(2.0, deadline - time.monotonic()))):
                return
        except OSError as e:
            why = "timed out" if isinstance(e, socket.timeout) else (e.strerror or str(e))
        time.sleep(0.2)
    raise DistributedError(f"--coordinator {address}: cannot reach process 0 there within {timeout:.0f} s ({why}); "
                           f"start process 0 (--process-id 0) on that host first, or give its address")


def initialize(coordinator: str, num_processes: int, process_id: int) -> None:
    """Join the run: before anything else touches JAX's devices. Raises
    :class:`DistributedError` with a one-line reason: in a non-zero process within
    :data:`PROBE_TIMEOUT_S` when nothing listens at ``coordinator``; in any process
    within :data:`JOIN_TIMEOUT_S` when not all ``num_processes`` joined."""
    parse_address(coordinator)
    if num_processes < 1 or not 0 <= process_id < num_processes:
        raise DistributedError(f"--process-id {process_id} with --num-processes {num_processes}: need "
                               f"0 <= process id < number of processes")
    if process_id != 0:
        _wait_for_port(coordinator, PROBE_TIMEOUT_S)
    import jax

    try:
        jax.distributed.initialize(coordinator_address=coordinator, num_processes=num_processes,
                                   process_id=process_id, initialization_timeout=JOIN_TIMEOUT_S)
    except Exception as e:  # XlaRuntimeError, RuntimeError, ValueError: each with pages of detail
        first = next((line.strip() for line in str(e).splitlines() if line.strip()), type(e).__name__)
        raise DistributedError(f"--coordinator {coordinator}: the {num_processes} processes did not all join "
                               f"within {JOIN_TIMEOUT_S} s ({first[:160]})") from None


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
