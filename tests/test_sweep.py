import contextlib
import csv
import dataclasses
import io
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
import types
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from agents.dqn import DQNConfig
from dsmc.esr import Run, driver
from experiments.report import main as report_main
from experiments.sweep import cli
from experiments.sweep.budget import space_memory
from experiments.sweep.errors import SweepError
from experiments.sweep.folder import FolderLock, RunFolder, atomic_write_json
from experiments.sweep.presets import build_jobs, load_preset
from experiments.sweep.runner import run_job
from racetrack_jax import FunctionPolicy, Racetrack, load_track

TINY = Path(__file__).parent / "data" / "tiny.toml"
ROOT = Path(__file__).resolve().parents[1]


def _sweep(*args, timeout=600):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run(
        [sys.executable, "-m", "experiments.sweep", *args, *([] if "--jobs" in args else ["--jobs", "1"])],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
    )


def _main(*args, command=cli.main):
    """The command in this process: returncode, stdout, stderr. Only what needs a process
    of its own (a kill, Ctrl-C, Ray, another device count) runs ``_sweep``; the rest shares
    this worker's compiled programs (a subprocess pays 5-20 s to import and load them)."""
    err, out = io.StringIO(), io.StringIO()
    if command is cli.main and "--jobs" not in args:
        args = (*args, "--jobs", "1")
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
        try:
            code = command(list(args))
        except SystemExit as exit_:  # argparse's usage errors
            code = exit_.code
    return types.SimpleNamespace(returncode=code, stdout=out.getvalue(), stderr=err.getvalue())


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_presets_expand_to_the_thesis_grids():
    g = build_jobs(load_preset("thesis-g"))
    assert len(g) == 3 * (2 + 2 * 16)
    assert {j.config.seeds for j in g} == {5} and {j.config.episodes for j in g} == {100_000}
    assert {(j.map, j.config.noise) for j in g} == {
        ("river-deadend", 0.5),
        ("maze", 0.25),
        ("hansen-bigger", 0.25),
    }
    r = build_jobs(load_preset("thesis-r"))
    staged = [j for j in r if j.config.stage.staged]
    assert {j.config.stage.block for j in staged} == {500} and {j.config.stage.error for j in staged} == {4.0}
    ppo = build_jobs(load_preset("thesis-ppo"))
    assert len(ppo) == 3 * (4 + 64) and {j.config.stage.psi_floor(j.config.learner) for j in ppo} == {0.4}
    es = build_jobs(load_preset("es"))
    assert all(j.config.random_start for j in es) and {j.config.stage.method for j in es} == {
        "none",
        "eid",
        "epr",
    }
    assert {j.slug for j in g}.__len__() == len(g)
    (five_one,) = [j for j in build_jobs(load_preset("section-5-1")) if j.agent == "EID-G"]
    assert five_one.map == "river-deadend" and five_one.config.stage.method == "eid"
    assert not five_one.config.random_start and five_one.config.noise == 0.5
    hansen = build_jobs(load_preset("hansen"))
    assert {j.config.stage.method for j in hansen} == {"none", "eidp", "eprp"}
    assert {j.config.stage.limit for j in hansen if j.config.stage.restarts} == {"regions2"}


def test_collision_rule_is_a_run_option(tmp_path):
    preset = tmp_path / "anywall.toml"
    preset.write_text(
        TINY.read_text().replace("random_start = false", 'random_start = false\ncollision = "any-wall"')
    )
    jobs = build_jobs(load_preset(str(preset)))
    assert {j.config.collision for j in jobs} == {"any-wall"}
    assert Run(jobs[0].config).env_params.collision == "any-wall"
    preset.write_text(preset.read_text().replace('"any-wall"', '"sideways"'))
    with pytest.raises(SweepError, match="collision must be one of"):
        build_jobs(load_preset(str(preset)))


def test_a_grid_that_cannot_fit_in_memory_is_refused_before_it_starts(tmp_path):
    preset = tmp_path / "huge.toml"
    text = TINY.read_text().replace("episodes = 400", "episodes = 100000").replace("capacity = 65536\n", "")
    preset.write_text(text.replace("seeds = 2", "seeds = 4000"))
    result = _main("--preset", str(preset), "--out", str(tmp_path / "o"))
    assert result.returncode == 2, result.stderr[-2000:]
    assert re.search(
        r"error: run DQN__barto-small__0.1 needs [\d.]+ GiB of replay memory and records \(4000 seeds",
        result.stderr,
    )
    assert not (tmp_path / "o" / "results.csv").exists() and not list((tmp_path / "o").glob("*/config.json"))


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/status").read_text().split("State:")[1].split()[0]
    except (FileNotFoundError, IndexError):
        return False
    return state != "Z"  # a zombie has died


