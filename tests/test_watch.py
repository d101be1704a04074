"""Loading a finished run's best policy and watching it drive (``experiments.watch``)."""

import shutil

import jax
import numpy as np
import pytest

from dsmc.esr import Run, seed_policy, stored_policy
from experiments import watch
from experiments.sweep.folder import RunFolder
from racetrack_jax import OUTCOME_NAMES


def test_the_kept_policy_is_the_best_snapshot_and_plays_episodes(tmp_path, finished_tiny_run, capsys):
    folder = finished_tiny_run.folder
    row = finished_tiny_run.summary["row"]
    run, policy, snapshot = watch.load_policy(folder)
    assert snapshot == {"seed": row["best_seed"], "episode": row["best_episode"]}
    # the same actions as the snapshot the call file of that episode holds
    plan = Run(finished_tiny_run.job.config).plan()
    call = next(i for i, c in enumerate(plan) if c.end == snapshot["episode"] and c.snapshot)
    stored = RunFolder(folder.parent, folder.name).read_call(call)
    template = seed_policy(run.learner, run.init(jax.random.key(0)).loop.learner, 0)
    reference = stored_policy(template, stored.params, snapshot["seed"])
    free = np.asarray(run.env.track.free_cells)
    vel = np.random.default_rng(0).integers(-2, 3, free.shape)
    obs = run.env.observation(free, vel)
    np.testing.assert_array_equal(np.asarray(policy(obs)), np.asarray(reference(obs)))

    params = run.env_params.replace(random_start=False)
    starts = np.repeat(run.env.track.start_cells[:1], 4, 0)
    episodes = watch.play(run.env, params, policy, starts, jax.random.key(3))
    assert episodes["path"].shape == (4, params.max_steps + 1, 2)
    np.testing.assert_array_equal(episodes["path"][:, 0], starts)
    assert set(episodes["outcome"]) <= set(OUTCOME_NAMES[1:]) and (episodes["steps"] >= 1).all()
    again = watch.play(run.env, params, policy, starts, jax.random.key(3))
    np.testing.assert_array_equal(again["path"], episodes["path"])  # the key decides the noise

    png = tmp_path / "watch.png"
    assert watch.main([str(folder), "--episodes", "3", "--png", str(png)]) == 0
    out = capsys.readouterr().out
    assert f"seed {snapshot['seed']} at episode {snapshot['episode']}" in out
    assert out.count("episode ") >= 4 and png.stat().st_size > 0


@pytest.mark.parametrize(
    "args, message",
    [
        (["--episodes", "0"], "--episodes must lie in 1..1000"),
        (["--start", "0,0"], "--start 0,0: start position on a wall cell"),
        (["--start", "9999,1"], "--start 9999,1: start position off the"),
        (["--png", "x.txt"], "name a .png or .pdf file"),
    ],
)
def test_watch_refuses_bad_input_with_one_line(finished_tiny_run, capsys, args, message):
    assert watch.main([str(finished_tiny_run.folder), *args]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and message in err and "Traceback" not in err


def test_watch_refuses_a_folder_without_a_policy_that_fits(tmp_path, finished_tiny_run, capsys):
    assert watch.main([str(tmp_path)]) == 2
    assert "has no config.json: not a run folder" in capsys.readouterr().err
    copy = tmp_path / finished_tiny_run.folder.name
    shutil.copytree(finished_tiny_run.folder, copy)
    data = dict(np.load(copy / "policy.npz"))
    data["leaf_000"] = data["leaf_000"][:1]
    np.savez(copy / "policy.npz", **data)
    assert watch.main([str(copy)]) == 2
    assert "does not fit this run's network" in capsys.readouterr().err
    (copy / "policy.npz").unlink()
    assert watch.main([str(copy)]) == 2
    assert "policy.npz does not exist" in capsys.readouterr().err
