"""The diagnosis of finished runs from their kept curves: each seed's best share of the
optimum, its first pass of half of it, whether the best came last, and the fall back after."""

import json

import numpy as np
import pytest
from sweep_helpers import sweep_main

from experiments.esr_diagnosis import main, map_summary, seed_record
from experiments.sweep.files import atomic_savez, atomic_write_json


def test_a_seed_record_reads_discovery_and_fall_back_from_the_snapshots():
    episodes = np.arange(1, 21) * 1000
    rising = np.r_[np.zeros(14), 0.2, 0.45, 0.5, 0.6, 0.7, 0.8]  # passes half at 17k, best last
    record = seed_record(episodes, rising, optimum=0.8)
    assert record["first_half_episode"] == 16_000 and record["first_positive_episode"] == 15_000
    assert record["best_share"] == pytest.approx(1.0) and record["best_in_last_tenth"]
    assert record["after_half_below_quarter"] == 0.0
    lost = np.r_[np.zeros(5), 0.6, 0.7, 0.0, 0.1, np.zeros(11)]  # found at 6k, then lost
    record = seed_record(episodes, lost, optimum=0.8)
    assert record["first_half_episode"] == 6_000 and not record["best_in_last_tenth"]
    assert record["after_half_below_quarter"] == pytest.approx(13 / 14)  # 13 of the 14 later snapshots
    assert record["last_tenth_mean_share"] == 0.0
    never = seed_record(episodes, np.zeros(20), optimum=0.8)
    assert never["first_half_episode"] is None and never["after_half_below_quarter"] is None


def test_the_command_tables_every_kept_run_and_refuses_a_folder_without_one(tmp_path):
    run = tmp_path / "kept" / "EIDP__maze__0.25"
    run.mkdir(parents=True)
    row = {"agent": "EIDP", "map": "maze", "noise": 0.25, "episodes": 3000, "optimal_initial_grp": 0.5}
    atomic_write_json(run / "summary.json", {"row": row, "best_by_seed": {}})
    grp = np.array([[0.0, 0.1], [0.3, 0.2], [0.1, 0.4]])  # 3 snapshots x 2 seeds
    atomic_savez(run / "curves.npz", snapshot_episode=np.array([1000, 2000, 3000]), snapshot_initial_grp=grp)
    out = tmp_path / "causes.json"
    result = sweep_main(str(tmp_path / "kept"), "--json", str(out), command=main)
    assert result.returncode == 0, result.stderr
    assert "| maze | 0.25 | EIDP (kept) | 0.60 / 0.80 | 2,000 / 3,000 |" in result.stdout
    (record,) = json.loads(out.read_text())
    assert [s["best_episode"] for s in record["seeds"]] == [2000, 3000]
    folder = sweep_main(str(tmp_path / "kept"), "--json", str(tmp_path), command=main)
    assert folder.returncode == 2 and "is a folder: name a file" in folder.stderr
    empty = sweep_main(str(tmp_path / "none"), command=main)
    assert empty.returncode == 2 and "holds no finished run" in empty.stderr


