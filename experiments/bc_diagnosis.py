"""Why a behaviour-cloning policy stalls: its commands against TAL-MPPI's on the same states.

    python experiments/bc_diagnosis.py --data DATA [DATA ...] --recording RECORDING [RECORDING ...]
        [--checkpoint CK ...] [--out runs/bc_diagnosis]

``DATA``: a data set built from trial bags of the policy driving with TAL-MPPI asked on
every observation (``taljax navigate --planner bc [--checkpoint CK] --teacher tal --bags
DIR``), so each tick holds the policy's command (sent) and the teacher's (a label).
``RECORDING``: the data set the policy learned from (its demonstrations' commands), one
per checkpoint.

For each ``--checkpoint`` (default: the shipped ``bc``) whose trials ``DATA`` holds (bags
named ``bc_SEED``; with several checkpoints, ``--data`` once per checkpoint):

* the commands on the policy's own states: mean and quantiles of throttle and steering,
  the policy's (recomputed from the bag's inputs, equal to those sent) against the
  teacher's, the mean absolute difference, and the share of ticks where the teacher
  drives forward (throttle > 0.3) while the policy does not;
* the throttle distribution of the demonstrations: the targets the policy learned from
  ``RECORDING``'s train split (:func:`taljax.train.batches.bc_demonstrations`, as its
  checkpoint's ``bc_demos`` says);
* which inputs the policy uses: the mean absolute change of each command when one
  feature group (terrain ahead, attitude, last motion, goal) is replaced by its mean over
  the policy's states.

Writes ``diagnosis.json``, ``diagnosis.md`` and ``diagnosis.png`` (throttle histograms).
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _loop import save_png, write_report  # noqa: E402

import numpy as np

GROUPS = {"terrain ahead": None, "attitude": (0, 2), "last motion": (2, 4), "goal": (4, 7)}  # after the terrain
FORWARD = 0.3        # throttle above this drives forward (the navigation planners' floor is 0.35)
QUANTILES = (0.1, 0.5, 0.9)


def _stats(u: np.ndarray) -> dict:
    return {"mean": float(u.mean()), **{f"q{int(q * 100)}": float(np.quantile(u, q)) for q in QUANTILES}}


def group_use(model, variables, features: np.ndarray) -> dict:
    """How much each feature group moves the commands: the mean ``|command - command with
    that group replaced by its mean over these states|`` ``{group: [throttle, steering]}``
    (an ablation: the bins head's command is piecewise constant, so gradients say nothing)."""
    import jax.numpy as jnp

    base = np.asarray(model.apply(variables, jnp.asarray(features)))
    n_look = features.shape[1] - 7
    out = {}
    for name, span in GROUPS.items():
        sl = slice(0, n_look) if span is None else slice(n_look + span[0], n_look + span[1])
        f = features.copy()
        f[:, sl] = features[:, sl].mean(axis=0)
        out[name] = [float(x) for x in np.abs(np.asarray(model.apply(variables, jnp.asarray(f))) - base).mean(axis=0)]
    return out


def diagnose(data: str, recording: str, checkpoint: str | None) -> dict:
    import jax.numpy as jnp

    from taljax import checkpoint as ckpt
    from taljax.dataset import Dataset
    from taljax.dataset.trials import trial_events
    from taljax.train import batches as B

    c = ckpt.load(checkpoint or ckpt.default_path("bc"), model="bc")
    model, variables = c.model, c.variables
    ds = Dataset.load(data)
    events = trial_events(ds)
    if not any(e is not None and e.label_t.size for e in events):
        raise ValueError(f"{data}: no trial bag in it carries teacher labels (navigate --teacher tal --bags)")
    view = ds.view("all")
    ex = B.bc_examples(model, view, "trials", events=events)           # the teacher's labels as targets
    mine = np.asarray(model.apply(variables, jnp.asarray(ex["features"])))
    teach = ex["control"]
    ticks, _, _ = B.bc_demonstrations(model, view, "trials", events)
    sent = np.asarray(ds.arrays["tick_control"])[ticks]
    rec = Dataset.load(recording)
    demos = c.meta.get("train_config", {}).get("bc_demos", "hindsight")
    demo_thr = B.bc_demonstrations(model, rec.train, demos)[2][:, 0]       # the targets it learned
    outcomes = [e.outcome for e in events if e is not None]
    return {
        "checkpoint": os.path.abspath(checkpoint or ckpt.default_path("bc")), "data": os.path.abspath(data),
        "trials": len(outcomes), "outcomes": {o: outcomes.count(o) for o in sorted(set(outcomes))},
        "ticks": int(len(teach)),
        "sent_equals_policy_mae": float(np.abs(sent - mine).mean()),
        "policy": {"throttle": _stats(mine[:, 0]), "steering": _stats(mine[:, 1])},
        "teacher": {"throttle": _stats(teach[:, 0]), "steering": _stats(teach[:, 1])},
        "mae_to_teacher": {"throttle": float(np.abs(mine[:, 0] - teach[:, 0]).mean()),
                           "steering": float(np.abs(mine[:, 1] - teach[:, 1]).mean())},
        "teacher_forward_policy_not": float(np.mean((teach[:, 0] > FORWARD) & (mine[:, 0] <= FORWARD))),
        "demonstrations": {"data": os.path.abspath(recording), "kind": demos, "throttle": _stats(demo_thr),
                           "reverse_share": float(np.mean(demo_thr < 0)),
                           "forward_share": float(np.mean(demo_thr > FORWARD))},
        "input_use": group_use(model, variables, ex["features"]),
        "_hist": {"policy": mine[:, 0].tolist(), "teacher": teach[:, 0].tolist(), "demos": demo_thr.tolist()},
    }


def plot(results: list[dict], path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt


    fig, axes = plt.subplots(1, len(results), figsize=(5 * len(results), 3.2), squeeze=False)
    bins = np.linspace(-1, 1, 41)
    for ax, r in zip(axes[0], results):
        h = r["_hist"]
        ax.hist(h["demos"], bins, density=True, alpha=0.4, color="0.5", label="demonstrations (its targets)")
        ax.hist(h["teacher"], bins, density=True, histtype="step", lw=1.5, color="tab:green",
                label="TAL-MPPI, same states")
        ax.hist(h["policy"], bins, density=True, histtype="step", lw=1.5, color="tab:red", label="policy")
        ax.set_xlabel("throttle")
        ax.set_title(os.path.relpath(r["checkpoint"]), fontsize=8)
        ax.legend(fontsize=7)
    fig.tight_layout()
    save_png(fig, path)


def markdown(results: list[dict], command: str) -> str:
    lines = [f"Made by `{command}`.", "",
             "| policy | trials (outcomes) | throttle policy / teacher (mean; q10-q90) | steering MAE to teacher | "
             "teacher forward, policy not | demos' throttle mean (reverse share) | input use, throttle: "
             + ", ".join(GROUPS) + " |", "|---|---|---|---|---|---|---|"]
    for r in results:
        p, t = r["policy"]["throttle"], r["teacher"]["throttle"]
        use = ", ".join(f"{v[0]:.3f}" for v in r["input_use"].values())
        lines.append(f"| {os.path.relpath(r['checkpoint'])} | {r['trials']} ({r['outcomes']}) | "
                     f"{p['mean']:.2f} ({p['q10']:.2f}-{p['q90']:.2f}) / "
                     f"{t['mean']:.2f} ({t['q10']:.2f}-{t['q90']:.2f}) "
                     f"| {r['mae_to_teacher']['steering']:.2f} | {r['teacher_forward_policy_not']:.0%} | "
                     f"{r['demonstrations']['throttle']['mean']:.2f} ({r['demonstrations']['reverse_share']:.0%}) | "
                     f"{use} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", nargs="+", required=True, help="data set(s) of the policy's trials with labels, one "
                                                             "per --checkpoint")
    ap.add_argument("--recording", nargs="+", required=True, help="the data set each policy learned from, one per "
                                                                  "--checkpoint")
    ap.add_argument("--checkpoint", nargs="*", default=None, help="policies (default: the shipped bc)")
    ap.add_argument("--out", default="runs/bc_diagnosis")
    args = ap.parse_args(argv)
    cks = args.checkpoint or [None]
    if not len(cks) == len(args.data) == len(args.recording):
        print(f"bc_diagnosis: error: {len(args.data)} --data and {len(args.recording)} --recording for {len(cks)} "
              f"checkpoint(s): give one each", file=sys.stderr)
        return 2
    from taljax.dataset import DatasetError
    from taljax.train import TrainError

    try:
        results = [diagnose(d, r, ck) for d, r, ck in zip(args.data, args.recording, cks)]
    except (DatasetError, TrainError, ValueError) as e:
        print(f"bc_diagnosis: error: {e}", file=sys.stderr)
        return 2
    os.makedirs(args.out, exist_ok=True)
    command = "python " + shlex.join(sys.argv)
    plot(results, os.path.join(args.out, "diagnosis.png"))
    for r in results:
        r.pop("_hist")
    write_report(args.out, "diagnosis", {"command": command, "results": results}, markdown(results, command))
    return 0


if __name__ == "__main__":
    sys.exit(main())
