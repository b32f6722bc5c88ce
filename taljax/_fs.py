"""Small file-system helpers shared by the stages that write files atomically."""

from __future__ import annotations

import os


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def publish(path: str, directory: bool = False) -> None:
    """Give a file or directory made by ``tempfile`` (0600 / 0700) the permissions a normal
    ``open``/``mkdir`` would have, before it is renamed into place."""
    os.chmod(path, (0o777 if directory else 0o666) & ~_umask())
