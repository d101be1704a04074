"""Bad input gets one clear message: a ValueError naming the value in the library, an
``error:`` line and exit 2 on the command line; never a silently wrong result."""

import contextlib
import io
import shutil
from pathlib import Path

import jax
import jax.numpy as jnp
import pytest
from jax.experimental import checkify

from agents.dqn import DQNConfig
from agents.ppo import PPOConfig
from dsmc.esr import Run, RunConfig, StageConfig
from experiments.sweep import cli
from experiments.sweep.errors import SweepError
from experiments.sweep.presets import build_jobs, load_preset
from racetrack_jax import EnvParams, Racetrack, TrackError, load_track

TINY = Path(__file__).parent / "data" / "tiny.toml"


def _cli(module_main, *args) -> tuple[int, str]:
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            code = module_main(list(args))
        except SystemExit as exit_:
            code = exit_.code
    return code, err.getvalue()


@pytest.mark.parametrize(
    "kwargs", [dict(noise_prob=1.5), dict(noise_prob=-0.1), dict(max_steps=0), dict(discount=1.5)]
)
def test_env_params_out_of_range_are_refused(kwargs):
    with pytest.raises(ValueError, match=next(iter(kwargs))):
        EnvParams(**kwargs)


@pytest.mark.parametrize("action", [9, 100, -1, 2.5, jnp.array([1.0, 2.0])])
def test_a_concrete_action_outside_0_to_8_is_refused(action):
    env = Racetrack(load_track("barto-small"))
    _, state = env.reset(jax.random.key(0), env.default_params)
    with pytest.raises(ValueError, match="actions must be integers in 0..8"):
        env.step(jax.random.key(1), state, action, env.default_params)


def test_traced_actions_are_checked_under_checkify():
    env = Racetrack(load_track("barto-small"))
    params = env.default_params
    _, state = env.reset(jax.random.key(0), params)

    def step(action):
        env.assert_actions(action)
        return env.step(jax.random.key(1), state, action, params)[2]

    checked = checkify.checkify(jax.jit(step))
    assert checked(jnp.int32(42))[0].get() is not None  # caught, not clamped silently
    assert checked(jnp.int32(4))[0].get() is None


@pytest.mark.parametrize(
    "make, message",
    [
        (lambda: DQNConfig(eps_decay=1.005), "eps_decay must lie in"),
        (lambda: DQNConfig(eps_decay=0.0), "eps_decay must lie in"),
        (lambda: DQNConfig(hidden=(0,)), "hidden must be a non-empty list of whole numbers"),
        (lambda: DQNConfig(hidden=(-5,)), "hidden must be a non-empty list of whole numbers"),
        (lambda: PPOConfig(hidden=()), "hidden must be a non-empty list of whole numbers"),
        (lambda: StageConfig(method="eid", eps=1e-5), "more than an int32"),
        (
            lambda: RunConfig(
                episodes=5000, stage=StageConfig(method="eidp", strategy="random", limit="single")
            ),
            "would never run a stage: its first comes after W = 10000",
        ),
    ],
)
def test_configs_check_their_ranges_at_construction(make, message):
    with pytest.raises(ValueError, match=message):
        make()


def test_a_pseudo_budget_larger_than_the_state_space_is_refused_before_training():
    stage = StageConfig(method="eidp", strategy="random", limit="single", W=100, U=100, B=10**6)
    with pytest.raises(ValueError, match="B = 1000000 pseudo initial states exceed the"):
        Run(RunConfig(map="barto-small", episodes=200, seeds=1, snapshot_every=100, stage=stage))


def test_track_names_are_resolved_as_a_user_means_them(tmp_path, monkeypatch):
    with pytest.raises(TrackError, match="unknown map 'maze-smal'; did you mean 'maze-small'"):
        load_track("maze-smal")
    with pytest.raises(TrackError, match="a map name is empty"):
        load_track("")
    monkeypatch.chdir(tmp_path)
    (tmp_path / "maze").mkdir()  # a folder named like a shipped map does not hide it
    assert load_track("maze").shape == (29, 30)


