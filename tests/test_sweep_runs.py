"""Running a sweep: resuming after a kill or Ctrl-C, executors, the folder's lock and corrupt
files, adopting runs (divergence: test_divergence.py; collecting: test_collect.py)."""

import dataclasses
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from sweep_helpers import ROOT, TINY, csv_rows, sweep_main, sweep_process

from dsmc.esr import Run
from experiments.report import main as report_main
from experiments.sweep.errors import SweepError
from experiments.sweep.folder import RunFolder, SweepFolder
from experiments.sweep.lock import FolderLock
from experiments.sweep.presets import build_jobs, load_preset
from experiments.sweep.runner import run_job
from racetrack_jax import FunctionPolicy, Racetrack, load_track


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/status").read_text().split("State:")[1].split()[0]
    except (FileNotFoundError, IndexError):
        return False
    return state != "Z"  # a zombie has died


@pytest.mark.slow
def test_sweep_resumes_after_sigkill_with_the_same_table(tmp_path):
    whole = tmp_path / "whole"
    done = sweep_main("--preset", str(TINY), "--out", str(whole), "--no-report")  # --jobs 1
    assert done.returncode == 0, done.stderr
    killed = tmp_path / "killed"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(  # two runs in two worker processes
        [sys.executable, "-m", "experiments.sweep", "--preset", str(TINY), "--out", str(killed), "--no-report",
         "--jobs", "2"],
        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    deadline = time.time() + 300
    while time.time() < deadline and not list(killed.glob("EIDP*/call-0001.npz")):
        time.sleep(0.2)
    children = [int(p) for p in Path(f"/proc/{proc.pid}/task/{proc.pid}/children").read_text().split()]
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    deadline = time.time() + 30
    while time.time() < deadline and any(_alive(p) for p in children):
        time.sleep(0.2)
    assert children and not any(_alive(p) for p in children)  # the workers died with the sweep
    assert not (killed / "EIDP-G_crash_single__barto-small__0.1" / "summary.json").exists()
    again = sweep_main("--preset", str(TINY), "--out", str(killed), "--no-report")
    assert again.returncode == 0, again.stderr
    assert csv_rows(killed / "results.csv") == csv_rows(whole / "results.csv")
    # a third run skips everything and changes nothing
    before = (killed / "results.csv").read_bytes()
    assert sweep_main("--preset", str(TINY), "--out", str(killed), "--no-report").returncode == 0
    assert (killed / "results.csv").read_bytes() == before
    # the report builds from the results folder
    report = sweep_main(str(killed), command=report_main)
    assert report.returncode == 0, report.stderr
    text = (killed / "report.md").read_text()
    assert "figures/initial_grp.png" in text and (killed / "figures" / "initial_grp.pdf").exists()
    assert "figures/initial_grp_best_limit.png" not in text  # one limit ran: that figure would repeat


@pytest.mark.slow
def test_ray_executor_on_a_local_cluster(tmp_path, monkeypatch):
    ray = pytest.importorskip("ray")
    # Ray starts its workers at niceness 15: beside the other test worker the run got a few
    # per cent of a core (478 s in the suite; 106 s at niceness 0 beside two training runs)
    monkeypatch.setenv("RAY_worker_niceness", "0")
    context = ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        address = context.address_info["address"]
        out = tmp_path / "ray"
        dqn_only = tmp_path / "dqn.toml"  # the executor's part is the same for any run: the cheapest
        dqn_only.write_text(
            TINY.read_text().split("[[agents]]")[0]
            + '[[agents]]\nname = "DQN"\nlearner = "dqn"\nmethod = "none"\n'
        )
        on_ray = ["--preset", str(dqn_only), "--out", str(out), "--executor", "ray", "--address", address]
        on_ray += ["--no-report", "--episodes", "200"]
        result = sweep_process(*on_ray, timeout=1200)  # Ray starts slowly on a loaded machine
        assert result.returncode == 0, result.stderr[-3000:]
        rows = csv_rows(out / "results.csv")
        assert [r["agent"] for r in rows] == ["DQN"]
        for run in out.glob("*/summary.json"):  # each run executed in a Ray worker process
            process = json.loads(run.read_text())["process"]
            assert process["ray_node"] and process["ray_worker"] and process["pid"] != os.getpid()
        # (skipping finished runs is the runner's, whatever the executor: the SIGKILL test; --jobs
        # 2, runs in local worker processes: it kills one, resumes it, and gets --jobs 1's table)
    finally:
        ray.shutdown()


@pytest.mark.slow
def test_a_changed_track_is_not_resumed_and_progress_shows_off_a_terminal(tmp_path):
    track = tmp_path / "strip.track"
    track.write_text("dim: 3 12\nxxxxxxxxxxxx\ns..........g\nxxxxxxxxxxxx\n")
    preset = tmp_path / "strip.toml"
    preset.write_text(
        f'episodes = 200\nseeds = 1\nsnapshot_every = 100\n[[maps]]\nname = "{track}"\nnoise = 0.0\n'
        '[dqn]\nbatch_size = 64\n[[agents]]\nname = "DQN"\nlearner = "dqn"\nmethod = "none"\n'
    )
    out = tmp_path / "out"
    first = sweep_main("--preset", str(preset), "--out", str(out), "--no-report", "--episodes", "100")
    assert first.returncode == 0, first.stderr[-2000:]
    # off a terminal: a line per phase and per finished call, not one line at the very end
    lines = first.stderr.splitlines()
    assert any(line.endswith("strip.track: training") for line in lines), first.stderr
    assert any("strip.track: 100/100 episodes" in line for line in lines)
    assert any("final evaluation (exact)" in line for line in lines) and any(
        "done: initial GRP" in line for line in lines
    )
    (run,) = out.glob("DQN__*")
    (run / "summary.json").unlink()  # as if the run were unfinished
    track.write_text("dim: 3 12\nxxxxxxxxxxxx\ns.........xg\nxxxxxxxxxxxx\n")
    again = sweep_main("--preset", str(preset), "--out", str(out), "--no-report", "--episodes", "100")
    assert (
        again.returncode == 2
        and "error: the track" in again.stderr
        and "changed since the run" in again.stderr
    )


def test_an_unreachable_ray_address_is_a_clear_error(tmp_path):
    result = sweep_main(
        "--preset", str(TINY), "--out", str(tmp_path / "o"), "--executor", "ray", "--address", "127.0.0.1:1"
    )
    assert (
        result.returncode == 2
        and "error: --address 127.0.0.1:1: no Ray cluster answers there" in result.stderr
    )
    assert not list((tmp_path / "o").glob("*/config.json"))  # nothing ran locally instead


def test_one_table_per_folder_a_lock_and_corrupt_files(tmp_path):
    out = tmp_path / "out"
    dqn_only = tmp_path / "dqn.toml"
    dqn_only.write_text(
        TINY.read_text().split("[[agents]]")[0]
        + '[[agents]]\nname = "DQN"\nlearner = "dqn"\nmethod = "none"\n'
    )
    eidp_only = tmp_path / "eidp.toml"
    eidp_only.write_text(
        TINY.read_text().split("[[agents]]")[0] + "[[agents]]" + TINY.read_text().split("[[agents]]")[2]
    )
    short = ["--no-report", "--episodes", "200"]
    assert sweep_main("--preset", str(dqn_only), "--out", str(out), *short).returncode == 0
    second = sweep_main("--preset", str(eidp_only), "--out", str(out), *short)
    assert second.returncode == 0, second.stderr[-2000:]
    assert [r["agent"] for r in csv_rows(out / "results.csv")] == [
        "DQN",
        "EIDP-G crash single",
    ]  # both commands' runs
    # a second sweep on a locked folder fails at once, naming the holder
    with FolderLock(out):
        locked = sweep_main("--preset", str(dqn_only), "--out", str(out), *short)
    assert (
        locked.returncode == 2 and f"another sweep (pid {os.getpid()}) is running on {out}" in locked.stderr
    )
    # corrupt state names its file and the way out
    (out / "sweep.json").write_text("{ not json")
    broken = sweep_main("--preset", str(dqn_only), "--out", str(out), *short)
    assert broken.returncode == 2 and f"{out / 'sweep.json'} is corrupt or unreadable" in broken.stderr
    (out / "sweep.json").unlink()
    run = out / "DQN__barto-small__0.1"
    (run / "summary.json").unlink()  # unfinished again: it resumes from its checkpoint...
    other = Run(build_jobs(load_preset(str(TINY)), episodes=200)[1].config)  # another run's state
    RunFolder(out, run.name).save_checkpoint(other.checkpoint(other.init(jax.random.key(0))), {})
    mismatch = sweep_main("--preset", str(dqn_only), "--out", str(out), *short)
    assert mismatch.returncode == 2 and "does not match this run's state" in mismatch.stderr
    assert "--restart-run DQN__barto-small__0.1" in mismatch.stderr and "Traceback" not in mismatch.stderr
    data = bytearray((run / "checkpoint.bin").read_bytes())
    middle = slice(len(data) // 2, len(data) // 2 + 64)
    data[middle] = bytes(b ^ 0xFF for b in data[middle])  # 64 bytes changed inside the state
    (run / "checkpoint.bin").write_bytes(bytes(data))
    corrupt = sweep_main("--preset", str(dqn_only), "--out", str(out), *short)
    assert (
        corrupt.returncode == 2
        and "checkpoint.bin is corrupt (its checksum does not match)" in corrupt.stderr
    )
    (run / "checkpoint.bin").write_bytes(b"garbage")
    foreign = sweep_main("--preset", str(dqn_only), "--out", str(out), *short)
    assert foreign.returncode == 2 and "is no checkpoint of this version's format" in foreign.stderr
    restarted = sweep_main(
        "--preset", str(dqn_only), "--out", str(out), *short, "--restart-run", "DQN__barto-small__0.1"
    )
    assert restarted.returncode == 0, restarted.stderr[-2000:]
    assert [r["agent"] for r in csv_rows(out / "results.csv")] == ["DQN", "EIDP-G crash single"]
    # the report reads the runs' summaries: a truncated table is written anew, not read
    table = (out / "results.csv").read_text()
    (out / "results.csv").write_text(table[: len(table) - 7])  # cut mid-number
    report = sweep_main(str(out), command=report_main)
    assert report.returncode == 0, report.stderr[-2000:]
    assert (out / "results.csv").read_text() == table


def test_missing_call_files_are_found_at_resume(tmp_path, finished_tiny_run):
    out, job = tmp_path / "out", finished_tiny_run.job
    run = out / job.slug
    shutil.copytree(finished_tiny_run.folder, run)
    (run / "summary.json").unlink()
    assert not (run / "checkpoint.bin").exists()  # a finished run left none; make an unfinished one
    plan_run = Run(job.config)
    state = plan_run.init(jax.random.key(0))
    state.emitted = 2
    state.position = dict.fromkeys(state.position, 2)
    RunFolder(out, job.slug).save_checkpoint(plan_run.checkpoint(state), {})
    (run / "call-0001.npz").unlink()
    with pytest.raises(SweepError, match=r"call-0001.npz is missing; run again with --restart-run"):
        run_job(job, out)


@pytest.mark.slow
def test_ctrl_c_stops_with_one_line(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = tmp_path / "interrupted"
    # Ctrl-C as a terminal delivers it, whatever this worker process inherited (a test
    # runner's worker may ignore SIGINT, and a child inherits that)
    proc = subprocess.Popen(
        [sys.executable, "-m", "experiments.sweep", "--preset", str(TINY), "--no-report", "--out", str(out)],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )  # fmt: skip
    deadline = time.time() + 300
    while time.time() < deadline and not list(out.glob("DQN*/call-0000.npz")):
        time.sleep(0.2)
    proc.send_signal(signal.SIGINT)
    _, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 130, stderr[-2000:]
    assert stderr.strip().splitlines()[-1].startswith("stopped: run the same command again to resume")
    assert "Traceback" not in stderr


def test_a_statistical_global_evaluation_reports_its_progress(monkeypatch):
    from experiments import evaluate

    told = []
    report = evaluate._tenths(told.append, "global", every_s=1e9)
    for done in range(0, 101, 4):  # 4 states a batch
        report(done, 100)
    assert told == [f"global: {n:,} of 100 cells" for n in (12, 20, 32, 40, 52, 60, 72, 80, 92, 100)]
    monkeypatch.setattr(evaluate, "GLOBAL_BATCH", 8)
    env = Racetrack(load_track("barto-small"))
    pos = jnp.asarray(env.track.free_cells[:20])
    policy = FunctionPolicy(lambda obs: jnp.full(obs.shape[:-1], 4))
    lines = []
    evaluate._values(
        env, env.default_params, policy, pos, jnp.zeros_like(pos), "smc", jax.random.key(0),
        lambda *told: lines.append(told),
    )  # fmt: skip
    assert lines == [(8, 20), (16, 20), (20, 20)]


def test_a_run_is_adopted_only_where_its_configuration_matches(tmp_path, finished_tiny_run):
    job = finished_tiny_run.job
    changed = dataclasses.replace(
        job, config=dataclasses.replace(job.config, dqn=dataclasses.replace(job.config.dqn, lr=0.5))
    )
    out = tmp_path / "out"
    shutil.copytree(finished_tiny_run.folder, out / job.slug)  # a finished run copied in
    assert run_job(job, out)["row"] == finished_tiny_run.summary["row"]  # its own config: adopted
    with pytest.raises(SweepError, match=r"holds a finished run of a different configuration \(dqn.lr"):
        run_job(changed, out)
    (out / job.slug / "summary.json").unlink()  # unfinished: its call files remain
    with pytest.raises(SweepError, match=r"holds a run of a different configuration \(dqn.lr"):
        run_job(changed, out)
    (out / job.slug / "config.json").unlink()  # files nobody can show to be of this config
    with pytest.raises(SweepError, match=r"holds a run's files but no config.json"):
        run_job(changed, out)


def test_the_long_table_holds_each_seeds_curves(finished_tiny_run):

    out = finished_tiny_run.folder.parent
    SweepFolder(out).write_seed_table([finished_tiny_run.job.slug])
    rows = csv_rows(out / "results_seeds.csv")
    curves = np.load(finished_tiny_run.folder / "curves.npz")
    grp = [r for r in rows if r["metric"] == "initial_grp"]
    assert {r["run"] for r in rows} == {finished_tiny_run.job.slug} and {r["seed"] for r in rows} == {
        "0",
        "1",
    }
    assert len(grp) == curves["snapshot_initial_grp"].size  # one row per snapshot and seed
    for r in grp:
        i = list(curves["snapshot_episode"]).index(int(r["episode"]))
        assert float(r["value"]) == pytest.approx(curves["snapshot_initial_grp"][i, int(r["seed"])])
    best = {s: max(float(r["value"]) for r in grp if r["seed"] == s) for s in ("0", "1")}
    assert best == pytest.approx({str(k): v for k, v in finished_tiny_run.summary["best_by_seed"].items()})
    assert {r["metric"] for r in rows} == {"initial_grp", "loss", "q_abs_max"}


def test_the_sweep_ends_with_its_report_unless_told_not_to(tmp_path, finished_tiny_run):
    out, job = tmp_path / "out", finished_tiny_run.job
    shutil.copytree(finished_tiny_run.folder, out / job.slug)  # finished: the sweep only reports
    dqn_only = tmp_path / "dqn.toml"
    dqn_only.write_text(
        TINY.read_text().split("[[agents]]")[0]
        + '[[agents]]\nname = "DQN"\nlearner = "dqn"\nmethod = "none"\n'
    )
    skipped = sweep_main("--preset", str(dqn_only), "--out", str(out), "--episodes", "200", "--no-report")
    assert skipped.returncode == 0 and not (out / "report.md").exists()
    done = sweep_main("--preset", str(dqn_only), "--out", str(out), "--episodes", "200")
    assert done.returncode == 0, done.stderr[-2000:]
    assert (
        f"report: {out / 'report.md'}" in done.stdout
        and "figures/initial_grp.png" in (out / "report.md").read_text()
    )


def test_a_run_file_of_another_configuration_is_refused_by_its_digest(tmp_path, finished_tiny_run):
    out, job = tmp_path / "out", finished_tiny_run.job
    shutil.copytree(finished_tiny_run.folder, out / job.slug)
    run = RunFolder(out, job.slug)
    assert run.read_curves() is not None and run.summary() is not None  # its own files: read
    other = RunFolder(tmp_path / "other", job.slug)  # the same run at another learning rate
    other.path.mkdir(parents=True)
    record = json.loads(run.file("config.json").read_text())
    other.write_config({**record, "dqn": {**record["dqn"], "lr": 0.5}})
    other.write_curves({"episode": np.arange(3)})
    shutil.copyfile(other.file("curves.npz"), run.file("curves.npz"))  # one file copied in alone
    with pytest.raises(SweepError, match=r"curves.npz is of another configuration than .*config.json"):
        run.read_curves()
    # placement is not configuration: the same run with its seeds sharded reads its files
    run.write_config({**record, "shard_seeds": True})
    assert run.summary() is not None and run.read_best() is not None
