"""The experiment scripts (``experiments/*.py``: scripts, not a package) as modules."""

from __future__ import annotations

import importlib.util
import pathlib

EXPERIMENTS = pathlib.Path(__file__).resolve().parents[1] / "experiments"


def load(name: str):
    """``experiments/NAME.py`` imported as a fresh module (its ``main(argv)`` and helpers)."""
    spec = importlib.util.spec_from_file_location(f"{name}_experiment", EXPERIMENTS / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod
