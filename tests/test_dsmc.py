import itertools

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import dsmc
from dsmc import heatmap
from dsmc.exact import state_space
from racetrack_jax import GOAL_REACHED, NOOP_ACTION, EnvParams, GreedyPolicy, Racetrack, load_track
from racetrack_jax.track import Track, compute_features, parse_track_text

GAMMA = EnvParams().discount


def _hand_track():
    grid = parse_track_text("dim: 4 5\nxx.gg\ns...x\ns.x..\n....x\n")
    return Track(name="hand", grid=grid, features=compute_features(grid))


def _fixed_policy(obs):
    """A deterministic, state-dependent policy: reaches the goal from some cells, not others."""
    p = obs[..., :4].astype(jnp.int32)
    return (p[..., 0] * 3 + p[..., 1] * 2 + p[..., 2] + 5 * p[..., 3]) % 9


def test_sample_size_and_bad_arguments():
    assert dsmc.sample_size(0.05, 0.05) == 738
    assert dsmc.sample_size(4, 0.05, value_range=120) == 1660
    assert abs(dsmc.hoeffding_half_width(738, 0.05) - 0.05) < 1e-4
    for eps, kappa in [(0, 0.05), (-1, 0.05), (0.05, 0), (0.05, 1), (0.05, 1.5)]:
        with pytest.raises(ValueError, match="eps must be positive|kappa must lie in"):
            dsmc.sample_size(eps, kappa)


def test_wilson_interval():
    lo, hi = dsmc.wilson_interval(np.array([0, 50, 100]), np.array([100, 100, 100]), 0.05)
    assert lo[0] == 0 and 0.0 < hi[0] < 0.05
    assert lo[1] < 0.5 < hi[1] and abs((hi[1] - lo[1]) / 2 - 0.096) < 0.005
    assert hi[2] == 1 and lo[2] > 0.95
    with pytest.raises(ValueError):
        dsmc.wilson_interval(5, 3)


def _brute_force(env, params, policy, pos, vel, horizon):
    """(GRP, E[G], Var[G]) of a fresh episode by enumerating every noise sequence."""
    step = jax.jit(env.step_with_noise)
    results = []  # (probability, goal, return)
    for noise in itertools.product([False, True], repeat=horizon):
        prob, ret = 1.0, 0.0
        _, state = env.reset_to(pos, vel)
        for t, noisy in enumerate(noise):
            if bool(state.done):
                # the remaining noise events do not matter: count this path once
                if any(noise[t:]):
                    prob = 0.0
                break
            action = policy(env.get_obs(state))
            prob *= params.noise_prob if noisy else 1 - params.noise_prob
            _, state, reward, _, _ = step(state, action, jnp.bool_(noisy), params)
            ret += GAMMA**t * float(reward)
        if prob > 0:
            results.append((prob, int(state.outcome) == GOAL_REACHED, ret))
    p = np.array([r[0] for r in results])
    goal = np.array([r[1] for r in results], float)
    ret = np.array([r[2] for r in results])
    assert abs(p.sum() - 1) < 1e-9
    mean = (p * ret).sum()
    return (p * goal).sum(), mean, (p * (ret - mean) ** 2).sum()


@pytest.mark.parametrize("penalize", [False, True])
def test_exact_equals_brute_force_on_a_tiny_track(penalize):
    env = Racetrack(_hand_track())
    params = EnvParams(noise_prob=0.3, max_steps=4, step_reward=-1.0, penalize_standing_still=penalize)
    values = dsmc.exact(env, params, _fixed_policy)
    space = state_space(env)
    assert space.size > 20
    rng = np.random.default_rng(0)
    at_rest = np.flatnonzero((space.vel == 0).all(-1))[:4]  # where standing still can be penalised
    for s in [*at_rest, *rng.choice(space.size, 12, replace=False)]:
        pos, vel = space.pos[s], space.vel[s]
        want = _brute_force(env, params, _fixed_policy, pos, vel, params.max_steps)
        got = (values.grp_at(pos, vel), values.return_at(pos, vel), values.var_at(pos, vel))
        np.testing.assert_allclose(np.array(got, float), want, rtol=1e-4, atol=1e-4)
    assert np.isnan(float(values.grp_at(np.array([0, 0]), np.array([0, 0]))))  # a wall cell


