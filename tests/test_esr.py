import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from agents.dqn import DQNConfig
from dsmc.esr import Run, RunConfig, train
from dsmc.esr.stages import Evaluator, StageConfig, rescaled_return
from dsmc.smc import rollout_sums

FAST_DQN = DQNConfig(eps_decay=0.99, capacity=1 << 16, batch_size=64)


def _run(map_name="barto-small", episodes=600, seeds=2, **stage):
    stage = StageConfig(**{"W": 100, "L": 100, "U": 200, "evaluation": "exact", **stage})
    return Run(
        RunConfig(
            map=map_name,
            noise=0.1,
            episodes=episodes,
            seeds=seeds,
            stage=stage,
            dqn=FAST_DQN,
            snapshot_every=100,
        )
    )


def _execute(run, key=0, seeds=None):
    """The run's final state (every seed) and its calls' results."""
    state = run.init(jax.random.key(key), seeds)
    out = list(run.calls(state))
    return run.all_seeds(state), [result for _, result in out]


@pytest.mark.slow
def test_schedule_first_evaluation_after_w_then_every_l_and_selection_every_u():
    run = _run(episodes=1400, W=200, U=400, method="eidp", strategy="crash", limit="regions2")
    plan = run.plan()
    assert [c.end for c in plan] == list(range(100, 1401, 100))  # snapshots every 100 episodes
    final, out = _execute(run)
    psi = np.concatenate([r.records["psi"] for r in out])  # [blocks, S]: after each block's stages
    assert np.isnan(psi[0]).all()  # pre-training: no stage before W
    assert (psi[1:] >= 0.2 - 1e-6).all()  # from W on after every block of L, psi_min at least
    e_orig = np.concatenate([r.records["e_orig"] for r in out])
    assert e_orig.shape == (14, 2, run.n_orig) and np.isfinite(e_orig[1:]).all()
    selected = [(i, list(r.selections["episode"])) for i, r in enumerate(out) if len(r.selections["episode"])]
    assert selected == [(1, [200]), (5, [600]), (9, [1000])]  # at W and W + kU, before the last episode
    assert out[1].selections["pseudo"].shape == (1, 2, run.hooks.budget)
    np.testing.assert_array_equal(np.asarray(final.hook_state.pseudo.sets), 3)
    np.testing.assert_array_equal(np.asarray(final.episodes), 1400)
    # the stage counts (what the cost estimate charges) are the stages this schedule runs
    assert run.config.schedule.counts() == (np.isfinite(psi[:, 0]).sum(), len(selected))


@pytest.mark.slow
def test_eidp_pseudo_start_share_follows_psi():
    run = _run(
        episodes=1000,
        method="eidp",
        strategy="random",
        limit="single",
        psi_min=0.3,
        psi_max=0.3,
    )
    _, out = _execute(run)
    region = np.concatenate([r.records["region"] for r in out])  # [blocks, S, L]
    psi = np.concatenate([r.records["psi"] for r in out])
    shares = (region[2:] >= run.n_orig).mean(-1)  # blocks after the stage point at W = 100
    psis = psi[1:-1]  # the psi of the stage before each block
    assert (psis >= 0.3 - 1e-6).all() and (psis <= 0.7 + 1e-6).all()
    assert abs(shares.mean() - psis.mean()) < 0.03  # 1600 episodes: sd of the mean ~0.012
    assert np.abs(shares - psis).max() < 0.2
    assert (region[0] < run.n_orig).all()  # no pseudo start before the first selection
    # the joint reading (the project's option) gives the many pseudo regions most of the starts
    joint = _run(
        episodes=400, method="eidp", strategy="random", limit="single", psi_min=0.3, psi_max=0.3,
        eidp_share="joint",
    )  # fmt: skip
    _, out = _execute(joint)
    region = np.concatenate([r.records["region"] for r in out])
    joint_orig = (region[1:] < joint.n_orig).mean()
    # joint-floor gives the originals psi_max of the starts where joint gives them less
    floor = Run(
        dataclasses.replace(
            joint.config, stage=dataclasses.replace(joint.config.stage, eidp_share="joint-floor")
        )
    )
    _, out = _execute(floor)
    region = np.concatenate([r.records["region"] for r in out])
    floor_orig = (region[1:] < floor.n_orig).mean()
    assert joint_orig < 0.15, joint_orig
    assert abs(floor_orig - 0.3) < 0.08, floor_orig  # 300 starts: sd 0.026


