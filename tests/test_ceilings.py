"""The return-optimal policy's GRP beside the maximum, for a results folder's settings."""

import json

import pytest

from experiments import ceilings


def test_the_return_optimal_policy_reaches_at_most_the_maximum_grp(tmp_path, capsys, finished_tiny_run):
    out = tmp_path / "ceilings.json"
    assert ceilings.main([str(finished_tiny_run.folder.parent), "--json", str(out)]) == 0
    (row,) = json.loads(out.read_text())
    assert row["runs"] == [f"{finished_tiny_run.folder.parent.name}/{finished_tiny_run.job.slug}"]
    assert row["noise"] == pytest.approx(finished_tiny_run.job.config.noise)
    # the maximum is the optimum the run's final evaluation divides by (another code path)
    assert row["max_initial_grp"] == pytest.approx(
        finished_tiny_run.summary["row"]["optimal_initial_grp"], abs=1e-6
    )
    assert 0 < row["return_optimal_initial_grp"] <= row["max_initial_grp"] + 1e-6
    assert row["return_optimal_share"] == pytest.approx(
        row["return_optimal_initial_grp"] / row["max_initial_grp"]
    )
    assert row["grp_optimal_initial_return"] <= row["max_initial_return"] + 1e-3
    assert "the return-optimal policy's" in capsys.readouterr().out


def test_other_discounts_add_rows_of_the_same_setting(tmp_path, finished_tiny_run):
    out = tmp_path / "ceilings.json"
    folder = str(finished_tiny_run.folder.parent)
    assert ceilings.main([folder, "--discounts", "0.9,0.999,0.99", "--json", str(out)]) == 0
    rows = json.loads(out.read_text())
    assert [r["discount"] for r in rows] == pytest.approx([0.99, 0.9, 0.999])  # the runs' own first, once
    # the maximum GRP does not depend on the discount; the return-optimal policy's does
    assert {round(r["max_initial_grp"], 6) for r in rows} == {round(rows[0]["max_initial_grp"], 6)}
    assert rows[1]["max_initial_return"] < rows[0]["max_initial_return"] < rows[2]["max_initial_return"]


@pytest.mark.parametrize(
    "args",
    [
        ["missing-folder"],
        [".", "--json", "."],
        ["tests"],
        [".", "--discounts", "0.5,1.5"],
        [".", "--discounts", "x"],
    ],
)
def test_bad_arguments_get_one_error_line(args, capsys):
    assert ceilings.main(args) == 2
    assert capsys.readouterr().err.startswith("error:")
