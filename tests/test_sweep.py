"""The sweep's grid: bad input, the folder's config and the cost estimate."""

import json
import re

import pytest
from sweep_helpers import TINY, sweep_main

from dsmc.esr import Run
from experiments.sweep.budget import space_memory
from experiments.sweep.errors import SweepError
from experiments.sweep.files import atomic_write_json
from experiments.sweep.presets import build_jobs, load_preset, select_agents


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


def test_the_memory_check_counts_the_networks_and_their_optimiser(tmp_path):
    """Wide networks for many seeds: a small replay, but 4 copies (online, target, Adam's two
    moments) of 2 x 4096^2 weights per seed, about 256 MiB, for 1,000 seeds."""
    preset = tmp_path / "wide.toml"
    text = (
        TINY.read_text().replace("seeds = 2", "seeds = 1000").replace("capacity = 65536", "capacity = 4096")
    )
    preset.write_text(text.replace("batch_size = 64", "batch_size = 64\nhidden = [4096, 4096]"))
    result = sweep_main("--preset", str(preset), "--out", str(tmp_path / "o"), "--dry-run")
    assert result.returncode == 2, result.stderr[-2000:]
    need = float(
        re.search(r"needs ([\d.]+) GiB for its learners \(networks, optimiser, replay\)", result.stderr)[1]
    )
    assert need > 240  # 1,000 x (4 x 2 x 4096^2 x 4 bytes): the networks, not the 4,096-slot replay


def test_a_grid_that_cannot_fit_in_memory_is_refused_before_it_starts(tmp_path):
    preset = tmp_path / "huge.toml"
    text = TINY.read_text().replace("episodes = 400", "episodes = 100000").replace("capacity = 65536\n", "")
    preset.write_text(text.replace("seeds = 2", "seeds = 1000"))
    result = sweep_main("--preset", str(preset), "--out", str(tmp_path / "o"))
    assert result.returncode == 2, result.stderr[-2000:]
    assert re.search(
        r"error: run DQN__barto-small__0.1 needs [\d.]+ GiB for its learners \(networks, optimiser, replay\) and records \(1000 seeds",
        result.stderr,
    )
    assert not (tmp_path / "o" / "results.csv").exists() and not list((tmp_path / "o").glob("*/config.json"))


@pytest.mark.parametrize(
    "args, message",
    [
        (["--preset", "nonsense"], "unknown preset 'nonsense'"),
        (["--preset", str(TINY), "--maps", "atlantis"], "unknown map 'atlantis'"),
        (["--preset", str(TINY), "--episodes", "150"], "must be a multiple of L"),
        (["--preset", str(TINY), "--seeds", "0"], "--seeds must be at least 1"),
        (["--preset", str(TINY), "--maps", "maze:abc"], "--maps maze:abc: noise 'abc' is not a number"),
        (
            ["--preset", str(TINY), "--agents", "DQM"],
            "--agents 'DQM': no such agent type in this grid; did you",
        ),
        (["--preset", str(TINY), "--agents", ""], "--agents '': no such agent type"),
    ],
)
def test_bad_input_exits_2_with_a_message(tmp_path, args, message):
    result = sweep_main(*args, "--out", str(tmp_path / "out"))
    assert result.returncode == 2 and message in result.stderr
    assert not (tmp_path / "out" / "results.csv").exists()


def test_agents_picks_agent_types_of_the_grid_in_its_order():
    jobs = build_jobs(load_preset(str(TINY)))
    names = list(dict.fromkeys(j.agent for j in jobs))
    assert len(names) == 2
    (second,) = select_agents(jobs, [names[1]])
    assert second.agent == names[1] and second == [j for j in jobs if j.agent == names[1]][0]
    assert select_agents(jobs, [names[1], f" {names[0]}"]) == jobs  # the preset's order


