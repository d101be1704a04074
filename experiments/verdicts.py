"""Seeds beside the best snapshot, and the comparisons chapter 6 tallies, by one rule.

The thesis reports each agent type's best snapshot (the best of every seed's snapshots).
With 3 seeds that figure hides how the seeds spread and how steady a policy stays, so per
run this gives, from the kept curves (``curves.npz``'s exact initial GRP of every snapshot
of every seed):

- each seed's best, the best (the thesis's figure) and the **median seed**;
- the **last-10 mean**: each seed's mean over its last 10 snapshots, averaged over the seeds;
- the episode at which each seed's snapshot first reaches **half the optimum** from the
  start line (None where none did);
- the **frontier**: the goal distance (min / 10th percentile / median) of the pseudo
  states selected at the last U-stage, the mean over the seeds (the one definition of it
  on every page).

**The rule** for "A beats B" (``compare``): every seed's best of A lies above every seed's
best of B. Under the null that the 6 seed bests of a 3-seed pair are exchangeable, that
complete separation has probability 1 / C(6, 3) = 0.05 one-sided, so it is the weakest
evidence 3 seeds can give at that level; "B beats A" likewise; anything else is an
``overlap``: not shown either way. The chapter's own tallies compare the best snapshots
alone (``raw``); both are computed here, from ``results.csv`` and the curves, never by hand.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from dsmc.esr import StageConfig
from experiments.sweep.folder import RunFolder, run_slug

LAST = 10  # snapshots of the last-10 mean
RESOLUTION = 1e-3  # GRPs closer than this count as equal (the tables print 3 places)
OWN_STAGE_KEYS = ("method", "strategy", "limit", "prop")  # what a chapter 6 configuration chooses
# the chapter's tallies: each ESR method against its own baseline (EIDP-G vs DQN, EPRP-G vs DQNPR)
BASELINE_OF = {"eidp": "dqn", "eprp": "dqnpr"}


@dataclasses.dataclass(frozen=True)
class SeedStats:
    """One run's seeds: ``bests`` [S] (each seed's best snapshot), ``last_mean`` (the
    last-10 mean), ``first_half`` [S] (episode of each seed's first snapshot at half the
    optimum or above, None where none), ``frontier`` (min, p10, median at the last U-stage,
    the mean over the seeds; None without pseudo states)."""

    bests: tuple[float, ...]
    last_mean: float
    first_half: tuple[int | None, ...]
    frontier: tuple[float, float, float] | None = None

    @property
    def best(self) -> float:
        return max(self.bests)

    @property
    def median(self) -> float:
        return float(np.median(self.bests))


def seed_stats(curves: dict, optimal_initial: float) -> SeedStats:
    """``SeedStats`` of a run from its curves (``snapshot_initial_grp`` [snapshots, S],
    NaN where a seed diverged; ``snapshot_episode`` [snapshots])."""
    grp, episode = np.asarray(curves["snapshot_initial_grp"], float), np.asarray(curves["snapshot_episode"])
    healthy = ~np.isnan(grp).all(0)
    grp = grp[:, healthy]
    reached = grp >= 0.5 * optimal_initial
    first = tuple(int(episode[np.argmax(col)]) if col.any() else None for col in reached.T)
    frontier = None
    if "frontier_pseudo" in curves and len(curves["frontier_pseudo"]):
        last = np.asarray(curves["frontier_pseudo"], float)[-1][healthy]  # [S, 3]
        frontier = tuple(float(x) for x in np.nanmean(last, 0))
    return SeedStats(
        bests=tuple(float(b) for b in np.nanmax(grp, 0)),
        last_mean=float(np.nanmean(grp[-LAST:], 0).mean()),
        first_half=first,
        frontier=frontier,
    )


def compare(a: tuple[float, ...], b: tuple[float, ...]) -> str:
    """``above`` where every seed best of ``a`` exceeds every one of ``b``, ``below`` the
    other way round, else ``overlap`` (the module's rule)."""
    if min(a) > max(b) + RESOLUTION:
        return "above"
    if max(a) < min(b) - RESOLUTION:
        return "below"
    return "overlap"


def run_stats(out: Path, rows: list[dict]) -> dict[str, SeedStats]:
    """``SeedStats`` per run slug, for the GRP runs whose curves hold every snapshot."""
    stats = {}
    for r in rows:
        if r.get("prop", "grp") != "grp":
            continue
        slug = run_slug(r["agent"], r["map"], float(r["noise"]))
        curves = RunFolder(out, slug).read_curves()
        if curves is not None and "snapshot_initial_grp" in curves:
            stats[slug] = seed_stats(curves, float(r.get("optimal_initial_grp") or "nan"))
    return stats


def tallies(rows: list[dict], stats: dict[str, SeedStats]) -> list[dict]:
    """Per ESR method (EIDP, EPRP) and map: its configurations at the thesis's readings
    (``thesis_readings``) against the method's baseline, as the chapter counts them
    (``raw``: a higher best snapshot) and by the rule (``clear``: every seed above;
    ``clearly_below``)."""
    out = []
    for method, baseline in BASELINE_OF.items():
        for map_name in dict.fromkeys(r["map"] for r in rows):
            noise_rows = [r for r in rows if r["map"] == map_name]
            base = [r for r in noise_rows if r["method"] == "none" and r["learner"] == baseline]
            runs = [
                r
                for r in noise_rows
                if r["method"] == method and r.get("prop", "grp") == "grp" and r.get("thesis_readings", True)
            ]
            if not base or not runs:
                continue
            b_slug = run_slug(base[0]["agent"], map_name, float(base[0]["noise"]))
            verdicts = [
                compare(stats[s].bests, stats[b_slug].bests)
                for s in (run_slug(r["agent"], map_name, float(r["noise"])) for r in runs)
                if s in stats and b_slug in stats
            ]
            out.append(
                {
                    "method": method,
                    "baseline": base[0]["agent"],
                    "map": map_name,
                    "configurations": len(runs),
                    "raw": sum(float(r["initial_grp"]) > float(base[0]["initial_grp"]) for r in runs),
                    "clear": verdicts.count("above"),
                    "clearly_below": verdicts.count("below"),
                    "compared": len(verdicts),
                }
            )
    return out


def thesis_readings(out: Path, row: dict) -> bool:
    """Whether a run's stage settings are the thesis's readings (``StageConfig``'s
    defaults) apart from what a configuration chooses (method, strategy, limit, property):
    a named option of this project (``eidp_share = "joint"``, say) is not one of the
    chapter's configurations."""
    stored = RunFolder(out, run_slug(row["agent"], row["map"], float(row["noise"]))).stored_config() or {}
    defaults = dataclasses.asdict(StageConfig())
    stage = stored.get("stage", {})
    return all(stage.get(k, v) == v for k, v in defaults.items() if k not in OWN_STAGE_KEYS)


def _frontier(f: tuple[float, float, float] | None) -> str:
    return "-" if f is None else " / ".join(f"{x:.0f}" for x in f)


def _episodes(first: tuple[int | None, ...]) -> str:
    return " / ".join("-" if e is None else f"{e // 1000}k" for e in first)


def seed_lines(out: Path, rows: list[dict]) -> list[str]:
    """The report's section: per run the seeds beside the best, then the tallies."""
    stats = run_stats(out, rows)
    if not stats:
        return []
    lines = [
        "## Seeds beside the best snapshot",
        "",
        "Exact initial GRP; median seed and the last-10 mean (each seed's last 10 snapshots, "
        "averaged over the seeds) beside the best of every snapshot; the episode at which each "
        "seed's snapshot first reached half the optimum; the frontier: the goal distance (min / "
        "10th percentile / median) of the pseudo states of the last U-stage, the mean over the seeds.",
        "",
        "| agent | map | noise | seeds | best | each seed's best | median seed | last-10 mean | first at 0.5 of optimal | frontier |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        s = stats.get(run_slug(r["agent"], r["map"], float(r["noise"])))
        if s is None:
            continue
        each = " / ".join(f"{b:.3f}" for b in s.bests)
        lines.append(
            f"| {r['agent']} | {r['map']} | {r['noise']} | {len(s.bests)} | {s.best:.3f} | {each} | "
            f"{s.median:.3f} | {s.last_mean:.3f} | {_episodes(s.first_half)} | {_frontier(s.frontier)} |"
        )
    counted = tallies([dict(r, thesis_readings=thesis_readings(out, r)) for r in rows], stats)
    if counted:
        lines += [
            "",
            "### Tallies (chapter 6: EIDP-G beat DQN in 9 of 12 configurations, EPRP-G beat DQNPR in 10 of 12)",
            "",
            "The configurations at the thesis's readings only. raw: a higher best snapshot, as the "
            "chapter counts; clear: every seed's best above every seed's best of the baseline by more "
            "than 0.001 (one-sided p = 0.05 with 3 seeds each); clearly below: the reverse.",
            "",
            "| method | baseline | map | configurations | raw | clear | clearly below |",
            "|---|---|---|---|---|---|---|",
        ]
        for t in counted:
            lines.append(
                f"| {t['method'].upper()}-G | {t['baseline']} | {t['map']} | {t['configurations']} | "
                f"{t['raw']} | {t['clear']} of {t['compared']} | {t['clearly_below']} |"
            )
        for method in BASELINE_OF:
            mine = [t for t in counted if t["method"] == method]
            if mine:
                total = sum(t["configurations"] for t in mine)
                lines.append(
                    f"| **{method.upper()}-G, all maps** | | | {total} | {sum(t['raw'] for t in mine)} | "
                    f"{sum(t['clear'] for t in mine)} of {sum(t['compared'] for t in mine)} | "
                    f"{sum(t['clearly_below'] for t in mine)} |"
                )
    return lines + [""]
