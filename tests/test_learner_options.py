"""The project's learner options beside the thesis's DQN and PPO (issue 34): double
Q-learning, layer normalisation, n-step targets, advantage learning, normalised advantages."""

from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from agents import replay as rb
from agents.dqn import DQN, DQNConfig, td_loss
from agents.loop import Spec, Transition, advance, init_state
from agents.networks import MLP
from agents.ppo import PPO, PPOConfig
from agents.starts import make_starts
from dsmc.esr import RunConfig, StageConfig, start_grp_curves
from dsmc.esr.hooks import ESRHooks
from racetrack_jax import EnvParams, Racetrack, is_terminal, load_track, transition_reward

NOISE = 0.1


@pytest.fixture(scope="module")
def env():
    return Racetrack(load_track("barto-small"))


def _episodes(env, params, count, rng):
    """``count`` episodes of random actions and noise from random start cells, as the
    transitions a seed writes (in order) and each one's episode number."""
    steps, episode_of = [], []
    for episode in range(count):
        pos = env.track.start_cells[rng.integers(len(env.track.start_cells))]
        _, state = env.reset_to(pos, (0, 0))
        while True:
            action, noisy = int(rng.integers(9)), bool(rng.random() < params.noise_prob)
            _, after, _, done, info = env.step_with_noise(state, jnp.int32(action), jnp.bool_(noisy), params)
            steps.append((np.asarray(state.pos), np.asarray(state.vel), action, noisy, int(info["outcome"])))
            episode_of.append(episode)
            state = after
            if bool(done):
                break
    return steps, episode_of


def _as_items(steps, env):
    pos, vel, action, noisy, outcome = (np.array(column) for column in zip(*steps, strict=True))
    next_pos, next_vel = env.next_state(
        jnp.asarray(pos), jnp.asarray(vel), jnp.asarray(action), jnp.asarray(noisy)
    )
    return Transition(
        pos=jnp.asarray(pos, jnp.int32), vel=jnp.asarray(vel, jnp.int32), action=jnp.asarray(action, jnp.int32),
        noisy=jnp.asarray(noisy), next_pos=next_pos, next_vel=next_vel,
        outcome=jnp.asarray(outcome, jnp.int32), region=jnp.zeros(len(steps), jnp.int32),
    )  # fmt: skip


