"""The dry run's calibration: a run's time read back from its log, committed runs scaled to a
job, finished and partial runs in the results folder counted as done."""

import dataclasses

import pytest
from sweep_helpers import TINY, sweep_main

from experiments.sweep.budget import estimate
from experiments.sweep.calibration import Calibration, committed_runs
from experiments.sweep.files import atomic_write_json
from experiments.sweep.folder import RunFolder
from experiments.sweep.presets import build_jobs, job_record, load_preset
from experiments.sweep.progress import logged_time

LOG = """\
23:59:50 [1/1] DQN @ m: training
23:59:58 [1/1] DQN @ m: 100/400 episodes useful 1.00 loss 1 max|Q| 2 ETA 24s
00:00:10 [1/1] DQN @ m: 200/400 episodes useful 1.00 loss 1 max|Q| 2 ETA 24s
00:30:00 [1/1] DQN @ m: training from episode 200
00:30:05 [1/1] DQN @ m: 300/400 episodes useful 1.00 loss 1 max|Q| 2 ETA 5s
00:30:07 [1/1] DQN @ m: 400/400 episodes useful 1.00 loss 1 max|Q| 2 ETA 0s
00:30:07 [1/1] DQN @ m: final evaluation (exact) of 4 snapshots x 2 seeds
00:30:10 [1/1] DQN @ m: final evaluation: snapshot 1 of 4
00:30:13 [1/1] DQN @ m: done: initial GRP 0.000, global GRP 0.028
"""


def test_a_logs_time_counts_each_call_within_its_process_across_midnight():
    time_ = logged_time(LOG)
    # 8 + 12 s in the first process (over midnight), 5 + 2 s in the second; not the 30 min between
    assert time_.train_s == 27.0 and time_.evaluation_s == 6.0
    unfinished = LOG.rsplit("\n", 2)[0]  # no "done" line: the final evaluation did not end
    assert logged_time(unfinished) is None and logged_time("") is None


def _commit(root, job, train_s: float, evaluation_s: float, **row):
    """A finished run of ``job`` kept under ``root`` as collect keeps one, its log showing
    ``train_s`` of training (one call) and ``evaluation_s`` of final evaluation."""
    folder = RunFolder(root / "kept", job.slug)
    folder.path.mkdir(parents=True)
    atomic_write_json(root / "kept" / "sweep.json", {"preset": "x", "jobs": {}})
    folder.write_config(job_record(job))
    cfg = job.config
    record = {"map": cfg.map, "noise": cfg.noise, "learner": cfg.learner, "method": cfg.stage.method}
    atomic_write_json(
        folder.file("summary.json"), {"row": record | {"final_eval": "exact"} | row, "best_by_seed": {}}
    )
    stamp = lambda s: f"{s // 3600:02d}:{s // 60 % 60:02d}:{s % 60:02d}"
    end = int(train_s) + int(evaluation_s)
    folder.log.write_text(
        f"{stamp(0)} x: training\n{stamp(int(train_s))} x: {cfg.episodes}/{cfg.episodes} episodes useful 1\n"
        f"{stamp(int(train_s))} x: final evaluation (exact) of 4 snapshots x 2 seeds\n{stamp(end)} x: done: 0\n"
    )


def test_a_committed_run_calibrates_its_agent_type_then_its_kind(tmp_path):
    dqn, eidp = build_jobs(load_preset(str(TINY)))  # 400 episodes, 2 seeds, a snapshot each 100
    _commit(tmp_path, eidp, train_s=600, evaluation_s=40)
    calibration = Calibration(committed_runs(tmp_path), speed=2.0)
    same = calibration.estimate(eidp, "exact")
    assert same.basis == "committed run" and same.likely == pytest.approx(2.0 * 640)
    assert same.low < same.likely < same.high
    longer = dataclasses.replace(eidp, config=dataclasses.replace(eidp.config, episodes=800, seeds=3))
    # training grows with episodes x seeds, the final evaluation with snapshots x seeds
    assert calibration.estimate(longer, "exact").likely == pytest.approx(2.0 * (600 * 3 + 40 * 3))
    other = dataclasses.replace(eidp, agent="EIDP-G value single", config=dataclasses.replace(
        eidp.config, stage=dataclasses.replace(eidp.config.stage, strategy="value")))  # fmt: skip
    assert calibration.estimate(other, "exact").basis == "committed runs of kind"
    assert calibration.estimate(dqn, "exact") is None  # another method: nothing committed of it
    assert calibration.estimate(eidp, "smc") is None  # another final evaluation engine
    wider = dataclasses.replace(eidp.config.dqn, hidden=(256, 256))
    wide = dataclasses.replace(eidp, agent="EIDP-G wide", config=dataclasses.replace(eidp.config, dqn=wider))
    assert calibration.estimate(wide, "exact") is None  # another network: its cost is not the 64-unit one's


def test_the_estimate_counts_finished_runs_as_done_and_partial_ones_by_what_is_left(tmp_path):
    dqn, eidp = build_jobs(load_preset(str(TINY)))
    _commit(tmp_path / "ref", eidp, train_s=600, evaluation_s=40)
    calibration = Calibration(committed_runs(tmp_path / "ref"), speed=1.0)
    out = tmp_path / "out"
    finished = RunFolder(out, eidp.slug)
    finished.path.mkdir(parents=True)
    finished.write_config(job_record(eidp))
    atomic_write_json(finished.file("summary.json"), {"row": {}, "best_by_seed": {}})
    assert estimate([eidp], out, "exact", calibration)[0].likely == 0.0
    finished.file("summary.json").unlink()
    for i in range(2):  # 2 of its 4 calls (a call per 100-episode snapshot) are done
        finished.file(f"call-{i:04d}.npz").write_bytes(b"")
    (half,) = estimate([eidp], out, "exact", calibration)
    assert half.likely == pytest.approx(0.5 * 640) and half.basis == "committed run"


def test_the_dry_run_of_a_committed_preset_probes_nothing(tmp_path):
    result = sweep_main("--preset", "quick", "--out", str(tmp_path / "o"), "--dry-run")
    assert result.returncode == 0, result.stderr
    assert "probing" not in result.stderr  # both runs calibrated by results/quick
    assert result.stdout.count("committed run") >= 2
