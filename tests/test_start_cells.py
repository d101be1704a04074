"""Each run's best snapshot start cell by start cell, from a finished run's kept files."""

import json
import os
from pathlib import Path

import pytest

from experiments import start_cells


def test_the_start_cells_of_the_best_snapshot_average_to_its_initial_grp(tmp_path, capsys, finished_tiny_run):
    out = tmp_path / "cells.json"
    assert start_cells.main([str(finished_tiny_run.folder.parent), "--json", str(out)]) == 0
    (row,) = json.loads(out.read_text())
    assert row["run"] == finished_tiny_run.job.slug and len(row["grp"]) == len(row["start_cells"]) > 1
    assert row["mean"] == pytest.approx(finished_tiny_run.summary["row"]["initial_grp"], abs=1e-6)
    assert row["max"] == max(row["grp"]) and all(
        g <= o + 1e-6 for g, o in zip(row["grp"], row["optimal"], strict=True)
    )
    assert row["agent"] in capsys.readouterr().out
    assert start_cells.main([str(tmp_path), "--map", "no-such-map"]) == 0  # nothing of that map


@pytest.mark.parametrize("args", [["missing-folder"], [".", "--json", "."]])
def test_bad_arguments_get_one_error_line(args, capsys):
    assert start_cells.main(args) == 2
    assert capsys.readouterr().err.startswith("error:")


def test_no_abbreviated_flag(capsys):
    with pytest.raises(SystemExit) as stop:
        start_cells.main([".", "--jso", "x.json"])
    assert stop.value.code == 2 and "error:" in capsys.readouterr().err


def test_a_run_records_the_versions_and_the_cpu_it_ran_with(finished_tiny_run):
    import platform

    import jax

    process = finished_tiny_run.summary["process"]
    assert process["jax"] == jax.__version__ and process["python"] == platform.python_version()
    assert process["cpu"] and process["backend"] == jax.default_backend()


def test_a_run_records_the_commit_of_the_code_it_ran(finished_tiny_run, tmp_path):
    """The summary names the checkout's commit (where the tests run from one), and a folder
    that is not the top of a checkout (one inside it, or none) names none."""
    import subprocess

    from experiments.sweep.runner import SOURCE_ROOT, source_commit

    try:
        head = subprocess.run(
            ["git", "-C", str(SOURCE_ROOT), "rev-parse", "--show-toplevel", "HEAD"],
            capture_output=True, text=True, check=True,
        ).stdout.split()  # fmt: skip
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout")
    if Path(head[0]).resolve() != SOURCE_ROOT:
        pytest.skip("the package is not imported from the top of a checkout")
    process = finished_tiny_run.summary["process"]
    assert process["commit"] == head[1] and isinstance(process["tree_modified"], bool)
    assert source_commit(SOURCE_ROOT / "experiments") == {} and source_commit(tmp_path) == {}


def test_process_record_names_the_vector_isa_and_xla_flags(finished_tiny_run, tmp_path):
    """XLA's float results depend on the CPU's vector instructions and XLA_FLAGS, so a run's
    record keeps both; the ISA is the widest the cpuinfo flags list."""
    from experiments.sweep.cores import VECTOR_ISAS, cpu_vector_isa

    process = finished_tiny_run.summary["process"]
    assert process["cpu_isa"] in (*VECTOR_ISAS, "")
    assert process["xla_flags"] == os.environ.get("XLA_FLAGS", "")
    cpuinfo = tmp_path / "cpuinfo"
    cpuinfo.write_text("model name\t: x\nflags\t\t: fpu sse4_2 avx avx2 fma\n")
    assert cpu_vector_isa(cpuinfo) == "avx2"
    cpuinfo.write_text("flags\t\t: fpu sse2\n")
    assert cpu_vector_isa(cpuinfo) == ""
    assert cpu_vector_isa(tmp_path / "absent") == ""