def _sampled_paths(step, params, probs_of, state, t, horizon, prob=1.0, ret=0.0):
    """(probability, goal, return) of every path of a stochastic policy: each step branches
    over the 9 actions (by ``probs_of`` of the state) and over the noise."""
    if bool(state.done) or t == horizon:
        return [(prob, int(state.outcome) == GOAL_REACHED, ret)]
    probs = np.asarray(probs_of(state))
    paths = []
    for action in range(9):
        for noisy, p_noise in ((False, 1 - params.noise_prob), (True, params.noise_prob)):
            if probs[action] * p_noise == 0:
                continue
            _, nxt, reward, _, _ = step(state, jnp.int32(action), jnp.bool_(noisy), params)
            paths += _sampled_paths(
                step, params, probs_of, nxt, t + 1, horizon, prob * probs[action] * p_noise,
                ret + GAMMA**t * float(reward),
            )  # fmt: skip
    return paths


def test_exact_of_a_sampled_policy_equals_its_paths_and_a_peaked_one_the_greedy():
    """A SampledPolicy (softmax of logits) is evaluated exactly: its GRP, return and variance
    equal the enumeration of every action and noise path; with one logit far above the
    rest it is its greedy policy."""
    env = Racetrack(_hand_track())
    params = EnvParams(noise_prob=0.3, max_steps=3, step_reward=-1.0)
    weights = jnp.asarray(np.random.default_rng(1).normal(size=(4, 9)), jnp.float32)
    apply = lambda w, obs: obs[..., :4] @ w
    sampled = dsmc.SampledPolicy(apply_fn=apply, params=weights)
    values = dsmc.exact(env, params, sampled)
    space = state_space(env)
    probs_of = jax.jit(lambda state: sampled.probabilities(env.get_obs(state)))
    step = jax.jit(env.step_with_noise)
    for s in np.random.default_rng(0).choice(space.size, 5, replace=False):
        _, state = env.reset_to(jnp.asarray(space.pos[s]), jnp.asarray(space.vel[s]))
        paths = _sampled_paths(step, params, probs_of, state, 0, params.max_steps)
        p, goal, ret = (np.array(column, float) for column in zip(*paths, strict=True))
        assert abs(p.sum() - 1) < 1e-5
        mean = (p * ret).sum()
        want = ((p * goal).sum(), mean, (p * (ret - mean) ** 2).sum())
        got = [f(space.pos[s], space.vel[s]) for f in (values.grp_at, values.return_at, values.var_at)]
        np.testing.assert_allclose(np.array(got, float), want, rtol=1e-4, atol=1e-4)
    peaked = dsmc.SampledPolicy(apply_fn=apply, params=weights * 1e4)
    greedy = dsmc.exact(env, params, GreedyPolicy(apply_fn=apply, params=weights))
    np.testing.assert_allclose(dsmc.exact(env, params, peaked).grp, greedy.grp, atol=1e-5)
    assert not np.allclose(values.grp, greedy.grp, atol=1e-3)  # sampling is another chain
    pos, vel = dsmc.start_states(env)
    with pytest.raises(ValueError, match="deterministic policies"):
        dsmc.evaluate(env, params, sampled, pos, vel, jax.random.key(0), runs=10)


def test_optimal_dominates_and_its_policy_attains_the_optimal_return():
    env = Racetrack(load_track("barto-small"))
    params = EnvParams(noise_prob=0.1)
    best = dsmc.optimal(env, params)
    fixed = dsmc.exact(env, params, _fixed_policy)
    own = dsmc.exact(env, params, best.return_policy)
    assert (np.asarray(best.grp) >= np.asarray(fixed.grp) - 1e-5).all()
    assert (np.asarray(best.grp) >= np.asarray(own.grp) - 1e-5).all()
    np.testing.assert_allclose(own.ret, best.ret, atol=1e-3)
    pos, vel = dsmc.start_states(env)
    assert float(own.grp_at(pos, vel).min()) > 0.95