@pytest.mark.parametrize(
    "maps, message",
    [
        (["maze-small,,"], "a map name is empty"),
        ([","], "a map name is empty"),
        ([":0.2"], "a map name is empty"),
        (["maze-small:0.1,maze-small:0.1"], "names maze-small:0.1 twice"),
        (["maze-small,maze-small"], "twice"),
        (["maze-small:1.5"], "noise 1.5 is not in [0, 1]"),
        (["maze-smal"], "did you mean 'maze-small'"),
    ],
)
def test_bad_map_entries_are_named(maps, message):
    with pytest.raises(SweepError, match=message.replace("[", r"\[").replace("]", r"\]")):
        build_jobs(load_preset(str(TINY)), maps[0].split(","))


def test_one_map_at_two_noises_gets_two_folders():
    jobs = build_jobs(load_preset(str(TINY)), ["maze-small:0.1", "maze-small:0.5"])
    assert len(jobs) == 4 and len({j.slug for j in jobs}) == 4
    assert {j.config.noise for j in jobs} == {0.1, 0.5}


def test_sweep_command_line_errors_are_one_line(tmp_path):
    code, err = _cli(
        cli.main, "--preset", str(TINY), "--address", "1.2.3.4:6379", "--out", str(tmp_path / "o")
    )
    assert code == 2 and "--address is the Ray cluster's address: use it with --executor ray" in err
    code, err = _cli(cli.main, "--preset", str(TINY), "--episodes", "50", "--out", str(tmp_path / "o"))
    assert code == 2 and "error:" in err and "Traceback" not in err
    assert not (tmp_path / "o").exists()


def test_report_and_bench_explain_themselves(tmp_path):
    from experiments import report
    from experiments.bench.__main__ import main as bench_main
    from experiments.sweep.files import atomic_write_json, write_table

    code, _ = _cli(report.main, "--help")
    assert code == 0
    row = {
        "agent": "DQN", "map": "barto-small", "noise": 0.1, "method": "none", "prop": "grp", "learner": "dqn",
        "strategy": "", "limit": "", "initial_grp": 0.5, "initial_return": 1.0, "initial_var": 1.0,
        "global_grp": 0.5, "global_return": 1.0,
    }  # fmt: skip
    write_table(tmp_path / "results.csv", [row])  # a table without its run folders
    code, err = _cli(report.main, str(tmp_path))
    assert code == 2 and "holds no finished runs (no */summary.json)" in err
    atomic_write_json(
        tmp_path / "DQN__barto-small__0.1" / "summary.json", {"row": {**row, "global_grp": "x"}}
    )
    code, err = _cli(report.main, str(tmp_path))
    assert code == 2 and "DQN on barto-small: global_grp = 'x' is not a number" in err
    atomic_write_json(tmp_path / "DQN__barto-small__0.1" / "summary.json", {"row": row})
    code, err = _cli(report.main, str(tmp_path))
    assert code == 2 and "has no best.npz" in err
    code, err = _cli(report.main, str(tmp_path / "nowhere"))
    assert code == 2 and "is no results folder" in err
    for bad, message in (("nope", "unknown map 'nope'"), (str(tmp_path / "x.track"), "no such track file")):
        code, err = _cli(bench_main, "env", "--map", bad)
        assert code == 2 and message in err


def test_crash_candidates_reads_the_run_its_folder_holds_and_refuses_bad_input(tmp_path, capsys):
    from experiments import crash_candidates
    from experiments.sweep.files import atomic_write_json
    from experiments.sweep.presets import build_jobs, job_record, load_preset

    jobs = build_jobs(load_preset(str(Path(__file__).parent / "data" / "tiny.toml")))  # DQN, EIDP-G
    run = tmp_path / "run"
    assert crash_candidates.main([str(run), "300"]) == 2
    assert "has no config.json: not a run folder" in capsys.readouterr().err
    atomic_write_json(run / "config.json", job_record(jobs[0]))
    assert crash_candidates.main([str(run), "300"]) == 2
    assert "DQN (the run in" in capsys.readouterr().err
    atomic_write_json(run / "config.json", job_record(jobs[1]))
    for args, message in (
        (["300"], "holds no call file of episode 300"),
        (["250"], "no snapshot at episode 250"),
        (["300", "--epsilon", "nan"], "--epsilon must lie in [0, 1], got nan"),
        (["300", "--psi", "1.5"], "--psi must lie in [0, 1]"),
        (["300", "--seed", "2"], "--seed must lie in 0..1"),
        (["300", "--episodes", "0"], "--episodes must lie in 1..1,000,000"),
    ):
        assert crash_candidates.main([str(run), *args]) == 2
        assert message in capsys.readouterr().err


