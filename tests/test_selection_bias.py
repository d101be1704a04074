"""The thesis's protocol (the best of DSMC estimates) against exact values, on a finished
tiny run: its call files, and the kept results of the same run."""

import json

import numpy as np
import pytest

from experiments import report, selection_bias
from experiments.sweep.folder import RunFolder
from experiments.sweep.presets import build_jobs, config_dict, job_from_record, load_preset, preset_names


def test_a_run_folder_gives_back_its_job():
    for name in preset_names():  # every learner, method and strategy
        for job in build_jobs(load_preset(name)):
            record = {"agent": job.agent, **config_dict(job.config), "track_sha1": "-"}  # job_record's
            assert job_from_record(record) == job


def test_the_best_of_many_estimates_reads_high_and_picks_no_better():
    rng = np.random.default_rng(0)
    tied = np.full((60, 3, 2), 0.5)  # [snapshots, seeds, start cells], all equal: the most bias
    one = np.zeros((60, 3, 2))
    one[17, 1] = 0.8  # one clear best: next to none
    spread = {}
    for name, exact in (("tied", tied), ("one", one)):
        best, picked_exact = selection_bias.protocol(rng.binomial(738, exact) / 738, exact.mean(-1))
        assert picked_exact <= exact.mean(-1).max() + 1e-12 and 0 <= best <= 1
        spread[name] = selection_bias.resample(exact, 738, 500, rng)
        assert spread[name]["picked_exact_mean"] <= exact.mean(-1).max() + 1e-12
    # the max of 180 estimates of 0.5, each with sd sqrt(0.25 / 1476) = 0.013: about 2.6 sd high
    assert 0.025 < spread["tied"]["bias_mean"] < 0.045
    assert abs(spread["one"]["bias_mean"]) < 0.002 and spread["one"]["picked_exact_mean"] == 0.8
    p5, mean, p95 = (spread["tied"][k] for k in ("protocol_p5", "protocol_mean", "protocol_p95"))
    assert p5 < mean < p95
    # one binomial of runs x cells at the mean spreads at least as wide as the cells' own
    cells = np.stack([np.full((60, 3), 0.2), np.full((60, 3), 0.8)], -1)
    own = selection_bias.resample(cells, 738, 500, rng)
    bound = selection_bias.resample(cells.mean(-1, keepdims=True), 2 * 738, 500, rng)
    width = lambda r: r["protocol_p95"] - r["protocol_p5"]
    assert bound["bias_mean"] > own["bias_mean"] and width(bound) > width(own)


def test_a_finished_run_is_measured_from_its_calls_and_from_its_kept_results(
    tmp_path, capsys, finished_tiny_run
):
    job, folder, summary = finished_tiny_run.job, finished_tiny_run.folder, finished_tiny_run.summary
    assert selection_bias.main([str(folder), "--resamples", "50", "--json", str(tmp_path / "b.json")]) == 0
    record = json.loads((tmp_path / "b.json").read_text())
    assert json.loads(capsys.readouterr().out) == record
    assert record["source"] == "call files" and (record["snapshots"], record["seeds"]) == (2, [0, 1])
    assert record["runs"] == 738 and record["drawn"]["picked_exact"] <= record["exact_best"] + 1e-9
    # the same exact values as the final evaluation, and each seed's best as its summary lists it
    assert record["exact_best"] == pytest.approx(summary["row"]["initial_grp"], abs=1e-6)
    assert record["exact_best_by_seed"] == pytest.approx(list(summary["best_by_seed"].values()), abs=1e-6)

    kept = RunFolder(tmp_path / "kept", job.slug)
    RunFolder(folder.parent, job.slug).copy_results(kept)
    assert selection_bias.main([str(kept.path), "--resamples", "50"]) == 0
    bound = json.loads(capsys.readouterr().out)
    assert bound["source"] == "curves (bound)" and "drawn" not in bound
    assert bound["exact_best_by_seed"] == pytest.approx(record["exact_best_by_seed"], abs=1e-6)

    # the report renders a results folder's records as a table, and refuses a broken one
    out = tmp_path / "results"
    (out / "selection-bias").mkdir(parents=True)
    row = {"agent": job.agent, "map": job.map, "noise": str(job.config.noise)}
    assert report.selection_bias_lines(out, [row]) == []  # no records, no section
    (out / "selection-bias" / f"{job.slug}.json").write_text(json.dumps(record))
    table = report.selection_bias_lines(out, [row])
    line = next(t for t in table if t.startswith(f"| {job.agent} |"))
    assert f"| call files | 2 x 2 | {record['exact_best']:.3f} | {record['drawn']['protocol']:.3f} (" in line
    (out / "selection-bias" / "broken.json").write_text("{")
    with pytest.raises(report.ReportError, match="broken.json is not a selection_bias record"):
        report.selection_bias_lines(out, [row])


@pytest.mark.parametrize(
    "args, message",
    [
        (["{tmp}"], "holds no config.json"),
        (["{tmp}", "--resamples", "0"], "--resamples must be at least 1"),
        (["{tmp}", "--eps", "0"], "eps must be positive"),
        (["{tmp}", "--json", "{tmp}"], "is a folder: name a file"),  # refused before any work
    ],
)
def test_bad_input_is_one_error_line(tmp_path, capsys, args, message):
    assert selection_bias.main([a.format(tmp=tmp_path) for a in args]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and message in err and err.count("\n") == 1


def test_a_run_judged_by_its_return_is_refused(tmp_path, capsys):
    job = next(j for j in build_jobs(load_preset("thesis-r-best")) if j.config.stage.prop == "return")
    folder = RunFolder(tmp_path, job.slug)
    folder.path.mkdir()
    folder.write_config({"agent": job.agent, **config_dict(job.config), "track_sha1": "-"})
    assert selection_bias.main([str(folder.path)]) == 2
    assert "picks its best snapshot by initial return" in capsys.readouterr().err
