"""The paper's prediction-accuracy experiments: one-step error per DoF, error versus
prediction step (open loop), and trajectory pictures, for every model.

    python experiments/prediction_accuracy.py [--data data/paper] [--split test|all]
        [--reference runs/kd_ref] [--out experiments/results]

Models: constant velocity (``cv``), the kinematic Ackermann model (``kinematic``), the
WMVCT model (``wmvct``), the explicit-patch model (``explicit``) and TAL (``tal_fast``,
``tal_reference`` when its checkpoint is given (it is larger than the package may ship), and
``tal_fast_rollout`` when ``--rollout`` names a fast model whose stage 2 was trained on
multi-step rollouts, ``taljax train kd --rollout-steps K``).
Shipped checkpoints are used unless ``--fast``, ``--wmvct``, ``--explicit`` name others.

* One step: every transition of the split from its true state, with the map in force.
  Absolute error per DoF (x, y, z in m; roll, pitch, yaw in rad and deg), mean and std, on
  rock and planar data separately and together; the reduction against WMVCT as in the
  paper (``1 - model / wmvct`` per DoF, averaged over the six DoFs).
* Open loop: from every ``--stride``-th start with ``--horizon`` steps left in its block,
  the recorded controls, the map fixed at the start, the model fed its own predictions.
* Writes ``accuracy.json``, ``accuracy.md``, ``accuracy_one_step.png``,
  ``accuracy_vs_step.png`` and ``accuracy_trajectories.png`` to ``--out``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

HORIZONS = (16, 40, 56, 64)   # the paper's trajectory figure
PLANNER_HORIZON = 20          # MPPI's horizon (issue 6): TAL must beat WMVCT there on every DoF
DEFAULT_OUT = os.path.join(os.path.dirname(__file__), "results")


def _fail(msg: str) -> int:
    print(f"prediction_accuracy: error: {msg}", file=sys.stderr)
    return 2


def load_models(args):
    """``{name: (model, variables, source)}`` in display order."""
    from taljax import checkpoint as ckpt
    from taljax import models

    out = {"cv": (models.ConstantVelocity(), {}, "constant velocity (no parameters)")}
    kin = models.kinematic()
    out["kinematic"] = (kin, kin.init(), "nominal vehicle gains (no training)")
    for name, path, kind in (("wmvct", args.wmvct or ckpt.default_path("wmvct"), "wmvct"),
                             ("explicit", args.explicit or ckpt.default_path("explicit"), "explicit"),
                             ("tal_fast", args.fast or ckpt.default_path("tal_fast"), "tal"),
                             ("tal_reference", args.reference, "tal"),
                             ("tal_fast_rollout", args.rollout, "tal")):
        if path is None:
            continue
        c = ckpt.load(path, model=kind)              # a file or a run directory
        preset = name.split("_")[1] if name.startswith("tal_") else None
        if preset is not None and c.config.preset != preset:
            raise ckpt.CheckpointError(f"{path}: preset {c.config.preset!r} given as a {preset} model")
        out[name] = (c.model, c.variables, os.path.relpath(path))
    return out


def evaluate(ds, split: str, model_set: dict, horizon: int, stride: int, show_progress: bool = True) -> dict:
    """All numbers (and the raw open-loop arrays for the plots)."""
    import jax
    from tqdm import tqdm

    from taljax import evaluation as E

    view = ds.view(split)
    kinds = ds.tick_kind()[np.asarray(ds.arrays["trans_tick"])[view.transitions]]
    starts = view.sequence_starts(horizon)[::stride]
    start_kind = ds.tick_kind()[starts]
    res: dict = {"models": {}, "timing_s": {}}
    raw = {}
    for name, (model, variables, source) in tqdm(model_set.items(), desc="models", disable=not show_progress):
        t0 = time.perf_counter()
        variables = jax.tree_util.tree_map(np.asarray, variables)
        pred, true = E.one_step(model, variables, view)
        err = E.pose_errors(pred, true)
        ol_pred, ol_true = E.open_loop(model, variables, view, starts, horizon)
        ol_err = E.pose_errors(ol_pred, ol_true)                       # [S, H, 6]
        m = {"source": source, "one_step": E.error_stats(err),
             "one_step_by_terrain": {k: E.error_stats(err[kinds == k]) for k in ("rocks", "planar")
                                     if np.any(kinds == k)},
             "multi_step": {"steps": list(range(1, horizon + 1)),
                            **{d: {"mean": ol_err[:, :, i].mean(0).tolist(), "std": ol_err[:, :, i].std(0).tolist(),
                                   "p25": np.percentile(ol_err[:, :, i], 25, axis=0).tolist(),
                                   "p75": np.percentile(ol_err[:, :, i], 75, axis=0).tolist()}
                               for i, d in enumerate(E.DOFS)}},
             "at_step": {str(h): E.error_stats(ol_err[:, h - 1]) for h in sorted({PLANNER_HORIZON, *HORIZONS})
                         if h <= horizon},
             "at_step_by_terrain": {k: {str(h): E.error_stats(ol_err[start_kind == k, h - 1])
                                        for h in sorted({PLANNER_HORIZON, *HORIZONS}) if h <= horizon}
                                    for k in ("rocks", "planar") if np.any(start_kind == k)}}
        res["models"][name] = m
        res["timing_s"][name] = time.perf_counter() - t0
        raw[name] = ol_pred
    raw["true"] = ol_true
    base = res["models"].get("wmvct")
    if base is not None:
        res["reduction_vs_wmvct"] = {n: E.reduction(m["one_step"], base["one_step"]) for n, m in res["models"].items()}
        res["reduction_vs_wmvct_by_terrain"] = {
            k: {n: E.reduction(m["one_step_by_terrain"][k], base["one_step_by_terrain"][k])
                for n, m in res["models"].items()} for k in base["one_step_by_terrain"]}
    res["counts"] = {"transitions": int(len(view)), "by_terrain": {k: int(np.sum(kinds == k)) for k in ("rocks", "planar")},
                     "open_loop_starts": int(len(starts)),
                     "open_loop_by_terrain": {k: int(np.sum(start_kind == k)) for k in ("rocks", "planar")}}
    return res, raw, starts


def checks(res: dict) -> dict:
    """The issue's targets, evaluated (never tuned on): pass/fail with the numbers."""
    from taljax.evaluation import DOFS

    out = {}
    red = res.get("reduction_vs_wmvct", {})
    for name in ("tal_fast", "tal_reference"):
        if name in red:
            out[f"{name}: mean reduction >= 51.1%"] = (red[name]["mean"], red[name]["mean"] >= 0.511)
            out[f"{name}: std reduction >= 62.5%"] = (red[name]["std"], red[name]["std"] >= 0.625)
            at = res["models"][name]["at_step"].get(str(PLANNER_HORIZON))
            wm = res["models"]["wmvct"]["at_step"].get(str(PLANNER_HORIZON))
            if at and wm:
                worse = [d for d in DOFS if at[d]["mean"] >= wm[d]["mean"]]
                out[f"{name}: lower error than wmvct at step {PLANNER_HORIZON} on every DoF"] = (
                    ", ".join(worse) if worse else "all lower", not worse)
    if "tal_fast" in res["models"] and "tal_reference" in res["models"]:
        # Averaged per-DoF ratio, as the paper's reduction: raw means mix metres and radians.
        ratio = np.mean([res["models"]["tal_fast"]["one_step"][d]["mean"] / res["models"]["tal_reference"]["one_step"][d]
                         ["mean"] for d in DOFS])
        out["tal_fast within 10% of tal_reference (avg per-DoF ratio)"] = (float(ratio), bool(ratio <= 1.10))
    return {k: {"value": v, "pass": bool(p)} for k, (v, p) in out.items()}


