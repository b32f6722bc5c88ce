"""Behaviour cloning that drives: the policy learns TAL-MPPI's commands, first on the
planner's own trials, then (DAgger) on the states the policy itself visits.

    python experiments/bc_dagger.py --demos runs/demos/tricky runs/demos/hard
        [--rounds 3] [--trials 40] [--courses tricky,hard] [--train-seeds 6000:6999]
        [--val-seeds 1:40] [--beta 0.5] [--head bins] [--epochs 30] [--batch 256] [--max-steps N]
        [--time-limit 60] [--out runs/bc_dagger] [--jobs N] [--no-progress]

``--demos``: folders of trial bags of the teacher driving (``taljax navigate --planner tal
--bags DIR`` on layouts of the training range), the policy's first data: the trials that
reached their goal, to their goal.

Round 0 (``--out/round_0/``) trains the policy on the demonstrations and validates it.
Round k >= 1 (``--out/round_k/``):

1. **drive**: the current policy on ``--trials`` training layouts of each course
   (``taljax navigate --planner bc --teacher tal --beta b_k --bags``), the teacher asked on
   every observation and its command kept in the bag as a label; the teacher's command is
   sent instead with probability ``b_k = beta ** k`` (DAgger's mixture, decaying);
2. **data**: one data set of the demonstrations and every round's bags so far;
3. **train**: ``taljax train bc --demos trials`` from scratch on it (labels where a bag
   has them, else the successful trials' commands);
4. **validate**: the new policy on the ``--val-seeds`` layouts of each course.

The chosen policy is the best by validation successes over the courses (ties: the lower
mean time to the goal), written with the rule into ``bc_dagger.json`` before round 0.
Resumable as ``experiments/on_policy.py`` is: every stage keeps what it finished, a
finished round is never redone, and the same command goes on where it stopped.

``--table``: no rounds; the paper's Table 1 row of behaviour cloning (tricky layouts
1000-1009) and the hard set (hard layouts 1000-1039) for the loop's chosen policy, for
each ``--variant NAME=CHECKPOINT`` beside it, and for the teacher, into ``table.json`` and
``table.md``.

Refused in one line before any work: fewer than one round, a teacher that needs a
checkpoint, training seeds that overlap the validation seeds or the declared test layouts
(1000-1039 and 2000-2199), and a missing demonstrations folder.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _loop import LoopError, load, run, save as _save, save_png, seeds  # noqa: E402

RULE = ("chosen = the policy of the round with the most validation successes, summed over the courses (ties: the "
        "lower mean time to the goal over the successes; then the earlier round); Table 1 and the hard set run "
        "once, after the loop, on the chosen policy")
SETTINGS = ("demos", "teacher", "courses", "train_seeds", "trials", "val_seeds", "beta", "head", "epochs", "max_steps",
            "batch", "seed", "time_limit")
TABLE = {"tricky": (1000, 10), "hard": (1000, 40)}        # the paper's Table 1 layouts; the hard set


def check(args) -> dict:
    """The loop's settings from the arguments (``SETTINGS``), or :class:`LoopError`."""
    from taljax import planners, tune

    if args.rounds < 1:
        raise LoopError(f"--rounds must be at least 1, got {args.rounds}")
    if args.teacher not in planners.SHIPPED or not planners.REGISTRY[args.teacher].mppi:
        raise LoopError(f"--teacher {args.teacher!r}: choose a shipped MPPI planner "
                        f"({', '.join(n for n in planners.SHIPPED if planners.REGISTRY[n].mppi)})")
    if args.trials < 1 or args.epochs < 1 or args.batch < 1 or (args.max_steps is not None and args.max_steps < 1) \
            or not 0.0 <= args.beta <= 1.0 or not args.time_limit > 0:
        raise LoopError("--trials, --epochs, --batch and --max-steps must be at least 1, --beta in [0, 1] and "
                        "--time-limit positive")
    courses = args.courses.split(",")
    bad = [c for c in courses if c not in TABLE]
    if bad or not courses:
        raise LoopError(f"--courses {args.courses}: choose from {', '.join(TABLE)}")
    train, val = seeds(args.train_seeds, "--train-seeds"), seeds(args.val_seeds, "--val-seeds")
    declared = [range(a, b + 1) for a, b in tune.TEST_SEEDS]
    for name, r in (("--train-seeds", train), ("--val-seeds", val)):
        for t in declared:
            if max(r.start, t.start) < min(r.stop, t.stop):
                raise LoopError(f"{name} {r.start}:{r.stop - 1} overlap the declared test layouts "
                                f"{t.start}:{t.stop - 1}: a policy trained or chosen on them makes the test say "
                                f"nothing")
    if max(train.start, val.start) < min(train.stop, val.stop):
        raise LoopError(f"--train-seeds {args.train_seeds} and --val-seeds {args.val_seeds} overlap: validate on "
                        f"layouts no round drove")
    if (args.rounds - 1) * args.trials > len(train):
        raise LoopError(f"{args.rounds - 1} driving rounds of {args.trials} trials need "
                        f"{(args.rounds - 1) * args.trials} training layouts; --train-seeds {args.train_seeds} holds "
                        f"{len(train)}")
    for d in args.demos:
        if not os.path.isdir(d):
            raise LoopError(f"--demos {d}: not a folder of trial bags")
    _check_demos(args.demos, [val] + declared)
    return {"demos": [os.path.abspath(d) for d in args.demos], "teacher": args.teacher, "courses": courses,
            "train_seeds": [train.start, train.stop - 1], "trials": args.trials,
            "val_seeds": [val.start, val.stop - 1], "beta": args.beta, "head": args.head, "epochs": args.epochs,
            "max_steps": args.max_steps, "batch": args.batch, "seed": args.seed, "time_limit": args.time_limit}


