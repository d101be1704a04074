"""Goal episodes per seed from a finished run's call files."""

import dataclasses
import json
import shutil

import numpy as np

from experiments import goal_episodes
from experiments.sweep.folder import RunFolder
from racetrack_jax import CRASHED, GOAL_REACHED, load_track


def _with_outcomes(folder: RunFolder, outcome: np.ndarray, region: np.ndarray) -> None:
    """Rewrite the run's call files with per-episode outcomes and regions [S, episodes]."""
    done = 0
    for i in range(folder.n_calls):
        call = folder.read_call(i)
        blocks, seeds, block = np.asarray(call.records["outcome"]).shape
        part = slice(done, done + blocks * block)
        outcome_i, region_i = (
            x[:, part].reshape(seeds, blocks, block).transpose(1, 0, 2) for x in (outcome, region)
        )
        records = dict(call.records, outcome=outcome_i, region=region_i)
        folder.write_call(i, dataclasses.replace(call, records=records))
        done += blocks * block


def test_goal_episodes_count_the_records_and_refuse_an_unfinished_run(tmp_path, capsys, finished_tiny_run):
    source = finished_tiny_run.folder
    run = RunFolder(tmp_path / "runs", source.name)
    shutil.copytree(source, run.path)
    n_orig = len(finished_tiny_run.job.config.original_cells(load_track("barto-small")))
    outcome = np.full((2, 200), CRASHED)
    region = np.zeros((2, 200), np.int64)
    outcome[0, [36, 90, 150]] = GOAL_REACHED  # seed 0: episodes 37 (from a pseudo state), 91, 151
    region[0, 36] = n_orig
    _with_outcomes(run, outcome, region)

    assert goal_episodes.main([str(run.path), "--json-dir", str(tmp_path / "goals")]) == 0
    record = json.loads((tmp_path / "goals" / f"{run.slug}.json").read_text())
    assert record["seeds"] == [0, 1] and record["episodes"] == 200
    assert record["goal"] == [3, 0] and record["goal_from_start"] == [2, 0]
    assert record["first_goal"] == [37, None] and record["first_goal_from_start"] == [91, None]
    assert "goal episodes [3, 0]" in capsys.readouterr().out
    tenths = record["tenths"]  # 20 episodes each: goals at 37, 91, 151 fall in tenths 1, 4, 7
    assert tenths["goal"] == [[0.05 * (t in (1, 4, 7)) for t in range(10)], [0.0] * 10]
    assert tenths["crash"] == [[1 - 0.05 * (t in (1, 4, 7)) for t in range(10)], [1.0] * 10]
    assert tenths["step_cap"] == tenths["beyond_bound"] == [[0.0] * 10] * 2
    length = goal_episodes.episode_tables(run, "length")["length"]
    assert tenths["mean_length"][1][9] == round(float(length[1, 180:].mean()), 4) > 0

    sorted(run.path.glob("call-*.npz"))[-1].unlink()
    assert goal_episodes.main([str(run.path)]) == 2
    assert "run it to the end first" in capsys.readouterr().err
    assert goal_episodes.main([str(tmp_path / "nothing")]) == 2
