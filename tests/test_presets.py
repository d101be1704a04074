"""The presets: the thesis's grids, and issue 34's screens and esr-plus against the
committed runs they are compared with, option for option."""

import json

from sweep_helpers import ROOT

from experiments.sweep.files import config_changes
from experiments.sweep.presets import build_jobs, job_record, load_preset


def test_presets_expand_to_the_thesis_grids():
    g = build_jobs(load_preset("thesis-g"))
    assert len(g) == 3 * (2 + 2 * 16)
    assert {j.config.seeds for j in g} == {5} and {j.config.episodes for j in g} == {100_000}
    assert {(j.map, j.config.noise) for j in g} == {
        ("river-deadend", 0.5),
        ("maze", 0.25),
        ("hansen-bigger", 0.25),
    }
    r = build_jobs(load_preset("thesis-r"))
    staged = [j for j in r if j.config.stage.staged]
    assert {j.config.stage.block for j in staged} == {500} and {j.config.stage.error for j in staged} == {4.0}
    ppo = build_jobs(load_preset("thesis-ppo"))
    assert len(ppo) == 3 * (4 + 64) and {j.config.psi_min for j in ppo} == {0.4}
    es = build_jobs(load_preset("es"))
    assert all(j.config.random_start for j in es) and {j.config.stage.method for j in es} == {
        "none",
        "eid",
        "epr",
    }
    assert {j.slug for j in g}.__len__() == len(g)
    (five_one,) = [j for j in build_jobs(load_preset("section-5-1")) if j.agent == "EID-G"]
    assert five_one.map == "river-deadend" and five_one.config.stage.method == "eid"
    assert not five_one.config.random_start and five_one.config.noise == 0.5
    hansen = build_jobs(load_preset("hansen"))
    assert {j.config.stage.method for j in hansen} == {"none", "eidp", "eprp"}
    assert {j.config.stage.limit for j in hansen if j.config.stage.restarts} == {"regions2"}


def _job_changes(committed_run: str, job) -> set[str]:
    """The config keys in which ``job`` differs from the committed run ``committed_run``
    (a folder under ``results/``), its agent name aside."""
    stored = json.loads((ROOT / "results" / committed_run / "config.json").read_text())
    return {c.split(":")[0] for c in config_changes(stored, job_record(job), ignore=("agent",))}


def _changed_keys(committed_run: str, preset: str) -> dict[str, set[str]]:
    """Per agent type of ``preset``, the config keys in which it differs from the committed
    run ``committed_run`` of ``results/reproduction``."""
    return {
        job.agent: _job_changes(f"reproduction/{committed_run}", job)
        for job in build_jobs(load_preset(preset))
    }


def test_the_screening_changes_only_its_named_options_against_the_committed_run():
    """Issue 34's screenings compare against thesis-g-best's committed EIDP-G random regions2
    on hansen-bigger, EPRP-G random max on maze and EIDP-G random max on river-deadend, seed
    for seed: each agent type differs
    from it in its options only."""
    assert _changed_keys("EIDP-G_random_regions2__hansen-bigger__0.25", "screen-esr-plus") == {
        "EIDP-G frontier regions2": {"stage.strategy"},
        "EIDP-G random regions2 n-step 3": {"dqn.n_step"},
        "EIDP-G random regions2 double": {"dqn.double"},
        "EIDP-G random regions2 joint floor": {"stage.eidp_share"},
        "EIDP-G random regions2 layer norm": {"dqn.layer_norm"},
        "EIDP-G random regions2 joint double": {"stage.eidp_share", "dqn.double"},
        "EIDP-G random regions2 joint to psi": {"stage.eidp_share"},
    }
    assert _changed_keys("EIDP-G_random_regions2_joint__hansen-bigger__0.25", "screen-esr-plus-long") == {
        "EIDP-G random regions2 joint": {"episodes"},
    }
    assert _changed_keys(
        "EIDP-G_random_regions2_joint__hansen-bigger__0.25", "screen-esr-plus-precision"
    ) == {
        "EIDP-G random regions2 joint lr falling": {"dqn.lr_end"},
        "EIDP-G random regions2 joint wide": {"dqn.hidden"},
        "EIDP-G random regions2 joint advantage learning": {"dqn.advantage_learning"},
        "EIDP-G random regions2 joint gamma 0.995": {"dqn.gamma"},
        "EIDP-G random regions2 joint lr by progress": {"dqn.lr_end", "dqn.lr_fall"},
        "EIDP-G random regions2 joint wide lr falling": {"dqn.hidden", "dqn.lr_end"},
        "EIDP-G random regions2 joint wide lr by progress": {"dqn.hidden", "dqn.lr_end", "dqn.lr_fall"},
    }
    assert _changed_keys("EPRP-G_random_max__maze__0.25", "screen-esr-plus-maze") == {
        "EPRP-G random max lr falling": {"dqn.lr_end", "snapshot_average"},
        "EPRP-G random max lr by progress": {"dqn.lr_end", "dqn.lr_fall", "snapshot_average"},
        "EPRP-G random max wide": {"dqn.hidden", "snapshot_average"},
        "EPRP-G random max double": {"dqn.double", "snapshot_average"},
        "EPRP-G random max layer norm": {"dqn.layer_norm", "snapshot_average"},
        "EPRP-G random max": {"snapshot_average"},  # its training the committed run's
    }
    assert _changed_keys("EIDP-G_random_max__river-deadend__0.5", "screen-esr-plus-river") == {
        "EIDP-G random max joint": {"stage.eidp_share", "snapshot_average"},
        "EIDP-G random max joint lr falling": {"stage.eidp_share", "dqn.lr_end", "snapshot_average"},
        "EIDP-G random max joint to psi": {"stage.eidp_share", "snapshot_average"},
        "EIDP-G random max wide": {"dqn.hidden", "snapshot_average"},
    }


def test_esr_plus_is_each_maps_thesis_type_with_the_screened_options():
    """esr-plus runs, per map, thesis-g-best's committed type with the options the screens
    found better, and nothing else; its hansen-bigger and river-deadend types differ from
    their screen runs only in the seed count (and the averaged scoring the precision screen
    did after the fact), so their seeds 0-2 train as those runs did."""
    thesis = {
        "hansen-bigger": ("reproduction/EIDP-G_random_regions2__hansen-bigger__0.25", {"stage.eidp_share"}),
        "maze": ("reproduction/EPRP-G_random_max__maze__0.25", set()),
        "river-deadend": ("reproduction/EIDP-G_random_max__river-deadend__0.5", set()),
    }
    screen = {
        "hansen-bigger": (
            "esr-plus-precision/EIDP-G_random_regions2_joint_wide__hansen-bigger__0.25",
            {"snapshot_average"},
        ),
        "river-deadend": ("esr-plus-river/EIDP-G_random_max_wide__river-deadend__0.5", set()),
    }
    jobs = build_jobs(load_preset("esr-plus"))
    assert sorted(j.map for j in jobs) == ["hansen-bigger", "maze", "river-deadend"]
    for job in jobs:
        folder, extra = thesis[job.map]
        assert _job_changes(folder, job) == {"dqn.hidden", "seeds", "snapshot_average"} | extra, job.agent
        if job.map in screen:
            folder, extra = screen[job.map]
            assert _job_changes(folder, job) == {"seeds"} | extra, job.agent
    assert {j.config.seeds for j in jobs} == {5} and {j.config.dqn.hidden for j in jobs} == {(256, 256)}