def _check_demos(folders: list[str], kept_out: list[range]) -> None:
    """Refuse demonstrations driven on a validation or declared test layout (a trial bag's
    metadata names its seed): a policy that learned there makes those layouts say nothing."""
    from taljax.bag import BagError, find_bags, read_metadata

    try:
        bags = find_bags(folders)
    except BagError as e:
        raise LoopError(f"--demos: {e}") from None
    for b in bags:
        seed = (read_metadata(b).get("trial") or {}).get("seed")
        for r in kept_out:
            if seed is not None and seed in r:
                raise LoopError(f"--demos: {b} was driven on layout {seed}, within {r.start}:{r.stop - 1} (validation "
                                f"or declared test layouts): demonstrate on training layouts only")


def _load(path: str, settings: dict) -> dict:
    return load(path, settings, SETTINGS, {"format": "taljax-bc-dagger/1", "rule": RULE, "rounds": []})


def _figures(r: dict) -> dict:
    return {k: r[k] for k in ("successes", "n_trials", "time_s_mean", "outcomes", "roll_mean", "pitch_mean",
                              "planning_hz_median", "wall_s")}


def _drive(planner, checkpoint, course, n, seed, folder, args, tag: str = "", **kw) -> dict:
    from taljax import navigate

    cfg = navigate.TrialConfig(level=course, time_limit_s=args.time_limit)
    tag = f"{tag}{course}_{seed}_{n}"
    return navigate.run_trials(planner, n, seed, cfg, checkpoint=checkpoint, jobs=args.jobs,
                               journal=os.path.join(folder, f".{tag}.trials.jsonl"),
                               show_progress=not args.no_progress, **kw)


def _validate(settings, ck: str, folder: str, args) -> dict:
    a, b = settings["val_seeds"]
    per = {c: _figures(_drive("bc", ck, c, b - a + 1, a, folder, args)) for c in settings["courses"]}
    ok = [(v["successes"], v["time_s_mean"]) for v in per.values()]
    n = sum(s for s, _ in ok)
    t = sum(s * (m or 0.0) for s, m in ok) / n if n else None
    return {"checkpoint": ck, "successes": n, "n_trials": sum(v["n_trials"] for v in per.values()),
            "time_s_mean": t, "courses": per}


def _rank(v: dict) -> tuple:
    return v["successes"], -(v["time_s_mean"] if v["successes"] else 0.0)


def _train(settings, sources: list[str], folder: str, args) -> dict:
    from taljax import dataset as D
    from taljax import train

    data = os.path.join(folder, "data")
    if os.path.exists(os.path.join(data, "manifest.json")):
        with open(os.path.join(data, "manifest.json")) as f:
            manifest = json.load(f)
    else:
        manifest = D.build(sources, data, jobs=args.jobs, show_progress=not args.no_progress)
    run = os.path.join(folder, "bc")
    cfg = train.BaselineConfig(epochs=settings["epochs"], max_steps=settings["max_steps"], seed=settings["seed"],
                               batch_size=settings["batch"], bc_head=settings["head"], bc_demos="trials")
    if os.path.exists(os.path.join(run, "metrics.json")):
        with open(os.path.join(run, "metrics.json")) as f:
            m = json.load(f)
    else:
        m = train.train_baseline("bc", data, run, cfg, show_progress=not args.no_progress, overwrite=True)
    return {"sources": len(manifest["sources"]), "split": manifest["split"], "steps": m["steps"],
            "test": m.get("test", {}), "checkpoint": os.path.join(run, "checkpoint.msgpack")}


