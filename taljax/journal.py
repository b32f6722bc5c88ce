"""Finished navigation trials kept as they finish, so that an interrupted run of many
trials (``taljax navigate --json``, ``experiments/navigation.py``) resumes where it stopped."""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import os


def checkpoint_file(path: str | None) -> str | None:
    """A checkpoint file, or a training run's directory's checkpoint."""
    return os.path.join(path, "checkpoint.msgpack") if path and os.path.isdir(path) else path


def run_key(planner: str, cfg, terrain_path=None, checkpoint=None, mppi_kw=None, goal=None, workers: int = 1,
            teacher=None) -> str:
    """What makes a trial of a given seed what it is (the planner, its model's bytes, the
    terrain file's bytes, the trial settings ``cfg``, a :class:`taljax.navigate.TrialConfig`,
    the planner's ``workers``, which round differently, and its ``teacher``: None or
    ``(planner, beta, checkpoint path or None)``, the checkpoint's bytes counted): trials of
    equal keys are interchangeable."""
    def digest(path):
        if not path:
            return None
        with open(path, "rb") as f:
            return hashlib.sha256(f.read()).hexdigest()

    what = {"planner": planner, "cfg": dataclasses.asdict(cfg), "mppi": dict(sorted((mppi_kw or {}).items())),
            "goal": None if goal is None else [float(v) for v in goal], "terrain": digest(terrain_path),
            "checkpoint": digest(checkpoint_file(checkpoint))}
    if workers != 1:    # absent for one: the keys of runs journalled before workers existed hold
        what["workers"] = workers
    if teacher:         # likewise absent without one
        what["teacher"] = [teacher[0], teacher[1], digest(teacher[2])]
    return hashlib.sha256(json.dumps(what, sort_keys=True, default=str).encode()).hexdigest()[:16]


class TrialJournal:
    """The finished trials of a run, one JSON line each (``{"key", "record"}``), appended
    and flushed as each finishes, so that an interrupted run resumes where it stopped.
    Lines of other keys (another run's) are ignored; so is a last line cut short."""

    def __init__(self, path: str, key: str):
        self.path, self.key = path, key

    def load(self) -> dict[int, dict]:
        """``{seed: record}`` of this key's finished trials."""
        done = {}
        try:
            with open(self.path) as f:
                for line in f:
                    try:
                        entry = json.loads(line)
                    except ValueError:
                        continue
                    if isinstance(entry, dict) and entry.get("key") == self.key:
                        done[int(entry["record"]["seed"])] = entry["record"]
        except FileNotFoundError:
            pass
        return done

    def add(self, rec: dict) -> None:
        """Append one finished trial. A write the disk refuses (full, read-only) leaves the
        journal as it was, no line cut short and no empty journal, and raises."""
        os.makedirs(os.path.dirname(os.path.abspath(self.path)), exist_ok=True)
        size = os.path.getsize(self.path) if os.path.exists(self.path) else None
        try:
            with open(self.path, "a") as f:
                f.write(json.dumps({"key": self.key, "record": rec}) + "\n")
                f.flush()
                os.fsync(f.fileno())
        except OSError:
            with contextlib.suppress(OSError):
                if size is None:
                    os.unlink(self.path)
                else:
                    os.truncate(self.path, size)
            raise

    def remove(self) -> None:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self.path)
