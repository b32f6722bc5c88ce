"""Shared fixtures: one small recording and data set for every test that trains or evaluates,
and one persistent compilation cache for the JAX processes the tests start."""

import os

import pytest

from taljax import dataset as D
from taljax import record

# JAX's own settings (read from the environment when a process imports jax): the
# directory of its persistent compilation cache, and the shortest compile worth a file.
XLA_CACHE_ENV = ("JAX_COMPILATION_CACHE_DIR", "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS")


@pytest.fixture(scope="session", autouse=True)
def subprocess_compilation_cache(tmp_path_factory):
    """Every JAX process a test starts (a training run, the distributed workers, a CLI)
    shares one compilation cache, new for each test session: a TAL model's initialisation
    (one program, ~10 s to compile) and its training step are the same in every process
    that trains the model. Zero seconds: op-by-op compiles take 0.2 s each. This process's JAX is imported first, so
    it keeps its configuration; test_cache, which counts JAX's cache events, removes these."""
    import jax  # noqa: F401  (read its configuration before the variables below exist)

    saved = {k: os.environ.get(k) for k in XLA_CACHE_ENV}
    os.environ.update(dict(zip(XLA_CACHE_ENV, (str(tmp_path_factory.mktemp("xla")), "0"))))
    yield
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