@pytest.mark.slow
def test_pseudo_states_spread_from_a_far_start():
    # river-deadend: the start line at the bottom, the goals at the top, 28 rows apart
    run = _run("river-deadend", episodes=600, seeds=1, method="eidp", strategy="random", limit="single", B=40)
    final, out = _execute(run)
    space = run.space
    picked = np.asarray(final.hook_state.pseudo.states[0])
    picked = picked[picked >= 0]
    cells = {tuple(p) for p in space.pos[picked]}
    assert len(picked) == 40 and len(cells) == 40  # single cell: one per cell
    rows = space.pos[picked][:, 0]
    start_row = run.env.track.start_cells[:, 0].min()
    assert start_row - rows.min() >= 8 and np.ptp(space.pos[picked][:, 1]) >= 15
    assert not np.isin(picked, np.asarray(run.hooks.orig_index)).any()


def test_reproducible_and_seeds_differ():
    run = _run(episodes=200, method="eid")  # the config of the whole-run test: one compiled program
    (_, a), (_, b) = _execute(run, 3), _execute(run, 3)
    for ra, rb in zip(a, b, strict=True):
        jax.tree.map(np.testing.assert_array_equal, (ra.records, ra.params), (rb.records, rb.params))
    returns = np.concatenate([r.records["discounted_return"] for r in a])
    assert not np.array_equal(returns[:, 0], returns[:, 1])


@pytest.mark.slow
@pytest.mark.parametrize("method", ["none", "eidp"])
def test_a_seed_does_not_depend_on_the_seeds_beside_it(method):
    """Seed i of a 3-seed run is the 1-seed run of seed i: its first block is identical
    (vmapped float reductions may make them part later), and no seed waits for another."""
    stage = {"method": method} | ({"strategy": "random", "limit": "single"} if method == "eidp" else {})
    run = _run(episodes=200, seeds=3, **stage)
    _, together = _execute(run)
    _, alone = _execute(run, seeds=[2])
    # a batch of its own: seed 2 as the only seed of a run whose seeds start at 2
    offset = Run(dataclasses.replace(run.config, seeds=1, first_seed=2))
    _, batch = _execute(offset)
    for name in ("discounted_return", "length", "outcome", "region"):
        np.testing.assert_array_equal(together[0].records[name][:, 2], alone[0].records[name][:, 0])
        np.testing.assert_array_equal(together[0].records[name][:, 2], batch[0].records[name][:, 0])
    lengths = sum(int(r.records["length"].sum()) for r in together)
    assert sum(r.useful_steps for r in together) == lengths  # every step taken is counted once
    computed = sum(r.computed_steps for r in together)
    # no seed waits for another; one done with the run is computed (still) until the others
    # finish their last call, here at most half of a 100-episode call of one seed in three
    assert lengths <= computed < lengths / 0.9, (lengths, computed)


