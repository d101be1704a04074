"""Differential test against racetrackgym itself, and replays of recorded racetrackgym runs."""

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from racetrack_jax import EnvParams, Racetrack, load_track, shipped_maps

rtg_env = pytest.importorskip("racetrackgym.environment")
from racetrackgym.argument_parser import RacetrackParser  # noqa: E402

EPISODES, HORIZON = 24, 40


class _LazyDistances:
    """racetrackgym's ``Map.init_distances`` evaluated per cell on demand.

    The same per-cell code racetrackgym runs eagerly (minutes on its 330 x 300 maps), so
    the reference features stay racetrackgym's own.
    """

    def __init__(self, rt_map):
        self.rt_map = rt_map

    def __getitem__(self, x):
        rt_map = self.rt_map

        class _Row:
            def __getitem__(self, y):
                if rt_map.terminal(x, y):
                    return np.zeros(11).tolist()
                return rt_map.calculate_wall_distances(x, y) + rt_map.calculate_goal_distances(x, y)

        return _Row()


@pytest.fixture
def reference(monkeypatch):
    monkeypatch.setattr(
        rtg_env.Map, "init_distances", lambda self: setattr(self, "distances", _LazyDistances(self))
    )

    def make(name):
        return rtg_env.Environment(RacetrackParser().parse_args([name]))  # noise off by default

    return make


def _rollout(env, params, pos, vel, actions):
    """Our environment over [E, T] actions from [E, 2] states; per-step arrays [T, E, ...]."""

    def one(pos, vel, acts):
        _, state = env.reset_to(pos, vel)

        def body(state, a):
            obs, state, reward, done, _ = env.step(jax.random.key(0), state, a, params)
            return state, (state.pos, state.vel, reward, done, obs)

        return jax.lax.scan(body, state, acts)[1]

    return jax.jit(jax.vmap(one))(jnp.asarray(pos), jnp.asarray(vel), jnp.asarray(actions))


@pytest.mark.parametrize("name", sorted(shipped_maps()))
def test_matches_racetrackgym(name, reference):
    track = load_track(name)
    env = Racetrack(track)
    params = EnvParams(noise_prob=0.0, max_steps=10_000)
    rng = np.random.default_rng(int(track.digest[:8], 16))
    pos = track.free_cells[rng.integers(0, len(track.free_cells), EPISODES)]
    speed = [min(s, 4) for s in track.max_speed]
    vel = np.stack([rng.integers(-s, s + 1, EPISODES) for s in speed], -1).astype(np.int32)
    vel[: EPISODES // 3] = 0  # some from rest, as episodes start
    actions = rng.integers(0, 9, (EPISODES, HORIZON))
    actions[EPISODES // 2 :] = np.where(
        rng.random((EPISODES - EPISODES // 2, HORIZON)) < 0.7, 4, actions[EPISODES // 2 :]
    )
    ours = [np.asarray(x) for x in _rollout(env, params, pos, vel, actions)]
    ref = reference(name)
    mismatches, compared = [], 0
    for e in range(EPISODES):
        ref.reset_to_state(pos[e], vel[e])
        for t in range(HORIZON):
            reward, state, done = ref.step(int(actions[e, t]))
            got = (
                ours[0][e, t].tolist(),
                ours[1][e, t].tolist(),
                float(ours[2][e, t]),
                bool(ours[3][e, t]),
                ours[4][e, t].tolist(),
            )
            want = (
                list(map(int, state[:2])),
                list(map(int, state[2:4])),
                float(reward),
                bool(done),
                [float(v) for v in state],
            )
            compared += 1
            if got != want:
                mismatches.append((e, t, got, want))
            if done:
                break
    assert compared >= EPISODES
    assert not mismatches, f"{len(mismatches)} mismatches, first: {mismatches[0]}"


@pytest.mark.parametrize("map_name", ["maze", "river-deadend"])
def test_golden_replays(map_name):
    # trajectories recorded with racetrackgym itself (noise 0), kept in the repository so
    # that a fresh clone checks them too
    path = Path(__file__).parent / "data" / "golden" / f"racetrackgym_{map_name}.jsonl"
    runs = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    env = Racetrack(load_track(map_name))
    step = jax.jit(lambda s, a, p: env.step(jax.random.key(0), s, a, p))
    mismatches = 0
    for run in runs:
        assert run["noise_probability"] == 0.0
        params = EnvParams(
            noise_prob=0.0, max_steps=10_000, **{f"{k}_reward": float(v) for k, v in run["rewards"].items()}
        )
        obs, state = env.reset_to(run["start"]["pos"], run["start"]["vel"])
        mismatches += obs.tolist() != [float(v) for v in run["start_obs"]]
        for action, want in zip(run["actions"], run["steps"], strict=True):
            obs, state, reward, done, info = step(state, action, params)
            got = (state.pos.tolist(), state.vel.tolist(), float(reward), bool(done), obs[4:].tolist())
            mismatches += got != (
                want["pos"],
                want["vel"],
                float(want["reward"]),
                want["done"],
                [float(v) for v in want["features"]],
            )
        assert {1: "goal", 2: "crash"}[int(info["outcome"])] == run["outcome"]
    assert len(runs) > 100 and mismatches == 0


def _reference_with_noise(reference, name, flags, pos, vel, actions):
    """racetrackgym's rewards, states and its own noise events over [E, T] actions."""
    env = rtg_env.Environment(RacetrackParser().parse_args([name, *flags]))
    rewards, noisy, steps = [], [], []
    for e in range(len(pos)):
        env.reset_to_state(pos[e], vel[e])
        r_e, n_e = np.zeros(actions.shape[1]), np.zeros(actions.shape[1], bool)
        for t in range(actions.shape[1]):
            reward, _, done = env.step(int(actions[e, t]))
            r_e[t], n_e[t] = reward, env.last_noisy
            if done:
                break
        rewards.append(r_e), noisy.append(n_e), steps.append(t + 1)
    return np.stack(rewards), np.stack(noisy), np.array(steps)


@pytest.mark.parametrize("penalize", [False, True])
def test_standing_still_penalty_matches_racetrackgym(reference, penalize):
    """racetrackgym's -pss: crash reward / 10 where the car stands still, the noise included,
    replayed with racetrackgym's own noise events (maze, noise 0.5)."""
    reference("maze")  # installs the lazy distances
    track = load_track("maze")
    env = Racetrack(track)
    params = EnvParams(noise_prob=0.5, max_steps=10_000, penalize_standing_still=penalize)
    rng = np.random.default_rng(7)
    pos = track.start_cells[rng.integers(0, len(track.start_cells), EPISODES)]
    vel = np.zeros_like(pos)
    actions = np.where(rng.random((EPISODES, HORIZON)) < 0.6, 4, rng.integers(0, 9, (EPISODES, HORIZON)))
    flags = ["-n", "-np", "0.5"] + (["-pss"] if penalize else [])
    want, noise, steps = _reference_with_noise(reference, "maze", flags, pos, vel, actions)

    def one(p, v, acts, noisy):
        _, state = env.reset_to(p, v)

        def body(state, an):
            _, state, reward, _, _ = env.step_with_noise(state, an[0], an[1], params)
            return state, reward

        return jax.lax.scan(body, state, (acts, noisy))[1]

    got = np.asarray(jax.jit(jax.vmap(one))(pos, vel, jnp.asarray(actions), jnp.asarray(noise)))
    live = np.arange(HORIZON)[None] < steps[:, None]
    np.testing.assert_array_equal(got[live], want[live].astype(np.float32))
    penalised = (want[live] == -2.0).sum()
    assert (penalised > 10) if penalize else penalised == 0
