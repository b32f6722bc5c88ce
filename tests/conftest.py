"""Shared fixtures: one small recording and data set for every test that trains or evaluates,
and one persistent compilation cache for the test workers and the JAX processes they start."""

import os
import signal

import pytest

from taljax import dataset as D
from taljax import record

# JAX's own settings (read from the environment when a process imports jax): the
# directory of its persistent compilation cache, and the shortest compile worth a file.
XLA_CACHE_ENV = ("JAX_COMPILATION_CACHE_DIR", "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS")


# A shell runs a background command (``bash .ci/run &`` in a script) with SIGINT ignored, and
# an ignored signal stays ignored in every process started after it: the tests that send a
# Ctrl-C (to a command in this process or to a node they started) would wait for nothing.
# The test processes take the default back; the commands they start then inherit it.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)


@pytest.fixture(autouse=True)
def _signal_handlers_as_found():
    """Each test leaves SIGINT and SIGTERM as it found them: a handler one left behind
    (SIG_IGN from a command's interrupt path run in-process) is inherited by every process
    this worker starts after it, and a later test's Ctrl-C to a node would go unheard."""
    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    yield
    for s, h in before.items():
        if signal.getsignal(s) is not h and h is not None:
            signal.signal(s, h)


# The test files that take longest (30-70 s each with two workers), first: each file runs
# on one worker (pyproject's --dist loadfile), so a long one collected last would keep one
# worker busy alone at the end. The rest keep their (alphabetical) order.
SLOW_FIRST = ("test_viewer.py", "test_distributed.py", "test_train.py", "test_ros1.py", "test_baselines.py",
              "test_record.py", "test_dataset.py", "test_interrupts.py", "test_cluster.py")


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(SLOW_FIRST)}
    items.sort(key=lambda it: rank.get(it.path.name, len(SLOW_FIRST)))   # stable: a file stays together


# The shortest compile this test process writes to the shared cache: the programs other
# processes compile again (a TAL model's initialisation, ~10 s; training steps; planners,
# 1-3 s), not the op-by-op compiles of eager code (~0.1 s each), whose writes would cost
# more than they save.
MAIN_MIN_COMPILE_S = 1.0


@pytest.fixture(scope="session", autouse=True)
def shared_compilation_cache(tmp_path_factory):
    """One persistent compilation cache, new for each test session, shared by both test
    workers and every JAX process a test starts (a training run, the distributed workers,
    a CLI): a TAL model's initialisation and its training step are the same programs in
    every process that trains the model. Subprocesses write every compile (zero seconds:
    op-by-op compiles take 0.2 s each in a fresh process); test_cache, which counts JAX's
    cache events, removes these variables for its own."""
    import jax
    from jax._src import compilation_cache   # the decision to use a cache is taken once per process

    base = tmp_path_factory.getbasetemp()
    d = (base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base) / "xla"
    d.mkdir(exist_ok=True)
    saved = {k: os.environ.get(k) for k in XLA_CACHE_ENV}
    os.environ.update(dict(zip(XLA_CACHE_ENV, (str(d), "0"))))
    before = (jax.config.jax_compilation_cache_dir, jax.config.jax_persistent_cache_min_compile_time_secs)
    jax.config.update("jax_compilation_cache_dir", str(d))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MAIN_MIN_COMPILE_S)
    compilation_cache.reset_cache()
    yield
    jax.config.update("jax_compilation_cache_dir", before[0])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", before[1])
    compilation_cache.reset_cache()
    for k, v in saved.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


@pytest.fixture(scope="session")
def small_data(tmp_path_factory):
    """1 min on rocks + 1 min planar, 10 s blocks: ``DIR/bags`` and ``DIR/data``."""
    d = tmp_path_factory.mktemp("small")
    specs = record.plan("rocks", 1.0, seed=21) + record.plan("planar", 1.0, seed=21)
    record.record(specs, str(d / "bags"), jobs=2, show_progress=False)
    D.build([str(d / "bags")], str(d / "data"), cfg=D.DatasetConfig(block_s=10.0), show_progress=False)
    return d
