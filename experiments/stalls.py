"""Do the models see the stalls? Where a navigation trial ended stuck, what each model
predicts for the commands the planner sent there.

    python experiments/stalls.py --data DATA [--horizon 20] [--out runs/stalls]

``DATA``: a data set built from trial bags (``taljax navigate --bags``, whose events name
each trial's outcome and its time). A trial ends ``stuck`` after the robot moved less than
the monitor's 5 cm in 5 s, so the robot was stalled over the last 5 s before that event:
every open-loop start there with ``--horizon`` steps left before the event is a *stall
start*; every start in the horizon before that window (the robot still moving, its
rollout ending in the stall) is an *approach start*; every start of a trial that reached
its goal is a *driving start*. A model given a stall start sees the robot standing (its
last increment about 0); only at approach starts must it see the stall in the terrain.
For each start and model: the planar progress over the horizon, true (the recording) and predicted (the
model from the true state, the recorded commands, the map at the start), in metres.

A model that sees a stall predicts little progress at stall starts; one that does not
predicts the progress the commands would give on open ground, and a planner using it keeps
pushing. Writes ``stalls.json``, ``stalls.md`` and ``stalls.png`` (predicted against true
progress) to ``--out``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

MODELS = ("kinematic", "explicit", "tal_fast")
STALL_S = 5.0          # the monitor's stuck window (sim.driver.MonitorConfig.stuck_window_s)
SEES = 0.10            # m: a prediction of more progress than this over the horizon misses the stall


def _trial_events(ds) -> list[dict]:
    """Each trial bag's outcome and its time, by source index."""
    from taljax.bag import read_bag

    out = []
    for i, s in enumerate(ds.manifest["sources"]):
        ev = [(t, e) for t, e in read_bag(s["path"]).events if e["event"] not in ("start", "goal")]
        out.append({"index": i, "outcome": ev[-1][1]["event"] if ev else None, "t": ev[-1][0] if ev else None})
    return out


def starts(ds, events: list[dict], horizon: int, stride: int = 1) -> dict[str, np.ndarray]:
    """``{"stall": ticks, "approach": ticks, "driving": ticks}``: open-loop starts (the ``all``
    view's) in stall windows of stuck trials, in the horizon before them, and in trials that
    reached the goal (``events``: :func:`_trial_events`)."""
    a = ds.arrays
    ok = ds.view("all").sequence_starts(horizon)
    bag, t = np.asarray(a["tick_bag"])[ok], np.asarray(a["tick_time"])[ok]
    stall, approach, driving = [], [], []
    for e in events:
        mine = bag == e["index"]
        if e["outcome"] == "stuck":
            stall.append(ok[mine & (t >= e["t"] - STALL_S) & (t + 0.1 * horizon <= e["t"] + 1e-6)])
            approach.append(ok[mine & (t >= e["t"] - STALL_S - 0.1 * horizon) & (t < e["t"] - STALL_S - 1e-6)])
        elif e["outcome"] == "success":
            driving.append(ok[mine][::stride])
    cat = lambda x: np.concatenate(x).astype(np.int64) if x else np.zeros(0, np.int64)   # noqa: E731
    return {"stall": cat(stall), "approach": cat(approach), "driving": cat(driving)}


