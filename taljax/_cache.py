"""JAX's persistent compilation cache for the programs the commands compile.

A plan compiles in 2-5 s on a CPU, every time a process starts (``taljax demo``, each
``taljax navigate`` worker, a robot's planner after a restart). With the cache, the
compiled programs are stored on disk and a later process loads them instead. The
commands enable it (:func:`enable`); the library alone never touches JAX's configuration.

Where: ``$TALJAX_COMPILATION_CACHE`` if set (``off`` disables it), else
``$XDG_CACHE_HOME/taljax/xla`` (``~/.cache/taljax/xla``), created readable by its owner
only: JAX runs what it finds there, so no one else may write to it.
"""

from __future__ import annotations

import os

ENV = "TALJAX_COMPILATION_CACHE"
MIN_COMPILE_S = 0.5    # programs that compile faster are not worth a file


def default_dir() -> str:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "taljax", "xla")


def enable(path: str | None = None) -> str | None:
    """Turn the cache on for this process and the worker processes it starts (through the
    environment, :func:`enable_in_worker`); returns the directory, or None if disabled or
    not writable (the command then simply compiles, as without a cache)."""
    import jax

    path = path or os.environ.get(ENV) or default_dir()
    if path == "off":
        return None
    try:
        os.makedirs(path, mode=0o700, exist_ok=True)
    except OSError:
        return None
    if not os.access(path, os.W_OK):
        return None
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_S)
    os.environ[ENV] = path
    return path


def enable_in_worker() -> str | None:
    """In a worker process: the cache its parent command enabled, if any (a library call
    that started the workers leaves JAX as it is)."""
    path = os.environ.get(ENV)
    return enable(path) if path and path != "off" else None
