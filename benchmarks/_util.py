"""Shared benchmark helpers: memory of a process tree, the processor a run measured."""

from __future__ import annotations

import json
import os
import threading

# Where a benchmark writes its JSON unless told (--json / --out): a git-ignored folder, so
# that running one leaves the checkout as it was. The committed results in results/ are
# written by naming them (each file's command says so).
OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "out")


def default_out(name: str) -> str:
    """``benchmarks/out/NAME``: a benchmark's output when none is named."""
    return os.path.join(OUT, name)


def write_json(path: str, obj) -> None:
    """Write a benchmark's results (making the folder), and say where."""
    from taljax._fs import atomic_file

    with atomic_file(path, "w") as f:
        json.dump(obj, f, indent=1)
    print(f"wrote {path}")


def rotated_medians(calls: list, n_calls: int, blocks: int) -> list[list[float]]:
    """Time each of ``calls`` (functions of no argument returning JAX arrays) in ``blocks``
    rounds that rotate through all of them, ``n_calls`` calls each a round, every call to
    ``block_until_ready``: per function, each round's median wall time (s). Rotating lets
    every variant see the same phases of a noisy machine; report the median over rounds."""
    import statistics
    import time

    import jax

    out = [[] for _ in calls]
    for _ in range(blocks):
        for i, fn in enumerate(calls):
            times = []
            for _ in range(n_calls):
                t0 = time.perf_counter()
                jax.block_until_ready(fn())
                times.append(time.perf_counter() - t0)
            out[i].append(statistics.median(times))
    return out


def cpu_info() -> dict:
    """The processor's model name and widest vector extension (Linux ``/proc/cpuinfo``):
    XLA and MuJoCo pick their code paths by it, so timings, and the simulation's and the
    planner's rounding (hence navigation outcomes), differ between an AVX2 and an AVX-512
    machine."""
    model, flags = "unknown", set()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, value = line.partition(":")
                if key.strip() == "model name" and model == "unknown":
                    model = value.strip()
                elif key.strip() == "flags" and not flags:
                    flags = set(value.split())
    except OSError:
        pass
    simd = next((x for x in ("avx512f", "avx2", "avx", "sse4_2") if x in flags), "unknown")
    return {"model": model, "simd": "avx512" if simd == "avx512f" else simd}


def cpu_times() -> tuple[int, int] | None:
    """This machine's ``(steal, total)`` CPU time so far, in clock ticks over all CPUs
    (Linux ``/proc/stat``), or ``None`` where there is none: on a virtual machine, steal is
    the time its virtual CPUs were ready to run and the host ran something else."""
    try:
        with open("/proc/stat") as f:
            fields = [int(x) for x in f.readline().split()[1:]]
    except (OSError, ValueError):
        return None
    # user nice system idle iowait irq softirq steal [guest guest_nice: already in user, nice]
    return (fields[7], sum(fields[:8])) if len(fields) >= 8 else None


def steal_share(before, after) -> float | None:
    """Share of all CPU time between two :func:`cpu_times` readings that was stolen."""
    if before is None or after is None or after[1] <= before[1]:
        return None
    return (after[0] - before[0]) / (after[1] - before[1])


def tree_rss_bytes(root: int) -> int:
    """Resident memory of ``root`` and all its descendants (Linux /proc)."""
    children = {}
    for pid in os.listdir("/proc"):
        if not pid.isdigit():
            continue
        try:
            with open(f"/proc/{pid}/stat") as f:
                ppid = int(f.read().rsplit(")", 1)[1].split()[1])
            children.setdefault(ppid, []).append(int(pid))
        except (OSError, ValueError, IndexError):
            continue
    total, stack = 0, [root]
    while stack:
        p = stack.pop()
        try:
            with open(f"/proc/{p}/statm") as f:
                total += int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
        except OSError:
            pass
        stack.extend(children.get(p, []))
    return total


class PeakMemory:
    """Context manager sampling this process tree's resident memory every ``period`` seconds."""

    def __init__(self, period: float = 0.2):
        self.period = period
        self.peak = 0
        self._stop = threading.Event()

    def _run(self):
        while not self._stop.is_set():
            self.peak = max(self.peak, tree_rss_bytes(os.getpid()))
            self._stop.wait(self.period)

    def __enter__(self):
        self._th = threading.Thread(target=self._run, daemon=True)
        self._th.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._th.join()
        self.peak = max(self.peak, tree_rss_bytes(os.getpid()))
        return False