def progress(ds, model, variables, ticks: np.ndarray, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """True and predicted planar progress (m) over ``horizon`` steps from each tick."""
    from taljax import evaluation

    pred, true = evaluation.open_loop(model, variables, ds.view("all"), ticks, horizon)
    x0 = np.asarray(ds.arrays["tick_pose"])[ticks, :2]
    return np.linalg.norm(true[:, -1, :2] - x0, axis=1), np.linalg.norm(pred[:, -1, :2] - x0, axis=1)


def run(args) -> dict:
    import importlib.util

    from taljax.dataset import Dataset

    ds = Dataset.load(args.data)
    spec = importlib.util.spec_from_file_location("pa", os.path.join(os.path.dirname(__file__),
                                                                     "prediction_accuracy.py"))
    pa = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(pa)
    models = pa.load_models(argparse.Namespace(wmvct=None, explicit=None, fast=args.fast, reference=None,
                                               rollout=None))
    events = _trial_events(ds)
    st = starts(ds, events, args.horizon, args.stride)
    res = {"command": "python experiments/stalls.py " + " ".join(sys.argv[1:]), "data": args.data,
           "horizon": args.horizon, "stall_window_s": STALL_S, "sees_below_m": SEES,
           "trials": {o: sum(e["outcome"] == o for e in events) for o in ("success", "stuck", "rollover")},
           "starts": {k: int(len(v)) for k, v in st.items()}, "models": {}}
    raw = {}
    for name in MODELS:
        model, variables, src = models[name]
        res["models"][name] = {"source": src}
        for kind, ticks in st.items():
            if len(ticks) == 0:
                continue
            true, pred = progress(ds, model, variables, ticks, args.horizon)
            raw[(name, kind)] = (true, pred)
            res["models"][name][kind] = {"true_m_mean": float(true.mean()), "pred_m_mean": float(pred.mean()),
                                         "pred_over_sees": float((pred > SEES).mean()),
                                         "abs_error_m_mean": float(np.abs(pred - true).mean()),
                                         "correlation": _correlation(true, pred)}
    os.makedirs(args.out, exist_ok=True)
    from taljax._fs import atomic_file

    with atomic_file(os.path.join(args.out, "stalls.json"), "w") as f:
        json.dump(res, f, indent=1)
    with atomic_file(os.path.join(args.out, "stalls.md"), "w") as f:
        f.write(markdown(res))
    _plot(raw, res, os.path.join(args.out, "stalls.png"))
    print(markdown(res))
    return res


def _correlation(true: np.ndarray, pred: np.ndarray) -> float | None:
    """Pearson's r of predicted and true progress over the starts (None: fewer than 2, or
    either constant): does the model rank the starts by how far the robot got?"""
    if len(true) < 2 or np.std(true) == 0 or np.std(pred) == 0:
        return None
    return float(np.corrcoef(true, pred)[0, 1])


def markdown(res: dict) -> str:
    h = res["horizon"]
    lines = ["# Do the models see the stalls?", "", f"Made by `{res['command']}`.", "",
             f"Trials: {res['trials']['success']} reached the goal, {res['trials']['stuck']} stuck, "
             f"{res['trials']['rollover']} rolled over. Starts: {res['starts']['stall']} in the last "
             f"{res['stall_window_s']:g} s before a stuck event, {res['starts'].get('approach', 0)} in the "
             f"{h / 10:g} s before that (approach: moving, the rollout ending in the stall), "
             f"{res['starts']['driving']} in successful trials. r: Pearson's correlation of predicted and true "
             f"progress over the approach starts. "
             f"Planar progress over {h} steps ({h / 10:g} s), metres, mean; 'over {res['sees_below_m']:g} m': the "
             f"share of starts where the model predicts more.", "",
             "| model | stall: true | stall: predicted | stall: over | approach: true | approach: predicted | "
             "approach: r | driving: true | driving: predicted |",
             "|---|---|---|---|---|---|---|---|---|"]
    for name, m in res["models"].items():
        s, ap, d = m.get("stall"), m.get("approach"), m.get("driving")
        cell = lambda x, k: "–" if x is None else f"{x[k]:.3f}"   # noqa: E731
        over = "–" if s is None else f"{100 * s['pred_over_sees']:.0f}%"
        lines.append(f"| {name} | {cell(s, 'true_m_mean')} | {cell(s, 'pred_m_mean')} | {over} | "
                     f"{cell(ap, 'true_m_mean')} | {cell(ap, 'pred_m_mean')} | "
                     f"{'–' if ap is None or ap['correlation'] is None else format(ap['correlation'], '.2f')} | "
                     f"{cell(d, 'true_m_mean')} | {cell(d, 'pred_m_mean')} |")
    return "\n".join(lines) + "\n"


def _plot(raw: dict, res: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from taljax._fs import atomic_file

    fig, axes = plt.subplots(1, len(MODELS), figsize=(3.2 * len(MODELS), 3.2), sharex=True, sharey=True)
    for ax, name in zip(np.atleast_1d(axes), MODELS):
        for kind, color in (("driving", "tab:green"), ("approach", "tab:orange"), ("stall", "tab:red")):
            if (name, kind) in raw:
                true, pred = raw[(name, kind)]
                ax.scatter(true, pred, s=4, alpha=0.4, color=color, label=kind)
        ax.plot([0, 1.2], [0, 1.2], color="0.5", lw=0.8)
        ax.set_title(name, fontsize=9)
        ax.set_xlabel(f"true progress in {res['horizon'] / 10:g} s (m)")
    np.atleast_1d(axes)[0].set_ylabel("predicted (m)")
    np.atleast_1d(axes)[0].legend(fontsize=7)
    fig.tight_layout()
    with atomic_file(path, "wb") as f:
        fig.savefig(f, format="png", dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True, help="a data set of trial bags (taljax navigate --bags)")
    ap.add_argument("--fast", help="TAL fast checkpoint (default: the shipped one)")
    ap.add_argument("--horizon", type=int, default=20)
    ap.add_argument("--stride", type=int, default=5, help="every N-th driving start")
    ap.add_argument("--out", default="runs/stalls")
    args = ap.parse_args(argv)
    if args.horizon < 1 or args.stride < 1:
        print("stalls: error: --horizon and --stride must be >= 1", file=sys.stderr)
        return 2
    from taljax.dataset import DatasetError

    try:
        run(args)
    except DatasetError as e:
        print(f"stalls: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
