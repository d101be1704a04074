"""The thesis's protocol after training: evaluate every stored snapshot of every seed with
the primary metric (initial GRP for G, initial return for R), keep the best, and describe
it: global GRP / return over every free cell, the fraction of the optimal initial GRP,
and the heatmaps (considered states, pseudo initial states)."""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import dsmc
from experiments import results


def _values(env, params, policy, pos, vel, engine, key):
    """(GRP, return, variance) per state, exact or statistical."""
    if engine == "exact":
        table = dsmc.exact(env, params, policy)
        return tuple(np.asarray(f(pos, vel)) for f in (table.grp_at, table.return_at, table.var_at))
    result = dsmc.evaluate(env, params, policy, pos, vel, key)
    return np.asarray(result.grp), np.asarray(result.mean_return), np.asarray(result.return_var)


def seed_policy(learner, learner_states, seed: int):
    """The greedy policy of one seed of vmapped learner states."""
    return learner.policy(jax.tree.map(lambda x: x[seed], learner_states))


def start_grp_curves(config, key):
    """Train ``config`` (a ``dsmc.esr.RunConfig``) and evaluate each seed's greedy policy
    exactly from the start cells (same noise and step cap) at every snapshot. Returns
    curves float[S, snapshots], every seed's final state and the per-episode records
    [S, episodes]; the thesis keeps each seed's best: ``curves.max(1)``."""
    from dsmc.esr.run import Run, episode_records

    run = Run(config)
    state = run.init(key)
    eval_params = run.env_params.replace(random_start=False)
    pos, vel = dsmc.start_states(run.env)
    template = seed_policy(run.learner, state.loop.learner, 0)
    treedef = jax.tree.structure(template.params)
    curves, records = [], []
    plan = run.plan()

    def on_call(index, result, state):
        records.append(result.records)
        if not plan[index]["snapshot"]:
            return
        grp = []
        for s in range(config.seeds):
            policy = template.replace(params=jax.tree.unflatten(treedef, [p[s] for p in result.params]))
            grp.append(float(dsmc.exact(run.env, eval_params, policy).grp_at(pos, vel).mean()))
        curves.append(grp)

    run.run(state, on_call)
    return np.array(curves).T, run.final(state), episode_records(records)


