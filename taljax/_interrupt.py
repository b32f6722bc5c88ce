"""Interrupts that always end a command: SIGINT and SIGTERM become ``KeyboardInterrupt``,
delivered again if a callback swallows it.

Python raises ``KeyboardInterrupt`` wherever the main thread happens to be. When that is
inside a garbage-collector callback (JAX registers one, ``_xla_gc_callback``), a weakref
callback or a ``__del__``, the exception cannot propagate: the interpreter reports it as
"Exception ignored in ..." (``sys.unraisablehook``) and the program runs on, to exit 0,
replacing the output it was asked to leave alone. :func:`handling` routes those reports
back: a swallowed interrupt is raised again a moment later, from the code that called
the callback, and :func:`check` lets a command ask, before it commits an output, whether
an interrupt arrived that has not ended it yet.

A signal while a C extension initialises its module is held until that is done: an
exception raised there (into jaxlib's nanobind, say) aborts or crashes the interpreter
instead of propagating.

A second signal within :data:`GRACE_S` of the first is ignored, so that the first one's
cleanup (terminating worker pools, removing temporary files) is not cut short by an
impatient second Ctrl-C; after that a signal interrupts again (a cleanup that hangs can
still be stopped).
"""

from __future__ import annotations

import contextlib
import signal
import sys
import threading
import time

GRACE_S = 2.0          # s after the first signal during which further ones are ignored
REDELIVER_S = 0.02     # s: long enough for the swallowing callback to have returned

_state = {"signal": None, "at": 0.0, "redeliver": False, "ended": False}


def _in_extension_init(frame) -> bool:
    """Whether Python code runs on behalf of a C extension's module initialisation: some
    frame on the stack was called (through C) by the import machinery's
    ``_call_with_frames_removed`` and is not a module body (a pure-Python module's body,
    which ``exec`` runs there, may be interrupted like any code)."""
    while frame is not None:
        back = frame.f_back
        if (back is not None and back.f_code.co_name == "_call_with_frames_removed"
                and back.f_code.co_filename.startswith("<frozen importlib") and frame.f_code.co_name != "<module>"):
            return True
        frame = back
    return False


def _handler(signum, frame):
    if _state["signal"] is not None and not _state["redeliver"] and time.monotonic() - _state["at"] < GRACE_S:
        return
    if _state["signal"] is None:
        _state["signal"], _state["at"] = signum, time.monotonic()
    _state["redeliver"] = False
    if _in_extension_init(frame):
        # An exception inside a C extension's module initialisation (jaxlib's nanobind,
        # OpenCV, MuJoCo) aborts or crashes the interpreter: raise once the import is done.
        threading.Timer(REDELIVER_S, _redeliver).start()
        return
    raise KeyboardInterrupt


def _redeliver():
    if _state["ended"]:
        return
    _state["redeliver"] = True
    signal.pthread_kill(threading.main_thread().ident, signal.SIGINT)


def _unraisable(previous):
    def hook(unraisable):
        if unraisable.exc_type is not None and issubclass(unraisable.exc_type, KeyboardInterrupt):
            # Raise it again once the callback that swallowed it has returned (a timer
            # thread: a signal sent from inside this hook would be handled inside it).
            threading.Timer(REDELIVER_S, _redeliver).start()
            return
        previous(unraisable)

    return hook


@contextlib.contextmanager
def handling():
    """Install the handlers for the duration of a command (in the main thread, before JAX
    or XLA start), and put back what was there after it: a command run in-process (a test,
    a notebook) leaves its caller's handlers as they were. A SIGINT that the process
    inherited as ignored (``nohup``, ``cmd &`` in a script) stays ignored."""
    previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    hook = sys.unraisablehook
    _state.update(signal=None, at=0.0, redeliver=False, ended=False)
    if previous[signal.SIGINT] is not signal.SIG_IGN:
        signal.signal(signal.SIGINT, _handler)
    signal.signal(signal.SIGTERM, _handler)
    sys.unraisablehook = _unraisable(hook)
    try:
        yield
    finally:
        # A redelivery still pending must find nothing to do.
        _state.update(signal=None, at=0.0, redeliver=False, ended=True)
        for s, h in previous.items():
            signal.signal(s, h if h is not None else signal.SIG_DFL)
        sys.unraisablehook = hook


def received() -> str | None:
    """Name of the first signal received (``"SIGINT"``, ``"SIGTERM"``), or None."""
    return None if _state["signal"] is None else signal.Signals(_state["signal"]).name


def check() -> None:
    """Raise ``KeyboardInterrupt`` if a signal arrived that has not ended the command yet
    (call it right before committing an output: renaming a finished file into place)."""
    if _state["signal"] is not None:
        raise KeyboardInterrupt


def acknowledge() -> None:
    """The interrupt was the expected way to end a wait (a viewer serving until Ctrl-C):
    forget it, so that what follows (writing the episode's record) goes ahead."""
    _state.update(signal=None, at=0.0, redeliver=False)


def end() -> None:
    """The command is ending on the interrupt (its message printed): further signals, and
    a redelivery still pending, must not turn the exit into a traceback or a death by
    SIGINT."""
    _state["ended"] = True
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_IGN)
