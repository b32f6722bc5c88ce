"""What a data set's navigation-trial bags say beyond their ticks: each trial's goal, its
outcome and, where a teacher drove beside the robot, the teacher's commands.

A trial bag (``taljax navigate --bags``, :mod:`taljax.trial_outputs`) carries the events
``goal`` (``xy``, world metres) and, last, the outcome (``success``, ``stuck``, ...). A bag
recorded while one planner drove and another was asked on the same observations
(:class:`taljax.planners.Relabel`, DAgger) also carries a ``label`` event (``u``: the
teacher's throttle and steering) at the stamp of every command. The data set's arrays keep
none of this (they are the robot's own streams), so it is read from the source bags, each
checked against the digest the data set recorded for it.
"""

from __future__ import annotations

import dataclasses
import os

import numpy as np

from taljax.bag import BagError, Topics, open_source, read_events
from taljax.dataset.config import TIME_EPS, DatasetError

NOT_OUTCOMES = ("start", "goal", "label")     # a trial bag's events that are not how it ended


@dataclasses.dataclass(frozen=True)
class TrialEvents:
    """One source bag's trial: ``goal [2]`` (m, world), ``outcome`` (None if the bag ended
    without one), ``label_t [L]`` (s, the ticks' clock) and ``label_u [L, 2]`` (the
    teacher's throttle, steering; empty without a teacher); ``outcome_t`` (s, the ticks'
    clock): the outcome's stamp, None without one; ``stuck_window_s`` (s): the stuck
    monitor's window the trial ran with (its ``start`` event's), None in a bag recorded
    before the event carried it."""

    goal: np.ndarray
    outcome: str | None
    label_t: np.ndarray
    label_u: np.ndarray
    outcome_t: float | None = None
    stuck_window_s: float | None = None

    def labels_at(self, t: np.ndarray, timeout_s: float) -> tuple[np.ndarray, np.ndarray]:
        """The label in force at each tick time ``t [N]`` (the last at or before it, at
        most ``timeout_s`` old, as a command is): ``(u [N, 2], has [N] bool)``."""
        if not self.label_t.size:
            return np.zeros((len(t), 2)), np.zeros(len(t), bool)
        j = np.searchsorted(self.label_t, t + TIME_EPS, side="right") - 1
        has = (j >= 0) & (t - self.label_t[np.maximum(j, 0)] <= timeout_s + TIME_EPS)
        return self.label_u[np.maximum(j, 0)], has


def trial_events(ds) -> list[TrialEvents | None]:
    """Per source of data set ``ds`` (a :class:`taljax.dataset.Dataset`), in manifest order:
    its :class:`TrialEvents`, or None for a bag with no ``goal`` event (a recording, a
    robot's log). Raises :class:`DatasetError` when a source bag is gone or is no longer
    the bag the data set was built from."""
    topics = Topics(**ds.manifest["topics"]) if isinstance(ds.manifest.get("topics"), dict) else Topics()
    out = []
    for s in ds.manifest["sources"]:
        path = s["path"]
        if not os.path.exists(path):
            raise DatasetError(f"{path}: a source bag of {ds.path} is gone (its trial events are read from it)")
        try:
            if open_source(path).sha256() != s["sha256"]:
                raise DatasetError(f"{path}: not the bag {ds.path} was built from (its SHA-256 differs); rebuild "
                                   f"the data set")
            events = read_events(path, topics)
        except BagError as e:
            raise DatasetError(str(e)) from None
        goals = [e for _, e in events if e.get("event") == "goal"]
        if not goals:
            out.append(None)
            continue
        ends = [(t, e.get("event")) for t, e in events if e.get("event") not in NOT_OUTCOMES]
        labels = [(t, e["u"]) for t, e in events if e.get("event") == "label"]
        window = [e.get("stuck_window_s") for _, e in events if e.get("event") == "start"]
        window = window[-1] if window and isinstance(window[-1], (int, float)) and window[-1] >= 0 else None
        out.append(TrialEvents(goal=np.asarray(goals[-1]["xy"], float), outcome=ends[-1][1] if ends else None,
                               label_t=np.array([t for t, _ in labels], float).reshape(-1),
                               label_u=np.array([u for _, u in labels], float).reshape(-1, 2),
                               outcome_t=float(ends[-1][0]) if ends else None,
                               stuck_window_s=None if window is None else float(window)))
    return out
