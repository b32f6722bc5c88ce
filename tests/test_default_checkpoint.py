"""The pretrained fast checkpoint shipped in the package: present, small, valid, and better
than the constant-velocity floor, on its own test split and on freshly recorded data."""

import os

import pytest

from taljax import checkpoint as ckpt
from taljax import dataset as D
from taljax import evaluation, record, train
from taljax.models import tal

MAX_BYTES = 10 * 2**20  # the brief's limit for a shipped checkpoint


def test_shipped_checkpoint_is_valid_and_small():
    path = ckpt.default_path()
    assert os.path.isfile(path), "the package ships taljax/checkpoints/tal_fast.msgpack"
    assert os.path.getsize(path) <= MAX_BYTES
    c = ckpt.load_default()
    assert c.config.preset == "fast" and c.meta["stage"] == "kd" and c.train_state is None
    assert tal.param_counts(c.variables)["total"] == 987_945
    assert c.meta["provenance"]["transitions_train"] > 60_000     # the paper + courses presets' data


def test_training_metrics_beat_the_baselines():
    m = ckpt.load_default().meta
    s1, s2 = m["stage1"], m["stage2"]
    assert s1["patch_rmse_m"] < 0.7 * s1["mean_patch_rmse_m"]          # well below the mean patch
    for dof in train.DOFS:
        assert s2["mae"][dof] < s2["mae_constant_velocity"][dof], dof  # every DoF beats the floor


@pytest.fixture(scope="module")
def fresh(tmp_path_factory):
    """Data the checkpoint never saw: new rock layouts and driving (seed 777)."""
    d = tmp_path_factory.mktemp("fresh")
    specs = record.plan("rocks", 1.5, seed=777) + record.plan("planar", 1.0, seed=777)
    record.record(specs, str(d / "bags"), jobs=2, show_progress=False)
    D.build([str(d / "bags")], str(d / "data"), show_progress=False)
    return D.Dataset.load(str(d / "data"))


def test_beats_constant_velocity_on_unseen_data(fresh):
    c = ckpt.load_default()
    ev = evaluation.one_step_mae(c.model, c.variables, fresh.view("all"))
    assert ev["transitions"] > 1000
    for dof in ("x", "y", "yaw"):
        assert ev["mae"][dof] < ev["mae_constant_velocity"][dof], (dof, ev)


# The fold is exact algebra; the two paths differ by float32 round-off in products of
# thousands of terms: poses (metres, radians, order 1) to a few 1e-6.
PATHS_TOL = 1e-5


def test_one_step_from_embeddings_is_the_planner_step(fresh):
    """Stage 2's per-epoch test metric steps unfolded from the run's frozen map embeddings
    (TAL.context); it must predict what the planner's folded embed_map path predicts."""
    import jax.numpy as jnp
    import numpy as np

    c = ckpt.load_default()
    heights = np.asarray(fresh.arrays["map_heights"], np.float32)
    emb = jnp.concatenate([c.model.map_embedding(c.variables, jnp.asarray(heights[k:k + 128]))[0]
                           for k in range(0, len(heights), 128)])
    view = fresh.view("all")
    folded, true = evaluation.one_step(c.model, c.variables, view)
    unfolded, true2 = evaluation.one_step(c.model, c.variables, view, embeddings=emb)
    assert np.array_equal(true, true2) and len(true) > 1000
    assert np.abs(folded - unfolded).max() < PATHS_TOL
    a = evaluation.one_step_mae(c.model, c.variables, view, floor=False)
    b = evaluation.one_step_mae(c.model, c.variables, view, floor=False, embeddings=emb)
    assert all(abs(a["mae"][d] - b["mae"][d]) < 1e-3 * a["mae"][d] for d in train.DOFS)