@pytest.mark.parametrize("cap_terminal", [True, False])
def test_n_step_targets_sum_the_episode_s_next_rewards_and_stop_where_it_ends(env, cap_terminal):
    """For every stored transition, the n-step target's reward, discount, bootstrap state
    and terminal flag are those of the next n steps of its own episode, cut at a terminal
    step, at the newest transition (after the ring wrapped), and at the step cap, which
    ends an episode without being terminal when ``cap_terminal`` is off."""
    n, gamma, capacity = 4, 0.9, 64
    params = EnvParams(noise_prob=0.3, max_steps=7)  # short episodes: many step caps
    steps, episode_of = _episodes(env, params, 40, np.random.default_rng(0))
    end = max(k for k, step in enumerate(steps) if step[4] == 0) + 1  # stop within an episode
    steps, episode_of = steps[:end], episode_of[:end]
    written = len(steps)
    assert written > capacity  # the ring wrapped
    items = _as_items(steps, env)
    config = DQNConfig(batch_size=capacity, gamma=gamma, n_step=n, cap_terminal=cap_terminal)
    learner = DQN(env, params, config, episodes=40)
    replay = rb.replay_add(
        rb.replay_init(capacity, jnp.int16), items, jnp.ones(written), jnp.ones(written, bool)
    )
    index = jnp.arange(capacity)
    run, stored = rb.gather_run(replay, env, index, n)
    (obs, action, reward, next_obs, terminal), discount = learner._n_step_batch(run, stored)

    outcome = np.array([s[4] for s in steps])
    terminal_of = np.asarray(is_terminal(jnp.asarray(outcome), cap_terminal))
    step_reward = np.asarray(transition_reward(jnp.asarray(outcome), items.vel, items.next_vel, params))
    cut = {"terminal": 0, "newest": 0, "episode": 0}
    for slot in range(capacity):
        w = max(written - capacity, 0) + (slot - written) % capacity  # the write held in this slot
        m = 1
        while m < n and w + m < written and episode_of[w + m] == episode_of[w] and not terminal_of[w + m - 1]:
            m += 1
        last = w + m - 1
        reason = (
            "terminal" if terminal_of[last] else "newest" if last == written - 1
            else "episode" if m < n else None
        )  # fmt: skip
        if reason:
            cut[reason] += 1
        expected = sum(gamma**j * step_reward[w + j] for j in range(m))
        np.testing.assert_allclose(float(reward[slot]), expected, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(float(discount[slot]), gamma**m, rtol=1e-6)
        assert bool(terminal[slot]) == bool(terminal_of[last])
        np.testing.assert_array_equal(obs[slot], env.observation(items.pos[w], items.vel[w]))
        np.testing.assert_array_equal(
            next_obs[slot], env.observation(items.next_pos[last], items.next_vel[last])
        )
        assert int(action[slot]) == steps[w][2]
    # every way a run ends was exercised; without cap_terminal a capped episode is cut where
    # the next one starts, with it at the cap's terminal step
    assert cut["terminal"] > 0 and cut["newest"] > 0 and (cut["episode"] > 0) != cap_terminal, cut


def test_one_step_target_is_the_n_step_target_with_n_equal_to_one(env):
    """n_step = 1 takes the thesis's path; an n-step run of length 1 gives the same arrays."""
    params = EnvParams(noise_prob=0.3, max_steps=7)
    steps, _ = _episodes(env, params, 10, np.random.default_rng(1))
    items = _as_items(steps, env)
    replay = rb.replay_add(
        rb.replay_init(256, jnp.int16), items, jnp.ones(len(steps)), jnp.ones(len(steps), bool)
    )
    index = jnp.arange(len(steps))
    one = DQN(env, params, DQNConfig(batch_size=32), episodes=10)
    single = one._batch(rb.gather(replay, env, index))
    run, stored = rb.gather_run(replay, env, index, 1)
    batch, discount = one._n_step_batch(run, stored)  # a run of length 1, through the n-step code
    for a, b in zip(single, batch, strict=True):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_allclose(discount, 0.99, rtol=1e-6)


@pytest.mark.slow
def test_dqn_with_n_step_targets_learns(env):
    """DQN with 3-step targets learns to reach the goal from random restarts on barto-small,
    as the one-step DQN does (test_agents' DQN test asserts 0.8 there)."""
    config = RunConfig(
        map="barto-small", noise=NOISE, random_start=True, episodes=2000, seeds=2, snapshot_every=100,
        stage=StageConfig(L=100, W=0, U=100), dqn=DQNConfig(eps_decay=0.995, n_step=3),
    )  # fmt: skip
    curves, carry, _ = start_grp_curves(config, jax.random.key(0))
    assert curves.max(1).min() >= 0.8, curves.max(1)
    assert (np.asarray(carry.learner.updates) > 0).all()


def test_double_q_target_values_the_online_choice_with_the_target_network():
    q_table = lambda params, obs: params[obs]  # a "network" that looks Q up by state
    online = jnp.array([[0.0, 0.0, 0.0], [1.0, 5.0, 2.0]])  # at s' = 1 it chooses action 1
    target = jnp.array([[0.0, 0.0, 0.0], [9.0, 3.0, 4.0]])  # and values it at 3 (its max: 9)
    batch = (
        jnp.array([0]),
        jnp.array([0]),
        jnp.array([1.0]),
        jnp.array([1]),
        jnp.array([False]),
        jnp.ones(1),
    )
    for double, bootstrap in ((False, 9.0), (True, 3.0)):
        _, (td, q_sa) = td_loss(q_table, online, target, *batch, 0.5, double)
        np.testing.assert_allclose(td, 1.0 + 0.5 * bootstrap - 0.0)


def test_advantage_learning_lowers_the_target_by_alpha_times_the_actions_gap():
    """y - alpha (max_b Q_target(s, b) - Q_target(s, a)) (Bellemare et al. 2016): the
    taken action's target falls by its gap below the best at s, the best action's not."""
    q_table = lambda params, obs: params[obs]
    online = jnp.zeros((2, 3))
    target = jnp.array([[2.0, 0.5, 1.0], [9.0, 3.0, 4.0]])  # at s = 0 action 1 is 1.5 below the best
    for action, gap in ((1, 1.5), (0, 0.0)):
        batch = (
            jnp.array([0]),
            jnp.array([action]),
            jnp.array([1.0]),
            jnp.array([1]),
            jnp.array([False]),
            jnp.ones(1),
        )
        for alpha in (0.0, 0.9):
            _, (td, _) = td_loss(q_table, online, target, *batch, 0.5, False, alpha)
            np.testing.assert_allclose(td, 1.0 + 0.5 * 9.0 - alpha * gap, rtol=1e-6)


def test_advantage_learning_reaches_the_update(env):
    """The option changes DQN's gradient step (its target, above), and at 0 the step is
    Q-learning's: the same replay, parameters and minibatch give the same parameters as
    the default config at alpha 0 and others at 0.9. Whether it learns better is measured,
    not tested (results/diagnostics/advantage-learning-barto-small.md, docs/esr-plus.md)."""
    params = EnvParams(noise_prob=0.3, max_steps=7)
    steps, _ = _episodes(env, params, 10, np.random.default_rng(2))
    items, k = _as_items(steps, env), len(steps)
    words = jax.random.bits(jax.random.key(1), (32,), jnp.uint32)
    after = {}
    for alpha in (None, 0.0, 0.9):
        options = {} if alpha is None else {"advantage_learning": alpha}
        learner = DQN(env, params, DQNConfig(batch_size=32, **options), episodes=10)
        state = learner.store(learner.init(jax.random.key(0)), items, None, jnp.ones(k), jnp.ones(k, bool))
        after[alpha] = jax.tree.leaves(learner.update(state, words, jnp.bool_(True), jnp.float32(0.0)).params)
    for a, b, c in zip(after[None], after[0.0], after[0.9], strict=True):
        np.testing.assert_array_equal(a, b)
        assert np.isfinite(c).all()
    assert any(not np.array_equal(a, c) for a, c in zip(after[None], after[0.9], strict=True))


def test_layer_norm_makes_the_initial_network_blind_to_the_inputs_scale(env):
    obs = env.observation(jnp.array([[3, 4]]), jnp.array([[1, -1]]))
    for layer_norm in (False, True):
        net = MLP(out=9, hidden=(16, 16), layer_norm=layer_norm)
        params = net.init(jax.random.key(0), obs)
        assert ("LayerNorm_0" in params["params"]) == layer_norm
        # Dense's bias starts at 0, so at init only the normalised net ignores a scaled input
        same = np.allclose(net.apply(params, obs), net.apply(params, 3.0 * obs), rtol=1e-4, atol=1e-5)
        assert same == layer_norm


def test_normalized_advantages_make_the_actor_update_blind_to_the_reward_scale(env):
    """With ``normalize_advantages`` the actor's step is the same whether the rewards are
    x1 or x10 (a critic that outputs 0, so that every advantage scales with the rewards);
    with the raw advantages of Algorithm 4 it is not: Adam's step is blind to the loss's
    scale, so what the reward scale changes is the entropy bonus's weight beside the
    advantages (a weight of 1 here makes that visible)."""
    rng = np.random.default_rng(0)
    k = 4
    pos = jnp.asarray(env.track.start_cells[rng.integers(0, len(env.track.start_cells), k)], jnp.int32)
    rollout = Transition(
        pos=pos, vel=jnp.zeros((k, 2), jnp.int32), action=jnp.asarray([0, 3, 5, 8], jnp.int32),
        noisy=jnp.zeros(k, bool), next_pos=pos, next_vel=jnp.zeros((k, 2), jnp.int32),
        outcome=jnp.asarray([0, 1, 2, 0], jnp.int32), region=jnp.zeros(k, jnp.int32),
    )  # fmt: skip
    actors = {}
    for normalize in (False, True):
        for scale in (1.0, 10.0):
            params = EnvParams(noise_prob=NOISE, goal_reward=100.0 * scale, crash_reward=-20.0 * scale)
            learner = PPO(env, params, PPOConfig(entropy=1.0, normalize_advantages=normalize), episodes=100)
            state = learner.init(jax.random.key(0))
            zero = jax.tree.map(jnp.zeros_like, state.critic_params)  # V = 0 everywhere
            state = state.replace(critic_params=zero, critic_opt=learner.critic_opt.init(zero))
            state = state.replace(rollout=rollout, logp=jnp.full(k, -np.log(9.0)), valid=jnp.ones(k, bool))
            after = learner.update(state, jnp.zeros(0, jnp.uint32), jnp.bool_(True), jnp.float32(0.0))
            actors[normalize, scale] = after.actor_params
    leaves = lambda tree: np.concatenate([np.ravel(x) for x in jax.tree.leaves(tree)])
    same = lambda a, b: np.allclose(leaves(a), leaves(b), atol=1e-6)
    assert same(actors[True, 1.0], actors[True, 10.0])
    assert not same(actors[False, 1.0], actors[False, 10.0])


def test_a_falling_learning_rate_is_adam_at_the_rate_the_run_has_reached(env):
    """lr_end: after half of the run's episodes, lr 1e-3 falling to 0 takes the step that Adam
    at 5e-4 takes from the same state and minibatch; at the first episode, Adam's at 1e-3."""
    params = EnvParams(noise_prob=NOISE)
    steps, _ = _episodes(env, params, 30, np.random.default_rng(1))
    items = _as_items(steps, env)
    words = jnp.arange(32, dtype=jnp.uint32) * jnp.uint32(2654435761)

    def stepped(lr, lr_end=None, episodes=0, lr_fall="episodes", progress=0.0):
        config = DQNConfig(lr=lr, lr_end=lr_end, lr_fall=lr_fall, batch_size=32, capacity=4096)
        learner = DQN(env, params, config, episodes=100)
        state = learner.init(jax.random.key(0))
        replay = rb.replay_add(state.replay, items, jnp.ones(len(steps)), jnp.ones(len(steps), bool))
        state = state.replace(replay=replay, episodes=jnp.int32(episodes))
        return learner.update(state, words, jnp.bool_(True), jnp.float32(progress)).params

    leaves = lambda tree: np.concatenate([np.ravel(x) for x in jax.tree.leaves(tree)])
    falling = leaves(stepped(1e-3, lr_end=0.0, episodes=50))
    np.testing.assert_allclose(falling, leaves(stepped(5e-4, episodes=50)), rtol=1e-5, atol=1e-7)
    assert not np.allclose(falling, leaves(stepped(1e-3, episodes=50)), rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(leaves(stepped(1e-3, lr_end=0.0)), leaves(stepped(1e-3)), rtol=1e-5, atol=1e-7)
    # lr_fall = "progress": the rate follows the progress it is given, not the episodes
    by_progress = lambda episodes, progress: leaves(
        stepped(1e-3, lr_end=0.0, episodes=episodes, lr_fall="progress", progress=progress)
    )
    np.testing.assert_allclose(
        by_progress(100, 0.5), leaves(stepped(5e-4, episodes=100)), rtol=1e-5, atol=1e-7
    )
    np.testing.assert_allclose(by_progress(90, 0.0), leaves(stepped(1e-3, episodes=90)), rtol=1e-5, atol=1e-7)


def test_the_loop_gives_the_learner_the_run_s_progress(env):
    """The loop hands ``Spec.progress`` of the hook state to every update: with the rate
    falling to 0 by progress and a progress of 1, 20 episodes of training leave the
    parameters as they began; with no progress (0) the same run moves them."""
    params = EnvParams(noise_prob=NOISE)
    config = DQNConfig(lr_end=0.0, lr_fall="progress", batch_size=16, capacity=4096, update_every=1)
    learner = DQN(env, params, config, episodes=20)
    starts = make_starts(np.asarray(env.track.start_cells[:1]), np.zeros((1, 2), np.int32), [1.0], [1.0])

    def trained(progress):
        spec = Spec(
            env=env, params=params, learner=learner, observer=None, block=None, episodes=20, progress=progress
        )
        state = init_state(spec, jax.random.key(2), [0], starts)
        before = state.learner.params
        state, _ = jax.jit(lambda s: advance(spec, None, s, jnp.array([20])))(state)
        assert int(state.learner.updates[0]) > 0
        return before, state.learner.params

    same = lambda a, b: all(
        np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True)
    )
    assert same(*trained(lambda hook_state: jnp.float32(1.0)))
    assert not same(*trained(None))


def test_esr_s_progress_is_the_start_line_s_mean_e_j_o():
    esr = SimpleNamespace(e_orig=jnp.array([0.2, 0.6, 0.4]))
    assert float(ESRHooks.progress(esr)) == pytest.approx(0.4)
    assert float(ESRHooks.progress(SimpleNamespace(e_orig=jnp.array([1.5, 1.5])))) == 1.0


def test_a_rate_falling_by_progress_needs_its_end_and_the_stages():
    with pytest.raises(ValueError, match="lr_fall 'progress' needs lr_end"):
        DQNConfig(lr_fall="progress")
    with pytest.raises(ValueError, match="lr_fall"):
        DQNConfig(lr_end=1e-4, lr_fall="by the clock")
    with pytest.raises(ValueError, match="only the stages measure"):
        RunConfig(
            map="barto-small",
            stage=StageConfig(method="none"),
            dqn=DQNConfig(lr_end=1e-4, lr_fall="progress"),
        )
    staged = RunConfig(
        map="barto-small",
        stage=StageConfig(method="eidp", strategy="random", limit="max"),
        dqn=DQNConfig(lr_end=1e-4, lr_fall="progress"),
    )
    assert staged.dqn.lr_fall == "progress"
