"""The example scripts run as documented, and say what the committed results say."""

import json
import re
import runpy
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_watch_best_policy_finds_the_committed_runs_initial_grp(tmp_path, capsys, monkeypatch):
    png = tmp_path / "watch.png"
    monkeypatch.setattr(sys, "argv", ["watch_best_policy.py", "--png", str(png)])
    runpy.run_path(str(ROOT / "examples" / "watch_best_policy.py"), run_name="__main__")
    out = capsys.readouterr().out
    summary = json.loads(
        (ROOT / "results/quick/EIDP-G_random_regions2__maze-small__0.1/summary.json").read_text()
    )
    row = summary["row"]
    found = re.search(r"seed (\d+), episode (\d+): exact initial GRP ([0-9.]+)", out)
    assert found, out
    assert (int(found[1]), int(found[2])) == (row["best_seed"], row["best_episode"])
    assert abs(float(found[3]) - row["initial_grp"]) < 1e-4  # the snapshot the summary scored
    assert (
        re.search(r"\d+ of 10 episodes from the start line reached the goal", out) and png.stat().st_size > 0
    )


def test_river_coverage_partitions_the_best_snapshots_free_cells(tmp_path, capsys):
    """Each partition covers the free cells once: its parts' GRPs, weighted by cells, give
    the summary's global GRP, and their considered shares sum to 1."""
    run = ROOT / "results/reproduction/DQN__river-deadend__0.5"
    out = tmp_path / "coverage.json"
    runpy.run_path(str(ROOT / "examples" / "river_coverage.py"), run_name="not main")["main"](
        [str(run), "--json", str(out)]
    )
    record = json.loads(out.read_text())[run.name]
    assert "DQN__river-deadend__0.5 halves: left" in capsys.readouterr().out
    summary = json.loads((run / "summary.json").read_text())
    for partition in ("halves", "safety"):
        parts = record[partition].values()
        cells = sum(part["free_cells"] for part in parts)
        weighted = sum(part["free_cells"] * part["mean_global_grp"] for part in parts) / cells
        assert abs(weighted - summary["row"]["global_grp"]) < 1e-6, partition
        assert abs(sum(part["considered_share"] for part in parts) - 1) < 1e-9, partition
    for bad in ([str(tmp_path / "absent")], [str(run), "--json", str(tmp_path)]):
        with pytest.raises(SystemExit) as exit_:
            runpy.run_path(str(ROOT / "examples" / "river_coverage.py"), run_name="not main")["main"](bad)
        assert exit_.value.code == 2
