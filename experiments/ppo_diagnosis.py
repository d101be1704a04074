"""Why a PPO run does not reach the goal: its greedy policy against the policy it trained,
and its critic against the returns' bounds, for every snapshot of a run folder:

    python -m experiments.ppo_diagnosis RUN_FOLDER [--json OUT]

DSMC evaluates the actor's argmax (``GreedyPolicy``, as it evaluates DQN's), while PPO
trains and acts with the sampled policy softmax(logits) (``SampledPolicy``). A policy that
reaches the goal when sampled can crash when greedy, or the reverse, so for each snapshot
and seed this gives the exact initial GRP (the mean over the start cells) and the exact
global GRP (the mean over the free cells at rest) of both (``dsmc.exact``).

The critic: each call's max |V(s)| over the states of its rollouts (``q_abs_max``) against
the bound on any discounted return of the task (``return_bound``). A value above it is no
estimate of a return: an overshooting critic feeds too large advantages to the actor.

How far the actor has turned deterministic: the entropy of its action distribution at the
start cells, in nats (ln 9 = 2.197 for a uniform choice; 0 for one action): a policy that
samples what its argmax does explores no more than the greedy one.

It reads the run's call files (the sweep's run folder, not a kept results folder).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax.numpy as jnp
import numpy as np

import dsmc
from dsmc.esr import Run, policy_template, stored_policy
from experiments.sweep.errors import SweepError, command
from experiments.sweep.files import atomic_write_json, check_json_target
from experiments.sweep.folder import RunFolder
from experiments.sweep.presets import run_from_record

# the record's per-snapshot arrays, each [seeds][snapshots]
SNAPSHOT_ARRAYS = ("greedy_initial", "sampled_initial", "greedy_global", "sampled_global", "start_entropy")


def return_bound(params) -> float:
    """The largest |discounted return| of any episode: a terminal reward, or the step
    rewards (with the standing-still penalty, crash_reward / 10 per step) summed over the
    step cap."""
    per_step = abs(params.step_reward) + (
        abs(params.crash_reward) / 10 if params.penalize_standing_still else 0
    )
    return float(max(abs(params.goal_reward), abs(params.crash_reward)) + per_step * params.max_steps)


def snapshot_values(run: Run, folder: RunFolder, seeds: list[int]) -> dict:
    """Exact initial and global GRP [K, S] of the greedy and sampled policies of every
    snapshot, the snapshots' episodes [K], and max |V| [calls, S] with the calls' ends."""
    plan = run.plan()
    template = policy_template(run.learner)
    start = jnp.asarray(run.original_pos)
    free, rest = dsmc.free_states(run.env)
    values = {key: [] for key in SNAPSHOT_ARRAYS}
    start_obs = run.env.observation(start, jnp.zeros_like(start))
    q_abs_max, call_end = [], []
    for i, call in enumerate(plan):
        result = folder.read_call(i)
        q_abs_max.append(np.asarray(result.records["q_abs_max"])[seeds])
        call_end.append(call.end)
        if not call.snapshot:
            continue
        rows = {key: [] for key in values}
        for s in seeds:
            greedy = stored_policy(template, result.params, s)
            sampled = dsmc.SampledPolicy.of(greedy)
            probs = np.asarray(sampled.probabilities(start_obs))
            entropy = -(probs * np.log(np.maximum(probs, 1e-30))).sum(-1)
            rows["start_entropy"].append(max(0.0, float(entropy.mean())))  # rounding: never -0.000
            for kind, policy in (("greedy", greedy), ("sampled", sampled)):
                table = dsmc.exact(run.env, run.env_params, policy)
                rows[f"{kind}_initial"].append(float(table.grp_at(start, jnp.zeros_like(start)).mean()))
                rows[f"{kind}_global"].append(float(table.grp_at(free, rest).mean()))
        for key in values:
            values[key].append(rows[key])
    episodes = [call.end for call in plan if call.snapshot]
    return {
        "episodes": np.asarray(episodes),
        **{key: np.asarray(v) for key, v in values.items()},
        "q_abs_max": np.asarray(q_abs_max),
        "call_end": np.asarray(call_end),
    }


def measure(run: Run, folder: RunFolder) -> dict:
    """The record: per seed, the best greedy and sampled snapshot (initial GRP, episode)
    and their global GRPs, the critic's largest |V| and the first call above the bound."""
    if folder.n_calls != len(run.plan()):
        raise SweepError(
            f"{folder.path} holds {folder.n_calls} of the run's {len(run.plan())} call files: "
            "point it at a finished run's folder from the sweep (a kept results folder has none)"
        )
    ids = [run.config.first_seed + s for s in range(run.config.seeds)]
    seeds = folder.healthy_seeds(run.config.first_seed, run.config.seeds)
    v = snapshot_values(run, folder, seeds)
    bound = return_bound(run.env_params)
    per_seed = []
    for j, s in enumerate(seeds):
        record = {"seed": ids[s]}
        for kind in ("greedy", "sampled"):
            best = int(np.argmax(v[f"{kind}_initial"][:, j]))
            record[kind] = {
                "best_initial_grp": float(v[f"{kind}_initial"][best, j]),
                "best_episode": int(v["episodes"][best]),
                "global_grp_of_best": float(v[f"{kind}_global"][best, j]),
                "last_initial_grp": float(v[f"{kind}_initial"][-1, j]),
                "last_global_grp": float(v[f"{kind}_global"][-1, j]),
            }
        record["start_entropy"] = {
            "first": float(v["start_entropy"][0, j]),
            "last": float(v["start_entropy"][-1, j]),
        }
        above = np.flatnonzero(v["q_abs_max"][:, j] > bound)
        record["critic"] = {
            "max_abs_value": float(v["q_abs_max"][:, j].max()),
            "calls_above_bound": int(len(above)),
            "first_above_bound_episode": int(v["call_end"][above[0]]) if len(above) else None,
        }
        per_seed.append(record)
    return {
        "return_bound": bound,
        "seeds": per_seed,
        "episodes": v["episodes"].tolist(),
        **{key: v[key].T.tolist() for key in SNAPSHOT_ARRAYS},
        "q_abs_max": v["q_abs_max"].T.tolist(),
        "call_end": v["call_end"].tolist(),
    }


