"""PPO's greedy policy against its sampled one, and its critic against the returns' bound,
on a finished tiny PPO run."""

import json
from pathlib import Path

import numpy as np
import pytest

from experiments import ppo_diagnosis
from experiments.sweep.presets import build_jobs, load_preset
from experiments.sweep.runner import run_job
from racetrack_jax import EnvParams

TINY = Path(__file__).parent / "data" / "tiny.toml"


def test_return_bound_counts_terminal_rewards_and_the_steps():
    assert ppo_diagnosis.return_bound(EnvParams()) == 100.0
    assert ppo_diagnosis.return_bound(EnvParams(step_reward=-1.0, max_steps=50)) == 150.0
    assert ppo_diagnosis.return_bound(EnvParams(penalize_standing_still=True, max_steps=10)) == 120.0


@pytest.mark.slow
def test_a_ppo_run_is_diagnosed_from_its_calls(tmp_path, capsys, finished_tiny_run):
    preset = tmp_path / "ppo.toml"
    preset.write_text(
        TINY.read_text().split("[[agents]]")[0]
        + '[[agents]]\nname = "PPO"\nlearner = "ppo"\nmethod = "none"\n'
    )
    job = build_jobs(load_preset(str(preset)), episodes=200)[0]
    summary = run_job(job, tmp_path / "out")
    folder = tmp_path / "out" / job.slug
    out = tmp_path / "d.json"
    assert ppo_diagnosis.main([str(folder), "--json", str(out)]) == 0
    record = json.loads(out.read_text())
    assert record["run"] == job.slug and "max |V|" in capsys.readouterr().out
    assert [s["seed"] for s in record["seeds"]] == [0, 1] and record["episodes"] == [100, 200]
    # the greedy policy is the one the final evaluation scored: the same best per seed
    best = [s["greedy"]["best_initial_grp"] for s in record["seeds"]]
    assert best == pytest.approx(list(summary["best_by_seed"].values()), abs=1e-6)
    sampled = np.asarray(record["sampled_initial"])
    assert ((sampled >= 0) & (sampled <= 1)).all()
    assert not np.allclose(sampled, record["greedy_initial"])  # a near-uniform actor samples another chain
    entropy = np.asarray(record["start_entropy"])  # nats at the start cells: 0 .. ln 9
    assert entropy.shape == (2, 2) and ((entropy >= 0) & (entropy <= np.log(9) + 1e-5)).all()
    assert entropy.max() > 1.0  # 200 episodes leave the actor far from deterministic
    # the critic's largest |V| is the calls' own record
    q = np.asarray(record["q_abs_max"])
    assert q.shape == (2, len(record["call_end"])) and (q > 0).all()
    assert [s["critic"]["max_abs_value"] for s in record["seeds"]] == pytest.approx(q.max(1).tolist())
    # a DQN run, and a folder that is no run, are refused with one line each
    assert ppo_diagnosis.main([str(finished_tiny_run.folder)]) == 2
    assert ppo_diagnosis.main([str(tmp_path)]) == 2
    assert ppo_diagnosis.main([str(folder), "--json", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all(line.startswith("error: ") for line in err), err
    assert "dqn run" in err[0] and "no config.json" in err[1] and "is a folder" in err[2]