def _fmt(stats, d):
    s = stats[d]
    if d in ("roll", "pitch", "yaw"):
        return f"{s['mean']:.4f} ± {s['std']:.4f} ({np.degrees(s['mean']):.2f}°)"
    return f"{s['mean'] * 100:.3f} ± {s['std'] * 100:.3f}"


def markdown(res: dict, command: str) -> str:
    from taljax.evaluation import DOFS

    names = list(res["models"])
    lines = ["# Prediction accuracy", "", f"Made by `{command}`.", "",
             f"Data: `{res['data']}` ({res['split']} split): {res['counts']['transitions']} transitions "
             f"({res['counts']['by_terrain']['rocks']} rocks, {res['counts']['by_terrain']['planar']} planar); "
             f"{res['counts']['open_loop_starts']} open-loop starts of {res['horizon']} steps. "
             "Absolute error, mean ± std: x, y, z in cm; roll, pitch, yaw in rad (mean in degrees).", ""]

    def table(title, get):
        lines.extend([f"## {title}", "", "| model | " + " | ".join(DOFS) + " |", "|---" * (len(DOFS) + 1) + "|"])
        for n in names:
            st = get(res["models"][n])
            if st is not None:
                lines.append(f"| {n} | " + " | ".join(_fmt(st, d) for d in DOFS) + " |")
        lines.append("")

    table("One step, all test data", lambda m: m["one_step"])
    for k in ("rocks", "planar"):
        table(f"One step, {k}", lambda m, k=k: m["one_step_by_terrain"].get(k))
    if "reduction_vs_wmvct" in res:
        lines.extend(["## Reduction against WMVCT (per-DoF, averaged over the six DoFs)", "",
                      "| model | mean, all | std, all | mean, rocks | std, rocks | mean, planar | std, planar |",
                      "|---|---|---|---|---|---|---|"])
        for n in names:
            r = res["reduction_vs_wmvct"][n]
            bt = res["reduction_vs_wmvct_by_terrain"]
            cells = [f"{r['mean'] * 100:.1f}%", f"{r['std'] * 100:.1f}%"]
            for k in ("rocks", "planar"):
                cells += [f"{bt[k][n]['mean'] * 100:.1f}%", f"{bt[k][n]['std'] * 100:.1f}%"] if k in bt else ["", ""]
            lines.append(f"| {n} | " + " | ".join(cells) + " |")
        lines.append("")
    for h in sorted(res["models"][names[0]]["at_step"], key=int):
        table(f"Open loop, after {h} steps (all)", lambda m, h=h: m["at_step"].get(h))
    lines.extend(["## Targets (issue 5)", "", "| target | value | pass |", "|---|---|---|"])
    for k, v in res["checks"].items():
        val = v["value"]
        val = f"{val * 100:.1f}%" if isinstance(val, float) and "reduction" in k else (
            f"{val:.3f}" if isinstance(val, float) else val)
        lines.append(f"| {k} | {val} | {'yes' if v['pass'] else 'no'} |")
    lines.append("")
    lines.append("Wall time per model (s): " + ", ".join(f"{n} {t:.1f}" for n, t in res["timing_s"].items()) + ".")
    return "\n".join(lines) + "\n"


