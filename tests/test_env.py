import jax
import jax.numpy as jnp
import numpy as np
import pytest

from racetrack_jax import (
    BEYOND_BOUND,
    CRASHED,
    GOAL_REACHED,
    RUNNING,
    STEP_CAP,
    EnvParams,
    Racetrack,
    load_track,
)
from racetrack_jax.track import Track, compute_features, parse_track_text


def _track(text, name="hand"):
    grid = parse_track_text(text)
    return Track(name=name, grid=grid, features=compute_features(grid))


# A goal cell followed by a wall on one straight move from (0, 0) with velocity (0, 3).
GOAL_THEN_WALL = _track("dim: 2 6\ns.gx..\n......\n")


@pytest.mark.parametrize(
    "rule, outcome, reward", [("first-hit", GOAL_REACHED, 100.0), ("any-wall", CRASHED, -20.0)]
)
def test_collision_rules(rule, outcome, reward):
    env = Racetrack(GOAL_THEN_WALL, max_speed=5)
    params = EnvParams(collision=rule)
    _, state = env.reset_to([0, 0], [0, 2])
    _, state, r, done, info = env.step(jax.random.key(0), state, 7, params)  # accelerate to (0, 3)
    assert state.vel.tolist() == [0, 3] and bool(done)
    assert int(info["outcome"]) == outcome and float(r) == reward


def test_any_wall_counts_off_map_and_keeps_plain_goals():
    env = Racetrack(GOAL_THEN_WALL, max_speed=5)
    params = EnvParams(collision="any-wall")
    _, state = env.reset_to([1, 1], [0, 1])
    _, state, r, done, info = env.step(jax.random.key(0), state, 0, params)  # to (0, 1): free
    assert int(info["outcome"]) == RUNNING and not bool(done)
    _, state = env.reset_to([1, 2], [-1, 0])
    _, _, r, _, info = env.step(jax.random.key(0), state, 4, params)  # onto the goal (0, 2)
    assert int(info["outcome"]) == GOAL_REACHED and float(r) == 100.0
    _, state = env.reset_to([0, 1], [-1, 0])
    _, _, r, _, info = env.step(jax.random.key(0), state, 4, params)  # off the map
    assert int(info["outcome"]) == CRASHED


def test_step_cap_ends_with_zero_reward():
    env = Racetrack(load_track("maze"))
    params = EnvParams(max_steps=5, goal_reward=100.0, step_reward=-1.0)
    _, state = env.reset_to([27, 29], [0, 0])
    rewards = []
    for _ in range(5):
        obs, state, r, done, info = env.step(jax.random.key(0), state, 4, params)  # stand still
        rewards.append(float(r))
    assert rewards == [-1.0] * 4 + [0.0]
    assert bool(done) and int(info["outcome"]) == STEP_CAP and int(state.t) == 5
    assert (np.asarray(obs[4:]) == 0).all()
    # a finished episode does not move on
    _, after, r, done, info = env.step(jax.random.key(0), state, 8, params)
    assert after.pos.tolist() == state.pos.tolist() and float(r) == 0.0 and int(info["outcome"]) == STEP_CAP


def test_noise_fraction_matches_noise_prob():
    env = Racetrack(load_track("maze"))
    params = EnvParams(noise_prob=0.25)
    _, state = env.reset_to(jnp.tile(jnp.array([[27, 29]]), (20_000, 1)), jnp.zeros((20_000, 2), jnp.int32))
    keys = jax.random.split(jax.random.key(3), 20_000)
    step = jax.vmap(env.step, in_axes=(0, 0, None, None))
    _, new, _, _, info = step(keys, state, 3, params)  # accelerate (-1, 0) unless noisy
    noisy = np.asarray(info["noisy"])
    assert abs(noisy.mean() - 0.25) < 4 * np.sqrt(0.25 * 0.75 / 20_000)
    np.testing.assert_array_equal(np.asarray(new.vel)[:, 0], np.where(noisy, 0, -1))


def test_reset_start_cells_and_random_start():
    track = load_track("maze")
    env = Racetrack(track)
    keys = jax.random.split(jax.random.key(0), 4000)
    reset = jax.vmap(env.reset, in_axes=(0, None))
    _, state = reset(keys, EnvParams())
    starts = {tuple(p) for p in np.asarray(state.pos)}
    assert starts == {tuple(p) for p in track.start_cells}
    assert (np.asarray(state.vel) == 0).all() and not np.asarray(state.done).any()
    _, state = reset(keys, EnvParams(random_start=True))
    cells = {tuple(p) for p in np.asarray(state.pos)}
    free = {tuple(p) for p in track.free_cells}
    assert cells <= free and len(cells) > 0.9 * len(free)


def test_observation_layout():
    env = Racetrack(load_track("maze"))
    obs, _ = env.reset_to([27, 29], [0, -1])
    assert obs.shape == (15,) and obs.dtype == jnp.float32
    assert obs[:4].tolist() == [27, 29, 0, -1]
    np.testing.assert_array_equal(obs[4:], env.track.features[27, 29])


