"""``taljax`` command line: a thin layer over the library (no logic lives only here).

One module per command group (:mod:`.data`: simulate, bag, dataset; :mod:`.models`: train,
model; :mod:`.drive`: navigate, demo, view; :mod:`.tune`: tune; :mod:`.ros1`: ros1 drive, ros1 sim); each adds
its parsers, with ``func`` the handler, and says what an interrupt leaves behind.

Exit codes: 0 success, 1 runtime failure, 2 bad input (one line on stderr saying why),
130 interrupted.
"""

from __future__ import annotations

import argparse
import errno
import os
import sys

from taljax.cli import _common as c

_GROUPS = ("data", "models", "drive", "tune", "ros1")


def _group(name: str):
    import importlib

    return importlib.import_module(f"taljax.cli.{name}")


def build_parser() -> argparse.ArgumentParser:
    from taljax import __version__

    p = c.Parser(prog="taljax", description="Terrain-Attentive Learning of 6-DoF kinodynamics, and planning with it.")
    p.add_argument("--version", action="version", version=f"taljax {__version__}")
    sub = p.add_subparsers(dest="command", required=True, parser_class=c.Parser)
    for g in _GROUPS:
        _group(g).add_parsers(sub)
    return p


def _run(args) -> int:
    if getattr(args, "compiles_planners", False):
        from taljax import _cache

        _cache.enable()
    return args.func(args)


def _interrupted(command: str | None, args, end: bool = True) -> int:
    from taljax import _interrupt

    if end:
        _interrupt.end()
    what = "nothing written"
    for g in _GROUPS:
        what = _group(g).INTERRUPTED.get(command, what)
    what = what(args) if callable(what) else what     # args None: the interrupt came before parsing ended
    print(f"taljax: interrupted ({_interrupt.received() or 'SIGINT'}); {what}", file=sys.stderr)
    return 130


# A write that the file system refused (full, over quota, read-only, a folder gone or a file
# where one should be): a fact about the machine, not a bug, so one line, not a traceback.
_WRITE_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.ENOENT, errno.ENOTDIR, errno.EFBIG, errno.EIO}


def _write_failed(command: str | None, args, e: OSError) -> int:
    """One line for a refused write: the path, the reason, and what was kept (the same
    account an interrupt gives: outputs are committed only when complete)."""
    what = "nothing written"
    for g in _GROUPS:
        what = _group(g).INTERRUPTED.get(command, what)
    what = what(args) if callable(what) else what
    # A write's OSError names no file (only an open's does): the command's output then.
    path = e.filename or next((v for v in (getattr(args, k, None) for k in ("out", "json", "record"))
                               if isinstance(v, str)), None)
    where = f"cannot write {path}: " if path else ""
    print(f"taljax: error: {where}{e.strerror or e}; {what}", file=sys.stderr)
    return 1


def main(argv=None) -> int:
    try:
        from taljax import _interrupt
    except KeyboardInterrupt:
        # The interpreter's own SIGINT handler, still in place while the handlers' module
        # loads (a signal 0.2 s after start on a loaded machine): the same end as later,
        # but the handlers left as they are (no handling() here to put them back): main
        # called in-process (a test) must not leave SIGINT ignored for everything the
        # process starts after it.
        return _interrupted(_command(argv), None, end=False)
    # First of all, before argparse imports the stages and any of them starts JAX / XLA:
    # from here on SIGINT and SIGTERM end the command with exit 130, whenever they come.
    with _interrupt.handling():
        return _main(argv)


def _command(argv) -> str | None:
    """The command's name, for the message of an interrupt that comes before parsing ends."""
    return next((a for a in (sys.argv[1:] if argv is None else argv) if not a.startswith("-")), None)


def _main(argv) -> int:
    from taljax import _interrupt

    args = None
    command = _command(argv)
    try:
        args = build_parser().parse_args(argv)
        code = _run(args)
        sys.stdout.flush()  # here, where a closed pipe is caught, not at exit
        return code
    except BrokenPipeError:
        # The reader went away (`taljax model info ... | head -1`): stop quietly, as a
        # program killed by SIGPIPE would, without a second error when Python flushes.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    except KeyboardInterrupt:
        return _interrupted(command, args)
    except OSError as e:
        if _interrupt.received() is not None:
            return _interrupted(command, args)
        if e.errno not in _WRITE_ERRNOS:
            raise
        return _write_failed(command, args, e)
    except Exception:
        # An interrupt can surface as another error: numpy's C import, interrupted,
        # reports an ImportError. After a signal, whatever ends the command is that signal.
        if _interrupt.received() is None:
            raise
        return _interrupted(command, args)


def entry() -> None:
    """The ``taljax`` program: :func:`main`, then exit with its code. After an interrupt the
    process ends once the exit handlers ran (outputs are already committed or cleaned up by
    then), without the interpreter's teardown, which can crash while XLA threads that the
    signal cut short are still compiling (seen as a segmentation fault after the message)."""
    code = main()
    if code == 130:
        import atexit

        # The exit handlers (multiprocessing's: semaphores, the resource tracker) still run;
        # what is skipped is the interpreter's own teardown, and JAX's exit handler, which
        # is part of it: it destroys the backend under whatever XLA still runs (exit -11
        # once, after the message, with two test workers loading the cores).
        api = sys.modules.get("jax._src.api")
        if api is not None and hasattr(api, "clean_up"):
            atexit.unregister(api.clean_up)
        atexit._run_exitfuncs()
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(130)
    sys.exit(code)


if __name__ == "__main__":
    entry()