def test_sweep_resumes_after_sigkill_with_the_same_table(tmp_path):
    whole = tmp_path / "whole"
    done = _main("--preset", str(TINY), "--out", str(whole), "--no-report")  # --jobs 1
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
    again = _main("--preset", str(TINY), "--out", str(killed), "--no-report")
    assert again.returncode == 0, again.stderr
    assert _rows(killed / "results.csv") == _rows(whole / "results.csv")
    # a third run skips everything and changes nothing
    before = (killed / "results.csv").read_bytes()
    assert _main("--preset", str(TINY), "--out", str(killed), "--no-report").returncode == 0
    assert (killed / "results.csv").read_bytes() == before
    # the report builds from the results folder
    report = _main(str(killed), command=report_main)
    assert report.returncode == 0, report.stderr
    text = (killed / "report.md").read_text()
    assert "figures/initial_grp.png" in text and (killed / "figures" / "initial_grp.pdf").exists()
    assert "figures/initial_grp_best_limit.png" in text  # one bar per strategy, its best limit


@pytest.mark.parametrize(
    "args, message",
    [
        (["--preset", "nonsense"], "unknown preset 'nonsense'"),
        (["--preset", str(TINY), "--maps", "atlantis"], "unknown map 'atlantis'"),
        (["--preset", str(TINY), "--episodes", "150"], "must be a multiple of L"),
        (["--preset", str(TINY), "--seeds", "0"], "--seeds must be at least 1"),
        (["--preset", str(TINY), "--maps", "maze:abc"], "--maps maze:abc: noise 'abc' is not a number"),
    ],
)
def test_bad_input_exits_2_with_a_message(tmp_path, args, message):
    result = _main(*args, "--out", str(tmp_path / "out"))
    assert result.returncode == 2 and message in result.stderr
    assert not (tmp_path / "out" / "results.csv").exists()


