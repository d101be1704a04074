"""Snapshot averaging (``RunConfig.snapshot_average``): each snapshot's policy from the mean
of the parameters stored at it and the snapshots before it, scored as the final
evaluation scores a snapshot, after the fact or in the run's own final evaluation."""

import dataclasses
import json

import jax
import numpy as np
import pytest

import dsmc
from dsmc.esr import Run, policy_template, stored_policy
from experiments import snapshot_average
from experiments.evaluate import score_snapshots, snapshot_leaves
from experiments.sweep.folder import RunFolder
from experiments.sweep.runner import run_job


def _folder(finished_tiny_run) -> RunFolder:
    return RunFolder(finished_tiny_run.folder.parent, finished_tiny_run.folder.name)


def test_an_averaged_snapshot_is_the_policy_of_the_mean_parameters(finished_tiny_run):
    folder = _folder(finished_tiny_run)
    run = Run(finished_tiny_run.job.config)
    snapshots = [i for i, call in enumerate(run.plan()) if call.snapshot]
    first, second = (folder.read_call(i).params for i in snapshots)
    averaged = dict(snapshot_leaves(folder, snapshots, average=2))
    for leaf, a in zip(averaged[snapshots[0]], first, strict=True):
        np.testing.assert_array_equal(leaf, a)  # a window of one at the start
    for leaf, a, b in zip(averaged[snapshots[1]], first, second, strict=True):
        assert leaf.dtype == a.dtype and not np.array_equal(a, b)
        np.testing.assert_allclose(leaf, (np.float64(a) + b) / 2, rtol=1e-6)
    template = policy_template(run.learner)
    healthy = [0, 1]
    scores, _ = score_snapshots(run, folder, template, healthy, "exact", jax.random.key(1), average=2)
    single, _ = score_snapshots(run, folder, template, healthy, "exact", jax.random.key(1))
    pos, vel = dsmc.start_states(run.env)
    for s in healthy:  # the return, as the tiny run's GRP is 0 from the start line
        policy = stored_policy(template, averaged[snapshots[1]], s)
        expected = float(dsmc.exact(run.env, run.env_params, policy).return_at(pos, vel).mean())
        (score,) = [r for r in scores if r.seed == s and r.call == snapshots[1]]
        (own,) = [r for r in single if r.seed == s and r.call == snapshots[1]]
        assert score.ret == pytest.approx(expected, rel=1e-5) and score.ret != own.ret


def test_the_command_scores_each_window_and_refuses_bad_windows(tmp_path, capsys, finished_tiny_run):
    folder = _folder(finished_tiny_run)
    out = tmp_path / "averaged.json"
    assert snapshot_average.main([str(folder.path), "--average", "1,2", "--json", str(out)]) == 0
    (record,) = json.loads(out.read_text())
    one, two = record["windows"]
    assert (one["average"], two["average"]) == (1, 2) and record["seeds"] == [0, 1]
    curves = folder.read_curves()  # window 1 is the run's own final evaluation
    assert one["shares"] == (curves["snapshot_initial_grp"] / record["optimum"]).round(4).tolist()
    assert record["snapshot_episodes"] == curves["snapshot_episode"].tolist()
    assert "| DQN (barto-small) | 2 |" in capsys.readouterr().out
    for bad in ("0", "a", "2,2", ""):
        assert snapshot_average.main([str(folder.path), "--average", bad]) == 2
        assert "--average" in capsys.readouterr().err
    assert snapshot_average.main([str(tmp_path / "nothing")]) == 2
    assert "not a folder" in capsys.readouterr().err


@pytest.mark.slow
def test_a_run_with_averaging_keeps_the_averaged_best_and_each_snapshots_own(tmp_path, finished_tiny_run):
    job = finished_tiny_run.job
    averaged_job = dataclasses.replace(job, config=dataclasses.replace(job.config, snapshot_average=2))
    summary = run_job(averaged_job, tmp_path)
    assert (
        summary["row"]["snapshot_average"] == 2 and "snapshot_average" not in finished_tiny_run.summary["row"]
    )
    folder, plain = RunFolder(tmp_path, job.slug), _folder(finished_tiny_run)
    curves = folder.read_curves()
    np.testing.assert_array_equal(  # the same training: each snapshot's own score is the plain run's
        curves["snapshot_initial_grp_single"], plain.read_curves()["snapshot_initial_grp"]
    )
    run = Run(averaged_job.config)
    plan = run.plan()
    snapshots = [i for i, call in enumerate(plan) if call.snapshot]
    policy, which = folder.read_policy(policy_template(run.learner))
    (call,) = [i for i in snapshots if plan[i].end == which["episode"]]
    expected = dict(snapshot_leaves(plain, snapshots, average=2))[call]  # the kept policy: averaged
    for leaf, want in zip(jax.tree.leaves(policy.params), expected, strict=True):
        np.testing.assert_allclose(leaf, want[which["seed"] - job.config.first_seed], rtol=1e-6)
