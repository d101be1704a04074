import jax
import jax.numpy as jnp
import numpy as np
import pytest

import dsmc
from agents import replay as rb
from agents.dqn import DQN, DQNConfig
from agents.ppo import PPO, PPOConfig
from agents.rnd import RND
from dsmc.training import Starts, Trainer, default_starts, run_blocks, uniform_starts
from racetrack_jax import EnvParams, Racetrack, load_track

NOISE = 0.1


@pytest.fixture(scope="module")
def env():
    return Racetrack(load_track("barto-small"))


def _best_start_grp(env, learner, episodes, n_seeds=2, key=0):
    """Train with random restart (a test-sized setting), snapshot every 100 episodes, and
    return each seed's best exact GRP from the start cells (the thesis keeps the best)."""
    params = EnvParams(noise_prob=NOISE, random_start=True)
    trainer = Trainer(env, params, learner)
    carry = trainer.init(jax.random.key(key), n_seeds, default_starts(env, params))
    pos, vel = dsmc.start_states(env)
    best = np.zeros(n_seeds)

    def on_block(b, carry, records):
        for s in range(n_seeds):
            policy = learner.policy(jax.tree.map(lambda x, s=s: x[s], carry.learner))
            grp = dsmc.exact(env, EnvParams(noise_prob=NOISE), policy).grp_at(pos, vel).mean()
            best[s] = max(best[s], float(grp))

    carry, records = run_blocks(trainer, carry, episodes // 100, 100, on_block)
    return best, carry, records


def test_dqn_learns_and_seeds_differ(env):
    params = EnvParams(noise_prob=NOISE, random_start=True)
    learner = DQN(env, params, DQNConfig(eps_decay=0.995, capacity=1 << 18), total_episodes=5000)
    best, carry, records = _best_start_grp(env, learner, 5000)
    assert best.max() >= 0.9, best
    assert records["discounted_return"].shape == (2, 5000)
    assert not np.array_equal(records["discounted_return"][0], records["discounted_return"][1])
    assert float(carry.learner.epsilon[0]) == pytest.approx(0.05)
    considered = np.asarray(carry.learner.considered).reshape(2, *env.track.shape)
    np.testing.assert_array_equal(considered.sum((1, 2)), np.asarray(carry.learner.updates) * 512)
    assert (considered[:, env.track.grid == 3] == 0).all()  # no stored state stands on a wall


def test_dqnpr_learns(env):
    params = EnvParams(noise_prob=NOISE, random_start=True)
    learner = DQN(env, params, DQNConfig(eps_decay=0.995, capacity=1 << 18, replay="td"), total_episodes=3000)
    best, carry, _ = _best_start_grp(env, learner, 3000)
    assert best.max() >= 0.9, best
    leaves = np.asarray(rb.priorities(jax.tree.map(lambda x: x[0], carry.learner.replay)))
    size = int(carry.learner.replay.size[0])
    assert (leaves[:size] > 0).all() and (leaves[size:] == 0).all() and leaves[:size].std() > 0


def test_ppo_beats_the_random_policy(env):
    params = EnvParams(noise_prob=NOISE, random_start=True)
    learner = PPO(env, params, PPOConfig(), total_episodes=3000)
    best, _, records = _best_start_grp(env, learner, 3000, n_seeds=4)
    space = dsmc.state_space(env)
    rand = np.random.default_rng(0).integers(0, 9, space.size)
    random_policy = dsmc.exact(
        env, EnvParams(noise_prob=NOISE), dsmc.TablePolicy(space.index, jnp.asarray(rand))
    )
    pos, vel = dsmc.start_states(env)
    assert float(random_policy.grp_at(pos, vel).mean()) < 0.01
    free, rest = dsmc.free_states(env)
    random_return = float(random_policy.return_at(free, rest).mean())  # the random-restart task
    late = records["discounted_return"][:, -300:].mean(1)
    assert (late > random_return + 10).all(), (late, random_return)  # every seed, clearly
    assert best.max() > 0.5, best  # and one reaches the goal from the start line


def test_same_seed_gives_identical_records(env):
    params = EnvParams(noise_prob=NOISE)
    learner = DQN(env, params, DQNConfig(batch_size=32, capacity=4096), total_episodes=40)
    trainer = Trainer(env, params, learner)

    def run():
        carry = trainer.init(jax.random.key(7), 2, default_starts(env, params))
        return run_blocks(trainer, carry, 2, 20)

    (c1, r1), (c2, r2) = run(), run()
    for k in r1:
        np.testing.assert_array_equal(r1[k], r2[k])
    jax.tree.map(np.testing.assert_array_equal, c1.learner.params, c2.learner.params)
    assert not np.array_equal(r1["length"][0], r1["length"][1])


def test_episodes_start_where_the_caller_says_and_priorities_steer_sampling(env):
    params = EnvParams(noise_prob=0.0)
    learner = DQN(env, params, DQNConfig(batch_size=64, capacity=8192, replay="region"), total_episodes=60)
    trainer = Trainer(env, params, learner)
    pos = np.array([[6, 10], [9, 20]], np.int32)
    vel = np.array([[0, 1], [-1, 0]], np.int32)
    starts = Starts(
        pos=jnp.asarray(pos), vel=jnp.asarray(vel), prob=jnp.array([0.5, 0.5]), priority=jnp.array([1.0, 0.0])
    )
    carry = trainer.init(jax.random.key(3), 1, starts)
    carry, records = run_blocks(trainer, carry, 3, 20)
    replay = jax.tree.map(lambda x: x[0], carry.learner.replay)
    size = int(replay.size)
    data = jax.tree.map(lambda x: np.asarray(x)[:size], replay.data)
    firsts = np.flatnonzero(np.r_[True, data.outcome[:-1] != 0])  # first transition of each episode
    starts_seen = {
        (tuple(p), tuple(v))
        for p, v in zip(data.pos[firsts].tolist(), data.vel[firsts].tolist(), strict=True)
    }
    assert starts_seen == {((6, 10), (0, 1)), ((9, 20), (-1, 0))}
    assert set(np.unique(records["region"])) == {0, 1}
    index, _ = rb.sample_proportional(replay, jax.random.key(0), 2000)
    assert (np.asarray(data.region)[np.asarray(index)] == 0).all()  # region 1 has priority 0


def test_sum_tree_samples_proportionally_and_stays_exact():
    replay = rb.replay_init(300, prioritized=True)
    assert replay.capacity == 512
    rng = np.random.default_rng(0)
    prio = rng.uniform(0.1, 5.0, 300).astype(np.float32)
    item = rb.Transition(
        *(jnp.zeros(2, jnp.int8),) * 2,
        jnp.int32(0),
        *(jnp.zeros(2, jnp.int8),) * 2,
        jnp.int32(0),
        jnp.int32(0),
    )
    add = jax.jit(rb.replay_add)
    for p in prio:
        replay = add(replay, item, jnp.float32(p))
    np.testing.assert_array_equal(
        np.asarray(rb.priorities(replay))[:300], prio
    )  # new items keep their priority
    update = jax.jit(rb.set_priorities)
    for _ in range(200):
        idx = rng.integers(0, 300, 64)
        new = rng.uniform(0.0, 3.0, 64).astype(np.float32)
        replay = update(replay, jnp.asarray(idx), jnp.asarray(new))
        prio[idx] = new  # duplicates: the last write wins in both
    leaves = np.asarray(rb.priorities(replay))
    tree = np.asarray(replay.tree)
    assert tree[1] == pytest.approx(prio.sum(), rel=1e-5)
    for node in range(1, 512):  # every inner node is exactly the sum of its children
        assert tree[node] == np.float32(tree[2 * node] + tree[2 * node + 1])
    index, prob = rb.sample_proportional(replay, jax.random.key(1), 200_000)
    counts = np.bincount(np.asarray(index), minlength=512)[:300]
    expected = 200_000 * leaves[:300] / leaves.sum()
    chi2 = ((counts - expected) ** 2 / np.maximum(expected, 1e-9))[expected > 0].sum()
    assert chi2 < 300 + 5 * np.sqrt(2 * 300)  # chi-square with ~300 degrees of freedom
    np.testing.assert_allclose(np.asarray(prob), leaves[np.asarray(index)] / leaves.sum(), rtol=1e-5)


def test_rnd_novelty_falls_with_visits_and_stays_high_elsewhere(env):
    rnd = RND(env)
    state = rnd.init(jax.random.key(0))
    visited = env.observation(jnp.array([[6, 3], [7, 4]]), jnp.array([[0, 1], [0, 1]]))
    unseen = env.observation(jnp.array([[1, 33], [2, 34]]), jnp.array([[-2, 0], [-1, 1]]))
    before_v, before_u = rnd.novelty(state, visited).mean(), rnd.novelty(state, unseen).mean()
    train = jax.jit(rnd.train)
    for _ in range(200):
        state = train(state, visited)
    after_v, after_u = rnd.novelty(state, visited).mean(), rnd.novelty(state, unseen).mean()
    assert after_v < 0.05 * before_v
    assert after_u > 5 * after_v and after_u > 0.2 * before_u


def test_uniform_starts_and_config_errors(env):
    starts = uniform_starts(env.track.start_cells, np.zeros_like(env.track.start_cells))
    assert float(starts.prob.sum()) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="replay must be one of"):
        DQNConfig(replay="prioritised")
    with pytest.raises(ValueError, match="batch_size must be positive"):
        DQNConfig(batch_size=0)
    with pytest.raises(ValueError, match="need gae_lambda"):
        PPOConfig(gae_lambda=2.0)
