"""What a navigation trial leaves besides its record: an HTML replay (:mod:`taljax.viewer`)
and a ROS 2 bag of what the robot saw (:mod:`taljax.bag`), composed here so that the
driving code (:mod:`taljax.navigate`) imports neither the view nor the bag writer: it
drives with the log and the callback this module hands it.

A trial's bag has the topics and message types ``taljax simulate`` writes
(:data:`taljax.bag.SIM_TOPICS`): odometry at :data:`taljax.navigate.ODOM_RATE_HZ`, every
elevation map the planner was given, every command it sent, the ground-truth terrain once,
and the trial's events (``start`` with the pose, ``goal`` with its x, y, then one event
named by the outcome: ``success``, ``stuck``, ``rollover``, ``timeout``, ``non_finite`` or
``stopped``, with the reason and the pose at that time; with a teacher, a ``label`` beside
each command: :class:`taljax.planners.Relabel`), so ``taljax dataset build`` reads
driving logs exactly as it reads a recording's. Its metadata (``taljax`` record) holds
``format`` (:data:`FORMAT`), ``trial`` (planner, seed, the data set's terrain ``kind``:
``LEVEL_trials``, the trial's settings and MPPI overrides), ``terrain_params`` and ``topics``.

Files are written under a hidden name and renamed when complete (a trial that fails or is
interrupted leaves none). A trial that ran on another machine (Ray) sends its files' bytes
back in its record (:data:`FILES`); :meth:`TrialOutputs.land` writes them here.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import shutil
import tempfile
from typing import Any

from taljax.journal import checkpoint_file

FORMAT = "taljax-trial-bag/1"     # a trial bag's metadata "format"
FILES = "output_files"            # a remote trial's record: {kind: bytes}, for this process to write
KINDS = {"replays": ".html", "bags": ".mcap"}


def file_name(planner: str, seed: int, kind: str = "replays") -> str:
    """A trial's file under ``--record DIR`` (``replays``: PLANNER_SEED.html) or ``--bags
    DIR`` (``bags``: PLANNER_SEED.mcap)."""
    return f"{planner}_{seed}{KINDS[kind]}"


@dataclasses.dataclass(frozen=True)
class TrialOutputs:
    """The folders a trial's files go to (None: not written). Picklable: it travels with
    each trial to a pool process or a Ray worker."""

    replays: str | None = None
    bags: str | None = None

    def kinds(self) -> dict[str, str]:
        return {k: d for k, d in (("replays", self.replays), ("bags", self.bags)) if d}

    def make_folders(self) -> None:
        """Each folder, made if missing (before the first trial)."""
        for d in self.kinds().values():
            os.makedirs(d, exist_ok=True)

    def paths(self, planner: str, seed: int) -> dict[str, str]:
        """``{kind: path}`` of the files trial ``seed`` writes."""
        return {k: os.path.join(d, file_name(planner, seed, k)) for k, d in self.kinds().items()}

    def run(self, planner, terrain, seed: int, cfg, goal, name: str, remote: bool = False,
            about: dict | None = None) -> dict[str, Any]:
        """Drive one trial (:func:`taljax.navigate.run_trial`) writing its files; returns
        its record. ``remote``: written to a temporary folder and returned as bytes in the
        record (:data:`FILES`) instead. ``about``: more of the trial's settings for the bag's
        metadata (the MPPI overrides, the checkpoint and terrain file: paths or
        :class:`taljax.executor.FileBlob` s, named by their file names)."""
        from taljax import navigate

        tmp = tempfile.mkdtemp(prefix="taljax-trial-") if remote else None
        paths = {k: os.path.join(tmp, os.path.basename(p)) if tmp else p for k, p in self.paths(name, seed).items()}
        try:
            with contextlib.ExitStack() as stack:
                log = None
                if "bags" in paths:
                    log = stack.enter_context(_bag_writer(paths["bags"], terrain, seed, cfg, name, about))
                    log.terrain(0.0, terrain)                   # the ground truth, once, first
                if "replays" in paths:
                    from taljax.viewer import record_trial   # the view only when a replay is asked for

                    rec = record_trial(planner, terrain, seed, cfg, paths["replays"], goal, log=log)
                else:
                    rec = navigate.run_trial(planner, terrain, seed, cfg, goal, log=log)
            if tmp:
                rec[FILES] = {}
                for k, p in paths.items():
                    with open(p, "rb") as f:
                        rec[FILES][k] = f.read()
            return rec
        finally:
            if tmp:
                shutil.rmtree(tmp, ignore_errors=True)

    def land(self, rec: dict, name: str) -> None:
        """Write the files a remote trial sent back in ``rec`` (removed from it)."""
        from taljax._fs import atomic_file

        files = rec.pop(FILES, None) or {}
        for k, path in self.paths(name, rec["seed"]).items():
            if k in files:
                with atomic_file(path, "wb") as f:
                    f.write(files[k])


def _file_name(f, path) -> str | None:
    """An input's file name, from its path (``path(f)``) or a :class:`taljax.executor.FileBlob`."""
    from taljax import executor

    return f.name if isinstance(f, executor.FileBlob) else f and os.path.basename(path(f))


def _bag_writer(path: str, terrain, seed: int, cfg, name: str, about: dict | None):
    """A :class:`taljax.bag.BagWriter` for one trial (to enter), its metadata set."""
    from taljax import navigate
    from taljax.bag import SIM_TOPICS, BagWriter

    about = dict(about or {})
    for k in ("checkpoint", "terrain"):      # by file name: the same from a pool process or a Ray worker
        about[k] = _file_name(about.get(k), checkpoint_file if k == "checkpoint" else str)
    meta = {"format": FORMAT, "topics": dataclasses.asdict(SIM_TOPICS), "terrain_params": terrain.params,
            "trial": {"planner": name, "seed": int(seed), "odom_rate_hz": navigate.ODOM_RATE_HZ,
                      # The data set's terrain kind: a kind of its own, so that adding trial bags
                      # to a recording's leaves the recording's split as it was (the split is
                      # drawn per kind; trials of kind "hard" moved the recorded hard blocks).
                      "kind": f"{'terrain_file' if about.get('terrain') else cfg.level}_trials",
                      "config": dataclasses.asdict(cfg), **about}}
    return BagWriter(path, SIM_TOPICS, metadata=meta)
