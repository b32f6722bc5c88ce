"""TAL learns from its own driving: rounds of drive, record, aggregate, refit, validate.

    python experiments/on_policy.py --bags bags/paper bags/courses [--checkpoint CK]
        [--rounds 3] [--train-seeds 3000:3999] [--trials 40] [--val-seeds 1:40]
        [--course hard] [--epochs 6] [--lr 5e-4] [--out runs/on_policy]
        [--jobs N | --ray auto|HOST:PORT] [--no-progress]

Round k (0, 1, ...), in ``--out/round_k/``:

1. **drive**: TAL-MPPI with the current checkpoint on ``--trials`` training layouts of
   ``--course`` (seeds ``A + k * trials ..`` of ``--train-seeds A:B``), every trial kept as a
   ROS 2 bag (``bags/``, :mod:`taljax.trial_outputs`);
2. **data**: one data set (``data/``) of the original recordings (``--bags``) and every
   round's trial bags so far (the aggregation of Ross & Bagnell 2012: the model refits on
   all the states its planners visited, not only the last round's);
3. **train**: stage 2 continued from the current checkpoint (``kd/``: its heads fine-tuned,
   stage 1 frozen as it is), ``--epochs`` at ``--lr``;
4. **validate**: the new checkpoint's TAL-MPPI on the ``--val-seeds`` layouts.

The current checkpoint is the best so far by validation successes (ties: the shorter mean
time to the goal), starting with ``--checkpoint`` (validated first, in ``baseline/``).
That rule is written into ``on_policy.json`` before the first round; every round's figures
are added to it as the round ends, and ``on_policy.png`` plots them.

Resumable: each stage's work is kept as it finishes (the trials in a journal beside the
bags, the data set and the run written whole, a run interrupted mid-way resumed from its
last checkpoint), and a finished round is never redone. The same command, or one with more
``--rounds``, goes on where it stopped; other settings are refused, naming what differs.

The test, once the loop is done (``--test --against TUNING_JSON``): the loop's best
checkpoint's TAL-MPPI on ``--test-trials`` fresh layouts from ``--test-seed`` (refused
unless they lie in a declared test range), paired by layout with the ``NAV_MPPI`` runs
that ``experiments/tuning.py`` made on the same layouts (exact sign test, Holm over the
comparisons); written to ``--out/test.json`` and ``test.md``.

Refused in one line before any work: a round count below 1, a planner that is not TAL-MPPI,
training and validation seeds that overlap each other or the declared test seeds
(``--test-seeds``, default :data:`taljax.tune.TEST_SEEDS`), and more rounds than the
training seeds hold.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _loop import LoopError, load, run, save as _save, save_png, seeds  # noqa: E402

PLANNERS = ("tal",)          # TAL-MPPI: the planners whose model this loop trains
RULE = ("current = the best checkpoint so far by validation successes on the --val-seeds layouts (ties: the "
        "lower mean time to the goal over the successes), starting with --checkpoint; each round drives and "
        "fine-tunes from the current one; the test (fresh layouts, declared before) is run separately")
SETTINGS = ("bags", "checkpoint", "planner", "course", "train_seeds", "trials", "val_seeds", "epochs", "max_steps",
            "lr", "seed", "time_limit", "test_seeds")


def _overlap(a: range, b: range) -> tuple[int, int] | None:
    lo, hi = max(a.start, b.start), min(a.stop, b.stop) - 1
    return (lo, hi) if lo <= hi else None


def check(args) -> dict:
    """The loop's settings from the arguments (``SETTINGS``), or :class:`LoopError`."""
    from taljax import tune

    if args.rounds < 1:
        raise LoopError(f"--rounds must be at least 1, got {args.rounds}")
    if args.planner not in PLANNERS:
        raise LoopError(f"--planner {args.planner!r}: this loop trains TAL-MPPI's model; choose from "
                        f"{', '.join(PLANNERS)}")
    if args.trials < 1 or args.epochs < 1 or (args.max_steps is not None and args.max_steps < 1) or not args.lr > 0:
        raise LoopError("--trials, --epochs and --max-steps must be at least 1 and --lr positive")
    train, val = seeds(args.train_seeds, "--train-seeds"), seeds(args.val_seeds, "--val-seeds")
    tests = [tuple(seeds(t, "--test-seeds")[i] for i in (0, -1)) for t in args.test_seeds.split(",")] \
        if args.test_seeds else list(tune.TEST_SEEDS)
    for name, r in (("--train-seeds", train), ("--val-seeds", val)):
        for a, b in tests:
            o = _overlap(r, range(a, b + 1))
            if o:
                raise LoopError(f"{name} {r.start}:{r.stop - 1} overlap the declared test seeds {a}:{b} (at "
                                f"{o[0]}..{o[1]}): a model trained or chosen on test layouts makes the test say "
                                f"nothing")
    o = _overlap(train, val)
    if o:
        raise LoopError(f"--train-seeds {args.train_seeds} and --val-seeds {args.val_seeds} overlap (at "
                        f"{o[0]}..{o[1]}): validate on layouts no round drove")
    if args.rounds * args.trials > len(train):
        raise LoopError(f"{args.rounds} rounds of {args.trials} trials need {args.rounds * args.trials} training "
                        f"layouts; --train-seeds {args.train_seeds} holds {len(train)}")
    for d in args.bags:
        if not os.path.isdir(d):
            raise LoopError(f"--bags {d}: not a folder of recorded bags")
    from taljax import checkpoint as ckpt
    from taljax.journal import checkpoint_file

    ck = os.path.abspath(checkpoint_file(args.checkpoint)) if args.checkpoint else ckpt.default_path()
    if not os.path.isfile(ck):
        raise LoopError(f"--checkpoint {args.checkpoint}: no checkpoint there")
    return {"bags": [os.path.abspath(d) for d in args.bags], "checkpoint": ck, "planner": args.planner,
            "course": args.course, "train_seeds": [train.start, train.stop - 1], "trials": args.trials,
            "val_seeds": [val.start, val.stop - 1], "epochs": args.epochs, "max_steps": args.max_steps,
            "lr": args.lr, "seed": args.seed,
            "time_limit": args.time_limit, "test_seeds": [list(t) for t in tests]}