@pytest.mark.parametrize("name, noise", [("maze", 0.25), ("river-deadend", 0.5), ("hansen-bigger", 0.25)])
def test_grp_policy_attains_the_maximum_grp(name, noise):
    env = Racetrack(load_track(name))
    params = EnvParams(noise_prob=noise)
    best = dsmc.optimal(env, params)
    pos, vel = dsmc.start_states(env)
    attained = dsmc.exact(env, params, best.grp_policy)
    np.testing.assert_allclose(attained.grp_at(pos, vel), best.grp_at(pos, vel), atol=1e-3)
    np.testing.assert_allclose(attained.grp, best.grp, atol=1e-3)  # from every reachable state
    # the stationary return policy falls short of it from the start line on these maps
    stationary = dsmc.exact(env, params, best.return_policy)
    assert float(stationary.grp_at(pos, vel).mean()) < float(best.grp_at(pos, vel).mean()) - 0.01
    if name == "maze":  # the statistical engine runs the time-indexed plan too
        stats = dsmc.evaluate(env, params, best.grp_policy, pos, vel, jax.random.key(0), runs=3000)
        assert abs(float(stats.grp.mean()) - float(best.grp_at(pos, vel).mean())) < 0.02


def test_evaluate_agrees_with_exact_within_eps():
    env = Racetrack(load_track("maze"))
    params = EnvParams(noise_prob=0.25)
    policy = dsmc.optimal(env, params).return_policy
    pos, vel = dsmc.free_states(env)
    eps, kappa = 0.1, 0.05
    result = dsmc.evaluate(env, params, policy, pos, vel, jax.random.key(0), eps=eps, kappa=kappa)
    assert result.runs == dsmc.sample_size(eps, kappa) and result.grp.shape == (len(pos),)
    truth = dsmc.exact(env, params, policy)
    error = np.abs(np.asarray(result.grp) - np.asarray(truth.grp_at(pos, vel)))
    assert (error <= eps).mean() >= 1 - kappa - 0.01
    grp = np.asarray(truth.grp_at(pos, vel))
    assert grp.max() - grp.min() > 0.3  # far from a constant: safe from some cells, not others
    np.testing.assert_allclose(result.grp + result.crash_prob + result.cap_prob, 1.0, atol=1e-5)
    ret_err = np.abs(np.asarray(result.mean_return) - np.asarray(truth.return_at(pos, vel)))
    assert (ret_err <= dsmc.hoeffding_half_width(result.runs, kappa, 120.0)).mean() >= 1 - kappa - 0.01


def test_a_standstill_is_recorded_as_stepping_it_out_would():
    """At rest, a stationary no-op can only reach the step cap: the engine ends such an
    episode at once with the records of stepping it out (capped, max_steps long, return
    0), and only then: not with a step reward to collect, nor for a plan that moves later."""
    env = Racetrack(load_track("maze"))
    params = EnvParams(noise_prob=0.25)
    best = dsmc.optimal(env, params)
    go = best.return_policy
    # stand still at rest in the upper half of the map, else the optimal return policy
    space, half = state_space(env), env.track.shape[0] // 2
    at_rest_above = (space.pos[:, 0] < half) & (space.vel == 0).all(-1)
    actions = jnp.where(jnp.asarray(at_rest_above), NOOP_ACTION, go.actions)
    policy = dsmc.TablePolicy(index=go.index, actions=actions)
    pos, vel = dsmc.free_states(env)
    eps, kappa = 0.1, 0.05
    result = dsmc.evaluate(env, params, policy, pos, vel, jax.random.key(0), eps=eps, kappa=kappa)
    truth = dsmc.exact(env, params, policy)
    grp = np.asarray(truth.grp_at(pos, vel))
    assert (np.abs(np.asarray(result.grp) - grp) <= eps).mean() >= 1 - kappa - 0.01
    stands = pos[:, 0] < half
    assert stands.any() and (~stands).any() and grp[~stands].max() > 0.5
    np.testing.assert_array_equal(result.cap_prob[stands], 1.0)
    np.testing.assert_array_equal(result.mean_length[stands], params.max_steps)
    np.testing.assert_array_equal(result.mean_return[stands], 0.0)
    ret_err = np.abs(np.asarray(result.mean_return) - np.asarray(truth.return_at(pos, vel)))
    assert (ret_err <= dsmc.hoeffding_half_width(result.runs, kappa, 120.0)).mean() >= 1 - kappa - 0.01

    # a step reward is collected step by step up to the cap (whose step earns 0)
    costly = EnvParams(noise_prob=0.25, step_reward=-1.0)
    start, rest = dsmc.start_states(env)
    still = dsmc.evaluate(
        env, costly, lambda obs: jnp.full(obs.shape[:-1], NOOP_ACTION), start, rest, jax.random.key(0), runs=8
    )
    np.testing.assert_allclose(still.mean_return, -(1 - GAMMA**99) / (1 - GAMMA), rtol=1e-5)
    np.testing.assert_array_equal(still.mean_length, params.max_steps)

    # a timed plan that waits one step at the start, then drives, is not cut short
    wait = dsmc.TimedTablePolicy(
        index=go.index, actions=jnp.stack([jnp.full_like(go.actions, NOOP_ACTION), go.actions])
    )
    waited = dsmc.evaluate(env, params, wait, start, rest, jax.random.key(0), runs=300)
    driven = np.asarray(dsmc.exact(env, params, go).grp_at(start, rest))
    assert float(waited.cap_prob.max()) < 0.5
    np.testing.assert_allclose(waited.grp, driven, atol=0.1)


