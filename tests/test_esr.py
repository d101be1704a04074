import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from agents.dqn import DQNConfig
from dsmc.esr import Run, RunConfig
from dsmc.stages import Evaluator, StageConfig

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


def _execute(run, key=0):
    carry = run.init(jax.random.key(key))
    out = []
    for step in run.plan():
        carry, records, extra = run.call(carry, step)
        out.append(
            (
                step,
                jax.tree.map(np.asarray, records),
                jax.tree.map(np.asarray, extra),
                jax.tree.map(lambda x: x.copy(), carry),
            )
        )  # calls donate their carry
    return carry, out


def test_schedule_first_evaluation_after_w_then_every_l_and_selection_every_u():
    run = _run(episodes=1400, W=200, U=400, method="eidp", strategy="crash", limit="regions2")
    plan = run.plan()
    assert [(c.get("point", False), c["end"], c.get("stages"), c.get("select")) for c in plan] == [
        (False, 100, False, False),  # snapshots every 100 episodes
        (False, 200, False, False),
        (True, 200, None, None),  # W: the first evaluation and selection
        *[(False, e, True, e in (600, 1000)) for e in range(300, 1401, 100)],  # L-stages; U at W + kU
    ]
    carry, out = _execute(run)
    pre_carry = out[1][3]  # after the W pre-training episodes
    assert (np.asarray(pre_carry.hook.psi) == 0).all() and (np.asarray(pre_carry.hook.e_orig) == 0).all()
    assert "e_orig" not in out[1][1]
    assert out[2][2]["psi"].shape == (2,) and (out[2][2]["psi"] >= 0.2).all()  # psi_min after the first stage
    assert out[3][1]["e_orig"].shape == (1, 2, run.n_orig)  # an evaluation after every block of L
    assert "pseudo" in out[6][2] and "pseudo" not in out[5][2]
    assert int(carry.hook.sets[0]) == 3  # at W, W + U, W + 2U


def test_eidp_pseudo_start_share_follows_psi():
    run = _run(
        episodes=1000,
        method="eidp",
        strategy="random",
        limit="single",
        psi_min=0.3,
        psi_max=0.3,
        eidp_share="psi",
    )
    carry, out = _execute(run)
    shares, psis = [], []
    psi = out[1][2]["psi"]  # after the stage point at W
    for _, records, _, _ in out[2:]:
        for b in range(records["region"].shape[0]):
            shares.append((records["region"][b] >= run.n_orig).mean(axis=1))
            psis.append(psi)
            psi = records["psi"][b]
    shares, psis = np.array(shares), np.array(psis)
    assert (psis >= 0.3 - 1e-6).all() and (psis <= 0.7 + 1e-6).all()
    assert abs(shares.mean() - psis.mean()) < 0.03  # 1600 episodes: sd of the mean ~0.012
    assert np.abs(shares - psis).max() < 0.2
    pre = out[0][1]["region"]
    assert (pre < run.n_orig).all()  # no pseudo start before the first selection
    # the joint reading (the default) gives the many pseudo regions most of the starts
    joint = _run(episodes=400, method="eidp", strategy="random", limit="single", psi_min=0.3, psi_max=0.3)
    _, out = _execute(joint)
    share = np.mean([(r["region"] >= joint.n_orig).mean() for _, r, _, _ in out[2:]])
    assert share > 0.6, share


def test_pseudo_states_spread_from_a_far_start():
    # river-deadend: the start line at the bottom, the goals at the top, 28 rows apart
    run = _run("river-deadend", episodes=600, seeds=1, method="eidp", strategy="random", limit="single", B=40)
    carry, out = _execute(run)
    space = run.space
    picked = np.asarray(carry.hook.pseudo[0])
    picked = picked[picked >= 0]
    cells = {tuple(p) for p in space.pos[picked]}
    assert len(picked) == 40 and len(cells) == 40  # single cell: one per cell
    rows = space.pos[picked][:, 0]
    start_row = run.env.track.start_cells[:, 0].min()
    assert start_row - rows.min() >= 8 and np.ptp(space.pos[picked][:, 1]) >= 15
    assert not np.isin(picked, np.asarray(run.orig_index)).any()


def test_reproducible_and_seeds_differ():
    run = _run(episodes=400, method="eid")
    (_, a), (_, b) = _execute(run, 3), _execute(run, 3)
    for (_, ra, ea, _), (_, rb, eb, _) in zip(a, b, strict=True):
        jax.tree.map(np.testing.assert_array_equal, (ra, ea), (rb, eb))
    returns = np.concatenate([r["discounted_return"].reshape(-1, 2, 100) for _, r, _, _ in a if r], 0)
    assert not np.array_equal(returns[:, 0], returns[:, 1])


@pytest.mark.parametrize("prop", ["grp", "return"])
def test_statistical_and_exact_engines_agree(prop):
    run = _run(method="eid", prop=prop, L=100)
    lstate = jax.tree.map(lambda x: x[0], run.init(jax.random.key(1)).learner)
    policy = run.learner.policy(lstate)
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


def test_seed_axis_sharded_over_two_host_devices_gives_the_same_run(tmp_path):
    import os
    import subprocess
    import sys
    from pathlib import Path

    script = tmp_path / "sharded.py"
    script.write_text(
        "import dataclasses, sys, jax, numpy as np\n"
        "sys.path.insert(0, sys.argv[2])\n"
        "from test_esr import _run, _execute\n"
        "run = _run(episodes=300, method='eidp', strategy='value', limit='regions2', seeds=2)\n"
        "run.config = dataclasses.replace(run.config, shard_seeds=sys.argv[3] == '1')\n"
        "carry, out = _execute(run)\n"
        "assert len(carry.region.sharding.device_set) == (2 if sys.argv[3] == '1' else 1)\n"
        "np.savez(sys.argv[1], *[r['discounted_return'] for _, r, _, _ in out if r], e=carry.hook.e_orig)\n"
    )
    tests = str(Path(__file__).parent)
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2"}
    for flag in ("0", "1"):
        done = subprocess.run(
            [sys.executable, str(script), str(tmp_path / f"r{flag}.npz"), tests, flag],
            env=env,
            capture_output=True,
            text=True,
        )
        assert done.returncode == 0, done.stderr[-2000:]
    a, b = np.load(tmp_path / "r0.npz"), np.load(tmp_path / "r1.npz")
    assert a.files == b.files
    for name in a.files:
        np.testing.assert_allclose(a[name], b[name], rtol=1e-4, atol=1e-4)


def test_train_runs_a_whole_config_as_a_pure_function_of_its_key():
    import agents

    config = _run(episodes=200, method="eid").config
    carry, records = agents.train(config, jax.random.key(5))
    again_carry, again = agents.train(config, jax.random.key(5))
    assert records["discounted_return"].shape == (2, 200)
    np.testing.assert_array_equal(records["discounted_return"], again["discounted_return"])
    assert int(carry.episodes) == 200
