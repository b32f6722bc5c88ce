"""Small file-system helpers shared by the stages that write files atomically."""

from __future__ import annotations

import contextlib
import os
import tempfile

from taljax import _interrupt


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
        _interrupt.check()  # an interrupt that a callback swallowed must not commit the file
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def check_output_file(path: str, overwrite: bool, flag: str) -> None:
    """Before any work: ``path`` can become an output file. Raises ValueError with a
    one-line reason if it is a directory, exists without ``overwrite``, or cannot be
    created (its nearest existing folder is not writable)."""
    if os.path.isdir(path):
        raise ValueError(f"{flag} {path} is a directory; give a file path")
    if os.path.exists(path) and not overwrite:
        raise ValueError(f"{flag} {path} already exists (use --overwrite to replace it)")
    d = os.path.dirname(os.path.abspath(path))
    while not os.path.exists(d):
        d = os.path.dirname(d)
    if not os.path.isdir(d):
        raise ValueError(f"{flag} {path}: {d} is not a directory")
    if not os.access(d, os.W_OK | os.X_OK):
        raise ValueError(f"{flag} {path}: {d} is not writable")


def within(path, root) -> bool:
    """Whether ``path`` is ``root`` or lies under it, on real paths (links and ``..``
    resolved): the test of an output that would hold, or be, one of a command's inputs."""
    p, r = os.path.realpath(os.fspath(path)), os.path.realpath(os.fspath(root))
    return p == r or os.path.commonpath([p, r]) == r
