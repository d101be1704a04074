"""The thesis's protocol after training: evaluate every stored snapshot of every seed with
the primary metric (initial GRP for G, initial return for R), keep the best, and describe
it: global GRP / return over every free cell, the fraction of the optimal initial GRP,
and the heatmaps (considered states, pseudo initial states).

In four steps over a finished run's folder: ``read_curves`` (the learning curves and
pseudo-state counts of its call files), ``score_snapshots``, ``describe_best`` and
``results_row``; ``final_evaluation`` runs them and writes curves.npz, best.npz and policy.npz.
"""

from __future__ import annotations

import collections
import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

import dsmc
from dsmc.esr import seed_policy, stored_policy
from dsmc.heatmap import cell_map

CURVE_NAMES = (
    "episode", "mean_return", "e_orig", "psi", "pseudo_share", "frontier_episode", "frontier_pseudo",
    "frontier_considered", "call_episode", "loss", "q_abs_max",
)  # fmt: skip


GLOBAL_BATCH = 4096  # states per compiled call of a statistical global evaluation (a progress line's unit)


def _values(env, params, policy, pos, vel, engine, key, progress=None):
    """(GRP, return, variance) per state, exact or statistical; a statistical evaluation
    with ``progress`` runs in batches of states and reports after each."""
    if engine == "exact":
        table = dsmc.exact(env, params, policy)
        return tuple(np.asarray(f(pos, vel)) for f in (table.grp_at, table.return_at, table.var_at))
    batch = None if progress is None else GLOBAL_BATCH
    result = dsmc.evaluate(env, params, policy, pos, vel, key, batch=batch, progress=progress)
    return np.asarray(result.grp), np.asarray(result.mean_return), np.asarray(result.return_var)


@dataclasses.dataclass
class Score:
    """The primary metrics of one snapshot of one seed from the original start states."""

    call: int
    seed: int
    episode: int
    grp: float
    ret: float
    var: float
    policy: object


def read_curves(run, folder) -> tuple[dict, np.ndarray, tuple[int, int]]:
    """The learning curves of every call file (``CURVE_NAMES``), the pseudo initial states
    per seed and cell summed over the U-stages [S, H*W], and the (useful, computed)
    seed-steps of the whole run."""
    env, cfg = run.env, run.config
    curves = {name: [] for name in CURVE_NAMES}
    pseudo_count = np.zeros((cfg.seeds, env.track.grid.size))
    useful = computed = 0
    for i, call in enumerate(run.plan()):
        result = folder.read_call(i)
        rec, sel = result.records, result.selections
        blocks = rec["discounted_return"]  # [blocks, S, L]
        for b in range(blocks.shape[0]):
            curves["episode"].append(call.start + (b + 1) * run.block)
            curves["mean_return"].append(blocks[b].mean(-1))
            curves["pseudo_share"].append((rec["region"][b] >= run.n_orig).mean(-1))
            if "e_orig" in rec:  # NaN before W (no stage)
                curves["e_orig"].append(rec["e_orig"][b].mean(-1))
                curves["psi"].append(rec["psi"][b])
        for j, episode in enumerate(sel.get("episode", ())):  # the call's U-stages
            for seed, states in enumerate(sel["pseudo"][j]):
                states = states[states >= 0]
                np.add.at(pseudo_count[seed], env.track.cell_index(run.space.pos[states]), 1)
            curves["frontier_episode"].append(int(episode))
            curves["frontier_pseudo"].append(sel["frontier_pseudo"][j])  # [S, 3]
            curves["frontier_considered"].append(sel["frontier_considered"][j])
        curves["call_episode"].append(call.end)
        curves["loss"].append(rec["loss"])
        curves["q_abs_max"].append(rec["q_abs_max"])
        useful += result.useful_steps
        computed += result.computed_steps
    return curves, pseudo_count, (useful, computed)


def snapshot_leaves(folder, snapshots: list[int], average: int = 1):
    """Per snapshot call ``i`` of ``snapshots`` (in order): ``(i, leaves)``, the stored
    parameter leaves [S, ...] of that call, or with ``average`` > 1 their mean over it and
    the ``average - 1`` snapshots before it (fewer at the start; ``RunConfig.snapshot_average``),
    each seed's own, accumulated in float64."""
    window = collections.deque(maxlen=average)
    for i in snapshots:
        window.append(folder.read_call(i).params)
        if average == 1:
            yield i, window[-1]
            continue
        mean = lambda n: np.mean([np.asarray(w[n], np.float64) for w in window], 0)
        yield i, [mean(n).astype(np.asarray(leaf).dtype) for n, leaf in enumerate(window[-1])]


