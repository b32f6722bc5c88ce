"""Shared fixtures: one small recording and data set for every test that trains or evaluates."""

import pytest

from taljax import dataset as D
from taljax import record


@pytest.fixture(scope="session")
def small_data(tmp_path_factory):
    """1 min on rocks + 1 min planar, 10 s blocks: ``DIR/bags`` and ``DIR/data``."""
    d = tmp_path_factory.mktemp("small")
    specs = record.plan("rocks", 1.0, seed=21) + record.plan("planar", 1.0, seed=21)
    record.record(specs, str(d / "bags"), jobs=2, show_progress=False)
    D.build([str(d / "bags")], str(d / "data"), cfg=D.DatasetConfig(block_s=10.0), show_progress=False)
    return d
