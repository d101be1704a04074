"""Where a finished run's best policy loses its GRP: the exact decomposition of the
return-optimal policy's start line GRP minus the best snapshot's over the states the
snapshot's episodes visit (``dsmc.regret``), and how sure its network is where it
chooses otherwise.

    python -m experiments.policy_regret RUN_FOLDER [RUN_FOLDER ...] [--top 10] [--json OUT]

The reference is the return-optimal policy (``dsmc.optimal``'s ``return_policy``) at the
run's settings: what DQN and PPO are trained for, whose GRP is the most such a learner
reaches (``experiments.ceilings``). Per run: the start line's GRP of both and the sum of the
terms (equal to their difference); how many states hold half and 90% of the positive terms;
the share of the policy's steps spent where it acts otherwise than the reference; and, at
the states where it does, weighted by their terms, the median return the other action
costs in a fresh episode (the true gap) beside the median margin by which the network
prefers its own (Q-values for DQN, logits for PPO). Then the GRP after one exact step of policy
improvement on the policy's own action values Q^pi: what it would reach if its network
knew the values of what it does. For DQN also its Q-values against Q^pi and against the
optimal return's Q* (what Q-learning's targets converge to), weighted by the visits, and at
the steps where another action gains by Q^pi, the errors at both actions beside the gain:
errors above the gains are a precision the network lacks.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax.numpy as jnp
import numpy as np

import dsmc
from dsmc.exact import action_values, state_space
from dsmc.regret import concentration, regret
from experiments.sweep.errors import SweepError, command
from experiments.sweep.files import atomic_write_json, check_json_target
from experiments.sweep.folder import RunFolder
from experiments.sweep.presets import job_from_record, run_identity
from experiments.watch import load_policy
from racetrack_jax import TablePolicy


def _weighted_median(values: np.ndarray, weights: np.ndarray) -> float:
    if values.size == 0 or weights.sum() <= 0:
        return float("nan")
    order = np.argsort(values)
    cum = np.cumsum(weights[order]) / weights.sum()
    return float(values[order][np.searchsorted(cum, 0.5)])


def return_action_values(space, params, ret) -> np.ndarray:
    """float[S, 9]: the return of each action once, then the policy whose fresh-episode
    returns are ``ret`` (its own policy's: Q^pi; the optimum's: Q*)."""
    zeros = jnp.zeros(space.size)
    succ, outcome = jnp.asarray(space.succ), jnp.asarray(space.outcome)
    return np.asarray(action_values(succ, outcome, (zeros, ret, zeros), False, params)[1])


def improvement(env, params, space, q_pi: np.ndarray, actions: np.ndarray) -> dict:
    """One exact step of policy improvement on the policy's own values: where another
    action's Q^pi beats its own (by 1e-3), that action; the start line GRP of the result,
    what the policy would reach if its network knew its own policy's action values."""
    better = q_pi.max(1) > q_pi[np.arange(space.size), actions] + 1e-3
    improved = TablePolicy(
        index=space.index, actions=jnp.asarray(np.where(better, q_pi.argmax(1), actions), jnp.int32)
    )
    cells = jnp.asarray(env.track.start_cells)
    return {
        "improved_initial_grp": float(
            dsmc.exact(env, params, improved).grp_at(cells, jnp.zeros_like(cells)).mean()
        )
    }


def q_errors(space, params, best, q, q_pi, actions, visits) -> dict:
    """A DQN's Q-values against the optimal return's Q* (what its targets converge to) and
    against its own policy's Q^pi, weighted medians over its visits: at its own action;
    and where another action gains more than half a unit of return by Q^pi (the
    ``improvable`` steps), the errors at its own and at that action beside the gain."""
    q_star = return_action_values(space, params, best.ret)
    rows = np.arange(space.size)
    gain = q_pi.max(1) - q_pi[rows, actions]
    seen, improvable = visits > 0, (visits > 0) & (gain > 0.5)
    at_own, at_better = (q - q_pi)[rows, actions], (q - q_pi)[rows, q_pi.argmax(1)]
    return {
        "q_minus_optimal_at_own_action": _weighted_median((q - q_star)[rows, actions][seen], visits[seen]),
        "q_minus_own_values_at_own_action": _weighted_median(at_own[seen], visits[seen]),
        "improvable_steps": float(visits[improvable].sum() / visits.sum()),
        "improvable_gain": _weighted_median(gain[improvable], visits[improvable]),
        "improvable_q_minus_own_values_at_own_action": _weighted_median(
            at_own[improvable], visits[improvable]
        ),
        "improvable_q_minus_own_values_at_better_action": _weighted_median(
            at_better[improvable], visits[improvable]
        ),
    }