def score_snapshots(
    run, folder, template, healthy, engine, key, progress=None, average: int = 1
) -> tuple[list[Score], jax.Array]:
    """Every snapshot of every healthy seed (its parameters, or their mean over ``average``
    snapshots: ``snapshot_leaves``), evaluated from the original start states; and the key
    after the statistical evaluations' draws."""
    env, params = run.env, run.env_params
    orig = jnp.asarray(run.original_pos)
    plan = run.plan()
    snapshots = [i for i, call in enumerate(plan) if call.snapshot]
    scores = []
    for n, (i, leaves) in enumerate(snapshot_leaves(folder, snapshots, average)):
        if progress is not None and n and n % max(1, len(snapshots) // 10) == 0:
            progress(f"final evaluation: snapshot {n + 1} of {len(snapshots)}")
        for s in healthy:
            policy = stored_policy(template, leaves, s)
            key, sub = jax.random.split(key)
            grp, ret, var = _values(env, params, policy, orig, jnp.zeros_like(orig), engine, sub)
            scores.append(Score(i, s, plan[i].end, grp.mean(), ret.mean(), var.mean(), policy))
    return scores, key


def snapshot_curve(scores: list[Score], seeds: int) -> tuple[list[int], np.ndarray]:
    """The snapshots' episodes and their initial GRP [snapshots, seeds] (NaN for a seed not
    scored: diverged)."""
    episodes = sorted({r.episode for r in scores})
    grp = np.full((len(episodes), seeds), np.nan)
    for r in scores:
        grp[episodes.index(r.episode), r.seed] = r.grp
    return episodes, grp


def best_snapshot(scores: list[Score], prop: str, engine: str) -> list[Score]:
    """The snapshots tied at the best primary metric (then initial GRP); with smc the
    latest 10 of them (each gets a statistical global evaluation)."""
    metric = (lambda r: r.grp) if prop == "grp" else (lambda r: r.ret)
    top = max((metric(r), r.grp) for r in scores)
    tied = [r for r in scores if (metric(r), r.grp) == top]
    return sorted(tied, key=lambda r: r.episode)[-10:] if engine == "smc" else tied


def describe_best(
    run, tied: list[Score], engine: str, key, progress=None
) -> tuple[Score, np.ndarray, np.ndarray]:
    """The tied snapshot with the best global GRP (a tie at 0, say), and its GRP and
    return per free cell; a statistical evaluation reports every tenth of the cells to
    ``progress`` (from every cell of a large map it takes minutes)."""
    env, params = run.env, run.env_params
    free = jnp.asarray(env.track.free_cells)

    def global_of(n: int, r: Score):
        what = f"final evaluation: global GRP of snapshot {n + 1} of {len(tied)} tied (episode {r.episode}, seed {r.seed})"
        report = None if progress is None or engine == "exact" else _tenths(progress, what)
        return _values(env, params, r.policy, free, jnp.zeros_like(free), engine, key, report)

    described = [(global_of(n, r), r) for n, r in enumerate(tied)]
    (g_grp, g_ret, _), best = max(described, key=lambda x: float(np.mean(x[0][0])))
    return best, g_grp, g_ret


def _tenths(progress, what: str, every_s: float = 60.0):
    """A ``dsmc.evaluate`` progress callback that tells ``progress`` each tenth of the
    states, or sooner when ``every_s`` seconds passed since its last line."""
    told, last = 0, time.perf_counter()  # the last tenth told, and when

    def report(done: int, total: int) -> None:
        nonlocal told, last
        tenth = 10 * done // total
        if tenth > told or time.perf_counter() - last > every_s:
            told, last = tenth, time.perf_counter()
            progress(f"{what}: {done:,} of {total:,} cells")

    return report


def results_row(agent, map_name, cfg, best: Score, g_grp, g_ret, optimal_initial, engine, n_tied, diverged_seeds, work) -> dict:  # fmt: skip
    """The results table's row of a run (``snapshot_average`` only where it is above 1, so
    that the tables of the thesis's protocol keep their columns)."""
    stage = cfg.stage
    averaged = {"snapshot_average": cfg.snapshot_average} if cfg.snapshot_average > 1 else {}
    return averaged | {
        "agent": agent,
        "map": map_name,
        "noise": cfg.noise,
        "learner": cfg.learner,
        "method": stage.method,
        "prop": stage.prop,
        "strategy": stage.strategy or "",
        "limit": stage.limit or "",
        "seeds": cfg.seeds,
        "episodes": cfg.episodes,
        "best_seed": cfg.first_seed
        + best.seed,  # seeds by their ids (first_seed ..), as the presets name them
        "best_episode": best.episode,
        "initial_grp": float(best.grp),
        "initial_return": float(best.ret),
        "initial_var": float(best.var),
        "global_grp": float(np.mean(g_grp)),
        "global_return": float(np.mean(g_ret)),
        "optimal_initial_grp": optimal_initial,
        "initial_grp_of_optimal": float(best.grp) / optimal_initial if optimal_initial > 0 else float("nan"),
        "final_eval": engine,
        "tied_snapshots": n_tied,
        "diverged_seeds": " ".join(str(cfg.first_seed + s) for s in diverged_seeds),
        "collision": cfg.collision,
        "per_refresh": bool(cfg.dqn.per_refresh) if cfg.kind.replay == "td" else "",
        "useful_fraction": work[0] / max(work[1], 1),
        "mean_episode_length": work[0] / (cfg.episodes * cfg.seeds),  # environment steps per episode
    }


def final_evaluation(
    run, agent: str, map_name: str, folder, all_seeds, engine: str = "exact", diverged_seeds=(),
    with_optimal: bool = True, progress=None,
) -> dict:  # fmt: skip
    """The best snapshot (primary metric; ties broken by initial GRP, then by global GRP)
    of the seeds that did not diverge, described; ``row`` is its results-table row.
    Writes the run folder's curves, best-agent heatmaps and the best snapshot's policy."""
    env, params, cfg = run.env, run.env_params, run.config
    healthy = [s for s in range(cfg.seeds) if s not in set(diverged_seeds)]
    if not healthy:
        raise ValueError(f"every seed of {folder.slug} diverged: no snapshot to evaluate")
    template = seed_policy(run.learner, all_seeds.learner, 0)
    curves, pseudo_count, (useful, computed) = read_curves(run, folder)
    average = cfg.snapshot_average
    scores, key = score_snapshots(
        run, folder, template, healthy, engine, jax.random.key(1), progress, average
    )
    tied = best_snapshot(scores, cfg.stage.prop, engine)
    best, g_grp, g_ret = describe_best(run, tied, engine, key, progress)
    orig = jnp.asarray(run.original_pos)
    optimal_initial = float("nan")
    if with_optimal:
        optimal_initial = float(
            np.asarray(dsmc.optimal(env, params).grp_at(orig, jnp.zeros_like(orig))).mean()
        )
    height, width = env.track.shape
    free = env.track.free_cells  # one state per free cell, at rest
    considered = np.asarray(all_seeds.learner.considered)[best.seed]
    folder.write_best(
        global_grp=cell_map(env.track, free, g_grp),
        global_return=cell_map(env.track, free, g_ret),
        considered=considered.reshape(height, width).astype(float),
        pseudo_count=pseudo_count[best.seed].reshape(height, width),
    )
    folder.write_policy(best.policy, cfg.first_seed + best.seed, best.episode)
    # the initial-GRP learning curve: the exact GRP from the original start states of every
    # snapshot, per seed (NaN for a diverged seed); with averaging, each snapshot's own too
    curves["snapshot_episode"], curves["snapshot_initial_grp"] = snapshot_curve(scores, cfg.seeds)
    if average > 1:  # its own draws: the averaged scores' key went to describe_best
        own = None if progress is None else (lambda line: progress(f"{line} (each snapshot's own)"))
        single, _ = score_snapshots(run, folder, template, healthy, engine, jax.random.key(2), own)
        curves["snapshot_initial_grp_single"] = snapshot_curve(single, cfg.seeds)[1]
    folder.write_curves(curves)
    row = results_row(
        agent, map_name, cfg, best, g_grp, g_ret, optimal_initial, engine, len(tied), diverged_seeds,
        (useful, computed),
    )  # fmt: skip
    per_seed = {}
    for r in scores:
        per_seed.setdefault(r.seed, []).append(float(r.grp if cfg.stage.prop == "grp" else r.ret))
    return {
        "row": row,
        "best_by_seed": {str(cfg.first_seed + s): max(v) for s, v in per_seed.items()},
        "diverged_seeds": [cfg.first_seed + s for s in diverged_seeds],
        "useful_fraction": row["useful_fraction"],
    }