def test_malformed_preset_and_unknown_strategy(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("episodes = [\n")
    result = sweep_main("--preset", str(bad), "--out", str(tmp_path / "o"))
    assert result.returncode == 2 and "malformed TOML" in result.stderr
    bad.write_text(TINY.read_text().replace('strategy = ["crash"]', 'strategy = ["teleport"]'))
    result = sweep_main("--preset", str(bad), "--out", str(tmp_path / "o"))
    assert result.returncode == 2 and "strategy must be one of" in result.stderr


def test_out_holding_a_different_config_is_refused(tmp_path):
    out = tmp_path / "out"
    first = build_jobs(load_preset(str(TINY)))
    atomic_write_json(out / "sweep.json", {"preset": "x", "jobs": {first[0].slug: {"agent": "other"}}})
    atomic_write_json(out / first[0].slug / "config.json", {"agent": "other"})  # it ran
    result = sweep_main("--preset", str(TINY), "--out", str(out))
    assert result.returncode == 2 and "holds results of a different config" in result.stderr


@pytest.mark.slow
def test_dry_run_prints_the_grid_and_a_measured_estimate(tmp_path):
    result = sweep_main("--preset", str(TINY), "--out", str(tmp_path / "o"), "--dry-run")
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
    assert lines[0].split()[-5:] == ["GiB", "hours", "(likely,", "range)", "basis"]  # learner memory per run
    assert re.search(r"memory of the largest run: [\d.]+ GiB", result.stdout)
    assert lines[0].split()[-6:-4] == ["states", "GiB"]  # the exact state space's memory
    assert 0 <= low <= likely <= high
    assert not (tmp_path / "o").exists()  # a dry run writes nothing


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
    result = sweep_main("--preset", str(TINY), "--out", str(out))
    assert result.returncode == 2 and f"error: --out {out} is a file, not a folder" in result.stderr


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
        ("snapshot_every = 100", "snapshot_every = 0", "snapshot_every must lie in"),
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


def test_a_map_whose_exact_state_space_cannot_fit_is_refused_before_training(tmp_path):
    rows = ["x" * 400] + ["s" + "." * 398 + "g" for _ in range(398)] + ["x" * 400]
    track = tmp_path / "huge.track"
    track.write_text("dim: 400 400\n" + "\n".join(rows) + "\n")
    maps = f'[[maps]]\nname = "{track}"\nnoise = 0.1\n'
    preset = tmp_path / "huge.toml"
    text = TINY.read_text()
    preset.write_text(text.split("[[maps]]")[0] + maps + "[stage]" + text.split("[stage]")[1])
    result = sweep_main("--preset", str(preset), "--out", str(tmp_path / "o"))
    assert result.returncode == 2, result.stderr[-2000:]
    assert re.search(
        r"GiB for the exact state space, more than this machine's [\d.]+ GiB allow", result.stderr
    )
    assert not list((tmp_path / "o").glob("*/config.json"))
    plain = [j for j in build_jobs(load_preset(str(preset))) if not j.config.stage.staged]
    assert space_memory(plain[0], "smc") == 0 and space_memory(plain[0], "exact") > 2**34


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
    from experiments.sweep.files import config_changes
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
    placed = json.loads(json.dumps(record)) | {"shard_seeds": True}  # where the seeds run, not what
    assert config_changes(record, placed) == []


@pytest.mark.slow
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
    uncalibrated, calibrated = estimate([job])[0], estimate([job], tmp_path)[0]
    assert uncalibrated.basis == "probe, uncalibrated" and calibrated.basis == "probe, lengths of its kind"
    assert uncalibrated.low <= uncalibrated.likely <= uncalibrated.high
    assert calibrated.low < calibrated.likely < calibrated.high
    twice = {**row, "mean_episode_length": 40.0}
    atomic_write_json(tmp_path / "done" / "summary.json", {"row": twice})
    longer = estimate([job], tmp_path)[0]
    assert longer.likely > calibrated.likely  # the steps scale with the measured length
    # a statistical final evaluation: its rollouts measured, up to 10 tied global evaluations
    smc = estimate([job], tmp_path, "smc")[0]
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
    costs = [budget.Estimate(1800.0, 3600.0, 7200.0, "probe, uncalibrated")] * len(jobs)
    budget.print_estimate(jobs, costs, [0.0] * len(jobs), [0.0] * len(jobs), n_jobs=2, factor=1.5)
    out = capsys.readouterr().out
    assert f"{len(jobs)} runs, estimated {len(jobs):.1f} hours in total" in out  # one after another
    wall = budget.wall_seconds([1.5 * 3600.0] * len(jobs), 2) / 3600
    assert f"with --jobs 2: {wall:.1f} hours of wall time" in out and "1.50 times as long" in out
    budget.print_estimate(jobs, costs, [0.0] * len(jobs), [0.0] * len(jobs), n_jobs=1)
    out = capsys.readouterr().out
    assert "with --jobs" not in out and "busy" not in out


def test_the_dry_run_says_when_it_measured_beside_other_work(capsys):
    """Its speed and probes are measured here and now: on a busy machine the table says so."""
    from experiments.sweep import budget

    jobs = build_jobs(load_preset(str(TINY)))
    costs = [budget.Estimate(1800.0, 3600.0, 7200.0, "committed run")] * len(jobs)
    budget.print_estimate(jobs, costs, [0.0] * len(jobs), [0.0] * len(jobs), load=2.1)
    assert "busy while this was measured (load average 2.1 on" in capsys.readouterr().out
    budget.print_estimate(jobs, costs, [0.0] * len(jobs), [0.0] * len(jobs), load=0.3)
    assert "busy" not in capsys.readouterr().out


def test_default_jobs_follow_the_cores_this_process_may_use(monkeypatch):
    from experiments.sweep import executors

    monkeypatch.setattr(executors.os, "sched_getaffinity", lambda pid: {1}, raising=False)
    assert executors.usable_cores() == 1 and executors.default_jobs(4) == 1
    monkeypatch.setattr(executors.os, "sched_getaffinity", lambda pid: {0, 1, 2}, raising=False)
    assert executors.default_jobs(2) == 2 and executors.default_jobs(5) == 3


def test_run_folders_are_told_apart_by_map_file_noise_and_length(tmp_path):
    from experiments.sweep.folder import run_slug

    assert (
        run_slug("EIDP-G random max", "river-deadend", 0.5) == "EIDP-G_random_max__river-deadend__0.5"
    )  # kept
    assert run_slug("DQN", "maze", 0.0) == "DQN__maze__0"
    assert run_slug("DQN", "a/foo.track", 0.1) != run_slug("DQN", "b/foo.track", 0.1)
    assert run_slug("DQN", "maze", 0.1000004) != run_slug("DQN", "maze", 0.1000001)
    assert len(run_slug("A" * 400, "maze", 0.25).encode()) < 255
    assert run_slug("A" * 400, "maze", 0.25) != run_slug("A" * 399 + "B", "maze", 0.25)
    # two maps (and two noises) whose folders would meet are refused before any work
    for name in ("x y", "x_y"):
        (tmp_path / f"{name}.track").write_text("dim: 3 5\nxxxxx\nsg..x\nxxxxx\n")
    both = f'[[maps]]\nname = "{tmp_path}/x y.track"\nnoise = 0.1\n\n[[maps]]\nname = "{tmp_path}/x_y.track"\nnoise = 0.1\n'
    preset = tmp_path / "two.toml"
    text = TINY.read_text()
    start = text.index("[[maps]]")
    end = text.index("[stage]")
    preset.write_text(text[:start] + both + "\n" + text[end:])
    slugs = {job.slug for job in build_jobs(load_preset(str(preset)))}
    assert len(slugs) == 4  # 2 agents x 2 maps, each in a folder of its own


def test_a_track_file_is_kept_by_its_absolute_path(tmp_path, monkeypatch):
    import shutil

    from racetrack_jax import load_track, shipped_maps

    (tmp_path / "rel").mkdir()
    shutil.copyfile(shipped_maps()["barto-small"], tmp_path / "rel" / "foo.track")
    preset = tmp_path / "p.toml"
    text = TINY.read_text().replace('name = "barto-small"', 'name = "rel/foo.track"')
    preset.write_text(text.replace('limit = "single"', 'limit = "single"\nmaps = ["rel/foo.track"]'))
    monkeypatch.chdir(tmp_path)
    jobs = build_jobs(load_preset(str(preset)))
    assert len(jobs) == 2 and {j.map for j in jobs} == {str(tmp_path / "rel" / "foo.track")}
    monkeypatch.chdir(tmp_path / "rel")  # the run's config.json names a file found from anywhere
    assert load_track(jobs[0].config.map).digest == load_track("barto-small").digest
    assert {j.map for j in build_jobs(load_preset("quick"))} == {"maze-small"}  # a shipped map keeps its name