def run_regret(path: Path, top: int) -> dict:
    """The decomposition of ``path``'s best snapshot against the return-optimal policy."""
    run, policy, snapshot = load_policy(path)
    job = job_from_record(RunFolder(path.parent, path.name).stored_config())
    env, params = run.env, run.config.env_params.replace(random_start=False)
    best = dsmc.optimal(env, params)
    r = regret(env, params, policy, best.return_policy)
    space = state_space(env, params.collision)
    logits = np.asarray(policy.apply_fn(policy.params, space.observations()))
    rows = np.arange(space.size)
    acts, ref = np.asarray(r.actions), np.asarray(r.reference_actions)
    margin = logits[rows, acts] - logits[rows, ref]
    loss, visits = np.asarray(r.grp_loss, float), np.asarray(r.visits, float)
    other = (acts != ref) & (visits > 0)
    weight = np.maximum(loss, 0) * other
    cells = env.track.start_cells
    order = np.argsort(-loss)[:top]
    q_pi = return_action_values(space, params, r.policy_returns)
    errors = q_errors(space, params, best, logits, q_pi, acts, visits) if run.config.learner == "dqn" else {}
    return (
        run_identity(path.name, job)
        | improvement(env, params, space, q_pi, acts)
        | errors
        | {
            "snapshot": snapshot,
            "max_initial_grp": float(
                best.grp_at(jnp.asarray(cells), jnp.zeros_like(jnp.asarray(cells))).mean()
            ),
            "return_optimal_initial_grp": r.reference_grp,
            "policy_initial_grp": r.policy_grp,
            "sum_of_grp_terms": float(loss.sum()),
            "positive_grp_terms": float(loss[loss > 0].sum()),
            "negative_grp_terms": float(loss[loss < 0].sum()),
            "states_visited": int((visits > 1e-6).sum()),
            "states_holding_half_and_90pct": concentration(loss),
            "steps_acting_otherwise": float(visits[acts != ref].sum() / visits.sum()),
            "median_true_return_gap": _weighted_median(
                np.asarray(r.return_step_loss, float)[other], weight[other]
            ),
            "median_network_margin": _weighted_median(margin[other], weight[other]),
            "top_states": [
                {
                    "pos": np.asarray(space.pos[s]).tolist(),
                    "vel": np.asarray(space.vel[s]).tolist(),
                    "visits": round(float(visits[s]), 6),
                    "grp_term": round(float(loss[s]), 6),
                    "grp_step_loss": round(float(r.grp_step_loss[s]), 6),
                    "true_return_gap": round(float(r.return_step_loss[s]), 4),
                    "network_margin": round(float(margin[s]), 4),
                    "action": int(acts[s]),
                    "reference_action": int(ref[s]),
                }  # fmt: skip
                for s in order
                if loss[s] > 0
            ],
        }
    )


def line(r: dict) -> str:
    half, most = r["states_holding_half_and_90pct"]
    return (
        f"{r['agent']} @ {r['map']} (seed {r['snapshot']['seed']}, episode {r['snapshot']['episode']}): GRP "
        f"{r['policy_initial_grp']:.4f}, the return-optimal policy's {r['return_optimal_initial_grp']:.4f} "
        f"(terms sum to {r['sum_of_grp_terms']:.4f}: +{r['positive_grp_terms']:.4f} "
        f"{r['negative_grp_terms']:.4f}); {half} states hold half of the positive terms, {most} hold 90%, "
        f"of {r['states_visited']} visited; {r['steps_acting_otherwise']:.0%} of its steps act otherwise; "
        f"there the other action's return gap {r['median_true_return_gap']:.3f}, "
        f"the network's margin {r['median_network_margin']:.3f} (medians weighted by the terms)"
        + f"; one exact improvement step on its own values: GRP {r['improved_initial_grp']:.4f}"
        + (
            f"; {r['improvable_steps']:.0%} of its steps improvable by {r['improvable_gain']:.2f} (median), its "
            f"Q-values minus its own policy's there {r['improvable_q_minus_own_values_at_own_action']:.2f} at its "
            f"action, {r['improvable_q_minus_own_values_at_better_action']:.2f} at the better one; minus the "
            f"optimal return's at its action {r['q_minus_optimal_at_own_action']:.2f}"
            if "improvable_steps" in r
            else ""
        )
    )


@command
def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.policy_regret", allow_abbrev=False,
                                     description=__doc__.split("\n\n")[0])  # fmt: skip
    parser.add_argument(
        "runs", type=Path, nargs="+", help="finished run folders (OUT/<agent>__<map>__<noise>)"
    )
    parser.add_argument("--top", type=int, default=10, help="how many of the largest terms to list per run")
    parser.add_argument("--json", type=Path, help="write the records to this file")
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    if args.top < 0:
        raise SweepError(f"--top {args.top}: a count of states, 0 or more")
    check_json_target(args.json)
    for path in args.runs:
        if not path.is_dir():
            raise SweepError(f"{path} is not a folder")
    records = [run_regret(path, args.top) for path in args.runs]
    print("\n".join(map(line, records)))
    if args.json is not None:
        atomic_write_json(args.json, records)
    return 0


if __name__ == "__main__":
    sys.exit(main())