def test_evaluate_is_deterministic_and_keys_are_independent():
    env = Racetrack(load_track("barto-small"))
    params = EnvParams(noise_prob=0.5)
    pos, vel = dsmc.free_states(env)
    run = lambda key: dsmc.evaluate(env, params, _fixed_policy, pos, vel, key, runs=50, chunk=1000)
    a, b, c = run(jax.random.key(1)), run(jax.random.key(1)), run(jax.random.key(2))
    np.testing.assert_array_equal(a.grp, b.grp)
    np.testing.assert_array_equal(a.mean_return, b.mean_return)
    assert not np.array_equal(a.mean_return, c.mean_return)
    assert a.runs == 50 and float(a.mean_length.max()) <= params.max_steps


def test_a_batched_evaluation_reports_after_each_batch_and_is_each_batch_on_its_own_key():
    env = Racetrack(load_track("barto-small"))
    params = EnvParams(noise_prob=0.5)
    pos, vel = dsmc.free_states(env)
    pos, vel = pos[:10], vel[:10]
    told = []
    run = lambda pos, vel, key, **kw: dsmc.evaluate(
        env, params, _fixed_policy, pos, vel, key, runs=50, chunk=1000, **kw
    )
    batched = run(pos, vel, jax.random.key(1), batch=4, progress=lambda *a: told.append(a))
    assert told == [(4, 10), (8, 10), (10, 10)]
    # batch b is the evaluation of its states (the last padded with its last) on fold_in(key, b)
    parts = [
        run(pos[take], vel[take], jax.random.fold_in(jax.random.key(1), b)).mean_return[:n]
        for b, (take, n) in enumerate([(slice(0, 4), 4), (slice(4, 8), 4), ([8, 9, 9, 9], 2)])
    ]
    np.testing.assert_array_equal(batched.mean_return, np.concatenate(parts))
    # a batch as large as the states is the unbatched call
    whole = run(pos, vel, jax.random.key(1))
    np.testing.assert_array_equal(run(pos, vel, jax.random.key(1), batch=10).grp, whole.grp)
    with pytest.raises(ValueError, match="batch must be at least 1"):
        run(pos, vel, jax.random.key(1), batch=0)