def test_malformed_preset_and_unknown_strategy(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("episodes = [\n")
    result = _main("--preset", str(bad), "--out", str(tmp_path / "o"))
    assert result.returncode == 2 and "malformed TOML" in result.stderr
    bad.write_text(TINY.read_text().replace('strategy = ["crash"]', 'strategy = ["teleport"]'))
    result = _main("--preset", str(bad), "--out", str(tmp_path / "o"))
    assert result.returncode == 2 and "strategy in" in result.stderr


def test_out_holding_a_different_config_is_refused(tmp_path):
    out = tmp_path / "out"
    first = build_jobs(load_preset(str(TINY)))
    atomic_write_json(out / "sweep.json", {"preset": "x", "jobs": {first[0].slug: {"agent": "other"}}})
    atomic_write_json(out / first[0].slug / "config.json", {"agent": "other"})  # it ran
    result = _main("--preset", str(TINY), "--out", str(out))
    assert result.returncode == 2 and "holds results of a different config" in result.stderr


def test_ray_executor_on_a_local_cluster(tmp_path):
    ray = pytest.importorskip("ray")
    context = ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        address = context.address_info["address"]
        out = tmp_path / "ray"
        on_ray = ["--preset", str(TINY), "--out", str(out), "--executor", "ray", "--address", address]
        on_ray += ["--no-report", "--episodes", "200"]
        result = _sweep(*on_ray)
        assert result.returncode == 0, result.stderr[-3000:]
        rows = _rows(out / "results.csv")
        assert [r["agent"] for r in rows] == ["DQN", "EIDP-G crash single"]
        for run in out.glob("*/summary.json"):  # each run executed in a Ray worker process
            process = json.loads(run.read_text())["process"]
            assert process["ray_node"] and process["ray_worker"] and process["pid"] != os.getpid()
        again = _sweep(*on_ray)
        assert again.returncode == 0 and _rows(out / "results.csv") == rows  # finished runs are skipped
        # --jobs 2 (each run in its own local process) gives the same results and layout; the
        # SIGKILL test compares --jobs 2 with --jobs 1
        jobs = _sweep("--preset", str(TINY), "--out", str(tmp_path / "jobs"), *on_ray[-3:], "--jobs", "2")
        assert jobs.returncode == 0 and _rows(tmp_path / "jobs" / "results.csv") == rows
        pids = {
            json.loads(p.read_text())["process"]["pid"] for p in (tmp_path / "jobs").glob("*/summary.json")
        }
        assert len(pids) == 2  # each run in its own process
    finally:
        ray.shutdown()


def test_dry_run_prints_the_grid_and_a_measured_estimate(tmp_path):
    result = _main("--preset", str(TINY), "--out", str(tmp_path / "o"), "--dry-run")
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()
    assert lines[0].split()[:2] == ["agent", "map"]
    assert any(line.startswith("DQN") and "barto-small" in line for line in lines)
    likely, low, high = map(
        float,
        re.search(
            r"estimated ([\d.]+) hours in total on this machine \(([\d.]+) to ([\d.]+)\)", result.stdout
        ).groups(),
    )
    assert lines[0].split()[-5:] == ["GiB", "hours", "(likely,", "range)", "basis"]  # replay memory per run
    assert re.search(r"memory of the largest run: [\d.]+ GiB", result.stdout)
    assert lines[0].split()[-6:-4] == ["states", "GiB"]  # the exact state space's memory
    assert 0 <= low <= likely <= high
    assert not (tmp_path / "o").exists()  # a dry run writes nothing


def _divergent_preset(tmp_path, lr="1.0e12", extra=""):
    text = TINY.read_text().replace("capacity = 65536", f"capacity = 65536\nlr = {lr}")
    text = text.replace("random_start = false", f"random_start = false\n{extra}")
    path = tmp_path / "diverge.toml"
    path.write_text(text)
    return path


def test_a_diverged_run_stops_with_a_clear_error_and_keeps_its_calls(tmp_path):
    out = tmp_path / "out"
    # one run at a time (_sweep's default): the second run must not have started when the first stops
    result = _main("--preset", str(_divergent_preset(tmp_path)), "--out", str(out), "--no-report")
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
    again = _main("--preset", str(fixed), "--out", str(out), "--no-report")
    assert again.returncode == 0, again.stderr[-2000:]
    assert {r["agent"] for r in _rows(out / "results.csv")} == {"DQN", "EIDP-G crash single"}
    assert not list(out.glob("*/checkpoint.pkl"))  # a finished run leaves no checkpoint behind


def test_mark_masks_diverged_seeds_out_of_the_best_snapshot(tmp_path, monkeypatch):
    """With on_divergence = "mark" a diverged seed trains on, is logged, and its snapshots
    are never chosen; the results row names it."""
    preset = _divergent_preset(tmp_path, lr="8.0e-4", extra='on_divergence = "mark"')
    job = build_jobs(load_preset(str(preset)), episodes=200)[0]
    calls = []

    def seed0_diverges_from_call_1(records):
        calls.append(1)
        return {0: "non-finite network parameters (test)"} if len(calls) >= 2 else {}

    monkeypatch.setattr(driver, "diverged", seed0_diverges_from_call_1)
    summary = run_job(job, tmp_path / "out")
    assert summary["row"]["diverged_seeds"] == "0" and summary["row"]["best_seed"] == 1
    assert summary["diverged_seeds"] == [0] and list(summary["best_by_seed"]) == ["1"]
    log = (tmp_path / "out" / job.slug / "log.txt").read_text()
    assert "marked: seed 0 diverged in call 1" in log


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


def test_colliding_agent_folders_and_an_out_that_is_a_file_are_refused(tmp_path):
    preset = tmp_path / "twins.toml"
    preset.write_text(
        TINY.read_text().replace('name = "DQN"', 'name = "DQN a"')
        + '\n[[agents]]\nname = "DQN_a"\nlearner = "dqn"\nmethod = "none"\n'
    )
    with pytest.raises(
        SweepError, match="agents 'DQN a' and 'DQN_a' map to the same folder 'DQN_a__barto-small__0.1'"
    ):
        build_jobs(load_preset(str(preset)))
    out = tmp_path / "file"
    out.write_text("not a folder")
    result = _main("--preset", str(TINY), "--out", str(out))
    assert result.returncode == 2 and f"error: --out {out} is a file, not a folder" in result.stderr


def test_a_changed_track_is_not_resumed_and_progress_shows_off_a_terminal(tmp_path):
    track = tmp_path / "strip.track"
    track.write_text("dim: 3 12\nxxxxxxxxxxxx\ns..........g\nxxxxxxxxxxxx\n")
    preset = tmp_path / "strip.toml"
    preset.write_text(
        f'episodes = 200\nseeds = 1\nsnapshot_every = 100\n[[maps]]\nname = "{track}"\nnoise = 0.0\n'
        '[dqn]\nbatch_size = 64\n[[agents]]\nname = "DQN"\nlearner = "dqn"\nmethod = "none"\n'
    )
    out = tmp_path / "out"
    first = _main("--preset", str(preset), "--out", str(out), "--no-report", "--episodes", "100")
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
    again = _main("--preset", str(preset), "--out", str(out), "--no-report", "--episodes", "100")
    assert (
        again.returncode == 2
        and "error: the track" in again.stderr
        and "changed since the run" in again.stderr
    )


@pytest.mark.parametrize(
    "old, new, message",
    [
        ("episodes = 400", "episods = 400", "unknown key 'episods'; did you mean 'episodes'?"),
        ("noise = 0.1", "nosie = 0.1", "[[maps]] #1: unknown key 'nosie'; did you mean 'noise'?"),
        ("[dqn]", "[dqnn]", "unknown key 'dqnn'; did you mean 'dqn'?"),
        ("random_start = false", 'random_start = "no"', "random_start = 'no' is not of type bool"),
        ("batch_size = 64", "batch_size = 1.5", "[dqn]: batch_size = 1.5 is not of type int"),
        ("seeds = 2", "seeds = true", "seeds = True is not of type int"),
        ("batch_size = 64", 'batch_size = 64\nhidden = "64"', "[dqn]: hidden = '64' is not of type tuple"),
        ("noise = 0.1", 'noise = "abc"', "[[maps]] #1: noise = 'abc' is not of type float"),
        ("snapshot_every = 100", "snapshot_every = 0", "snapshot_every must be positive"),
        ('name = "DQN"', 'name = "DQN {foo}"', "agent name template 'DQN {foo}': no setting 'foo'"),
        ('limit = "single"', 'limt = "single"', "unknown key 'limt'; did you mean 'limit'?"),
    ],
)
def test_presets_are_strict(tmp_path, old, new, message):
    preset = tmp_path / "p.toml"
    assert old in TINY.read_text()
    preset.write_text(TINY.read_text().replace(old, new, 1))
    with pytest.raises(SweepError) as err:
        build_jobs(load_preset(str(preset)))
    assert message in str(err.value) and str(preset) in str(err.value), str(err.value)


def test_a_missing_preset_file_says_so_and_layer_sizes_are_read(tmp_path):
    with pytest.raises(SweepError, match="no such preset file"):
        load_preset(str(tmp_path / "absent.toml"))
    preset = tmp_path / "p.toml"
    preset.write_text(TINY.read_text().replace("batch_size = 64", "batch_size = 64\nhidden = [32, 32]"))
    assert {j.config.dqn.hidden for j in build_jobs(load_preset(str(preset)))} == {(32, 32)}


def test_an_unreachable_ray_address_is_a_clear_error(tmp_path):
    result = _main(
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
    assert _main("--preset", str(dqn_only), "--out", str(out), *short).returncode == 0
    second = _main("--preset", str(eidp_only), "--out", str(out), *short)
    assert second.returncode == 0, second.stderr[-2000:]
    assert [r["agent"] for r in _rows(out / "results.csv")] == [
        "DQN",
        "EIDP-G crash single",
    ]  # both commands' runs
    # a second sweep on a locked folder fails at once, naming the holder
    with FolderLock(out):
        locked = _main("--preset", str(dqn_only), "--out", str(out), *short)
    assert (
        locked.returncode == 2 and f"another sweep (pid {os.getpid()}) is running on {out}" in locked.stderr
    )
    # corrupt state names its file and the way out
    (out / "sweep.json").write_text("{ not json")
    broken = _main("--preset", str(dqn_only), "--out", str(out), *short)
    assert broken.returncode == 2 and f"{out / 'sweep.json'} is corrupt or unreadable" in broken.stderr
    (out / "sweep.json").unlink()
    run = out / "DQN__barto-small__0.1"
    (run / "summary.json").unlink()  # unfinished again: it resumes from its checkpoint...
    other = Run(build_jobs(load_preset(str(TINY)), episodes=200)[1].config)  # another run's state
    RunFolder(out, run.name).save_checkpoint(other.checkpoint(other.init(jax.random.key(0))), {})
    mismatch = _main("--preset", str(dqn_only), "--out", str(out), *short)
    assert mismatch.returncode == 2 and "does not match this run's state" in mismatch.stderr
    assert "--restart-run DQN__barto-small__0.1" in mismatch.stderr and "Traceback" not in mismatch.stderr
    (run / "checkpoint.pkl").write_bytes(b"garbage")
    corrupt = _main("--preset", str(dqn_only), "--out", str(out), *short)
    assert corrupt.returncode == 2 and "checkpoint.pkl is corrupt" in corrupt.stderr
    restarted = _main(
        "--preset", str(dqn_only), "--out", str(out), *short, "--restart-run", "DQN__barto-small__0.1"
    )
    assert restarted.returncode == 0, restarted.stderr[-2000:]
    assert [r["agent"] for r in _rows(out / "results.csv")] == ["DQN", "EIDP-G crash single"]
    # the report refuses a hand-edited table with a line
    (out / "results.csv").write_text("agent,map\nDQN,barto-small\n")
    report = _main(str(out), command=report_main)
    assert report.returncode == 2 and "lacks the columns method, initial_grp" in report.stderr
    (out / "results.csv").write_text("")
    report = _main(str(out), command=report_main)
    assert report.returncode == 2 and "holds no runs" in report.stderr


def test_missing_call_files_are_found_at_resume(tmp_path, finished_tiny_run):
    out, job = tmp_path / "out", finished_tiny_run.job
    run = out / job.slug
    shutil.copytree(finished_tiny_run.folder, run)
    (run / "summary.json").unlink()
    assert not (run / "checkpoint.pkl").exists()  # a finished run left none; make an unfinished one
    plan_run = Run(job.config)
    state = plan_run.init(jax.random.key(0))
    state.emitted = 2
    state.position = dict.fromkeys(state.position, 2)
    RunFolder(out, job.slug).save_checkpoint(plan_run.checkpoint(state), {})
    (run / "call-0001.npz").unlink()
    with pytest.raises(SweepError, match=r"call-0001.npz is missing; run again with --restart-run"):
        run_job(job, out)


def test_a_map_whose_exact_state_space_cannot_fit_is_refused_before_training(tmp_path):
    rows = ["x" * 400] + ["s" + "." * 398 + "g" for _ in range(398)] + ["x" * 400]
    track = tmp_path / "huge.track"
    track.write_text("dim: 400 400\n" + "\n".join(rows) + "\n")
    maps = f'[[maps]]\nname = "{track}"\nnoise = 0.1\n'
    preset = tmp_path / "huge.toml"
    text = TINY.read_text()
    preset.write_text(text.split("[[maps]]")[0] + maps + "[stage]" + text.split("[stage]")[1])
    result = _main("--preset", str(preset), "--out", str(tmp_path / "o"))
    assert result.returncode == 2, result.stderr[-2000:]
    assert re.search(
        r"GiB for the exact state space, more than this machine's [\d.]+ GiB allow", result.stderr
    )
    assert not list((tmp_path / "o").glob("*/config.json"))
    plain = [j for j in build_jobs(load_preset(str(preset))) if not j.config.stage.staged]
    assert space_memory(plain[0], "smc") == 0 and space_memory(plain[0], "exact") > 2**34


def test_ctrl_c_stops_with_one_line(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = tmp_path / "interrupted"
    proc = subprocess.Popen(
        [sys.executable, "-m", "experiments.sweep", "--preset", str(TINY), "--no-report", "--out", str(out)],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    deadline = time.time() + 300
    while time.time() < deadline and not list(out.glob("DQN*/call-0000.npz")):
        time.sleep(0.2)
    proc.send_signal(signal.SIGINT)
    _, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 130, stderr[-2000:]
    assert stderr.strip().splitlines()[-1].startswith("stopped: run the same command again to resume")
    assert "Traceback" not in stderr


def test_every_method_is_judged_on_the_same_snapshots():
    """A staged run's calls also end at its selection points; only the snapshot boundaries
    (and the last call) are snapshots, so EIDP and DQN pick their best from as many."""
    from dsmc.esr import Run, RunConfig, StageConfig

    eidp = StageConfig(method="eidp", strategy="random", limit="single", W=100, L=100, U=100)
    for stage, calls in ((eidp, 10), (StageConfig(), 4)):
        config = RunConfig(map="barto-small", episodes=1000, seeds=1, snapshot_every=300, stage=stage)
        plan = Run(config).plan()
        assert len(plan) == calls
        assert [call.end for call in plan if call.snapshot] == [300, 600, 900, 1000]


def test_config_changes_name_each_setting_and_ignore_what_a_run_does_not_read():
    from experiments.sweep.folder import config_changes
    from experiments.sweep.presets import job_record

    dqn, eidp = build_jobs(load_preset(str(TINY)))[:2]
    record = job_record(eidp)
    changed = json.loads(json.dumps(record))
    changed["stage"]["U"], changed["dqn"]["lr"] = 400, 1e-3
    assert config_changes(record, changed) == ["dqn.lr: 0.0008 -> 0.001", "stage.U: 200 -> 400"]
    # a record written before a setting existed holds its default then
    older = json.loads(json.dumps(record))
    del older["ppo"]["cap_terminal"], older["stage"]["candidates"]
    assert config_changes(older, record) == []
    # a plain DQN run does not read the stage schedule, nor PPO's section
    plain, other = job_record(dqn), job_record(dqn)
    other["stage"]["eidp_share"], other["ppo"]["entropy"] = "joint", 0.5
    assert config_changes(plain, other) == []
    other["stage"]["prop"] = "return"  # the final evaluation's metric
    assert config_changes(plain, other) == ["stage.prop: 'grp' -> 'return'"]


def test_the_estimate_takes_its_episode_length_from_finished_runs(tmp_path):
    from experiments.sweep.budget import estimate

    job = build_jobs(load_preset(str(TINY)), episodes=200)[0]  # DQN on barto-small, noise 0.1
    row = {
        "map": "barto-small",
        "noise": 0.1,
        "learner": "dqn",
        "method": "none",
        "mean_episode_length": 20.0,
    }
    atomic_write_json(tmp_path / "done" / "summary.json", {"row": row})
    uncalibrated, calibrated = estimate([job])[0], estimate([job], [tmp_path])[0]
    assert uncalibrated.basis == "uncalibrated" and calibrated.basis == "finished runs"
    assert uncalibrated.low <= uncalibrated.likely <= uncalibrated.high
    assert calibrated.low < calibrated.likely < calibrated.high
    twice = {**row, "mean_episode_length": 40.0}
    atomic_write_json(tmp_path / "done" / "summary.json", {"row": twice})
    longer = estimate([job], [tmp_path])[0]
    assert longer.likely > calibrated.likely  # the steps scale with the measured length
    # a statistical final evaluation: its rollouts measured, up to 10 tied global evaluations
    smc = estimate([job], [tmp_path], "smc")[0]
    assert 0 < smc.low < smc.likely < smc.high and smc.likely != longer.likely


def test_the_wall_time_of_runs_at_once_follows_the_executors_order():
    from experiments.sweep.budget import wall_seconds

    assert wall_seconds([3.0, 1.0, 1.0, 1.0], 1) == 6.0
    assert wall_seconds([3.0, 1.0, 1.0, 1.0], 2) == 3.0  # the three short ones beside the long one
    assert wall_seconds([1.0, 1.0, 3.0], 2) == 4.0  # the long one starts when a worker frees
    assert wall_seconds([2.0], 4) == 2.0


def test_the_dry_run_prints_the_wall_time_of_runs_at_once(capsys):
    from experiments.sweep import budget

    jobs = build_jobs(load_preset(str(TINY)))
    costs = [budget.Estimate(1800.0, 3600.0, 7200.0, "uncalibrated")] * len(jobs)
    budget.print_estimate(jobs, costs, [0.0] * len(jobs), [0.0] * len(jobs), n_jobs=2, factor=1.5)
    out = capsys.readouterr().out
    assert f"{len(jobs)} runs, estimated {len(jobs):.1f} hours in total" in out  # one after another
    wall = budget.wall_seconds([1.5 * 3600.0] * len(jobs), 2) / 3600
    assert f"with --jobs 2: {wall:.1f} hours of wall time" in out and "1.50 times as long" in out
    budget.print_estimate(jobs, costs, [0.0] * len(jobs), [0.0] * len(jobs), n_jobs=1)
    assert "with --jobs" not in capsys.readouterr().out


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
    assert by_agent(_rows(tmp_path / "kept" / "results.csv")) == by_agent(_rows(source / "results.csv"))
    with pytest.raises(SweepError, match="no such results folder"):
        collect([tmp_path / "absent"], tmp_path / "kept")