def test_speed_bound_is_never_exceeded_from_rest():
    """Breadth-first closure of all states reachable from rest (every free cell) on maze."""
    track = load_track("maze")
    env = Racetrack(track)
    params = EnvParams(max_steps=10_000)
    actions = jnp.arange(9)

    @jax.jit
    def successors(pos, vel):
        _, state = env.reset_to(pos, vel)
        step = jax.vmap(jax.vmap(env.step, (None, None, 0, None)), (None, 0, None, None))
        _, nxt, _, _, info = step(jax.random.key(0), state, actions, params)
        return nxt.pos, nxt.vel, info["outcome"]

    frontier = {(r, c, 0, 0) for r, c in track.free_cells}
    seen, max_speed, beyond = set(frontier), 0, 0
    while frontier:
        batch = np.array(sorted(frontier), np.int32)
        pos, vel, outcome = (
            np.asarray(x).reshape(-1, *np.shape(x)[2:]) for x in successors(batch[:, :2], batch[:, 2:])
        )
        beyond += int((outcome == BEYOND_BOUND).sum())
        live = outcome == RUNNING
        new = {tuple(s) for s in np.concatenate([pos, vel], -1)[live].tolist()} - seen
        if new:
            max_speed = max(max_speed, int(np.abs(np.array(list(new))[:, 2:]).max()))
        seen |= new
        frontier = new
    assert beyond == 0
    assert max_speed == max(track.max_speed) == 7  # the bound holds and is tight on maze
    assert len(seen) > 5000


def test_reset_to_rejects_states_beyond_the_bound_and_step_flags_them():
    env = Racetrack(load_track("maze"))
    with pytest.raises(ValueError, match="exceeds the speed bound 7"):
        env.reset_to([27, 29], [0, 8])
    with pytest.raises(ValueError, match="off the 29x30 map"):
        env.reset_to([29, 0], [0, 0])
    wall = env.track.cells(3)[0].tolist()
    goal = env.track.goal_cells[0].tolist()
    with pytest.raises(ValueError, match=rf"start position on a wall cell: \[{wall[0]}, {wall[1]}\]"):
        env.reset_to(wall, [0, 0])
    with pytest.raises(ValueError, match="start position on a goal cell"):
        env.reset_to(goal, [0, 0])
    with pytest.raises(ValueError, match="pos must hold whole numbers"):
        env.reset_to([27.5, 29.0], [0, 0])
    env.reset_to(np.array([27.0, 29.0]), [0, 0])  # whole numbers as floats are cells
    # a state that only a traced reset_to could produce is flagged, never silently stepped
    _, state = jax.jit(env.reset_to)(jnp.array([6, 1]), jnp.array([0, 9]))
    _, _, _, done, info = env.step(jax.random.key(0), state, 4, EnvParams())
    assert bool(done) and int(info["outcome"]) == BEYOND_BOUND


def test_jit_vmap_over_params():
    env = Racetrack(load_track("barto-small"))
    params = jax.vmap(lambda p: EnvParams(noise_prob=p))(jnp.array([0.0, 1.0]))
    _, state = env.reset_to(jnp.array([[6, 1], [6, 1]]), jnp.zeros((2, 2), jnp.int32))
    step = jax.jit(jax.vmap(env.step, in_axes=(None, 0, None, 0)))
    _, new, _, _, _ = step(jax.random.key(0), state, 3, params)
    assert new.vel.tolist() == [[-1, 0], [0, 0]]


@pytest.mark.parametrize("rule", ["first-hit", "any-wall"])
def test_outcome_table_equals_traced_moves(rule):
    env = Racetrack(load_track("maze"))
    assert env._use_table
    speed, (height, width) = env.max_speed + 2, env.track.shape  # one beyond the table's range
    grid = np.mgrid[-1 : height + 1, -1 : width + 1, -speed : speed + 1, -speed : speed + 1].reshape(4, -1).T
    pos, vel = jnp.asarray(grid[:, :2], jnp.int32), jnp.asarray(grid[:, 2:], jnp.int32)
    params = EnvParams(collision=rule)
    looked_up = np.asarray(env.move_outcome(pos, vel, params))
    traced = np.asarray(env.trace_move(pos, vel, params))
    np.testing.assert_array_equal(looked_up, traced)
    assert set(np.unique(looked_up)) == {RUNNING, GOAL_REACHED, CRASHED, BEYOND_BOUND}


def test_fused_draws_are_jax_random_bit_for_bit():
    """racetrack_jax.prng writes jax.random's default cipher out (so that XLA fuses it): the
    same words, uniforms and folded keys, for any key, shape and datum."""
    from racetrack_jax import prng

    for seed, shape in ((0, ()), (5, (7,)), (11, (3, 5)), (2, (8192,))):
        key = jax.random.key(seed)
        np.testing.assert_array_equal(
            np.asarray(prng.bits(key, shape)), np.asarray(jax.random.bits(key, shape))
        )
        np.testing.assert_array_equal(
            np.asarray(prng.uniform(key, shape)), np.asarray(jax.random.uniform(key, shape))
        )
    key = jax.random.key(3)
    for data in (0, 1, 17, 2**31 + 5):
        np.testing.assert_array_equal(
            np.asarray(jax.random.key_data(prng.fold_in(key, data))),
            np.asarray(jax.random.key_data(jax.random.fold_in(key, data))),
        )
    edges = np.asarray(prng.to_uniform(jnp.array([0, 2**32 - 1], jnp.uint32)))
    assert edges[0] == 0.0 and edges[1] < 1.0
