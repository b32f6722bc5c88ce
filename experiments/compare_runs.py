"""Paired comparison of navigation runs on the same layouts (``taljax navigate --json`` files).

    python experiments/compare_runs.py --base NAME=RUN.json --run NAME=RUN.json [--run ...]
        [--out runs/compare] [--title TEXT]

Each ``--run`` against ``--base``: goals, mean time to the goal, outcomes, the layouts only
one of the two reached and the exact two-sided sign test on them
(:func:`taljax.navigate.paired_comparison`), with Holm's adjustment over the runs
(:func:`taljax.navigate.holm_adjust`). Refused in one line: runs on other layouts than
the base's, a file that is no navigate run. Writes ``compare.json`` and ``compare.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _loop import write_report  # noqa: E402


def _named(text: str, flag: str) -> tuple[str, dict]:
    name, sep, path = text.partition("=")
    if not sep or not name:
        raise ValueError(f"{flag} {text!r}: give NAME=RUN.json")
    try:
        with open(path) as f:
            run = json.load(f)
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"{flag} {text!r}: cannot read {path} ({e})") from None
    if not isinstance(run, dict) or not isinstance(run.get("trials"), list):
        raise ValueError(f"{flag} {text!r}: {path} is not a taljax navigate --json run")
    return name, run


def compare(base: tuple[str, dict], runs: list[tuple[str, dict]]) -> dict:
    from taljax import navigate

    comps = {name: navigate.paired_comparison(r, base[1]) for name, r in runs}
    holm = navigate.holm_adjust([c["p_value"] for c in comps.values()])
    def row(r):
        return {**{k: r.get(k) for k in ("planner", "level", "seed", "n_trials", "successes", "time_s_mean",
                                         "outcomes")},
                "trials": [{k: t.get(k) for k in ("seed", "outcome", "time_s")} for t in r["trials"]]}

    return {"base": {"name": base[0], **row(base[1])},
            "runs": {name: {**row(r), **comps[name], "p_holm": h} for (name, r), h in zip(runs, holm)}}


def _time(t) -> str:
    return "–" if t is None else f"{t:.1f}"


def markdown(res: dict, title: str, command: str) -> str:
    b = res["base"]
    lines = [f"# {title}", "", f"Made by `{command}`.", "",
             f"| run | goals of {b['n_trials']} | mean time (s) | stuck / rollover | only it / only {b['name']} | p | "
             f"p (Holm) |", "|---|---|---|---|---|---|---|",
             f"| {b['name']} | {b['successes']} | {_time(b['time_s_mean'])} | "
             f"{b['outcomes'].get('stuck', 0)} / {b['outcomes'].get('rollover', 0)} | | | |"]
    for name, r in res["runs"].items():
        lines.append(f"| {name} | {r['successes']} | {_time(r['time_s_mean'])} | "
                     f"{r['outcomes'].get('stuck', 0)} / {r['outcomes'].get('rollover', 0)} | {r['only_a']} / "
                     f"{r['only_b']} | {r['p_value']:.2f} | {r['p_holm']:.2f} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--base", required=True, metavar="NAME=RUN.json")
    ap.add_argument("--run", action="append", required=True, metavar="NAME=RUN.json")
    ap.add_argument("--title", default="Paired comparison")
    ap.add_argument("--out", default="runs/compare")
    args = ap.parse_args(argv)
    from taljax.navigate import NavigationError

    try:
        res = compare(_named(args.base, "--base"), [_named(r, "--run") for r in args.run])
    except (ValueError, NavigationError) as e:
        print(f"compare_runs: error: {e}", file=sys.stderr)
        return 2
    command = "python " + shlex.join(sys.argv)
    write_report(args.out, "compare", {"command": command, **res}, markdown(res, args.title, command))
    return 0


if __name__ == "__main__":
    sys.exit(main())