def _load(path: str, settings: dict) -> dict:
    """The loop's record in ``path`` (a new one if none), refused if made with other settings."""
    return load(path, settings, SETTINGS, {"format": "taljax-on-policy/1", "rule": RULE, "baseline": None,
                                           "rounds": []})


def _trial_figures(r: dict) -> dict:
    return {k: r[k] for k in ("successes", "n_trials", "time_s_mean", "outcomes", "wall_s")}


def _validate(settings, ck: str, folder: str, args) -> dict:
    from taljax import navigate

    a, b = settings["val_seeds"]
    cfg = navigate.TrialConfig(level=settings["course"], time_limit_s=settings["time_limit"])
    r = navigate.run_trials(settings["planner"], b - a + 1, a, cfg, checkpoint=ck, jobs=args.jobs, ray=args.ray,
                            journal=os.path.join(folder, ".validation.trials.jsonl"),
                            show_progress=not args.no_progress)
    return {"checkpoint": ck, **_trial_figures(r), "seeds": settings["val_seeds"]}


def _rank(v: dict) -> tuple:
    """A validation's place under the rule: more successes, then less mean time to the goal."""
    return v["successes"], -(v["time_s_mean"] if v["successes"] else 0.0)


def _better(a: dict, b: dict) -> bool:
    """Validation ``a`` beats ``b`` (:func:`_rank`)."""
    return _rank(a) > _rank(b)


def run_round(k: int, settings: dict, current: dict, out: str, args) -> dict:
    """Round ``k`` from the current checkpoint ``current`` (its validation record): drive,
    aggregate, train, validate; returns the round's figures."""
    from taljax import dataset as D
    from taljax import navigate, train
    from taljax.trial_outputs import TrialOutputs

    out = os.path.abspath(out)           # the checkpoints' paths in the JSON hold from any folder
    folder = os.path.join(out, f"round_{k}")
    os.makedirs(folder, exist_ok=True)
    fig = {"round": k, "start": current["checkpoint"]}
    t0 = time.perf_counter()
    seed0 = settings["train_seeds"][0] + k * settings["trials"]
    cfg = navigate.TrialConfig(level=settings["course"], time_limit_s=settings["time_limit"])
    r = navigate.run_trials(settings["planner"], settings["trials"], seed0, cfg, checkpoint=current["checkpoint"],
                            jobs=args.jobs, ray=args.ray, journal=os.path.join(folder, ".drive.trials.jsonl"),
                            outputs=TrialOutputs(bags=os.path.join(folder, "bags")),
                            show_progress=not args.no_progress)
    fig["drive"] = {"seeds": [seed0, seed0 + settings["trials"] - 1], **_trial_figures(r)}
    t1 = time.perf_counter()
    data = os.path.join(folder, "data")
    sources = settings["bags"] + [os.path.join(out, f"round_{j}", "bags") for j in range(k + 1)]
    if os.path.exists(os.path.join(data, "manifest.json")):        # built whole before an interrupt
        with open(os.path.join(data, "manifest.json")) as f:
            manifest = json.load(f)
    else:
        manifest = D.build(sources, data, jobs=args.jobs, show_progress=not args.no_progress)
    fig["data"] = {"sources": len(manifest["sources"]), "split": manifest["split"], "warnings": manifest["warnings"]}
    t2 = time.perf_counter()
    run = os.path.join(folder, "kd")
    tcfg = train.TrainConfig(stage="kd", epochs=settings["epochs"], max_steps=settings["max_steps"], lr=settings["lr"],
                             seed=settings["seed"])
    resume = os.path.exists(os.path.join(run, train.CHECKPOINT))
    m = train.train(data, run, stage="kd", tal_run=current["checkpoint"], cfg=tcfg, resume=resume,
                    show_progress=not args.no_progress)
    fig["train"] = {"steps": m["steps"], "test": m.get("test", {}), "resumed": resume}
    t3 = time.perf_counter()
    fig["validation"] = _validate(settings, os.path.join(run, train.CHECKPOINT), folder, args)
    fig["kept"] = _better(fig["validation"], current)
    fig["wall_s"] = {"drive": t1 - t0, "data": t2 - t1, "train": t3 - t2, "validate": time.perf_counter() - t3}
    return fig


