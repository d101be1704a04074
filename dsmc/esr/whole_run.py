"""Whole runs as functions over ``Run`` (``dsmc.esr.driver``): ``train`` (every seed's final
state and records), ``start_grp_curves`` (each snapshot's exact initial GRP), and the
greedy policy of one seed (``seed_policy``, ``stored_policy``). The run folder's driver
(``experiments.sweep.runner``) goes through ``Run.calls`` itself, call by call."""

from __future__ import annotations

import jax
import numpy as np

import dsmc
from agents import loop
from dsmc.esr.config import RunConfig
from dsmc.esr.divergence import watch_divergence
from dsmc.esr.driver import Run


def episode_records(records: list[dict]) -> dict:
    """The per-episode records of calls ([blocks, S, L] each) along one axis: [S, episodes]."""
    return {
        k: np.concatenate([np.concatenate(list(r[k]), axis=-1) for r in records], -1) for k in loop.RECORDS
    }


def train(config: RunConfig, key: jax.Array, seeds=None) -> tuple[loop.LoopState, dict]:
    """A whole run: every seed's final state and the records of every call, concatenated
    along the episode axis ([S, episodes] for the per-episode ones); ``blocks``: E(J_O) and
    psi after each block ([blocks, S, ...], staged runs); ``stages``: each call's
    selections; ``calls``: each call's diagnostics (mean loss, max |Q|, finite parameters,
    per seed) and ``useful_fraction``. Divergence follows ``config.on_divergence``
    (``watch_divergence``): DivergenceError, or the seed listed in ``diverged_seeds``.
    ``seeds``: which seeds to run (default all; seed i uses fold_in(key, i))."""
    run = Run(config)
    state = run.init(key, seeds)
    plan = run.plan()
    episodes, blocks, stages, calls, marked = [], [], [], [], {}
    for index, result in run.calls(state):
        records = result.records
        episodes.append({k: records[k] for k in loop.RECORDS})
        if run.staged:
            blocks.append({k: records[k] for k in ("e_orig", "psi")})
        calls.append(
            {k: records[k] for k in ("loss", "q_abs_max", "params_finite")}
            | {"useful_fraction": result.useful_fraction}
        )
        watch_divergence(records, index, plan[index], config.on_divergence, marked)
        stages.append(result.selections)
    return run.all_seeds(state), {
        **episode_records(episodes),
        "blocks": {k: np.concatenate([b[k] for b in blocks]) for k in ("e_orig", "psi")} if blocks else {},
        "stages": stages,
        "calls": calls,
        "useful_fraction": [c["useful_fraction"] for c in calls],
        "diverged_seeds": sorted(marked),
    }


def seed_policy(learner, learner_states, seed: int):
    """The greedy policy of one seed of vmapped learner states."""
    return learner.policy(jax.tree.map(lambda x: x[seed], learner_states))


def policy_template(learner):
    """The structure of ``learner``'s greedy policy, shapes only (``jax.eval_shape`` of its
    init: nothing computed), for ``stored_policy`` and ``RunFolder.read_policy`` to fill."""
    return jax.eval_shape(lambda key: learner.policy(learner.init(key)), jax.random.key(0))


def stored_policy(template, params, seed: int):
    """One seed's greedy policy from a call's stored parameters (``CallResult.params``, the
    leaves of the seed-vmapped network parameters), in ``template``'s structure."""
    leaves = [x[seed] for x in params]
    return template.replace(params=jax.tree.unflatten(jax.tree.structure(template.params), leaves))


def start_grp_curves(config: RunConfig, key: jax.Array):
    """Train ``config`` and evaluate each seed's greedy policy exactly from the start cells
    (same noise and step cap) at every snapshot. Returns curves float[S, snapshots] (NaN
    from a seed's divergence on, with ``on_divergence = "mark"``), every seed's final state
    and the per-episode records [S, episodes]; the thesis keeps each seed's best:
    ``np.nanmax(curves, 1)``."""
    run = Run(config)
    state = run.init(key)
    eval_params = run.env_params.replace(random_start=False)
    pos, vel = dsmc.start_states(run.env)
    template = seed_policy(run.learner, state.loop.learner, 0)
    curves, records, marked = [], [], {}
    plan = run.plan()

    def on_call(index, result, state):
        records.append(result.records)
        watch_divergence(result.records, index, plan[index], config.on_divergence, marked)
        if not plan[index].snapshot:
            return
        grp = []
        for s in range(config.seeds):
            if s in marked:
                grp.append(float("nan"))
                continue
            policy = stored_policy(template, result.params, s)
            grp.append(float(dsmc.exact(run.env, eval_params, policy).grp_at(pos, vel).mean()))
        curves.append(grp)

    run.run(state, on_call)
    return np.array(curves).T, run.all_seeds(state), episode_records(records)
