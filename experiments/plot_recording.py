"""Picture of one recorded bag: terrain and driven path, events, an elevation map, attitude.

    python experiments/plot_recording.py BAG [--out experiments/results/recording.png]

Reads only the bag (ground-truth terrain from ``/taljax/terrain``), so it also shows what
a later stage will see.
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("bag")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "recording.png"))
    ap.add_argument("--map-index", type=int, default=None,
                    help="which elevation map to show (default: the one with most rock in view)")
    args = ap.parse_args(argv)

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from taljax.bag import BagError, read_bag

    try:
        d = read_bag(args.bag)
    except BagError as e:
        print(f"plot_recording: error: {e}", file=sys.stderr)
        return 2
    if d.terrain is None or len(d.odom_t) == 0:
        print(f"plot_recording: error: {args.bag} has no terrain or no odometry (not a taljax simulator bag)",
              file=sys.stderr)
        return 2
    pose = d.odom_pose
    ter = d.terrain
    nx, ny = ter.heights.shape
    x0, y0 = ter.origin
    ext = (x0, x0 + (nx - 1) * ter.resolution, y0, y0 + (ny - 1) * ter.resolution)
    tb = d.metadata.get("terrain_params", {}).get("testbed", [-2, 2, -1, 1])

    fig = plt.figure(figsize=(13, 7.5), constrained_layout=True)
    gs = fig.add_gridspec(2, 3, width_ratios=[2.2, 1, 0.05], height_ratios=[1.35, 1])
    ax = fig.add_subplot(gs[0, 0])
    im = ax.imshow(ter.heights.T, origin="lower", extent=ext, cmap="terrain", vmin=-0.05, vmax=0.65)
    # Segments between resets are drawn separately so jumps are not lines.
    jumps = np.nonzero(np.hypot(*np.diff(pose[:, :2], axis=0).T) > 0.2)[0] + 1
    for seg in np.split(np.arange(len(pose)), jumps):
        sc = ax.scatter(pose[seg, 0], pose[seg, 1], c=np.degrees(np.abs(pose[seg, 3])), s=1.5,
                        cmap="magma", vmin=0, vmax=45)
    marks = {"rollover": ("X", "red"), "stuck": ("s", "orange"), "out_of_bounds": ("^", "cyan")}
    for kind, (m, col) in marks.items():
        pts = np.array([e["pose"][:2] for _, e in d.events if e["event"] == kind]).reshape(-1, 2)
        ax.scatter(pts[:, 0], pts[:, 1], marker=m, color=col, s=45, edgecolor="k", linewidth=0.5,
                   label=f"{kind} ({len(pts)})", zorder=5)
    ax.set_xlim(tb[0] - 1.2, tb[1] + 1.2)
    ax.set_ylim(tb[2] - 0.9, tb[3] + 0.9)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"{os.path.basename(args.bag)}: path coloured by |roll| (deg)")
    ax.legend(loc="upper left", fontsize=8)
    fig.colorbar(im, cax=fig.add_subplot(gs[0, 2]), label="terrain height (m)")
    fig.colorbar(sc, ax=ax, location="bottom", shrink=0.5, pad=0.02, label="|roll| (deg)")

    if args.map_index is None:
        k = int(np.argmax((np.nan_to_num(d.maps, nan=0.0) > 0.1).sum(axis=(1, 2))))
    else:
        k = args.map_index
    axm = fig.add_subplot(gs[0, 1])
    n = d.maps.shape[1]
    half = (n - 1) / 2 * d.map_resolution
    cx, cy = d.map_center[k]
    m = np.ma.masked_invalid(d.maps[k])
    axm.imshow(m.T, origin="lower", extent=(cx - half, cx + half, cy - half, cy + half), cmap="terrain",
               vmin=-0.05, vmax=0.65)
    axm.set_facecolor("0.85")
    j = int(np.searchsorted(d.odom_t, d.map_t[k]))
    j = min(j, len(pose) - 1)
    axm.arrow(pose[j, 0], pose[j, 1], 0.3 * np.cos(pose[j, 5]), 0.3 * np.sin(pose[j, 5]), width=0.03, color="red")
    axm.set_title(f"elevation map at t = {d.map_t[k]:.1f} s\n(grey: not seen, NaN)", fontsize=10)
    axm.set_xlabel("x (m)")
    axm.set_ylabel("y (m)")

    axt = fig.add_subplot(gs[1, :])
    axt.plot(d.odom_t, np.degrees(pose[:, 3]), lw=0.7, label="roll")
    axt.plot(d.odom_t, np.degrees(pose[:, 4]), lw=0.7, label="pitch")
    axt.plot(d.odom_t, 100 * pose[:, 2], lw=0.7, label="z (cm)")
    for t, e in d.events:
        if e["event"] in marks:
            axt.axvline(t, color=marks[e["event"]][1], lw=0.8, alpha=0.7)
    axt.set_ylim(-100, 100)
    axt.set_xlabel("time (s)")
    axt.set_ylabel("deg / cm")
    axt.legend(loc="upper right", fontsize=8, ncol=3)
    axt.set_title("attitude and height; vertical lines: rollover (red), stuck (orange)", fontsize=10)
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
