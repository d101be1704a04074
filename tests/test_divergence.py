"""A run whose network diverges: stopped with one error line and its finished calls kept, or
marked and masked out of the best snapshot (RunConfig.on_divergence)."""

import dataclasses
import re

import jax
import numpy as np
import pytest
from sweep_helpers import TINY, csv_rows, sweep_main

from agents.dqn import DQNConfig
from dsmc.esr import divergence
from experiments.sweep.folder import SweepFolder
from experiments.sweep.presets import build_jobs, load_preset
from experiments.sweep.runner import run_job


def _divergent_preset(tmp_path, lr="1.0e12", extra=""):
    text = TINY.read_text().replace("capacity = 65536", f"capacity = 65536\nlr = {lr}")
    text = text.replace("random_start = false", f"random_start = false\n{extra}")
    path = tmp_path / "diverge.toml"
    path.write_text(text)
    return path


def test_a_diverged_run_stops_with_a_clear_error_and_keeps_its_calls(tmp_path):
    out = tmp_path / "out"
    # one run at a time (sweep_process's default): the second run must not have started when the first stops
    result = sweep_main("--preset", str(_divergent_preset(tmp_path)), "--out", str(out), "--no-report")
    assert result.returncode == 2, result.stderr[-2000:]
    line = result.stderr.strip().splitlines()[-1]
    assert re.match(
        r"error: run DQN__barto-small__0.1: seed \d diverged in call (\d+) \(episodes \d+-\d+\)", line
    ), line
    assert "non-finite network parameters" in line and "Traceback" not in result.stderr
    call = int(re.search(r"in call (\d+)", line).group(1))
    run = out / "DQN__barto-small__0.1"
    kept = sorted(p.name for p in run.glob("call-*.npz"))
    assert kept == [f"call-{i:04d}.npz" for i in range(call)]  # the finished calls, none after
    assert (run / "diverged.json").exists() and not (run / "summary.json").exists()
    assert not (out / "results.csv").exists()  # no row of zeros
    # a changed configuration restarts the stopped run and finishes
    fixed = _divergent_preset(tmp_path, lr="8.0e-4")
    again = sweep_main("--preset", str(fixed), "--out", str(out), "--no-report")
    assert again.returncode == 0, again.stderr[-2000:]
    assert {r["agent"] for r in csv_rows(out / "results.csv")} == {"DQN", "EIDP-G crash single"}
    assert not list(out.glob("*/checkpoint.bin"))  # a finished run leaves no checkpoint behind


@pytest.mark.slow
def test_mark_masks_diverged_seeds_out_of_the_best_snapshot(tmp_path, monkeypatch):
    """With on_divergence = "mark" a diverged seed trains on, is logged, and its snapshots
    are never chosen; the results row names it."""
    preset = _divergent_preset(tmp_path, lr="8.0e-4", extra='on_divergence = "mark"')
    job = build_jobs(load_preset(str(preset)), episodes=200)[0]
    job = dataclasses.replace(job, config=dataclasses.replace(job.config, first_seed=5))  # seeds 5 and 6
    calls = []

    def seed0_diverges_from_call_1(records):
        calls.append(1)
        return {0: "non-finite network parameters (test)"} if len(calls) >= 2 else {}

    monkeypatch.setattr(divergence, "diverged", seed0_diverges_from_call_1)
    summary = run_job(job, tmp_path / "out")
    # every file names the seeds by their ids, as --first-seed gave them
    assert summary["row"]["diverged_seeds"] == "5" and summary["row"]["best_seed"] == 6
    assert summary["diverged_seeds"] == [5] and list(summary["best_by_seed"]) == ["6"]
    log = (tmp_path / "out" / job.slug / "log.txt").read_text()
    assert "marked: seed 5 diverged in call 1" in log
    SweepFolder(tmp_path / "out").write_seed_table([job.slug])
    seeds = {r["seed"] for r in csv_rows(tmp_path / "out" / "results_seeds.csv")}
    assert seeds == {"5", "6"}


def test_train_marks_or_stops_on_divergence():
    from dsmc.esr import DivergenceError, RunConfig, StageConfig, train

    config = RunConfig(
        map="barto-small", episodes=200, seeds=2, snapshot_every=100, stage=StageConfig(L=100),
        dqn=DQNConfig(lr=1e12, batch_size=64), on_divergence="mark",
    )  # fmt: skip
    _, records = train(config, jax.random.key(0))
    assert records["diverged_seeds"] == [0, 1]
    assert records["discounted_return"].shape == (2, 200)  # marked seeds train to the end
    assert not records["calls"][-1]["params_finite"].any() and records["calls"][0]["loss"].shape == (2,)
    with pytest.raises(
        DivergenceError, match=r"seed 0 diverged in call 0 \(episodes 0-100\): non-finite network"
    ):
        train(dataclasses.replace(config, on_divergence="stop"), jax.random.key(0))
    normal = dataclasses.replace(config, dqn=DQNConfig(batch_size=64), on_divergence="stop")
    _, records = train(normal, jax.random.key(0))
    assert records["diverged_seeds"] == [] and all(c["params_finite"].all() for c in records["calls"])
    assert all(np.isfinite(c["loss"]).all() and (c["q_abs_max"] > 0).all() for c in records["calls"])