COLORS = {"cv": "0.6", "kinematic": "tab:brown", "wmvct": "tab:red", "explicit": "tab:green",
          "tal_fast": "tab:blue", "tal_reference": "tab:purple", "tal_fast_rollout": "tab:cyan"}


def plots(res: dict, raw: dict, starts: np.ndarray, ds, out: str, seed: int) -> list[str]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from taljax.evaluation import DOFS

    names = list(res["models"])
    paths = []
    # One-step error per DoF.
    fig, axes = plt.subplots(1, 6, figsize=(18, 3.6))
    for i, d in enumerate(DOFS):
        ax = axes[i]
        scale = 100 if i < 3 else np.degrees(1)
        for j, n in enumerate(names):
            s = res["models"][n]["one_step"][d]
            ax.bar(j, s["mean"] * scale, yerr=s["std"] * scale, color=COLORS.get(n, "k"), capsize=3)
        ax.set_xticks(range(len(names)), names, rotation=60, fontsize=8)
        ax.set_title(f"{d} ({'cm' if i < 3 else 'deg'})")
    fig.suptitle("One-step absolute error, mean ± std (test split)")
    fig.tight_layout()
    paths.append(os.path.join(out, "accuracy_one_step.png"))
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)
    # Error versus prediction step.
    fig, axes = plt.subplots(2, 3, figsize=(15, 8))
    for i, d in enumerate(DOFS):
        ax = axes.flat[i]
        scale = 100 if i < 3 else np.degrees(1)
        for n in names:
            ms = res["models"][n]["multi_step"]
            k = np.asarray(ms["steps"])
            ax.plot(k, np.asarray(ms[d]["mean"]) * scale, color=COLORS.get(n, "k"), label=n)
            ax.fill_between(k, np.asarray(ms[d]["p25"]) * scale, np.asarray(ms[d]["p75"]) * scale,
                            color=COLORS.get(n, "k"), alpha=0.12)
        for h in HORIZONS:
            ax.axvline(h, color="0.85", lw=0.8, zorder=0)
        ax.set_yscale("log")
        ax.set_xlabel("prediction step (0.1 s)")
        ax.set_title(f"{d} ({'cm' if i < 3 else 'deg'}): mean, 25-75% band")
    axes.flat[0].legend(fontsize=8)
    fig.tight_layout()
    paths.append(os.path.join(out, "accuracy_vs_step.png"))
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)
    # Trajectories over the map at the paper's horizons (rock starts that move >= 0.3 m).
    a = ds.arrays
    true = raw["true"]
    kinds = ds.tick_kind()[starts]
    rng = np.random.default_rng(seed)
    horizon = true.shape[1]
    hs = [h for h in HORIZONS if h <= horizon]
    fig, axes = plt.subplots(1, len(hs), figsize=(4.6 * len(hs), 4.6), squeeze=False)
    L = ds.config.map_length
    for ax, h in zip(axes[0], hs):
        travelled = np.sum(np.linalg.norm(np.diff(true[:, :h, :2], axis=1), axis=-1), axis=1)
        moved = np.linalg.norm(true[:, h - 1, :2] - np.asarray(a["tick_pose"][starts])[:, :2], axis=1)
        cand = np.nonzero((kinds == "rocks") & (travelled >= 0.3) & (moved >= 0.3))[0]
        if len(cand) == 0:
            cand = np.arange(len(starts))
        s = int(rng.choice(cand))
        mi = int(a["tick_map"][starts[s]])
        c = np.asarray(a["map_center"][mi])
        ax.imshow(np.asarray(a["map_heights"][mi]).T, origin="lower", extent=[-L / 2, L / 2, -L / 2, L / 2],
                  cmap="terrain")
        p0 = np.asarray(a["tick_pose"][starts[s]])[:2] - c
        ax.plot(*np.vstack([p0, true[s, :h, :2] - c]).T, "k-", lw=2, label="true")
        for n in ("wmvct", "tal_fast", "tal_reference"):
            if n in raw:
                ax.plot(*np.vstack([p0, raw[n][s, :h, :2] - c]).T, "-", color=COLORS[n], lw=1.6, label=n)
        ax.plot(*p0, "ko")
        ax.set_title(f"{h} steps ({h / 10:.1f} s)")
        ax.set_xlabel("x (m, map frame)")
    axes[0][0].set_ylabel("y (m)")
    axes[0][0].legend(fontsize=8, loc="lower left")
    fig.tight_layout()
    paths.append(os.path.join(out, "accuracy_trajectories.png"))
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)
    return paths


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default="data/paper", help="a data set built by `taljax dataset build`")
    ap.add_argument("--split", default="test", choices=("test", "all"),
                    help="`all` for a data set never used in training")
    ap.add_argument("--fast", help="TAL fast checkpoint (default: the shipped one)")
    ap.add_argument("--reference", help="TAL reference checkpoint or run directory (not shipped: 57 MB)")
    ap.add_argument("--rollout", help="a TAL fast checkpoint or run with a rollout-trained stage 2 (extra row)")
    ap.add_argument("--wmvct", help="WMVCT checkpoint (default: the shipped one)")
    ap.add_argument("--explicit", help="explicit-patch checkpoint (default: the shipped one)")
    ap.add_argument("--horizon", type=int, default=64)
    ap.add_argument("--stride", type=int, default=5, help="use every N-th open-loop start")
    ap.add_argument("--seed", type=int, default=0, help="which starts the trajectory picture shows")
    ap.add_argument("--out", default=DEFAULT_OUT)
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    if args.horizon < 1 or args.stride < 1:
        return _fail("--horizon and --stride must be >= 1")

    from taljax import checkpoint as ckpt
    from taljax.dataset import Dataset, DatasetError

    t0 = time.perf_counter()
    try:
        ds = Dataset.load(args.data)
        model_set = load_models(args)
        for name, (model, _, src) in model_set.items():
            if hasattr(model, "config"):
                ckpt.check_dataset(model.config, ds.manifest)
    except (DatasetError, ckpt.CheckpointError) as e:
        return _fail(str(e))
    if len(ds.view(args.split)) == 0:
        return _fail(f"{args.data}: the {args.split} split has no transitions")
    if len(ds.view(args.split).sequence_starts(args.horizon)) == 0:
        return _fail(f"{args.data}: no {args.horizon}-step sequence in the {args.split} split (try a smaller --horizon)")
    res, raw, starts = evaluate(ds, args.split, model_set, args.horizon, args.stride, not args.no_progress)
    res.update({"data": args.data, "split": args.split, "horizon": args.horizon, "stride": args.stride})
    res["checks"] = checks(res)
    command = "python experiments/prediction_accuracy.py " + " ".join(argv if argv is not None else sys.argv[1:])
    res["command"] = command.strip()
    os.makedirs(args.out, exist_ok=True)
    paths = plots(res, raw, starts, ds, args.out, args.seed)
    res["wall_s"] = time.perf_counter() - t0
    from taljax._fs import atomic_file

    with atomic_file(os.path.join(args.out, "accuracy.json"), "w") as f:
        json.dump(res, f, indent=1)
    with atomic_file(os.path.join(args.out, "accuracy.md"), "w") as f:
        f.write(markdown(res, res["command"]))
    print(markdown(res, res["command"]))
    print(f"wrote accuracy.json, accuracy.md and {len(paths)} plots to {args.out} in {res['wall_s']:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
