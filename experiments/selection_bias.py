"""The thesis's protocol against exact values: how much picking the best of many DSMC
estimates overstates a run's initial GRP.

    python -m experiments.selection_bias RUN_FOLDER [--json OUT]

Chapter 6 reports the best-performing snapshot's initial GRP, each snapshot's a DSMC
estimate (Appendix A.1: eps_err = kappa = 0.05; section 4.2's bound: 738 runs per start
state). The maximum of many noisy estimates lies above the truth. For every snapshot of every seed of a finished run
(its call files) this measures, from the start line:

- ``exact``: each snapshot's exact initial GRP per start cell (``dsmc.exact``), and the best;
- ``drawn``: the protocol run once, each snapshot's DSMC estimate (``dsmc.evaluate``), the best
  estimate and the exact value of the snapshot it picks;
- ``resampled``: the protocol's distribution, the estimates drawn ``--resamples`` times from
  the exact values (a DSMC GRP estimate from one start cell is Binomial(runs, p) / runs, runs
  being independent episodes), as the mean and the 5th / 95th percentiles.

A folder of kept results (no call files) holds only each snapshot's mean over the start
cells; from it ``resampled`` is an upper bound on the spread (one binomial of runs x cells
draws at the mean has at least the variance of the cells' sum), marked ``bound``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import dsmc
from dsmc.esr import Run, policy_template, stored_policy
from experiments.sweep.errors import SweepError, command
from experiments.sweep.files import atomic_write_json, check_json_target
from experiments.sweep.folder import RunFolder
from experiments.sweep.presets import run_from_record


def snapshot_values(
    run: Run, folder: RunFolder, seeds: list[int], runs: int, key
) -> tuple[np.ndarray, np.ndarray]:
    """Exact GRP [K, S, cells] and one DSMC draw [K, S, cells] of every snapshot of each of
    ``seeds`` from the original start cells."""
    plan = run.plan()
    template = policy_template(run.learner)
    orig = jnp.asarray(run.original_pos)
    exact, drawn = [], []
    for i in [i for i, call in enumerate(plan) if call.snapshot]:
        leaves = folder.read_call(i).params
        exact_row, drawn_row = [], []
        for s in seeds:
            policy = stored_policy(template, leaves, s)
            table = dsmc.exact(run.env, run.env_params, policy)
            exact_row.append(np.asarray(table.grp_at(orig, jnp.zeros_like(orig))))
            key, sub = jax.random.split(key)
            estimate = dsmc.evaluate(
                run.env, run.env_params, policy, orig, jnp.zeros_like(orig), sub, runs=runs
            )
            drawn_row.append(np.asarray(estimate.grp))
        exact.append(exact_row)
        drawn.append(drawn_row)
    return np.asarray(exact), np.asarray(drawn)


def protocol(estimates: np.ndarray, initial: np.ndarray) -> tuple[float, float]:
    """The best mean estimate over snapshots and seeds (first of ties), and the exact
    initial GRP of the snapshot it picks. estimates: [K, S, cells]; initial (the exact
    initial GRPs, the mean over the cells): [K, S]."""
    mean = estimates.mean(-1).ravel()
    pick = int(np.argmax(mean))
    return float(mean[pick]), float(initial.ravel()[pick])


def resample(exact: np.ndarray, runs: int, n: int, rng) -> dict:
    """The protocol's figure over ``n`` draws of Binomial(runs, p) / runs per cell."""
    best, picked, initial, p = np.empty(n), np.empty(n), exact.mean(-1), np.clip(exact, 0, 1)
    for r in range(n):
        best[r], picked[r] = protocol(rng.binomial(runs, p) / runs, initial)
    return {
        "protocol_mean": float(best.mean()),
        "protocol_p5": float(np.percentile(best, 5)),
        "protocol_p95": float(np.percentile(best, 95)),
        "picked_exact_mean": float(picked.mean()),
        "bias_mean": float(best.mean()) - float(initial.max()),
    }


def from_curves(folder: RunFolder) -> np.ndarray:
    """[K, S, 1] exact initial GRPs of a kept results folder (the mean over its start cells)."""
    curves = folder.read_curves()
    if curves is None or "snapshot_initial_grp" not in curves:
        raise SweepError(
            f"{folder.path} holds neither all the run's call files nor curves.npz: is it a finished run?"
        )
    return curves["snapshot_initial_grp"][..., None]


def measure(run: Run, folder: RunFolder, runs: int, resamples: int, seed: int) -> dict:
    """The measurement's record (the module's docstring), over the seeds that did not diverge."""
    rng, n_cells = np.random.default_rng(seed), run.n_orig
    seeds = folder.healthy_seeds(run.config.first_seed, run.config.seeds)
    if folder.n_calls == len(run.plan()):
        exact, drawn = snapshot_values(run, folder, seeds, runs, jax.random.key(seed))
        best, picked = protocol(drawn, exact.mean(-1))
        bias = best - float(exact.mean(-1).max())
        record = {"source": "call files", "drawn": {"protocol": best, "picked_exact": picked, "bias": bias}}
        cells_runs = runs
    else:
        exact, record = from_curves(folder)[:, seeds], {"source": "curves (bound)"}
        cells_runs = runs * n_cells  # one binomial for the mean over the cells: the spread's bound
    by_seed = exact.mean(-1).max(0)
    record.update(
        runs=runs, start_cells=n_cells, snapshots=exact.shape[0], seeds=seeds,
        exact_best=float(by_seed.max()), exact_best_by_seed=[float(x) for x in by_seed],
        resampled={"draws": resamples, **resample(exact, cells_runs, resamples, rng)},
    )  # fmt: skip
    return record


@command
def main(argv=None) -> int:
    parser = argparse.ArgumentParser(allow_abbrev=False, prog="python -m experiments.selection_bias", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    parser.add_argument("folder", type=Path, help="a run's folder: its call files, or its kept results")
    parser.add_argument("--eps", type=float, default=0.05, help="DSMC's eps (default 0.05, section 4.2's)")
    parser.add_argument("--kappa", type=float, default=0.05, help="DSMC's kappa (default 0.05)")
    parser.add_argument("--resamples", type=int, default=2000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path, help="write the record here too")
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    check_json_target(args.json)
    if args.resamples < 1:
        raise SweepError(f"--resamples must be at least 1, got {args.resamples}")
    try:
        runs = dsmc.sample_size(args.eps, args.kappa)
    except ValueError as err:
        raise SweepError(f"--eps {args.eps} --kappa {args.kappa}: {err}") from None
    folder = RunFolder(args.folder.parent, args.folder.name)
    stored = folder.stored_config()
    if stored is None:
        raise SweepError(f"{args.folder} holds no config.json: point it at a run's folder")
    job, run = run_from_record(stored, args.folder)
    if job.config.stage.prop != "grp":
        raise SweepError(
            f"{args.folder.name} picks its best snapshot by initial return: this measures GRP runs"
        )
    record = measure(run, folder, runs, args.resamples, args.seed)
    record = {"run": args.folder.name, "eps": args.eps, "kappa": args.kappa, **record}
    print(json.dumps(record, indent=1))
    if args.json is not None:
        atomic_write_json(args.json, record)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
