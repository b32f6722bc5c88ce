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
def atomic_file(path: str, mode: str = "wb", on_interrupt: bool = False):
    """Open a temporary file beside ``path`` for writing (``mode`` "wb" or "w"); on success it gets normal
    permissions and is renamed to ``path``, on any error it is deleted (``path`` untouched).
    ``on_interrupt``: commit it even after an interrupt arrived (a file that records what
    was kept, as a recording's manifest does), not only when the command goes on."""
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix="." + os.path.basename(path) + ".", suffix=".partial", dir=d)
    try:
        with os.fdopen(fd, mode) as f:
            yield f
        publish(tmp)
        if not on_interrupt:
            _interrupt.check()  # an interrupt that a callback swallowed must not commit the file
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def check_output_file(path: str, overwrite: bool, flag: str, kind: str = "a regular file",
                      is_kind=None) -> None:
    """Before any work: ``path`` can become an output file. Raises ValueError with a
    one-line reason if it is a directory, exists without ``overwrite``, exists and is not
    a regular file of ``kind`` (:func:`check_replaceable`: never a device, FIFO or another
    kind's file, even with ``overwrite``), or cannot be created (its nearest existing
    folder is not writable)."""
    if os.path.isdir(path):
        raise ValueError(f"{flag} {path} is a directory; give a file path")
    if os.path.lexists(path):
        if not overwrite:
            raise ValueError(f"{flag} {path} already exists (use --overwrite to replace it)")
        check_replaceable(path, flag, kind, is_kind)
    check_creatable(path, flag)


def check_creatable(path: str, flag: str) -> None:
    """``path`` (a file or folder, it and its missing parents) can be made: the nearest
    folder above it that exists is a writable folder. Raises ValueError naming it."""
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


# -- one writer per output ----------------------------------------------------------------

class OutputBusy(ValueError):
    """Another process is writing the same output (its advisory lock is held)."""


def lock_path(path: str) -> str:
    """The lock file of output ``path``: ``.<name>.lock`` beside it (a file or a folder)."""
    p = os.path.abspath(os.fspath(path)).rstrip(os.sep) or os.sep
    return os.path.join(os.path.dirname(p), "." + os.path.basename(p) + ".lock")


def _holder(fd: int) -> str:
    try:
        text = os.pread(fd, 64, 0).decode("ascii", "replace").strip()
    except OSError:
        return "unknown"
    return text if text.isdigit() else "unknown"


@contextlib.contextmanager
def exclusive(path: str, flag: str = "output"):
    """Hold the advisory lock of output ``path`` while the block runs: a second writer of the
    same output (another command, another process) is refused with :class:`OutputBusy`
    naming the holder's PID, before it does any work.

    The lock is ``flock`` on :func:`lock_path`, so the kernel releases it when its holder
    dies however it dies: a lock file left by a killed process is taken over as it is.
    The file is removed on release; a waiter that locked a file removed meanwhile locks
    the new one instead (the inode check). Missing parent folders are created, and
    removed again if the block leaves them empty. Where no lock file can be made
    (a file in the way, a read-only disk) the block runs holding nothing: the command
    cannot write that output either, and its own checks say why."""
    import fcntl

    lp = lock_path(path)
    made = []
    d = os.path.dirname(lp)
    while not os.path.isdir(d):
        made.append(d)
        d = os.path.dirname(d)
    fd = -1
    try:
        for m in reversed(made):
            os.mkdir(m)
        while True:
            fd = os.open(lp, os.O_RDWR | os.O_CREAT, 0o666 & ~_umask())
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                pid = _holder(fd)
                os.close(fd)
                fd = -1
                _remove_empty(made)
                raise OutputBusy(f"{flag} {path} is being written by another process (PID {pid}); wait for it "
                                 f"to finish or choose another {flag}") from None
            try:
                same = os.fstat(fd).st_ino == os.stat(lp).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)     # released and removed by its holder while this one waited: again
            fd = -1
    except OSError:
        # No lock file can be made there (a file in the way, no permission, a read-only or
        # full disk): the command cannot write that output either, and its own checks say
        # why in its words. Nothing is held.
        if fd >= 0:
            os.close(fd)
        _remove_empty(made)
        yield
        return
    try:
        with contextlib.suppress(OSError):   # the PID only informs a refused writer: a full disk may refuse it
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        try:
            yield
        finally:
            with contextlib.suppress(OSError):
                os.unlink(lp)     # while locked: a waiter then finds its inode gone and retries
            _remove_empty(made)   # those the output did not go into
    finally:
        if fd >= 0:
            os.close(fd)


