from experiments.report import reading_order


def test_the_report_lists_runs_per_map_baselines_first():
    rows = [
        {"agent": "EIDP-G random single", "map": "maze", "method": "eidp"},
        {"agent": "DQNPR", "map": "hansen-bigger", "method": "none"},
        {"agent": "EPRP-G value max", "map": "hansen-bigger", "method": "eprp"},
        {"agent": "DQN", "map": "maze", "method": "none"},
        {"agent": "DQN", "map": "hansen-bigger", "method": "none"},
        {"agent": "EIDP-G crash regions3", "map": "maze", "method": "eidp"},
    ]
    assert [(r["map"], r["agent"]) for r in reading_order(rows)] == [
        ("maze", "DQN"),
        ("maze", "EIDP-G crash regions3"),
        ("maze", "EIDP-G random single"),
        ("hansen-bigger", "DQN"),
        ("hansen-bigger", "DQNPR"),
        ("hansen-bigger", "EPRP-G value max"),
    ]


def test_curves_smooth_to_their_own_length_and_draw_the_seeds_spread():
    import numpy as np

    from experiments import figures

    assert figures.smooth(np.ones((1, 3))).shape == (1, 3)
    for n in (2, 4, 5, 11):  # shorter, as long as and longer than the window
        y = np.arange(n * 3, dtype=float).reshape(n, 3)
        y[0, 1] = np.nan
        smoothed = figures.smooth(y)
        assert smoothed.shape == y.shape
        assert np.isfinite(smoothed).all()  # a NaN is left out of its window, not spread
    np.testing.assert_allclose(figures.smooth(np.array([0.0, 3.0, 6.0, 9.0, 12.0]), 3), [1.5, 3, 6, 9, 10.5])
    series = figures.Series("run", np.arange(4), np.ones((4, 2)))
    fig = figures.curves([figures.Panel("p", [series])], "t")
    assert len(fig.axes[0].collections) == 1  # the seeds' range, shaded


def test_the_best_limit_figure_is_per_noise_and_only_where_limits_differ():
    from experiments.report import _several_limits, best_limit_rows

    row = {
        "map": "maze",
        "noise": "0.1",
        "learner": "dqn",
        "method": "eidp",
        "prop": "grp",
        "strategy": "random",
    }
    rows = [
        {**row, "agent": "a", "limit": "single", "initial_grp": "0.2"},
        {**row, "agent": "b", "limit": "max", "initial_grp": "0.5"},
        {**row, "agent": "c", "limit": "single", "initial_grp": "0.9", "noise": "0.5"},
    ]
    assert _several_limits(rows) and not _several_limits([rows[0], rows[2]])
    best = best_limit_rows(rows)
    assert sorted((r["noise"], r["initial_grp"]) for r in best) == [("0.1", "0.5"), ("0.5", "0.9")]