def final_evaluation(
    run, job, folder: Path, plan: list[dict], carry, engine: str = "exact", diverged_seeds=(),
    with_optimal: bool = True, progress=None,
) -> dict:  # fmt: skip
    """The best snapshot (primary metric; ties broken by initial GRP, then by global GRP)
    of the seeds that did not diverge, described; ``row`` is its results-table row."""
    env, params, cfg = run.env, run.env_params, job.config
    healthy = [s for s in range(cfg.seeds) if s not in set(diverged_seeds)]
    if not healthy:
        raise ValueError(f"every seed of {job.slug} diverged: no snapshot to evaluate")
    template = run.learner.policy(jax.tree.map(lambda x: x[0], carry.learner))
    treedef = jax.tree.structure(template.params)
    orig = jnp.asarray(run.original_pos)
    orig_vel = jnp.zeros_like(orig)
    names = ("episode", "mean_return", "e_orig", "psi", "pseudo_share", "frontier_episode", "frontier_pseudo")
    names += ("frontier_considered", "call_episode", "loss", "q_abs_max")
    scores, curves = [], {name: [] for name in names}
    pseudo_count = np.zeros((cfg.seeds, env.track.grid.size))
    key = jax.random.key(1)
    work = [0, 0]  # useful and computed seed-steps of the whole run
    snapshots = [i for i, step in enumerate(plan) if step["snapshot"]]
    for i, step in enumerate(plan):
        with np.load(folder / f"call-{i:04d}.npz") as data:
            arrays = {k: data[k] for k in data.files}
        blocks = arrays["rec_discounted_return"]  # [blocks, S, L]
        for b in range(blocks.shape[0]):
            curves["episode"].append(step["start"] + (b + 1) * run.block)
            curves["mean_return"].append(blocks[b].mean(-1))
            curves["pseudo_share"].append((arrays["rec_region"][b] >= run.n_orig).mean(-1))
            if "rec_e_orig" in arrays:  # NaN before W (no stage)
                curves["e_orig"].append(arrays["rec_e_orig"][b].mean(-1))
                curves["psi"].append(arrays["rec_psi"][b])
        for j, episode in enumerate(arrays.get("stage_episode", ())):  # the call's U-stages
            for seed, states in enumerate(arrays["stage_pseudo"][j]):
                states = states[states >= 0]
                np.add.at(pseudo_count[seed], env.track.cell_index(run.space.pos[states]), 1)
            curves["frontier_episode"].append(int(episode))
            curves["frontier_pseudo"].append(arrays["stage_frontier_pseudo"][j])  # [S, 3]
            curves["frontier_considered"].append(arrays["stage_frontier_considered"][j])
        curves["call_episode"].append(step["end"])
        curves["loss"].append(arrays["rec_loss"])
        curves["q_abs_max"].append(arrays["rec_q_abs_max"])
        work[0] += int(arrays["useful_steps"])
        work[1] += int(arrays["computed_steps"])
        if not step["snapshot"]:
            continue
        n = snapshots.index(i)
        if progress is not None and n and n % max(1, len(snapshots) // 10) == 0:
            progress(f"final evaluation: snapshot {n + 1} of {len(snapshots)}")
        leaves = [arrays[f"param{j:03d}"] for j in range(treedef.num_leaves)]
        for s in healthy:
            policy = template.replace(params=jax.tree.unflatten(treedef, [x[s] for x in leaves]))
            key, sub = jax.random.split(key)
            grp, ret, var = _values(env, params, policy, orig, orig_vel, engine, sub)
            scores.append(
                {
                    "call": i,
                    "seed": s,
                    "episode": step["end"],
                    "grp": grp.mean(),
                    "ret": ret.mean(),
                    "var": var.mean(),
                    "policy": policy,
                }
            )
    metric = "grp" if cfg.stage.prop == "grp" else "ret"
    top = max((r[metric], r["grp"]) for r in scores)
    tied = [r for r in scores if (r[metric], r["grp"]) == top]
    if engine == "smc":  # a statistical global evaluation per tied snapshot: the latest 10
        tied = sorted(tied, key=lambda r: r["episode"])[-10:]
    free = jnp.asarray(env.track.free_cells)
    global_of = lambda r: _values(env, params, r["policy"], free, jnp.zeros_like(free), engine, key)
    described = [(global_of(r), r) for r in tied]  # a tie (all at 0, say): the best global GRP
    (g_grp, g_ret, _), best = max(described, key=lambda x: float(np.mean(x[0][0])))
    optimal_initial = float("nan")
    if with_optimal:
        optimal_initial = float(np.asarray(dsmc.optimal(env, params).grp_at(orig, orig_vel)).mean())
    height, width = env.track.shape
    global_grp = np.full(height * width, np.nan)
    global_ret = np.full(height * width, np.nan)
    flat = np.asarray(env.track.cell_index(free))
    global_grp[flat], global_ret[flat] = g_grp, g_ret
    considered = np.asarray(carry.learner.considered)[best["seed"]]
    results.atomic_savez(
        folder / "best.npz",
        global_grp=global_grp.reshape(height, width),
        global_return=global_ret.reshape(height, width),
        considered=considered.reshape(height, width).astype(float),
        pseudo_count=pseudo_count[best["seed"]].reshape(height, width),
    )
    # the initial-GRP learning curve: the exact GRP from the original start states of every
    # snapshot, per seed (NaN for a diverged seed)
    episodes = sorted({r["episode"] for r in scores})
    snapshot_grp = np.full((len(episodes), cfg.seeds), np.nan)
    for r in scores:
        snapshot_grp[episodes.index(r["episode"]), r["seed"]] = r["grp"]
    curves["snapshot_episode"], curves["snapshot_initial_grp"] = episodes, snapshot_grp
    results.atomic_savez(folder / "curves.npz", **{k: np.asarray(v) for k, v in curves.items() if len(v)})
    stage = cfg.stage
    row = {
        "agent": job.agent,
        "map": job.map,
        "noise": cfg.noise,
        "learner": cfg.learner,
        "method": stage.method,
        "prop": stage.prop,
        "strategy": stage.strategy or "",
        "limit": stage.limit or "",
        "seeds": cfg.seeds,
        "episodes": cfg.episodes,
        "best_seed": best["seed"],
        "best_episode": best["episode"],
        "initial_grp": float(best["grp"]),
        "initial_return": float(best["ret"]),
        "initial_var": float(best["var"]),
        "global_grp": float(np.mean(g_grp)),
        "global_return": float(np.mean(g_ret)),
        "optimal_initial_grp": optimal_initial,
        "initial_grp_of_optimal": float(best["grp"]) / optimal_initial
        if optimal_initial > 0
        else float("nan"),
        "final_eval": engine,
        "tied_snapshots": len(tied),
        "diverged_seeds": " ".join(str(s) for s in diverged_seeds),
        "collision": cfg.collision,
        "per_refresh": bool(cfg.dqn.per_refresh) if cfg.learner == "dqnpr" else "",
        "useful_fraction": work[0] / max(work[1], 1),
    }
    per_seed = {}
    for r in scores:
        per_seed.setdefault(r["seed"], []).append(float(r[metric]))
    return {
        "row": row,
        "best_by_seed": {str(s): max(v) for s, v in per_seed.items()},
        "diverged_seeds": list(diverged_seeds),
        "useful_fraction": row["useful_fraction"],
    }
