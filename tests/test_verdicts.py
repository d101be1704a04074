"""Seeds beside the best snapshot, and the chapter's tallies by the stated rule."""

import numpy as np

from experiments import verdicts


def test_seed_stats_from_the_curves():
    episode = np.arange(1, 21) * 1000
    grp = np.zeros((20, 3))
    grp[:, 0] = np.linspace(0, 0.8, 20)  # rising: its best is the last snapshot
    grp[5, 1] = 0.9  # one peak, then nothing
    grp[:, 2] = np.nan  # diverged: left out
    stats = verdicts.seed_stats({"snapshot_initial_grp": grp, "snapshot_episode": episode}, 0.8)
    assert stats.bests == (0.8, 0.9) and stats.best == 0.9 and abs(stats.median - 0.85) < 1e-12
    assert stats.last_mean == np.mean([grp[-10:, 0].mean(), 0.0])
    assert stats.first_half == (int(episode[np.argmax(grp[:, 0] >= 0.4)]), 6000) and stats.frontier is None
    frontier = np.array([[[9, 20, 50], [5, 10, 30], [0, 0, 0]], [[1, 4, 20], [3, 6, 40], [0, 0, 0]]])
    staged = verdicts.seed_stats(
        {"snapshot_initial_grp": grp, "snapshot_episode": episode, "frontier_pseudo": frontier}, 0.8
    )
    assert staged.frontier == (2.0, 5.0, 30.0)  # the last stage, the healthy seeds' mean
    none = verdicts.seed_stats(
        {"snapshot_initial_grp": np.zeros((3, 1)), "snapshot_episode": episode[:3]}, 0.8
    )
    assert none.first_half == (None,)


def test_compare_needs_every_seed_apart():
    assert verdicts.compare((0.7, 0.8, 0.75), (0.1, 0.0, 0.6)) == "above"
    assert verdicts.compare((0.1, 0.0, 0.6), (0.7, 0.8, 0.75)) == "below"
    assert verdicts.compare((0.9, 0.0, 0.0), (0.1, 0.1, 0.1)) == "overlap"  # a best alone is not enough
    assert verdicts.compare((0.0, 0.0), (3e-8, 1e-7)) == "overlap"  # below the resolution


def test_tallies_count_raw_and_clear_against_the_methods_baseline():
    row = lambda agent, learner, method, best: {
        "agent": agent, "map": "m", "noise": "0.25", "learner": learner, "method": method,
        "initial_grp": str(best), "prop": "grp", "thesis_readings": True,
    }  # fmt: skip
    rows = [
        row("DQN", "dqn", "none", 0.1),
        row("DQNPR", "dqnpr", "none", 0.5),
        row("EIDP-G a", "dqn", "eidp", 0.7),
        row("EIDP-G b", "dqn", "eidp", 0.6),
        row("EPRP-G a", "dqn", "eprp", 0.6),
        dict(row("EIDP-G joint", "dqn", "eidp", 0.9), thesis_readings=False),  # the project's option
    ]
    seeds = {"DQN": (0.1, 0.0, 0.05), "DQNPR": (0.5, 0.2, 0.1), "EIDP-G a": (0.7, 0.6, 0.65),
             "EIDP-G b": (0.6, 0.0, 0.0), "EPRP-G a": (0.6, 0.55, 0.52), "EIDP-G joint": (0.9, 0.9, 0.9)}  # fmt: skip
    stats = {
        f"{a.replace(' ', '_')}__m__0.25": verdicts.SeedStats(b, 0.0, (None,) * 3) for a, b in seeds.items()
    }
    eidp, eprp = verdicts.tallies(rows, stats)
    assert (eidp["baseline"], eidp["configurations"], eidp["raw"], eidp["clear"]) == ("DQN", 2, 2, 1)
    assert (eprp["baseline"], eprp["configurations"], eprp["raw"], eprp["clear"]) == ("DQNPR", 1, 1, 1)