@pytest.mark.parametrize("bad", [-1, 9, -9])
def test_a_policy_with_actions_outside_0_to_8_is_refused_by_dsmc(bad):
    import dsmc

    env = Racetrack(load_track("barto-small"))
    params = EnvParams(noise_prob=0.1, max_steps=20)
    policy = lambda obs: jnp.full(obs.shape[:-1], bad, jnp.int32)
    with pytest.raises(ValueError, match="actions outside 0..8"):
        dsmc.exact(env, params, policy)
    pos, vel = dsmc.start_states(env)
    with pytest.raises(ValueError, match="actions outside 0..8"):
        dsmc.evaluate(env, params, policy, pos, vel, jax.random.key(0), runs=4)
    with pytest.raises(ValueError, match="actions outside 0..8"):
        dsmc.evaluate(env, params, policy, pos, vel, jax.random.key(0), runs=4, batch=2)


@pytest.mark.parametrize("seeds", [[], [0, 0], [-1], [1.5]])
def test_train_refuses_seeds_that_are_no_seeds(seeds):
    from dsmc.esr import train

    config = RunConfig(map="barto-small", episodes=200, seeds=1, snapshot_every=100)
    with pytest.raises(ValueError, match="seeds must be distinct whole numbers >= 0"):
        train(config, jax.random.key(0), seeds=seeds)


def test_run_files_of_the_wrong_shape_and_paths_in_the_way_are_named(tmp_path, finished_tiny_run):
    from experiments import report
    from experiments.sweep.collect import collect
    from experiments.sweep.files import atomic_write_json
    from experiments.sweep.folder import RunFolder

    run = RunFolder(tmp_path / "shapes", "r")
    for bad in ([], {"best_by_seed": {}}, {"row": "x"}, {"row": {}, "best_by_seed": [0.5]}):
        atomic_write_json(run.file("summary.json"), bad)
        with pytest.raises(SweepError, match=r"summary.json is no run summary"):
            run.summary()
    source = tmp_path / "src"
    shutil.copytree(finished_tiny_run.folder, source / finished_tiny_run.folder.name)
    (tmp_path / "afile").write_text("")
    with pytest.raises(SweepError, match="--into .*afile is a file"):
        collect([source], tmp_path / "afile")
    with pytest.raises(SweepError, match="is the source .* itself"):
        collect([source], source)
    (source / "figures").write_text("")
    code, err = _cli(report.main, str(source))
    assert code == 2 and "figures is in the way: the report writes it as a folder" in err
    (source / "figures").unlink()
    (source / "report.md").mkdir()
    code, err = _cli(report.main, str(source))
    assert code == 2 and "report.md is in the way: the report writes it as a file" in err


def test_a_full_disk_leaves_the_old_file_and_no_temporary_one(tmp_path, monkeypatch):
    import errno
    import json
    import os

    import matplotlib.pyplot as plt

    from experiments import figures
    from experiments.sweep import files

    target = tmp_path / "summary.json"
    files.atomic_write_json(target, {"old": 1})

    def full(_):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", full)
    with pytest.raises(SweepError, match=r"cannot write .*summary.json: No space left on device"):
        files.atomic_write_json(target, {"new": 2})
    assert json.loads(target.read_text()) == {"old": 1} and sorted(tmp_path.iterdir()) == [target]
    monkeypatch.undo()
    monkeypatch.setattr(plt.Figure, "savefig", lambda self, path, **kw: full(path))
    with pytest.raises(SweepError, match=r"cannot write .*curves.png: No space left on device"):
        figures.save(plt.figure(), tmp_path / "figures", "curves")
    assert list((tmp_path / "figures").iterdir()) == []