@pytest.mark.parametrize("prop", ["grp", "return"])
def test_statistical_and_exact_engines_agree(prop):
    run = _run(method="eid", prop=prop, L=100)
    learner_state = jax.tree.map(lambda x: x[0], run.init(jax.random.key(1)).loop.learner)
    policy = run.learner.policy(learner_state)
    states = jnp.arange(0, run.space.size, max(1, run.space.size // 40))
    exact = Evaluator(
        run.env, run.env_params, run.space, dataclasses.replace(run.config.stage, evaluation="exact")
    )
    smc = Evaluator(
        run.env,
        run.env_params,
        run.space,
        dataclasses.replace(run.config.stage, evaluation="smc", eps=0.1 if prop == "grp" else 12.0),
    )
    e_exact = np.asarray(exact(policy, states, jax.random.key(0)))
    e_smc = np.asarray(jax.jit(smc.__call__)(policy, states, jax.random.key(0)))
    tolerance = 0.1 if prop == "grp" else 0.1
    assert (np.abs(e_exact - e_smc) <= tolerance).mean() >= 0.94


def test_statistical_engine_runs_the_network_policy_from_its_table():
    """The stage's rollouts look the greedy action up per state (one network pass over the
    space); with the same key they are the runs of the network itself, episode for episode
    (one action changed anywhere the runs go would move a state's mean return by far more
    than the tolerance)."""
    run = _run(method="eid", prop="return", eps=12.0, L=100, evaluation="smc")
    learner_state = jax.tree.map(lambda x: x[0], run.init(jax.random.key(1)).loop.learner)
    policy = run.learner.policy(learner_state)
    states = jnp.arange(0, run.space.size, max(1, run.space.size // 40))
    evaluator = Evaluator(run.env, run.env_params, run.space, run.config.stage)
    from_table = np.asarray(jax.jit(evaluator.__call__)(policy, states, jax.random.key(0)))
    pos, vel = jnp.asarray(run.space.pos)[states], jnp.asarray(run.space.vel)[states]
    sums = jax.jit(
        lambda p: rollout_sums(run.env, run.env_params, p, pos, vel, jax.random.key(0), evaluator.runs)
    )
    params = run.env_params
    from_network = np.asarray(
        rescaled_return(sums(policy)["ret"] / evaluator.runs, params.crash_reward, params.goal_reward)
    )
    assert len(np.unique(from_network)) > 5  # returns differ between states: every action counts
    # the same episodes: equal up to the summation order of the two compiled programs
    np.testing.assert_allclose(from_table, from_network, rtol=1e-4, atol=1e-7)


@pytest.mark.slow
def test_seed_axis_sharded_over_two_host_devices_gives_the_same_run(tmp_path):
    import os
    import subprocess
    import sys
    from pathlib import Path

    script = tmp_path / "sharded.py"  # one process with two host devices runs the run both ways
    script.write_text(
        "import dataclasses, sys, jax, numpy as np\n"
        "sys.path.insert(0, sys.argv[2])\n"
        "from test_esr import _run, _execute\n"
        "for flag in (False, True):\n"
        "    run = _run(episodes=200, method='eidp', strategy='value', limit='regions2', seeds=2)\n"
        "    run.config = dataclasses.replace(run.config, shard_seeds=flag)\n"
        "    state = run.init(jax.random.key(0))\n"
        "    assert len(state.loop.episodes.sharding.device_set) == (2 if flag else 1)\n"
        "    out = [r for _, r in run.calls(state)]\n"
        "    e = run.all_seeds(state).hook_state.e_orig\n"
        "    np.savez(f'{sys.argv[1]}/r{int(flag)}.npz', *[r.records['discounted_return'] for r in out], e=e)\n"
    )
    tests = str(Path(__file__).parent)
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2"}
    done = subprocess.run(
        [sys.executable, str(script), str(tmp_path), tests], env=env, capture_output=True, text=True
    )
    assert done.returncode == 0, done.stderr[-2000:]
    a, b = np.load(tmp_path / "r0.npz"), np.load(tmp_path / "r1.npz")
    assert a.files == b.files
    for name in a.files:
        np.testing.assert_allclose(a[name], b[name], rtol=1e-4, atol=1e-4)


def test_train_runs_a_whole_config_as_a_pure_function_of_its_key():
    config = _run(episodes=200, method="eid").config
    final, records = train(config, jax.random.key(5))
    _, again = train(config, jax.random.key(5))
    assert records["discounted_return"].shape == (2, 200)
    np.testing.assert_array_equal(records["discounted_return"], again["discounted_return"])
    np.testing.assert_array_equal(np.asarray(final.episodes), 200)
    assert records["blocks"]["psi"].shape == (2, 2) and len(records["useful_fraction"]) == 2


@pytest.mark.slow
def test_a_seed_done_with_the_run_leaves_the_batch_and_the_others_go_on_alike(monkeypatch):
    """With LEAVE_AFTER_STEPS 0 a done seed leaves at once: the batch shrinks, the work counted
    is then every step taken, and each seed's run is the one it has in the full batch."""
    from dsmc.esr import driver

    run = _run(episodes=200, seeds=3, method="none")  # the independence test's: its programs
    full_state, full = _execute(run)
    monkeypatch.setattr(driver, "LEAVE_AFTER_STEPS", 0)
    rows_seen = []
    state = run.init(jax.random.key(0))
    left = []
    for _, result in run.calls(state):
        left.append(result)
        rows_seen.append(len(state.rows))
    assert min(rows_seen) < 3 or len(state.rows) < 3  # someone left before the end
    for a, b in zip(full, left, strict=True):
        jax.tree.map(np.testing.assert_array_equal, a.records, b.records)
        jax.tree.map(np.testing.assert_array_equal, a.params, b.params)
    jax.tree.map(
        np.testing.assert_array_equal, full_state.learner.params, run.all_seeds(state).learner.params
    )


def test_a_plain_run_has_its_state_space_too():
    plain, staged = _run(method="none"), _run(method="eid")
    assert plain.hooks is None and plain.space.size == staged.space.size > 0
    np.testing.assert_array_equal(plain.space.pos, staged.space.pos)


@pytest.mark.slow
def test_a_longer_run_begins_as_the_shorter_one():
    """The 'more episodes' lever (preset screen-esr-plus-long) compares a run of 2N episodes
    with the committed run of N on the same seeds: with uniform replay (its capacity set by
    the run's length when unset) and the per-episode schedules, the longer run's first N
    episodes are the shorter run's, record for record."""
    stage = StageConfig(
        W=100, L=100, U=200, evaluation="exact", method="eidp", strategy="random", limit="single"
    )
    dqn = dataclasses.replace(FAST_DQN, capacity=None)
    config = RunConfig(
        map="barto-small", noise=0.1, episodes=200, seeds=1, stage=stage, dqn=dqn, snapshot_every=100
    )
    short, long = Run(config), Run(dataclasses.replace(config, episodes=400))
    assert long.learner.capacity == 2 * short.learner.capacity
    _, a = _execute(short)
    _, b = _execute(long)
    for ra, rb in zip(a, b[: len(a)], strict=True):
        jax.tree.map(np.testing.assert_array_equal, (ra.records, ra.params), (rb.records, rb.params))