def run_round(k: int, settings: dict, current: str | None, out: str, args) -> dict:
    """Round ``k``: drive (k >= 1) with ``current``, aggregate, train, validate."""
    folder = os.path.join(out, f"round_{k}")
    os.makedirs(folder, exist_ok=True)
    fig, t0 = {"round": k}, time.perf_counter()
    if k:
        from taljax.trial_outputs import TrialOutputs

        beta = settings["beta"] ** k
        seed0 = settings["train_seeds"][0] + (k - 1) * settings["trials"]
        fig["drive"] = {"beta": beta, "seeds": [seed0, seed0 + settings["trials"] - 1], "courses": {
            c: _figures(_drive("bc", current, c, settings["trials"], seed0, folder, args, teacher=settings["teacher"],
                               beta=beta, outputs=TrialOutputs(bags=os.path.join(folder, "bags", c))))
            for c in settings["courses"]}}
    t1 = time.perf_counter()
    sources = settings["demos"] + [os.path.join(out, f"round_{j}", "bags", c) for j in range(1, k + 1)
                                   for c in settings["courses"]]
    fig["train"] = _train(settings, sources, folder, args)
    t2 = time.perf_counter()
    fig["validation"] = _validate(settings, fig["train"]["checkpoint"], folder, args)
    fig["wall_s"] = {"drive": t1 - t0, "data_and_train": t2 - t1, "validate": time.perf_counter() - t2}
    return fig


