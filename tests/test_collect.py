"""experiments.sweep.collect: gathering finished runs' small files and their table."""

import json
import shutil

import pytest
from sweep_helpers import ROOT, csv_rows

from experiments.sweep.errors import SweepError
from experiments.sweep.folder import RunFolder


def test_collect_gathers_finished_runs_small_files_and_their_table(tmp_path):
    from experiments.sweep.collect import collect

    source = ROOT / "results" / "reproduction"
    if not (source / "results.csv").exists():
        pytest.skip("no committed results to collect")
    copied = collect([source], tmp_path / "kept")
    assert sorted(copied) == sorted(p.parent.name for p in source.glob("*/summary.json"))
    for slug in copied:
        names = {p.name for p in (tmp_path / "kept" / slug).iterdir()}
        assert (
            names <= set(RunFolder.KEPT) and "summary.json" in names and not any("call-" in n for n in names)
        )
    by_agent = lambda rows: sorted(rows, key=lambda row: (row["agent"], row["map"], row["noise"]))
    assert by_agent(csv_rows(tmp_path / "kept" / "results.csv")) == by_agent(csv_rows(source / "results.csv"))
    with pytest.raises(SweepError, match="no such results folder"):
        collect([tmp_path / "absent"], tmp_path / "kept")


def test_collect_refuses_clashing_runs_and_keeps_no_stale_file(tmp_path, finished_tiny_run):
    from experiments.sweep.collect import collect

    slug = finished_tiny_run.job.slug
    for name in ("a", "b"):
        shutil.copytree(finished_tiny_run.folder, tmp_path / name / slug)
    with pytest.raises(SweepError, match=rf"are both the run {slug}: collect one of them"):
        collect([tmp_path / "a", tmp_path / "b"], tmp_path / "kept")
    assert not (tmp_path / "kept" / slug).exists()  # nothing half-copied
    collect([tmp_path / "a"], tmp_path / "kept")
    assert (tmp_path / "kept" / slug / "best.npz").exists()
    (tmp_path / "b" / slug / "best.npz").unlink()  # the same run, kept without its heatmaps
    collect([tmp_path / "b"], tmp_path / "kept")
    assert not (tmp_path / "kept" / slug / "best.npz").exists()  # never one run's beside another's
    config = json.loads((tmp_path / "b" / slug / "config.json").read_text())
    config["dqn"]["lr"] = 0.5
    (tmp_path / "b" / slug / "config.json").write_text(json.dumps(config))
    other = RunFolder(tmp_path / "b", slug)
    with pytest.raises(SweepError, match=r"summary.json is of another configuration than"):
        other.summary()  # its files carry the digest of the configuration they were written under
    other.finish(json.loads(other.file("summary.json").read_text()))  # as a run of lr 0.5 writes it
    with pytest.raises(SweepError, match=r"holds the run .* of another configuration \(dqn.lr"):
        collect([tmp_path / "b"], tmp_path / "kept")
