"""What a test compares files by, and the small real file system the full-disk cases write to."""

from __future__ import annotations

import contextlib
import os
import shutil
import subprocess

import pytest


def tree(d) -> dict[str, bytes]:
    """``{relative path: bytes}`` of every file under ``d``, hidden ones too (what must
    survive byte for byte)."""
    out = {}
    for root, _dirs, files in os.walk(d):
        for f in files:
            p = os.path.join(root, f)
            with open(p, "rb") as fh:
                out[os.path.relpath(p, d)] = fh.read()
    return out


@contextlib.contextmanager
def mounted_tmpfs(d, size: str):
    """A tmpfs of ``size`` (mount's syntax: "2m") mounted on the folder ``d`` for the block:
    a real file system that fills up. ``mount`` needs root (as here and in CI); the test is
    skipped, with the reason, where it is not permitted."""
    if shutil.which("mount") is None:
        pytest.skip("no mount command: the full-disk cases need a small tmpfs")
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(d)], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"mounting a tmpfs is not permitted here ({r.stderr.strip()[:80]}): the full-disk cases need one")
    try:
        yield d
    finally:
        subprocess.run(["umount", "-l", str(d)], capture_output=True)