def test_return_metric_sample_size_and_given_states():
    env = Racetrack(load_track("barto-small"))
    params = EnvParams(noise_prob=0.1)
    pos, vel = dsmc.given_states(env, [[6, 5], [8, 10]], [[0, 0], [-1, 1]])
    result = dsmc.evaluate(env, params, _fixed_policy, pos, vel, jax.random.key(0), eps=4, metric="return")
    assert result.runs == 1660 and abs(result.half_width - 4) < 0.01
    # the standing-still penalty widens the returns' range by max_steps x 2
    penalised = params.replace(penalize_standing_still=True)
    wider = dsmc.evaluate(env, penalised, _fixed_policy, pos, vel, jax.random.key(0), eps=4, metric="return")
    assert abs(wider.half_width - 4) < 0.01 and wider.runs == dsmc.sample_size(4, 0.05, 120.0 + 200.0)
    with pytest.raises(ValueError, match="metric must be one of"):
        dsmc.evaluate(env, params, _fixed_policy, pos, vel, jax.random.key(0), metric="grd")
    with pytest.raises(ValueError, match="exceeds the speed bound"):
        dsmc.given_states(env, [[6, 5]], [[0, 30]])


class _MLP(nn.Module):
    @nn.compact
    def __call__(self, x):
        return nn.Dense(9)(nn.relu(nn.Dense(16)(x)))


def test_the_greedy_policy_takes_new_parameters_without_recompiling():
    env = Racetrack(load_track("barto-small"))
    net = _MLP()
    obs = jnp.zeros((3, 15))
    params_a = net.init(jax.random.key(0), obs)
    params_b = net.init(jax.random.key(1), obs)
    policy_a = GreedyPolicy(apply_fn=net.apply, params=params_a)
    policy_b = GreedyPolicy(apply_fn=net.apply, params=params_b)
    observed = env.observation(
        jnp.asarray(env.track.free_cells), jnp.zeros_like(jnp.asarray(env.track.free_cells))
    )
    np.testing.assert_array_equal(policy_a(observed), jnp.argmax(net.apply(params_a, observed), -1))
    p, v = dsmc.start_states(env)
    dsmc.evaluate(env, EnvParams(), policy_a, p, v, jax.random.key(0), runs=4)
    cache = dsmc.smc._evaluate_sums._cache_size()
    dsmc.evaluate(env, EnvParams(), policy_b, p, v, jax.random.key(0), runs=4)
    assert dsmc.smc._evaluate_sums._cache_size() == cache


def test_racetrackgym_agrees_with_exact():
    rtg_env = pytest.importorskip("racetrackgym.environment")
    from racetrackgym.argument_parser import RacetrackParser

    env = Racetrack(load_track("barto-small"))
    params = EnvParams(noise_prob=0.3)
    policy = dsmc.optimal(env, params).return_policy
    truth = dsmc.exact(env, params, policy)
    space = state_space(env)
    lookup = space.action_dict(policy.actions)
    ref = rtg_env.Environment(RacetrackParser().parse_args(["barto-small", "-n", "-np", "0.3", "-s", "7"]))
    episodes = 300
    tolerance = float(dsmc.hoeffding_half_width(episodes, 0.01))
    grp = np.asarray(truth.grp)
    picked = [int(np.argmin(np.abs(grp - target))) for target in (0.3, 0.5, 0.7, 0.9)]
    starts = [(tuple(space.pos[s]), tuple(space.vel[s])) for s in picked]
    assert np.ptp(grp[picked]) > 0.4
    for pos, vel in starts:
        goals = 0
        for _ in range(episodes):
            ref.reset_to_state(np.array(pos), np.array(vel))
            for _ in range(params.max_steps):
                state = (tuple(int(x) for x in ref.position), tuple(int(x) for x in ref.velocity))
                _, _, done = ref.step(lookup[state])
                if done:
                    goals += ref.reached_goal
                    break
        assert abs(goals / episodes - float(truth.grp_at(np.array(pos), np.array(vel)))) < tolerance, pos


def test_cell_map_and_heatmap(tmp_path):
    track = load_track("barto-small")
    pos = np.array([[11, 5], [11, 5], [8, 10]])
    values = np.array([1.0, 0.0, 0.5])
    mean = heatmap.cell_map(track, pos, values)
    assert mean[11, 5] == 0.5 and mean[8, 10] == 0.5 and np.isnan(mean[0, 0])
    assert heatmap.cell_map(track, pos, values, reduce="sum")[11, 5] == 1.0
    assert heatmap.cell_map(track, pos, values, reduce="max")[11, 5] == 1.0
    out = heatmap.save_heatmap(track, mean, tmp_path / "grp.png", title="global GRP", label="GRP")
    assert out.stat().st_size > 1000
