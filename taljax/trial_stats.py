"""Navigation trials' records and their statistics: one trial's record, a run's summary,
a success rate's interval, two planners on the same layouts (the exact sign test), several
such comparisons adjusted for their number. :mod:`taljax.navigate` re-exports them."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from taljax.interfaces import PITCH, ROLL, XY, XYZ

OUTCOMES = ("success", "rollover", "stuck", "timeout", "non_finite")


def trial_record(seed: int, outcome: str, reason: str, times, poses, start, goal, *, plans: int,
                 compute_ms_median: float | None, planning_hz: float | None,
                 control_hz: float | None) -> dict[str, Any]:
    """One trial's record (the format of ``taljax navigate --json``'s ``trials``): ``times``
    [T] s and ``poses`` [T, 6] at the control ticks, start (x, y, yaw), goal (x, y). A rate
    or time the caller did not measure is None (``taljax ros1 sim`` plans nothing itself)."""
    def num(v):
        return None if v is None else float(v)

    P = np.asarray(poses)
    goal = np.asarray(goal, float)
    seg = np.linalg.norm(np.diff(P[:, XY], axis=0), axis=1)
    roll, pitch = np.abs(P[:, ROLL]), np.abs(P[:, PITCH])
    return {"seed": int(seed), "outcome": outcome, "reason": reason, "time_s": float(times[-1]),
            "path_length_m": float(seg.sum()), "final_goal_distance_m": float(np.hypot(*(P[-1, XY] - goal))),
            "roll_mean": float(roll.mean()), "roll_max": float(roll.max()), "pitch_mean": float(pitch.mean()),
            "pitch_max": float(pitch.max()), "plans": int(plans), "compute_ms_median": num(compute_ms_median),
            "planning_hz": num(planning_hz), "control_hz": num(control_hz),
            "start": np.asarray(start, float).tolist(), "goal": goal.tolist(), "path": P[:, XYZ].round(4).tolist()}


def summarize(planner: str, cfg, terrain_path, seed: int, results: list[dict], wall_s: float) -> dict:
    """The result of :func:`taljax.navigate.run_trials` from its trial records (``cfg``: its
    :class:`taljax.navigate.TrialConfig`)."""
    ok = [r for r in results if r["outcome"] == "success"]
    times = [r["time_s"] for r in ok]
    return {"planner": planner, "mode": cfg.mode, "compute_scale": cfg.compute_scale, "level": cfg.level,
            "terrain": terrain_path, "seed": seed, "successes": len(ok), "n_trials": len(results),
            "outcomes": {o: sum(r["outcome"] == o for r in results) for o in OUTCOMES},
            "time_s_mean": float(np.mean(times)) if times else None,
            "time_s_std": float(np.std(times)) if times else None,
            "roll_mean": float(np.mean([r["roll_mean"] for r in results])),
            "pitch_mean": float(np.mean([r["pitch_mean"] for r in results])),
            "roll_max": float(np.max([r["roll_max"] for r in results])),
            "pitch_max": float(np.max([r["pitch_max"] for r in results])),
            "planning_hz_median": float(np.median([r["planning_hz"] for r in results])),
            "wall_s": wall_s, "trials": results}


def wilson_interval(successes: int, trials: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson score interval (default 95%) of a success rate ``successes / trials``: unlike
    the normal approximation it stays inside [0, 1] and is not empty at 0 or n successes."""
    if trials < 1 or not 0 <= successes <= trials:
        raise ValueError(f"need 0 <= successes <= trials and trials >= 1, got {successes} / {trials}")
    p, n, z2 = successes / trials, trials, z * z
    centre = (p + z2 / (2 * n)) / (1 + z2 / n)
    half = z * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n)) / (1 + z2 / n)
    # Exact at the ends (0 and n successes), where rounding would leave 1e-16 off.
    return (0.0 if successes == 0 else centre - half), (1.0 if successes == trials else centre + half)


def paired_comparison(a: dict[str, Any], b: dict[str, Any]) -> dict[str, Any]:
    """Two :func:`run_trials` results on the same layouts: counts of layouts both, only
    ``a``, only ``b`` and neither reached, and the exact two-sided sign (McNemar) test's
    p-value on the discordant ones (1 when there are none)."""
    sa = {t["seed"]: t["outcome"] == "success" for t in a["trials"]}
    sb = {t["seed"]: t["outcome"] == "success" for t in b["trials"]}
    if sorted(sa) != sorted(sb):
        from taljax.navigate import NavigationError   # the trials' error (navigate imports this module)

        raise NavigationError("paired comparison needs the same layouts (seeds) in both results")
    only_a = sum(sa[s] and not sb[s] for s in sa)
    only_b = sum(sb[s] and not sa[s] for s in sa)
    both = sum(sa[s] and sb[s] for s in sa)
    n = only_a + only_b
    tail = sum(math.comb(n, i) for i in range(min(only_a, only_b) + 1)) / 2.0 ** n if n else 0.5
    return {"both": both, "only_a": only_a, "only_b": only_b, "neither": len(sa) - both - n,
            "p_value": min(1.0, 2 * tail)}


def holm_adjust(p_values) -> list[float]:
    """Holm's step-down adjusted p-values, in the order given: comparing each with the
    family-wise error rate ``alpha`` rejects what Holm's procedure at ``alpha`` rejects
    (the smallest of m p-values against alpha / m, the next against alpha / (m - 1), ...,
    stopping at the first that fails). ``adjusted_(i) = max_(j <= i) min(1, (m - j + 1) p_(j))``
    over the p-values sorted ascending."""
    p = [float(v) for v in p_values]
    if not all(0.0 <= v <= 1.0 for v in p):    # also rejects NaN
        raise ValueError(f"p-values must lie in [0, 1], got {p}")
    m, out, running = len(p), [0.0] * len(p), 0.0
    for rank, i in enumerate(sorted(range(m), key=p.__getitem__)):
        running = max(running, min(1.0, (m - rank) * p[i]))
        out[i] = running
    return out
