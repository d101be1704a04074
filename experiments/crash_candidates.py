"""Where the crash strategy's candidates fall, measured on a snapshot of a finished run:

    python -m experiments.crash_candidates RUN_FOLDER EPISODE [--seed S]

The run is the one the folder's ``config.json`` describes (a sweep's own run folder, with
its call files).

It plays ``--episodes`` episodes with the snapshot's epsilon-greedy policy from the
training's start mixture (the start line with probability 1 - psi, else one of the pseudo
initial states the U-stage at EPISODE selected, each uniform), takes Algorithm 9's
candidate for every crash (the state n steps before it, the start state if the episode was
shorter, none if that is an original start), groups the candidates by cell and prints how
near the goal the episodes, the candidates and the B largest groups came (path distance to
the goal: min / 10th percentile / median). docs/reproduction.md has what it found. A
measurement, not the training: the training's own candidates are not recorded.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from dsmc.esr import Run, policy_template, stored_policy
from experiments.sweep.errors import SweepError, command
from experiments.sweep.folder import RunFolder
from experiments.sweep.presets import run_from_record
from racetrack_jax import CRASHED, GOAL_REACHED
from racetrack_jax.policy import act


def snapshot(run: Run, folder: RunFolder, episode: int, seed: int):
    """The seed's policy after ``episode`` episodes and the pseudo states selected then."""
    plan = run.plan()
    calls = [i for i, call in enumerate(plan) if call.end == episode and call.snapshot]
    if calls and not folder.file(f"call-{calls[0]:04d}.npz").exists():
        raise SweepError(
            f"{folder.path} holds no call file of episode {episode} (a kept results folder has none: "
            "point it at the sweep's own run folder)"
        )
    if not calls:
        raise SweepError(f"no snapshot at episode {episode} in {folder.path}")
    result = folder.read_call(calls[0])
    stages = list(result.selections.get("episode", ()))
    if episode not in stages:
        raise SweepError(f"no U-stage at episode {episode} in {folder.path}: choose one of W + jU")
    template = policy_template(run.learner)
    policy = stored_policy(template, result.params, seed)
    pseudo = result.selections["pseudo"][stages.index(episode)][seed]
    return policy, pseudo[pseudo >= 0], len(pseudo)


def play(run: Run, policy, pos0, vel0, key, epsilon: float) -> tuple[np.ndarray, ...]:
    """Every episode to its end: positions and velocities [T + 1, N, 2], lengths [N], outcomes [N]."""
    env, params, n = run.env, run.env_params, len(pos0)

    @jax.jit
    def step(state, key):
        explore_key, action_key, noise_key = jax.random.split(key, 3)
        greedy = act(policy, env.get_obs(state), state.t)
        explore = jax.random.uniform(explore_key, (n,)) < epsilon
        action = jnp.where(explore, jax.random.randint(action_key, (n,), 0, env.num_actions), greedy)
        return env.step(noise_key, state, action, params)[1]

    _, state = env.reset_to(jnp.asarray(pos0, jnp.int32), jnp.asarray(vel0, jnp.int32))
    pos, vel = [np.asarray(state.pos)], [np.asarray(state.vel)]
    for step_key in jax.random.split(key, params.max_steps):
        state = step(state, step_key)
        pos.append(np.asarray(state.pos))
        vel.append(np.asarray(state.vel))
    return np.stack(pos), np.stack(vel), np.asarray(state.t), np.asarray(state.outcome)


def quantiles(values) -> str:
    return " / ".join(f"{v:.0f}" for v in np.percentile(values, [0, 10, 50]))


