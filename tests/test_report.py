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