def test_agents_pick_runs_and_the_figure_draws_every_seed(tmp_path):
    for agent, grp in (("EIDP", [[0.0, 0.1], [0.3, 0.2]]), ("DQN", [[0.0, 0.0], [0.0, 0.05]])):
        run = tmp_path / "kept" / f"{agent}__maze__0.25"
        run.mkdir(parents=True)
        row = {"agent": agent, "map": "maze", "noise": 0.25, "episodes": 2000, "optimal_initial_grp": 0.5}
        atomic_write_json(run / "summary.json", {"row": row, "best_by_seed": {}})
        atomic_savez(
            run / "curves.npz", snapshot_episode=np.array([1000, 2000]), snapshot_initial_grp=np.array(grp)
        )
        atomic_write_json(
            run / "config.json", {"agent": agent, "first_seed": 6}
        )  # the figure names seeds 6, 7
    out, picture = tmp_path / "causes.json", tmp_path / "seeds.png"
    result = sweep_main(
        str(tmp_path / "kept"), "--agents", "EIDP", "--json", str(out), "--figure", str(picture), command=main
    )
    assert result.returncode == 0, result.stderr
    (record,) = json.loads(out.read_text())
    assert record["agent"] == "EIDP" and record["shares"] == [[0.0, 0.2], [0.6, 0.4]]
    assert record["seed_ids"] == [6, 7]
    assert picture.stat().st_size > 0 and picture.with_suffix(".pdf").stat().st_size > 0
    missing = sweep_main(str(tmp_path / "kept"), "--agents", "PPO", command=main)
    assert missing.returncode == 2 and "no finished run of the agent types PPO" in missing.stderr
    other_map = sweep_main(
        str(tmp_path / "kept"), "--agents", "EIDP", "--maps", "river-deadend", command=main
    )
    assert (
        other_map.returncode == 2 and "of the agent types EIDP on the maps river-deadend" in other_map.stderr
    )
    on_maze = sweep_main(str(tmp_path / "kept"), "--maps", "maze", "--json", str(out), command=main)
    assert on_maze.returncode == 0 and {r["agent"] for r in json.loads(out.read_text())} == {"EIDP", "DQN"}
    bad = sweep_main(str(tmp_path / "kept"), "--figure", str(tmp_path / "seeds.jpg"), command=main)
    assert bad.returncode == 2 and "--figure" in bad.stderr and not (tmp_path / "seeds.jpg").exists()


def test_the_map_summary_counts_the_esr_seeds_that_pass_half_and_their_medians():
    episodes = np.arange(1, 11) * 1000
    record = lambda method, *curves: {
        "map": "maze", "noise": 0.25, "method": method,
        "seeds": [seed_record(episodes, np.asarray(c), optimum=1.0) for c in curves],
    }  # fmt: skip
    late = np.r_[np.zeros(8), 0.5, 0.9]  # passes at 9k, best last, none under 0.25 after
    lost = np.r_[np.zeros(2), 0.6, 0.1, 0.1, 0.1, 0.7, 0.2, 0.2, 0.2]  # passes at 3k, 6 of 7 under
    summary = map_summary([record("eidp", late, np.zeros(10)), record("eprp", lost), record(None, late)])
    row = summary.splitlines()[2]  # the DQN record (method None) is not an ESR seed
    assert row.startswith("| maze (0.25) | 3 | 2 | 6,000 (3,000-9,000) | 1 of 2 |"), row
    assert f"| {np.median([0.0, 6 / 7]):.2f} (0.00-0.86) |" in row
    assert row.endswith(f"| {np.mean([0.9, 0.2]):.2f} | {np.mean([0.9, 0.7]):.2f} |"), row
    nobody = map_summary([record("eidp", np.zeros(10))]).splitlines()[2]
    assert nobody == "| maze (0.25) | 1 | 0 | - | 0 of 0 | - | - | - |"


def test_an_averaging_run_gives_each_snapshots_own_record_and_the_averaged_one(tmp_path):
    run = tmp_path / "kept" / "EIDP__maze__0.25"
    run.mkdir(parents=True)
    row = {"agent": "EIDP", "method": "eidp", "map": "maze", "noise": 0.25, "episodes": 2000,
           "optimal_initial_grp": 0.5, "snapshot_average": 3}  # fmt: skip
    atomic_write_json(run / "summary.json", {"row": row, "best_by_seed": {}})
    own, averaged = np.array([[0.1], [0.3]]), np.array([[0.1], [0.4]])
    atomic_savez(run / "curves.npz", snapshot_episode=np.array([1000, 2000]), snapshot_initial_grp=averaged,
                 snapshot_initial_grp_single=own)  # fmt: skip
    out = tmp_path / "causes.json"
    result = sweep_main(str(tmp_path / "kept"), "--json", str(out), command=main)
    assert result.returncode == 0, result.stderr
    single, mean = json.loads(out.read_text())
    assert (single["snapshot_average"], mean["snapshot_average"]) == (1, 3)
    assert single["shares"] == [[0.2], [0.6]] and mean["shares"] == [[0.2], [0.8]]
    assert "| maze | 0.25 | EIDP, averaged over 3 (kept) | 0.80 |" in result.stdout
    assert "| maze | 0.25 | EIDP (kept) | 0.60 |" in result.stdout
    assert "| maze (0.25) | 1 | 1 |" in result.stdout  # the summary counts the seed once, its own scores