@command
def main(argv=None) -> int:
    parser = argparse.ArgumentParser(allow_abbrev=False, prog="python -m experiments.crash_candidates", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    parser.add_argument("folder", type=Path, help="the run's folder (its config.json and call files)")
    parser.add_argument("episode", type=int, help="a snapshot at a U-stage: W + jU")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--episodes", type=int, default=20_000, help="episodes to play (1-1,000,000)")
    parser.add_argument("--psi", type=float, default=0.2, help="share of pseudo starts (default psi_min)")
    parser.add_argument("--epsilon", type=float, default=0.05, help="exploration (default: the final)")
    parser.add_argument("--n", type=int, default=5, help="Algorithm 9's n (default 5, A.1's)")
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    for name, value in (("--psi", args.psi), ("--epsilon", args.epsilon)):
        if not 0.0 <= value <= 1.0:  # NaN fails too
            raise SweepError(f"{name} must lie in [0, 1], got {value}")
    if not 1 <= args.episodes <= 1_000_000 or args.n < 1:
        raise SweepError(
            f"--episodes must lie in 1..1,000,000 and --n be at least 1, got {args.episodes}, {args.n}"
        )
    if not (args.folder / "config.json").is_file():
        raise SweepError(f"{args.folder} has no config.json: not a run folder")
    folder = RunFolder(args.folder.parent, args.folder.name)
    job, run = run_from_record(folder.stored_config(), args.folder)
    if not job.config.stage.restarts:
        raise SweepError(f"{job.agent} (the run in {args.folder}) selects no pseudo initial states")
    if not 0 <= args.seed < job.config.seeds:
        raise SweepError(f"--seed must lie in 0..{job.config.seeds - 1} (the run's seeds), got {args.seed}")
    policy, pseudo, budget = snapshot(run, folder, args.episode, args.seed)
    rng, n = np.random.default_rng(args.seed), args.episodes
    space, orig, distance = run.space, run.original_pos, run.env.track.goal_distance
    from_pseudo = rng.random(n) < args.psi
    chosen = pseudo[rng.integers(len(pseudo), size=n)]
    pos0 = np.where(from_pseudo[:, None], space.pos[chosen], orig[rng.integers(len(orig), size=n)])
    vel0 = np.where(from_pseudo[:, None], space.vel[chosen], 0)
    pos, vel, length, outcome = play(run, policy, pos0, vel0, jax.random.key(args.seed), args.epsilon)
    height, width = distance.shape
    visited = distance[np.clip(pos[..., 0], 0, height - 1), np.clip(pos[..., 1], 0, width - 1)].astype(float)
    visited[np.arange(len(pos))[:, None] >= length[None]] = np.inf  # the states each episode was in
    nearest = visited.min(0)
    back = np.maximum(length - args.n, 0)
    kept = (outcome == CRASHED) & ~((back == 0) & ~from_pseudo)  # a start in I is no candidate
    cells, speeds = pos[back, np.arange(n)][kept], vel[back, np.arange(n)][kept]
    print(f"snapshot {args.episode}, seed {args.seed}: {n} episodes, psi {args.psi}, epsilon {args.epsilon}: "
          f"crashed {(outcome == CRASHED).mean():.2f}, goal {(outcome == GOAL_REACHED).mean():.3f}")  # fmt: skip
    print(
        f"pseudo states: {len(pseudo)} of B = {budget}, goal distance {quantiles(distance[tuple(space.pos[pseudo].T)])}"
    )
    print(f"nearest the goal an episode came: from the start line {quantiles(nearest[~from_pseudo])}, "
          f"from the pseudo states {quantiles(nearest[from_pseudo])}")  # fmt: skip
    print(f"candidates: {kept.sum()} ({(kept & from_pseudo).sum()} from pseudo starts), goal distance "
          f"{quantiles(distance[tuple(cells.T)])}")  # fmt: skip
    for reading in ("set", "multiset"):
        groups: dict[tuple, list] = {}
        for cell, speed in zip(map(tuple, cells), map(tuple, speeds), strict=True):
            groups.setdefault(cell, []).append(speed)
        size = (lambda g: len(set(g))) if reading == "set" else len
        largest = sorted(groups, key=lambda c: size(groups[c]), reverse=True)[:budget]
        print(f"{reading}: {len(groups)} cells hold candidates; the B largest groups' goal distance "
              f"{quantiles([distance[c] for c in largest])}")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
