"""Small file-system helpers shared by the stages that write files atomically."""

from __future__ import annotations

import contextlib
import os
import tempfile


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def publish(path: str, directory: bool = False) -> None:
    """Give a file or directory made by ``tempfile`` (0600 / 0700) the permissions a normal
    ``open``/``mkdir`` would have, before it is renamed into place."""
    os.chmod(path, (0o777 if directory else 0o666) & ~_umask())


@contextlib.contextmanager
def atomic_file(path: str, mode: str = "wb"):
    """Open a temporary file beside ``path`` for writing (``mode`` "wb" or "w"); on success it gets normal
    permissions and is renamed to ``path``, on any error it is deleted (``path`` untouched)."""
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix="." + os.path.basename(path) + ".", suffix=".partial", dir=d)
    try:
        with os.fdopen(fd, mode) as f:
            yield f
        publish(tmp)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
