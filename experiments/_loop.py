"""What the resumable experiment loops share (``on_policy.py``, ``bc_dagger.py``): their
one-line error, seed ranges, and the JSON record that holds the rule and every round."""

from __future__ import annotations

import json
import os


class LoopError(ValueError):
    """Bad loop input, with the reason (one line)."""


def seeds(text: str, flag: str) -> range:
    """``FIRST:LAST`` (:func:`taljax.tune.parse_seeds`), refused as :class:`LoopError` naming ``flag``."""
    from taljax import tune

    try:
        return tune.parse_seeds(text)
    except tune.TuneError as e:
        raise LoopError(f"{flag}: {e}") from None


def save(path: str, res: dict) -> None:
    """Write the record whole (a reader never sees half of it)."""
    from taljax._fs import atomic_file

    with atomic_file(path, "w") as f:
        json.dump(res, f, indent=1)


def load(path: str, settings: dict, keys: tuple[str, ...], fresh: dict) -> dict:
    """The loop's record in ``path``, or ``fresh`` (with ``settings``) if there is none;
    refused when it was made with other ``settings`` (compared on ``keys``)."""
    if not os.path.exists(path):
        return {**fresh, "settings": settings}
    with open(path) as f:
        res = json.load(f)
    diff = [k for k in keys if res.get("settings", {}).get(k) != settings[k]]
    if diff:
        raise LoopError(f"{path} is a loop of other settings ({', '.join(diff)} differ): give another --out or the "
                        f"same settings")
    return res


def run(name: str, work, out: str) -> int:
    """``work()`` as a script's ``main`` does it: 0 when done; 2 and one line ``NAME: error:
    ...`` for bad input (of the loop or of the stages it runs); 130 on Ctrl-C, saying that
    the finished work in ``out`` is kept."""
    import sys

    from taljax.checkpoint import CheckpointError
    from taljax.dataset import DatasetError
    from taljax.executor import ExecutorError
    from taljax.navigate import NavigationError
    from taljax.train import TrainError

    try:
        work()
    except (LoopError, NavigationError, DatasetError, TrainError, CheckpointError, ExecutorError) as e:
        print(f"{name}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{name}: interrupted: finished work kept in {out}; the same command goes on from there",
              file=sys.stderr)
        return 130
    return 0


def save_png(fig, path: str) -> None:
    """A matplotlib figure laid out, written whole to ``path`` (PNG, 110 dpi) and closed."""
    import matplotlib.pyplot as plt

    from taljax._fs import atomic_file

    fig.tight_layout()
    with atomic_file(path, "wb") as f:
        fig.savefig(f, format="png", dpi=110)
    plt.close(fig)


def write_report(folder: str, stem: str, record: dict, markdown: str) -> None:
    """``folder/STEM.json`` (``record``) and ``folder/STEM.md`` (``markdown``), each written
    whole, the folder made if needed; the markdown printed."""
    from taljax._fs import atomic_file

    os.makedirs(folder, exist_ok=True)
    save(os.path.join(folder, f"{stem}.json"), record)
    with atomic_file(os.path.join(folder, f"{stem}.md"), "w") as f:
        f.write(markdown)
    print(markdown)
