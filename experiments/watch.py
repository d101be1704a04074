"""Load a finished run's best policy and watch it drive: episodes from the start line (or
from a chosen cell at rest), each one's outcome, steps and return, and a picture of their
trajectories.

    python -m experiments.watch RUN_FOLDER [--episodes 5] [--key 0] [--start ROW,COL] [--png FILE]

RUN_FOLDER is a finished run's folder (``OUT/<agent>__<map>__<noise>``): its final
evaluation keeps the best snapshot's network as ``policy.npz`` beside ``config.json``,
which says the environment (map, noise, step cap, collision rule) the episodes run in. The
policy acts greedily (Definition 4.1), the noise as in training; ``--key`` picks the noise.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from dsmc.esr import Run, policy_template
from experiments.sweep.errors import SweepError, command
from experiments.sweep.folder import RunFolder
from experiments.sweep.presets import run_from_record
from racetrack_jax import OUTCOME_NAMES, Racetrack
from racetrack_jax.policy import act
from racetrack_jax.render import draw_trajectories, save_figure


def load_policy(path: Path) -> tuple[Run, object, dict]:
    """The run a finished run folder describes, its best snapshot's greedy policy, and
    which snapshot that is (``seed``, ``episode``)."""
    folder = RunFolder(path.parent, path.name)
    stored = folder.stored_config()
    if stored is None:
        raise SweepError(f"{path} has no config.json: not a run folder")
    _, run = run_from_record(stored, path)
    policy, snapshot = folder.read_policy(policy_template(run.learner))
    return run, policy, snapshot


def play(env: Racetrack, params, policy, pos: np.ndarray, key: jax.Array) -> dict[str, np.ndarray]:
    """Episodes from ``pos`` (int[N, 2], at rest) under ``policy``: the cells each visits
    (``path`` int[N, T+1, 2], T = the step cap, repeated after the end), its outcome name,
    steps and discounted return. One jitted scan over the step cap, vmapped over episodes."""

    @jax.jit
    def rollout(pos, key):
        obs, state = env.reset_to(pos, jnp.zeros_like(pos))

        def step(carry, k):
            obs, state, ret, scale = carry
            action = act(policy, obs, state.t)
            obs, state, reward, _, _ = env.step(k, state, action, params)
            return (obs, state, ret + scale * reward, scale * params.discount), state.pos

        keys = jax.random.split(key, params.max_steps)
        carry = (obs, state, jnp.zeros(pos.shape[0]), jnp.ones(pos.shape[0]))
        (_, state, ret, _), path = jax.lax.scan(step, carry, keys)
        return jnp.concatenate([pos[None], path]).swapaxes(0, 1), state.outcome, state.t, ret

    path, outcome, steps, ret = (np.asarray(x) for x in rollout(jnp.asarray(pos, jnp.int32), key))
    return {"path": path, "outcome": [OUTCOME_NAMES[int(o)] for o in outcome], "steps": steps, "return": ret}


def _cell(text: str) -> tuple[int, int]:
    try:
        row, col = (int(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not ROW,COL (two whole numbers)") from None
    return row, col


@command
def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.watch", allow_abbrev=False,
                                     description=__doc__.split("\n\n")[0])  # fmt: skip
    parser.add_argument("run", type=Path, help="a finished run's folder (OUT/<agent>__<map>__<noise>)")
    parser.add_argument("--episodes", type=int, default=5, help="episodes to play (1-1000; default 5)")
    parser.add_argument("--key", type=int, default=0, help="the noise's random key (default 0)")
    parser.add_argument(
        "--start", type=_cell, help="start every episode at this cell, ROW,COL (default: the start line)"
    )
    parser.add_argument("--png", type=Path, help="draw the trajectories into this file (.png or .pdf)")
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    if not 1 <= args.episodes <= 1000:
        raise SweepError(f"--episodes must lie in 1..1000, got {args.episodes}")
    if not 0 <= args.key < 2**31:
        raise SweepError(f"--key must lie in 0..2**31-1, got {args.key}")
    if args.png is not None and (args.png.suffix not in (".png", ".pdf") or args.png.is_dir()):
        raise SweepError(f"--png {args.png}: name a .png or .pdf file")
    run, policy, snapshot = load_policy(args.run)
    env, params = run.env, run.env_params.replace(random_start=False)
    key_starts, key_noise = jax.random.split(jax.random.key(args.key))
    if args.start is None:
        cells = env.track.start_cells
        pos = cells[np.asarray(jax.random.randint(key_starts, (args.episodes,), 0, len(cells)))]
    else:
        try:
            env.check_states(np.asarray([args.start]), np.zeros((1, 2), int))
        except ValueError as err:
            raise SweepError(f"--start {args.start[0]},{args.start[1]}: {err}") from None
        pos = np.repeat(np.asarray([args.start]), args.episodes, 0)
    episodes = play(env, params, policy, pos, key_noise)
    print(f"{args.run.name}: the snapshot of seed {snapshot['seed']} at episode {snapshot['episode']}")
    for n in range(args.episodes):
        start = tuple(int(x) for x in episodes["path"][n, 0])
        print(
            f"episode {n}: from {start} {episodes['outcome'][n]} after {episodes['steps'][n]} steps, return {episodes['return'][n]:.2f}"
        )
    if args.png is not None:
        paths = [p[: s + 1] for p, s in zip(episodes["path"], episodes["steps"], strict=True)]
        labels = [f"{n}: {o}" for n, o in enumerate(episodes["outcome"])]
        print(save_figure(draw_trajectories(env.track, paths, labels=labels), args.png))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
