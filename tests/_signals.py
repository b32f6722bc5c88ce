"""Starting a command as a terminal would: with SIGINT at its default, even when the test
run itself was started in the background of a non-interactive shell (``cmd &``, nohup),
which leaves SIGINT ignored, as the command would then inherit it."""

from __future__ import annotations

import contextlib
import signal


@contextlib.contextmanager
def sigint_not_ignored():
    """Around starting a command: for the moment of the start this process handles SIGINT
    instead of ignoring it, and exec resets a handled signal to the default: the command
    starts with SIGINT as from a terminal. Not a ``preexec_fn``: that makes subprocess fork
    with Python's fork hooks, where JAX (once this test process has used it) warns
    "os.fork() was called ... JAX is multithreaded"; nor a trampoline process, which would
    shift every moment a signal test picks by its start."""
    if signal.getsignal(signal.SIGINT) is not signal.SIG_IGN:
        yield
        return
    signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