def _remove_empty(folders: list[str]) -> None:
    for m in folders:     # deepest first
        with contextlib.suppress(OSError):
            os.rmdir(m)


# -- what an output may be ----------------------------------------------------------------

def _kind_of(mode: int) -> str:
    import stat

    for test, name in ((stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
                       (stat.S_ISFIFO, "a FIFO"), (stat.S_ISSOCK, "a socket"), (stat.S_ISDIR, "a directory")):
        if test(mode):
            return name
    return "not a regular file"


def check_replaceable(path: str, flag: str, kind: str, is_kind=None) -> None:
    """``path`` exists and ``--overwrite`` would replace it: refuse (``ValueError``, one line)
    anything but a regular file (a device, FIFO, socket; a symbolic link is judged by what
    it points to, and replaced itself, not its target), and, with ``is_kind(path)``, a regular
    file that is not of the ``kind`` the command writes."""
    import stat

    try:
        st = os.stat(path)
    except FileNotFoundError:
        return   # a dangling link: replacing the link loses nothing
    if not stat.S_ISREG(st.st_mode):
        raise ValueError(f"{flag} {path} is {_kind_of(st.st_mode)}; --overwrite replaces only {kind}")
    if is_kind is not None and not is_kind(path):
        raise ValueError(f"{flag} {path} is not {kind}; --overwrite replaces only {kind}")


def read_json(path: str, unreadable: str, malformed: str, error: type[Exception] = ValueError):
    """The JSON value in file ``path`` (UTF-8). Raises ``error`` in one line:
    ``"{unreadable} (reason)"`` when the file cannot be read, ``"{malformed} (reason)"``
    when it holds no JSON."""
    import json

    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except OSError as e:
        raise error(f"{unreadable} ({e.strerror or e})") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise error(f"{malformed} ({e})") from None


def is_json_file(path: str) -> bool:
    """Whether ``path`` holds one JSON document (what a ``--json`` output writes)."""
    import json

    try:
        with open(path, "rb") as f:
            json.load(f)
    except (OSError, ValueError):
        return False
    return True


def is_html_file(path: str) -> bool:
    """Whether ``path`` starts as an HTML page does (what a ``--record`` replay writes)."""
    try:
        with open(path, "rb") as f:
            head = f.read(1024).lstrip().lower()
    except OSError:
        return False
    return head.startswith(b"<!doctype html") or head.startswith(b"<html")


def check_distinct(outputs: dict[str, str | None], inputs: dict[str, str | None] = ()) -> None:
    """A command's outputs may be neither one another nor any of its inputs, nor hold an
    input (a folder output), after resolving links and ``..``: raises ``ValueError`` naming
    both flags. ``outputs`` and ``inputs`` map a flag (``"--json"``) to a path or None."""
    outs = [(f, os.path.realpath(os.fspath(p))) for f, p in outputs.items() if p]
    for i, (fa, a) in enumerate(outs):
        for fb, b in outs[i + 1:]:
            if a == b:
                raise ValueError(f"{fa} and {fb} are the same path ({a}); give each output its own")
    for fo, o in outs:
        for fi, p in dict(inputs).items():
            if p and within(p, o):
                what = "is" if os.path.realpath(os.fspath(p)) == o else "holds"
                raise ValueError(f"{fo} {outputs[fo]} {what} the input {fi} {p}; write the output elsewhere")
