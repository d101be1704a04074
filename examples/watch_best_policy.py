"""Load the best policy of a finished run, check its value exactly, watch it drive.

    python examples/watch_best_policy.py [RUN_FOLDER] [--png FILE]

RUN_FOLDER defaults to the main job's committed EIDP-G run (``results/quick``). The script
loads the run's best snapshot (``policy.npz``, kept by the final evaluation), computes its
exact goal-reaching probability from the start line (``dsmc.exact``: the number the run's
summary reports as ``initial_grp``), plays ten episodes from the start line and draws
them with the map. Each step is one call of the library; ``dsmc-esr watch`` is the same
as a command.
"""

import argparse
from pathlib import Path

import jax
import jax.numpy as jnp

import dsmc
from experiments.watch import load_policy, play
from racetrack_jax.render import draw_trajectories, save_figure

ROOT = Path(__file__).resolve().parents[1]
QUICK_EIDP = ROOT / "results" / "quick" / "EIDP-G_random_regions2__maze-small__0.1"


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], allow_abbrev=False)
    parser.add_argument("run", type=Path, nargs="?", default=QUICK_EIDP, help="a finished run's folder")
    parser.add_argument("--png", type=Path, default=Path("watch.png"), help="where to draw the episodes")
    args = parser.parse_args(argv)

    run, policy, snapshot = load_policy(args.run)  # the run's environment and its best policy
    env, params = run.env, run.env_params.replace(random_start=False)
    start = jnp.asarray(env.track.start_cells)
    grp = dsmc.exact(env, params, policy).grp_at(start, jnp.zeros_like(start)).mean()
    print(f"seed {snapshot['seed']}, episode {snapshot['episode']}: exact initial GRP {float(grp):.4f}")

    pos = env.track.start_cells[jnp.arange(10) % len(env.track.start_cells)]
    episodes = play(env, params, policy, pos, jax.random.key(0))
    reached = sum(outcome == "goal" for outcome in episodes["outcome"])
    print(f"{reached} of 10 episodes from the start line reached the goal")
    paths = [p[: s + 1] for p, s in zip(episodes["path"], episodes["steps"], strict=True)]
    labels = [f"{n}: {outcome}" for n, outcome in enumerate(episodes["outcome"])]
    print(save_figure(draw_trajectories(env.track, paths, labels=labels), args.png))


if __name__ == "__main__":
    main()
