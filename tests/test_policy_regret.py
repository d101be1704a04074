"""Where a policy loses against a reference: the exact performance-difference decomposition
(``dsmc.regret``) and its command line over a finished run (``experiments.policy_regret``)."""

import json

import jax.numpy as jnp
import numpy as np
import pytest

import dsmc
from dsmc.regret import concentration, regret
from experiments import policy_regret
from racetrack_jax import Racetrack, TablePolicy, load_track


@pytest.fixture(scope="module")
def barto():
    env = Racetrack(load_track("barto-small"))
    params = env.default_params.replace(noise_prob=0.25)
    return env, params, dsmc.optimal(env, params)


def _perturbed(best, share: float, seed: int) -> TablePolicy:
    """The return-optimal policy with ``share`` of its states' actions drawn at random."""
    rng = np.random.default_rng(seed)
    actions = np.asarray(best.return_policy.actions).copy()
    flip = rng.random(actions.shape) < share
    actions[flip] = rng.integers(0, 9, int(flip.sum()))
    return TablePolicy(index=best.return_policy.index, actions=jnp.asarray(actions, jnp.int32))


@pytest.mark.parametrize("seed", [0, 1])
def test_the_terms_sum_to_the_difference_of_the_exact_start_line_values(barto, seed):
    env, params, best = barto
    policy = _perturbed(best, 0.2, seed)
    r = regret(env, params, policy, best.return_policy)
    cells = env.track.start_cells
    rest = np.zeros_like(cells)
    own = dsmc.exact(env, params, policy)
    assert r.policy_grp == pytest.approx(float(own.grp_at(cells, rest).mean()), abs=1e-6)
    assert r.policy_return == pytest.approx(float(own.return_at(cells, rest).mean()), abs=1e-4)
    ref = dsmc.exact(env, params, best.return_policy)
    assert r.reference_grp == pytest.approx(float(ref.grp_at(cells, rest).mean()), abs=1e-6)
    gap = r.reference_grp - r.policy_grp
    assert gap > 0.01  # the perturbation costs GRP: the identity below is not 0 = 0
    assert float(r.grp_loss.sum()) == pytest.approx(gap, abs=1e-5)
    assert float(r.return_loss.sum()) == pytest.approx(r.reference_return - r.policy_return, abs=1e-3)
    # terms only where the policy goes and acts otherwise than the reference
    visited = np.asarray(r.visits) > 0
    same = np.asarray(r.actions) == np.asarray(r.reference_actions)
    assert not np.any(np.asarray(r.grp_loss)[~visited | same])
    assert float(r.visits.sum()) >= 1.0  # every episode spends its first step at the start line


def test_the_reference_against_itself_loses_nothing(barto):
    env, params, best = barto
    r = regret(env, params, best.return_policy, best.return_policy)
    assert not np.any(np.asarray(r.grp_loss)) and not np.any(np.asarray(r.return_loss))
    assert r.policy_grp == pytest.approx(r.reference_grp)


def test_only_stationary_deterministic_policies_are_decomposed(barto):
    env, params, best = barto
    with pytest.raises(ValueError, match="deterministic and stationary"):
        regret(env, params, best.grp_policy, best.return_policy)  # a plan over the steps left


def test_concentration_counts_the_largest_terms_first():
    assert concentration(np.array([0.5, -1.0, 0.3, 0.2, 0.0])) == [1, 3]
    assert concentration(np.array([-0.1, 0.0])) == [0, 0]


def test_the_command_decomposes_a_finished_runs_best_policy(finished_tiny_run, tmp_path, capsys):
    out = tmp_path / "regret.json"
    assert policy_regret.main([str(finished_tiny_run.folder), "--top", "3", "--json", str(out)]) == 0
    (record,) = json.loads(out.read_text())
    assert record["run"] == finished_tiny_run.job.slug and record["seeds"] == [0, 1]
    assert record["sum_of_grp_terms"] == pytest.approx(
        record["return_optimal_initial_grp"] - record["policy_initial_grp"], abs=1e-5
    )
    assert record["max_initial_grp"] == pytest.approx(
        finished_tiny_run.summary["row"]["optimal_initial_grp"], abs=1e-6
    )
    assert len(record["top_states"]) <= 3
    assert all(s["grp_term"] > 0 for s in record["top_states"])
    assert np.isfinite(
        record["q_minus_own_values_at_own_action"]
    )  # a DQN run: its Q-values against exact ones
    assert 0 <= record["improvable_steps"] <= 1
    assert "the return-optimal policy's" in capsys.readouterr().out


@pytest.mark.parametrize("args", [["missing-folder"], ["tests"], [".", "--top", "-1"], [".", "--json", "."]])
def test_bad_arguments_get_one_error_line(args, capsys):
    assert policy_regret.main(args) == 2
    assert capsys.readouterr().err.startswith("error:")


def test_one_improvement_step_changes_nothing_in_the_optimum_and_mends_a_perturbed_policy(barto):
    env, params, best = barto
    space = dsmc.state_space(env, params.collision)
    for policy in (best.return_policy, _perturbed(best, 0.2, 0)):
        own = dsmc.exact(env, params, policy)
        actions = np.asarray(policy.actions)
        q_pi = policy_regret.return_action_values(space, params, own.ret)
        np.testing.assert_allclose(
            q_pi[np.arange(space.size), actions], own.ret, atol=1e-3
        )  # Q^pi(s, pi(s)) = V^pi
        improved = policy_regret.improvement(env, params, space, q_pi, actions)["improved_initial_grp"]
        cells = env.track.start_cells
        grp = float(own.grp_at(cells, np.zeros_like(cells)).mean())
        if policy is best.return_policy:
            assert improved == pytest.approx(grp, abs=1e-6)
        else:
            assert improved > grp + 0.05
