"""Why did the robot get stuck, and would backing out have freed it? Each stuck trial of a
navigation run, replayed.

    python experiments/stuck_diagnosis.py --run RUN.json [--mppi-config FILE] [--limit 10]
        [--out runs/stuck_diagnosis]

``RUN.json``: a ``taljax navigate --json`` run (its planner, course and layouts; pass the
run's ``--mppi-config`` again where it had one: the run does not record it). A lockstep
trial is the same every time it is driven, so each stuck trial (the first ``--limit``) is
driven again by the same planner:

* to :data:`LOOK_S` before its stuck event, where the robot has stood for about 3 s (stuck
  means under 5 cm in 5 s): what lies under it there, on the map it was given, by the
  planner's own terrain probes (:func:`taljax.mppi.belly_rise`: the terrain under the
  chassis middle above the ground under the wheels, high-centred above ``belly_clearance``;
  :func:`taljax.mppi.obstacle_rise`; the ground's tilt under the wheels);
* from :data:`FORCE_S` before the event, once per command of :data:`FORCED` (straight back
  at two throttles), that command alone for :data:`FORCE_FOR_S`: how far the robot got from
  where it stood (the farthest point, as the stuck monitor measures progress).

Writes ``stuck_diagnosis.json`` and ``.md`` to ``--out``; refused in one line: a file that
is no navigate run, a run that is not lockstep (a realtime trial is not driven the same
twice), one without a stuck trial or whose stuck trials lack their seed and time, a
``--limit`` below 1. A replay that ends before the look (it drove otherwise) is a row
saying so, without terrain terms.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shlex
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _loop import LoopError, write_report  # noqa: E402

LOOK_S = 2.05            # s before the stuck event: the robot stood ~3 s (ticks are 0.1 s: between two)
FORCE_S = 3.5            # s before the stuck event the forced command starts (the robot standing 1.5 s)
FORCE_FOR_S = 3.0        # s of it
FORCED = ((-0.6, 0.0), (-1.0, 0.0))     # (throttle, steering): straight back


class _Forced:
    """The planner until ``t`` s into the trial, then the fixed command ``u``; and the
    observation at ``look`` s, kept."""

    def __init__(self, inner, t: float = math.inf, u=(0.0, 0.0), look: float = math.inf):
        self.inner, self.t, self.u, self.look, self.name = inner, t, np.asarray(u, float), look, inner.name
        self.seen = None

    @property
    def last_plan(self):
        return self.inner.last_plan

    def reset(self, goal, seed: int = 0):
        self.inner.reset(goal, seed)

    def act(self, obs):
        if self.seen is None and obs.time >= self.look:
            self.seen = obs
        return self.u.copy() if obs.time >= self.t else self.inner.act(obs)


def _read_run(path: str) -> dict:
    try:
        with open(path) as f:
            run = json.load(f)
    except (OSError, json.JSONDecodeError) as e:
        raise LoopError(f"--run {path}: cannot read it ({e})") from None
    if not isinstance(run, dict) or not isinstance(run.get("trials"), list) or "planner" not in run:
        raise LoopError(f"--run {path}: not a taljax navigate --json run")
    if run.get("mode", "lockstep") != "lockstep":
        raise LoopError(f"--run {path}: a {run['mode']} run (only a lockstep trial is driven the same again)")
    stuck = [t for t in run["trials"] if isinstance(t, dict) and t.get("outcome") == "stuck"]
    if not stuck:
        raise LoopError(f"--run {path}: no trial ended stuck")
    if not run.get("terrain") and run.get("level") is None:
        raise LoopError(f"--run {path}: names neither a course level nor a terrain file")
    for t in stuck:
        if not (isinstance(t.get("seed"), int) and isinstance(t.get("time_s"), (int, float))):
            raise LoopError(f"--run {path}: a stuck trial without its seed and time_s ({t.get('seed')!r})")
    return run


def _terrain_terms(cfg, obs) -> dict:
    from taljax import mppi, planners

    h = planners.filled_map(obs.emap, obs.pose)
    o = mppi.observation(h, obs.emap.center, obs.pose, obs.goal, obs.prev_delta)
    roll, pitch = np.degrees(np.asarray(mppi.map_tilt(cfg, o.state, o)))
    return {"belly_rise_m": float(mppi.belly_rise(cfg, o.state, o)),
            "obstacle_rise_m": float(mppi.obstacle_rise(cfg, o.state, o)),
            "ground_roll_deg": float(roll), "ground_pitch_deg": float(pitch),
            "pose": [round(float(v), 4) for v in obs.pose]}


def diagnose(run: dict, cfg, limit: int, show_progress: bool = True) -> dict:
    from tqdm import tqdm

    from taljax import navigate, planners
    from taljax import terrain as T

    if run["planner"] not in planners.REGISTRY:
        raise LoopError(f"the run's planner {run['planner']!r} is no taljax planner")
    planner = planners.make(run["planner"], None, cfg)
    stuck = [t for t in run["trials"] if t["outcome"] == "stuck"][:limit]
    rows = []
    for t in tqdm(stuck, desc="stuck trials", disable=not show_progress):
        ter = T.Terrain.load(run["terrain"]) if run.get("terrain") else T.course(t["seed"], run["level"])
        end = t["time_s"]
        look = _Forced(planner, look=end - LOOK_S)
        again = navigate.run_trial(look, ter, t["seed"], navigate.TrialConfig(level=run["level"],
                                                                              time_limit_s=end - LOOK_S + 0.3))
        # The replay must be the recorded drive (the same planner, config and code: both
        # paths rounded alike by the trial record), or what it finds is another trial's.
        n = min(len(again["path"]), len(t.get("path", [])))
        same = bool(n) and np.array_equal(np.asarray(again["path"][:n]), np.asarray(t["path"][:n]))
        row = {"seed": t["seed"], "stuck_at_s": end, "same_drive": bool(same and look.seen is not None)}
        if look.seen is None:     # the replay ended (another outcome) before the look: nothing to read
            row.update(replay_ended_s=again["time_s"], high_centred=None, forced_moved_m=None)
            rows.append(row)
            continue
        row.update(_terrain_terms(cfg, look.seen))
        row["high_centred"] = row["belly_rise_m"] > cfg.belly_clearance
        moved = {}
        for u in FORCED:
            start = max(end - FORCE_S, 0.0)
            rec = navigate.run_trial(_Forced(planner, start, u), ter, t["seed"],
                                     navigate.TrialConfig(level=run["level"], time_limit_s=start + FORCE_FOR_S))
            path = np.asarray(rec["path"])[:, :2]
            k = int(round(start * 10))            # path: one pose a 0.1 s tick from 0
            moved[f"{u[0]:g},{u[1]:g}"] = (float(np.max(np.linalg.norm(path[k:] - path[k], axis=1)))
                                           if k < len(path) else None)   # None: it ended before the command
        row["forced_moved_m"] = moved
        rows.append(row)
    return {"planner": run["planner"], "level": run["level"], "stuck_trials": len(stuck),
            "belly_clearance_m": cfg.belly_clearance, "look_s_before": LOOK_S, "force_s_before": FORCE_S,
            "force_for_s": FORCE_FOR_S, "rows": rows,
            "high_centred": sum(bool(r["high_centred"]) for r in rows),
            "same_drive": sum(r["same_drive"] for r in rows)}


def markdown(res: dict, command: str) -> str:
    keys = [f"{u[0]:g},{u[1]:g}" for u in FORCED]
    num = lambda v, f=".3f": "–" if v is None else format(v, f)    # noqa: E731
    lines = ["# Why the robot got stuck", "", f"Made by `{command}`.", "",
             f"{res['planner']}, {res['stuck_trials']} stuck trials replayed. Terrain terms {res['look_s_before']:g} s "
             f"before the stuck event (belly rise above {res['belly_clearance_m']:g} m: high-centred; "
             f"{res['high_centred']} of {res['stuck_trials']}); from {res['force_s_before']:g} s before it, each "
             f"command (throttle, steering) alone for {res['force_for_s']:g} s: how far the robot got (m). "
             f"Replays that drove as recorded: {res['same_drive']} of {res['stuck_trials']}.", "",
             "| layout | stuck at (s) | belly rise (m) | obstacle rise (m) | ground roll / pitch (deg) | "
             + " | ".join(f"moved at {k}" for k in keys) + " |",
             "|---|---|---|---|---|" + "---|" * len(keys)]
    for r in res["rows"]:
        if r["forced_moved_m"] is None:
            lines.append(f"| {r['seed']} | {r['stuck_at_s']:.1f} | replay ended at {r['replay_ended_s']:.1f} s, "
                         f"before the look | | |" + " |" * len(keys))
            continue
        lines.append(f"| {r['seed']} | {r['stuck_at_s']:.1f} | {r['belly_rise_m']:.3f} | {r['obstacle_rise_m']:.3f} | "
                     f"{r['ground_roll_deg']:.1f} / {r['ground_pitch_deg']:.1f} | "
                     + " | ".join(num(r["forced_moved_m"][k]) for k in keys) + " |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", required=True, help="a taljax navigate --json run")
    ap.add_argument("--mppi-config", help="the run's --mppi-config, if it had one (default: NAV_MPPI)")
    ap.add_argument("--limit", type=int, default=10, help="stuck trials to replay, the first ones")
    ap.add_argument("--out", default="runs/stuck_diagnosis")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    try:
        if args.limit < 1:
            raise LoopError(f"--limit must be >= 1, got {args.limit}")
        run = _read_run(args.run)
        from taljax import mppi, planners

        cfg = planners.NAV_MPPI
        if args.mppi_config:
            try:
                cfg = mppi.load_config(args.mppi_config, planners.NAV_MPPI)
            except ValueError as e:
                raise LoopError(str(e)) from None
        res = diagnose(run, cfg, args.limit, not args.no_progress)
    except LoopError as e:
        print(f"stuck_diagnosis: error: {e}", file=sys.stderr)
        return 2
    command = "python experiments/stuck_diagnosis.py " + " ".join(shlex.quote(a) for a in (argv or sys.argv[1:]))
    res["command"] = command
    write_report(args.out, "stuck_diagnosis", res, markdown(res, command))
    return 0


if __name__ == "__main__":
    sys.exit(main())
