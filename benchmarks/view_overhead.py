"""What the browser view costs: one TAL-MPPI episode (the demo's) headless, with the
viewer serving nobody, with a wire client connected, and with a headless Chromium connected.

The wire client is a separate process that opens the viewer's websocket as the browser
does (same subprotocol) and receives every message, but renders nothing: the planner then
pays exactly what serving a remote browser costs it (serialising, compressing, sending),
without a WebGL renderer competing for this machine's CPU. Chromium renders in software
here; on a robot the browser runs on another computer with a GPU.

Reports the planner's median compute time per plan (planning Hz), the view's update rate
(plans drawn per second of wall time) and its drawing time per tick.

    python benchmarks/view_overhead.py [--seed 1000] [--repeats 2] [--json FILE]

Needs Chromium for the connected case (Debian package ``chromium``); without it that
row is skipped and says so. The browser renders WebGL in software on the CPU and shares
the cores with the planner (default); ``--pin`` puts this process on core 0 and the
browser on the others.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests"))
sys.path.insert(0, os.path.dirname(__file__))
from _util import write_json, default_out  # noqa: E402


# Receives until the server closes, then prints what it got.
_WIRE = """
import json, sys, time
import viser
from websockets.sync.client import connect
n = size = 0
with connect(sys.argv[1], subprotocols=["viser-v" + viser.__version__], max_size=None) as ws:
    print("connected", flush=True)
    try:
        while True:
            m = ws.recv()
            n, size = n + 1, size + len(m)
    except Exception:
        pass
print(json.dumps({"messages": n, "bytes": size}), flush=True)
"""


def episode(seed: int, mode: str, browser_cpus: str | None = None) -> dict:
    import subprocess

    from taljax import viewer

    v = None
    browser = wire = None
    if mode != "headless":
        from _browser import free_port

        v = viewer.Viewer(port=free_port(), quiet=True)
        if mode == "client":
            from _browser import CHROMIUM, Browser

            if CHROMIUM is None:
                v.close()
                return {"mode": mode, "skipped": "no chromium"}
            browser = Browser(v.url, cpus=browser_cpus)
            v.wait_for_client(30.0)
            time.sleep(2.0)
        elif mode == "wire":
            pin = ["taskset", "-c", browser_cpus] if browser_cpus else []
            wire = subprocess.Popen(pin + [sys.executable, "-c", _WIRE, v.url.replace("http://", "ws://")],
                                    stdout=subprocess.PIPE, text=True)
            assert wire.stdout.readline().strip() == "connected"
            v.wait_for_client(30.0)
            time.sleep(1.0)
    t0 = time.perf_counter()
    rec = viewer.run_demo(seed=seed, headless=v is None, viewer=v, out=lambda *_: None)
    wall = time.perf_counter() - t0
    if browser is not None:
        browser.close()
    if v is not None:
        v.close()
    received = None
    if wire is not None:
        out, _ = wire.communicate(timeout=30)
        received = json.loads(out.strip().splitlines()[-1])
    return {"mode": mode, "received": received, "planning_hz": rec["planning_hz"], "compute_ms_median": rec["compute_ms_median"],
            "plans": rec["plans"], "wall_s": wall,
            "view_updates_per_s": rec.get("view_updates", 0) / wall if v else None,
            "view_ms_median": rec.get("view_ms_median"), "outcome": rec["outcome"]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--json", help="output (default: benchmarks/out/view_overhead.json, or view_overhead_pinned.json "
                    "with --pin)")
    ap.add_argument("--pin", action=argparse.BooleanOptionalAction, default=False)
    args = ap.parse_args(argv)
    if args.json is None:
        name = "view_overhead_pinned.json" if args.pin else "view_overhead.json"
        args.json = default_out(name)
    browser_cpus = None
    if args.pin:
        n = os.cpu_count() or 1
        os.sched_setaffinity(0, {0})       # before JAX starts its thread pool
        browser_cpus = f"1-{n - 1}" if n > 2 else "1"
    episode(args.seed, "headless")  # compile once outside the measurement
    rows = []
    for _ in range(args.repeats):
        for mode in ("headless", "server", "wire", "client"):
            rows.append(episode(args.seed, mode, browser_cpus))
    by = {}
    for r in rows:
        if "skipped" not in r:
            by.setdefault(r["mode"], []).append(r)
    print(f"{'mode':<10}{'plan ms':>9}{'plan Hz':>9}{'view upd/s':>12}{'view ms':>9}")
    summary = {}
    for mode, rs in by.items():
        ms = statistics.median(r["compute_ms_median"] for r in rs)
        ups = [r["view_updates_per_s"] for r in rs if r["view_updates_per_s"]]
        vms = [r["view_ms_median"] for r in rs if r["view_ms_median"] is not None]
        summary[mode] = {"compute_ms_median": ms, "planning_hz": 1e3 / ms,
                         "view_updates_per_s": statistics.median(ups) if ups else None,
                         "view_ms_median": statistics.median(vms) if vms else None}
        s = summary[mode]
        print(f"{mode:<10}{ms:>9.2f}{1e3 / ms:>9.1f}{(s['view_updates_per_s'] or 0):>12.1f}"
              f"{(s['view_ms_median'] or 0):>9.2f}")
    for mode, what in (("server", "the view serving nobody"), ("wire", "a connected wire client"),
                       ("client", "a connected Chromium")):
        if mode in summary:
            slow = summary[mode]["compute_ms_median"] / summary["headless"]["compute_ms_median"] - 1
            summary[f"planning_slowdown_{mode}"] = slow
            print(f"planning slowed by {slow * 100:+.1f}% with {what}")
    got = [r["received"] for r in rows if r.get("received")]
    if got:
        summary["wire_bytes_per_episode"] = statistics.median(g["bytes"] for g in got)
        print(f"the wire client received {summary['wire_bytes_per_episode'] / 2**20:.2f} MiB per episode")
    write_json(args.json, {"command": "python benchmarks/view_overhead.py " + " ".join(argv or sys.argv[1:]),
                   "pinned": bool(args.pin), "summary": summary, "rows": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