def plot(res: dict, path: str) -> None:
    """Validation success rate by round and course (the chosen round marked): ``path`` (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rounds = res["rounds"]
    fig, ax = plt.subplots(figsize=(6, 3.2))
    k = [r["round"] for r in rounds]
    for c in res["settings"]["courses"]:
        v = [r["validation"]["courses"][c] for r in rounds]
        ax.plot(k, [x["successes"] / x["n_trials"] for x in v], "o-", label=f"validation, {c}")
    best = res.get("chosen")
    if best is not None:
        ax.axvline(best, color="0.6", ls="--", label=f"chosen (round {best})")
    ax.set_xlabel("round (0: the teacher's own trials; then DAgger)")
    ax.set_ylabel("success rate")
    ax.set_ylim(0, 1)
    ax.set_xticks(k)
    ax.set_title("Behaviour cloning of TAL-MPPI", fontsize=10)
    ax.legend(fontsize=8)
    save_png(fig, path)


def loop(args) -> dict:
    settings = check(args)
    out = os.path.abspath(args.out)
    os.makedirs(out, exist_ok=True)
    path = os.path.join(out, "bc_dagger.json")
    res = _load(path, settings)
    res["command"] = "python " + shlex.join(sys.argv)
    _save(path, res)                                             # the rule, written before any round
    for k in range(len(res["rounds"]), args.rounds):
        current = None
        if res["rounds"]:
            current = res["rounds"][res["chosen"]]["validation"]["checkpoint"]
        fig = run_round(k, settings, current, out, args)
        res["rounds"].append(fig)
        res["chosen"] = max(range(len(res["rounds"])), key=lambda i: (_rank(res["rounds"][i]["validation"]), -i))
        _save(path, res)
        plot(res, os.path.join(out, "bc_dagger.png"))
        v = fig["validation"]
        print(f"round {k}: validation {v['successes']}/{v['n_trials']} ("
              + ", ".join(f"{c} {x['successes']}/{x['n_trials']}" for c, x in v["courses"].items())
              + f"); chosen: round {res['chosen']}", flush=True)
    return res


def table(args) -> dict:
    """Table 1 and the hard set for the chosen policy, the ``--variant`` s and the teacher."""
    settings = check(args)
    out = os.path.abspath(args.out)
    path = os.path.join(out, "bc_dagger.json")
    if not os.path.exists(path):
        raise LoopError(f"--table: no loop in {args.out} (run it first)")
    res = _load(path, settings)
    rows = {"bc (chosen)": ("bc", res["rounds"][res["chosen"]]["validation"]["checkpoint"])}
    for v in args.variant or []:
        name, sep, ck = v.partition("=")
        if not sep or not os.path.exists(ck):
            raise LoopError(f"--variant {v!r}: give NAME=CHECKPOINT of an existing checkpoint")
        if name in rows or name == settings["teacher"]:
            raise LoopError(f"--variant {v!r}: the table has a row {name!r} already")
        rows[name] = ("bc", os.path.abspath(ck))
    rows[settings["teacher"]] = (settings["teacher"], None)
    folder = os.path.join(out, "table")
    os.makedirs(folder, exist_ok=True)
    from taljax import navigate

    runs = {name: {c: _drive(p, ck, c, n, s, folder, args, tag=f"row{i}_") for c, (s, n) in TABLE.items()}
            for i, (name, (p, ck)) in enumerate(rows.items())}
    got = {name: {c: _figures(r) for c, r in per.items()} for name, per in runs.items()}
    teacher = runs[settings["teacher"]]
    result = {"command": "python " + shlex.join(sys.argv), "rule": RULE, "layouts": TABLE,
              "rows": {n: {"planner": p, "checkpoint": ck, **got[n],
                           "against_teacher": {c: navigate.paired_comparison(runs[n][c], teacher[c]) for c in TABLE},
                           "trials": {c: [{k: t[k] for k in ("seed", "outcome", "time_s")} for t in runs[n][c]["trials"]]
                                      for c in TABLE}}
                       for n, (p, ck) in rows.items()}}
    _save(os.path.join(out, "table.json"), result)
    lines = ["| policy | tricky (10) | time (s) | mean roll / pitch | hard (40) | hard: only it / only "
             f"{settings['teacher']} (p) | policy rate (Hz) |", "|---|---|---|---|---|---|---|"]
    import math

    for n, r in got.items():
        t = r["tricky"]
        c = result["rows"][n]["against_teacher"]["hard"]
        pair = f"{c['only_a']} / {c['only_b']} ({c['p_value']:.2f})" if n != settings["teacher"] else ""
        time_s = f"{t['time_s_mean']:.1f}" if t["time_s_mean"] else "–"
        lines.append(f"| {n} | {t['successes']} | {time_s} | {math.degrees(t['roll_mean']):.1f}° / "
                     f"{math.degrees(t['pitch_mean']):.1f}° | {r['hard']['successes']} | {pair} | "
                     f"{t['planning_hz_median']:.0f} |")
    from taljax._fs import atomic_file

    with atomic_file(os.path.join(out, "table.md"), "w") as f:
        f.write(f"Made by `{result['command']}`.\n\n" + "\n".join(lines) + "\n")
    print("\n".join(lines))
    return result


def _parser():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--demos", nargs="+", required=True, help="folders of the teacher's trial bags")
    ap.add_argument("--teacher", default="tal")
    ap.add_argument("--rounds", type=int, default=3, help="rounds, round 0 (the demonstrations alone) included")
    ap.add_argument("--trials", type=int, default=40, help="trials a driving round, per course (default 40)")
    ap.add_argument("--courses", default="tricky,hard")
    ap.add_argument("--train-seeds", default="6000:6999", help="driving layouts, FIRST:LAST (default 6000:6999)")
    ap.add_argument("--val-seeds", default="1:40", help="validation layouts, FIRST:LAST (default 1:40)")
    ap.add_argument("--beta", type=float, default=0.5, help="round k sends the teacher's command with chance beta**k")
    ap.add_argument("--head", choices=("mean", "bins"), default="bins")
    ap.add_argument("--epochs", type=int, default=30)
    ap.add_argument("--batch", type=int, default=256, help="examples per training batch (default 256)")
    ap.add_argument("--max-steps", type=int, default=None, help="stop each round's training after this many steps")
    ap.add_argument("--time-limit", type=float, default=60.0, help="seconds a trial (default 60)")
    ap.add_argument("--seed", type=int, default=0, help="training seed")
    ap.add_argument("--jobs", type=int, default=None)
    ap.add_argument("--out", default="runs/bc_dagger")
    ap.add_argument("--table", action="store_true", help="no rounds: Table 1 and the hard set (see --variant)")
    ap.add_argument("--variant", action="append", metavar="NAME=CHECKPOINT",
                    help="--table: another behaviour-cloning checkpoint in the table")
    ap.add_argument("--no-progress", action="store_true")
    return ap


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    return run("bc_dagger", lambda: table(args) if args.table else loop(args), args.out)


if __name__ == "__main__":
    sys.exit(main())