def plot(res: dict, path: str) -> None:
    """Every round's validation successes (the kept ones filled) and training-drive successes,
    against the starting checkpoint's validation: ``path`` (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rounds = res["rounds"]
    fig, ax = plt.subplots(figsize=(6, 3.2))
    base = res["baseline"]
    ax.axhline(base["successes"] / base["n_trials"], color="0.5", ls="--", label="start, validation")
    k = [r["round"] for r in rounds]
    val = [r["validation"]["successes"] / r["validation"]["n_trials"] for r in rounds]
    ax.plot(k, val, "-", color="tab:blue")
    ax.scatter(k, val, c=["tab:blue" if r["kept"] else "white" for r in rounds], edgecolors="tab:blue", zorder=3,
               label="validation (filled: kept)")
    ax.plot(k, [r["drive"]["successes"] / r["drive"]["n_trials"] for r in rounds], "s:", color="tab:orange",
            label="training drive (new layouts)")
    ax.set_xlabel("round")
    ax.set_ylabel("success rate")
    ax.set_ylim(0, 1)
    ax.set_xticks(k)
    ax.set_title(f"TAL learns from its own driving ({res['settings']['course']})", fontsize=10)
    ax.legend(fontsize=8)
    save_png(fig, path)


def loop(args) -> dict:
    settings = check(args)
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, "on_policy.json")
    res = _load(path, settings)
    res["command"] = "python " + " ".join(sys.argv)
    _save(path, res)                                             # the rule, written before any round
    if res["baseline"] is None:
        os.makedirs(os.path.join(args.out, "baseline"), exist_ok=True)
        res["baseline"] = _validate(settings, settings["checkpoint"], os.path.join(args.out, "baseline"), args)
        _save(path, res)
    for k in range(len(res["rounds"]), args.rounds):
        best = max([res["baseline"]] + [r["validation"] for r in res["rounds"]], key=_rank)   # ties: the earlier
        fig = run_round(k, settings, best, args.out, args)
        res["rounds"].append(fig)
        res["best"] = fig["validation"] if fig["kept"] else best
        _save(path, res)
        plot(res, os.path.join(args.out, "on_policy.png"))
        v = fig["validation"]
        print(f"round {k}: drove {fig['drive']['successes']}/{fig['drive']['n_trials']}, validation "
              f"{v['successes']}/{v['n_trials']} ({'kept' if fig['kept'] else 'not kept'}; best "
              f"{res['best']['successes']}/{res['best']['n_trials']})", flush=True)
    res.setdefault("best", res["baseline"])
    _save(path, res)
    return res


def test(args) -> dict:
    """The loop's best against the ``NAV_MPPI`` runs of ``args.against`` (a tuning.json)."""
    from taljax import navigate

    settings = check(args)
    path = os.path.join(args.out, "on_policy.json")
    if not os.path.exists(path):
        raise LoopError(f"--test: no loop in {args.out} (run it first)")
    res = _load(path, settings)
    best = res.get("best")
    if best is None or best["checkpoint"] == res["baseline"]["checkpoint"]:
        raise LoopError("--test: the loop's best is the starting checkpoint (no round beat it on validation): "
                        "nothing new to test")
    seeds = range(args.test_seed, args.test_seed + args.test_trials)
    if not any(a <= seeds.start and seeds.stop - 1 <= b for a, b in settings["test_seeds"]):
        raise LoopError(f"--test-seed {args.test_seed} with --test-trials {args.test_trials}: not within a declared "
                        f"test range ({settings['test_seeds']})")
    with open(args.against) as f:
        tuning = json.load(f)
    others = {k.split("/")[0]: v for k, v in tuning["runs"].items() if k.endswith("/nav_mppi")}
    for name, r in others.items():
        if sorted(t["seed"] for t in r["trials"]) != list(seeds) or tuning["course"] != settings["course"]:
            raise LoopError(f"--against {args.against}: its {name} run is not on {settings['course']} layouts "
                            f"{seeds.start}..{seeds.stop - 1}")
    cfg = navigate.TrialConfig(level=settings["course"], time_limit_s=settings["time_limit"])
    mine = navigate.run_trials(settings["planner"], args.test_trials, args.test_seed, cfg,
                               checkpoint=best["checkpoint"], jobs=args.jobs, ray=args.ray,
                               journal=os.path.join(args.out, ".test.trials.jsonl"),
                               show_progress=not args.no_progress)
    comps = {name: navigate.paired_comparison(mine, r) for name, r in others.items()}
    adj = navigate.holm_adjust([c["p_value"] for c in comps.values()])
    out = {"command": "python " + " ".join(sys.argv), "checkpoint": best["checkpoint"], "course": settings["course"],
           "seeds": [seeds.start, seeds.stop - 1], "rule": RULE, "against": os.path.abspath(args.against),
           "on_policy": _trial_figures(mine),
           "nav_mppi": {n: {k: r[k] for k in ("successes", "n_trials", "time_s_mean")} for n, r in others.items()},
           "comparisons": {n: {**c, "p_holm": h} for (n, c), h in zip(comps.items(), adj)},
           "trials": [{k: t[k] for k in ("seed", "outcome", "time_s")} for t in mine["trials"]]}
    lines = [f"# TAL-MPPI after learning from its own driving: {len(seeds)} fresh {settings['course']} layouts", "",
             f"Made by `{out['command']}`; the model: `{best['checkpoint']}`.", "",
             "| planner (NAV_MPPI) | goals | mean time (s) | both | only on-policy | only other | p | p (Holm) |",
             "|---|---|---|---|---|---|---|---|",
             f"| TAL-MPPI, on-policy model | {mine['successes']}/{mine['n_trials']} | "
             f"{mine['time_s_mean'] or float('nan'):.1f} | | | | | |"]
    for n, c in out["comparisons"].items():
        r = out["nav_mppi"][n]
        lines.append(f"| {n} | {r['successes']}/{r['n_trials']} | {r['time_s_mean'] or float('nan'):.1f} | "
                     f"{c['both']} | {c['only_a']} | {c['only_b']} | {c['p_value']:.3f} | {c['p_holm']:.3f} |")
    _save(os.path.join(args.out, "test.json"), out)
    from taljax._fs import atomic_file

    with atomic_file(os.path.join(args.out, "test.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    navigate.TrialJournal(os.path.join(args.out, ".test.trials.jsonl"), "").remove()
    print("\n".join(lines))
    return out


def _parser():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bags", nargs="+", required=True, help="the original recordings (folders of bags), aggregated "
                                                              "into every round's data set")
    ap.add_argument("--checkpoint", help="the model to start from (default: the shipped TAL checkpoint)")
    ap.add_argument("--planner", default="tal")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--train-seeds", default="3000:3999", help="training layouts, FIRST:LAST (default 3000:3999)")
    ap.add_argument("--trials", type=int, default=40, help="training trials a round (default 40)")
    ap.add_argument("--val-seeds", default="1:40", help="validation layouts, FIRST:LAST (default 1:40)")
    ap.add_argument("--test-seeds", default=None, help="declared test layouts, FIRST:LAST[,FIRST:LAST] (default: "
                                                       "1000:1039,2000:2199)")
    ap.add_argument("--course", choices=("tricky", "hard"), default="hard")
    ap.add_argument("--time-limit", type=float, default=60.0)
    ap.add_argument("--epochs", type=int, default=6, help="stage-2 epochs a round (default 6)")
    ap.add_argument("--max-steps", type=int, default=None, help="stop each round's training after this many steps")
    ap.add_argument("--lr", type=float, default=5e-4)
    ap.add_argument("--seed", type=int, default=0, help="training seed")
    ap.add_argument("--jobs", type=int, default=None)
    ap.add_argument("--ray", metavar="auto|HOST:PORT")
    ap.add_argument("--out", default="runs/on_policy")
    ap.add_argument("--test", action="store_true", help="no rounds: test the loop's best (see --against)")
    ap.add_argument("--against", help="--test: the tuning.json whose NAV_MPPI runs to pair with")
    ap.add_argument("--test-seed", type=int, default=2000)
    ap.add_argument("--test-trials", type=int, default=200)
    ap.add_argument("--no-progress", action="store_true")
    return ap


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    if args.test and not args.against:
        print("on_policy: error: --test needs --against TUNING_JSON", file=sys.stderr)
        return 2
    return run("on_policy", lambda: test(args) if args.test else loop(args), args.out)


if __name__ == "__main__":
    sys.exit(main())
