"""A learning experiment, not a benchmark: DQN with and without the fixed input scaling
(``DQNConfig.scale_inputs``), the same seeds, random restart and epsilon decay 0.995 (the
learning tests' settings). Every 100 episodes the greedy policy's exact GRP from the start
cells (the thesis keeps the best snapshot) and the mean discounted return.

``python -m experiments.scaling [--map barto-small] [--noise 0.1] [--episodes 3000]
[--seeds 4] [--out DIR]`` writes ``DIR/scaling.json``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import numpy as np

from agents.dqn import DQNConfig
from dsmc.esr import RunConfig, StageConfig, start_grp_curves


def measure(map_name: str, noise: float, episodes: int, seeds: int) -> dict:
    result = {"map": map_name, "noise_prob": noise, "episodes": episodes, "seeds": seeds}
    for scaled in (True, False):
        config = RunConfig(
            map=map_name, noise=noise, random_start=True, episodes=episodes, seeds=seeds, snapshot_every=100,
            stage=StageConfig(L=100),
            dqn=DQNConfig(eps_decay=0.995, capacity=min(1 << 20, episodes * 100), scale_inputs=scaled),
        )  # fmt: skip
        start = time.perf_counter()
        curves, _, records = start_grp_curves(config, jax.random.key(0))
        name = "scaled" if scaled else "unscaled"
        best = curves.max(1)
        result[f"{name}_best_start_grp_per_seed"] = best.tolist()
        result[f"{name}_median_best_start_grp"] = float(np.median(best))
        result[f"{name}_final_start_grp_per_seed"] = curves[:, -1].tolist()
        result[f"{name}_mean_return_last_500_episodes"] = (
            records["discounted_return"][:, -500:].mean(1).tolist()
        )
        result[f"{name}_start_grp_curves"] = curves.tolist()
        result[f"{name}_seconds"] = time.perf_counter() - start
    return result


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        allow_abbrev=False, prog="python -m experiments.scaling", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument("--map", default="barto-small")
    parser.add_argument("--noise", type=float, default=0.1)
    parser.add_argument("--episodes", type=int, default=3000, help="a multiple of 100")
    parser.add_argument("--seeds", type=int, default=4)
    parser.add_argument("--out", type=Path, default=Path("bench-results"))
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    if args.episodes < 100 or args.episodes % 100 or args.seeds < 1 or not 0 <= args.noise <= 1:
        parser.error("--episodes must be a positive multiple of 100, --seeds positive, --noise in [0, 1]")
    result = measure(args.map, args.noise, args.episodes, args.seeds)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "scaling.json").write_text(json.dumps(result, indent=2))
    print(json.dumps({k: v for k, v in result.items() if "curves" not in k}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
