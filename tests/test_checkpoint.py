"""A run's checkpoint: plain arrays read back into the resuming run's structure, array for
array, with what some seeds have not finished and the marked seeds; nothing pickled."""

import io
import zipfile

import jax
import numpy as np
import pytest
from sweep_helpers import TINY

from dsmc.esr import Run
from dsmc.esr.driver import SeedCall
from experiments.sweep.errors import SweepError
from experiments.sweep.files import decode_checkpoint, encode_checkpoint
from experiments.sweep.folder import RunFolder
from experiments.sweep.presets import build_jobs, load_preset


@pytest.fixture(scope="module")
def dqn_run():
    return Run(build_jobs(load_preset(str(TINY)), episodes=200)[0].config)  # replay buffers, PRNG keys


def test_a_checkpoint_comes_back_array_for_array_with_its_pending_calls(dqn_run):
    run = dqn_run
    ckpt = run.checkpoint(run.init(jax.random.key(3)))
    waiting = SeedCall(
        records={"loss": np.array([1.5], np.float32), "goal": np.zeros((1, 100), bool)},
        params=[np.ones((15, 64), np.float32), np.arange(9.0)],
        selections={"frontier_pseudo": np.full((1, 3), 7.0)},
        selection_episode=np.array([100], np.int64),
    )
    ckpt = ckpt.replace(pending=((0, 1, waiting),))
    payload = encode_checkpoint(ckpt, {1: 0})
    with zipfile.ZipFile(io.BytesIO(payload)) as archive:  # an .npz of plain arrays
        assert all(name.endswith(".npy") for name in archive.namelist())
    back, marked = decode_checkpoint(payload, run.all_seeds(run.init(jax.random.key(9))))
    assert marked == {1: 0}
    ours, theirs = jax.tree.leaves(back.seeds), jax.tree.leaves(ckpt.seeds)
    assert len(ours) == len(theirs)
    for got, want in zip(ours, theirs, strict=True):
        if jax.dtypes.issubdtype(want.dtype, jax.dtypes.prng_key):
            got, want = jax.random.key_data(got), jax.random.key_data(want)
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
        assert np.asarray(got).dtype == np.asarray(want).dtype
    ((call, seed, result),) = back.pending
    assert (call, seed) == (0, 1) and sorted(result.records) == ["goal", "loss"]
    np.testing.assert_array_equal(result.params[0], waiting.params[0])
    np.testing.assert_array_equal(result.selections["frontier_pseudo"], waiting.selections["frontier_pseudo"])
    for name in ("seed_ids", "position", "work"):
        np.testing.assert_array_equal(getattr(back, name), getattr(ckpt, name))


def test_an_older_versions_pickled_checkpoint_is_refused_with_the_way_out(tmp_path, dqn_run):
    folder = RunFolder(tmp_path, "run")
    folder.path.mkdir()
    folder.file("checkpoint.pkl").write_bytes(b"dsmc-esr checkpoint\n1 0\n")
    with pytest.raises(SweepError, match=r"older version's checkpoint .*--restart-run run"):
        folder.load_checkpoint(dqn_run.all_seeds(dqn_run.init(jax.random.key(0))))