def table(record: dict) -> str:
    """One line per seed: best greedy and sampled initial GRP (episode), their global GRPs,
    the start cells' entropy at the first and last snapshot, the critic's max |V| against
    the bound."""
    lines = [
        f"{'seed':>4}  {'greedy best (episode)':>22}  {'global':>6}  {'sampled best (episode)':>23}  "
        f"{'global':>6}  {'entropy first, last':>19}  max |V| (bound {record['return_bound']:g})"
    ]
    for s in record["seeds"]:
        g, p, c = s["greedy"], s["sampled"], s["critic"]
        lines.append(
            f"{s['seed']:>4}  {g['best_initial_grp']:>12.3f} ({g['best_episode']:>7})  {g['global_grp_of_best']:>6.3f}  "
            f"{p['best_initial_grp']:>13.3f} ({p['best_episode']:>7})  {p['global_grp_of_best']:>6.3f}  "
            f"{s['start_entropy']['first']:>12.3f}, {s['start_entropy']['last']:.3f}  "
            f"{c['max_abs_value']:.1f} ({c['calls_above_bound']} calls above)"
        )
    return "\n".join(lines)


@command
def main(argv=None) -> int:
    parser = argparse.ArgumentParser(allow_abbrev=False, prog="python -m experiments.ppo_diagnosis", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    parser.add_argument(
        "folder", type=Path, help="a finished PPO run's folder from the sweep (its call files)"
    )
    parser.add_argument("--json", type=Path, help="write the record here too")
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    check_json_target(args.json)
    folder = RunFolder(args.folder.parent, args.folder.name)
    stored = folder.stored_config()
    if stored is None:
        raise SweepError(f"{args.folder} holds no config.json: point it at a run's folder")
    job, run = run_from_record(stored, args.folder)
    if job.config.learner != "ppo":
        raise SweepError(f"{args.folder.name} is a {job.config.learner} run: this diagnoses PPO runs")
    record = {"run": args.folder.name, **measure(run, folder)}
    print(table(record))
    if args.json is not None:
        atomic_write_json(args.json, record)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
