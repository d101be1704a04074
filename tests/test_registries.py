"""A new pseudo-state strategy and a new learner are each one class and one registry entry:
registered here, a toy of each runs a whole ESR run, validated by the configs like the
project's own, and the run uses them."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from agents.dqn import DQN, DQNConfig
from dsmc.esr import Run, RunConfig
from dsmc.esr.config import LEARNER_KINDS, LearnerKind
from dsmc.esr.pseudo import NEG, STRATEGY_CLASSES, RandomStrategy
from dsmc.esr.stages import StageConfig


class MostVisitedStrategy(RandomStrategy):
    """A toy: C as the random strategy's, and only its most counted state is scored."""

    def scores(self, c, key, policy):
        best = jnp.argmax(c.count)
        return jnp.where((jnp.arange(c.count.shape[0]) == best) & (c.count > 0), 1.0, NEG)


class FrozenDQN(DQN):
    """A toy learner: DQN's acting and replay, and no gradient step ever."""

    def update(self, state, words, active, progress):
        return state


@pytest.fixture
def registered(monkeypatch):
    monkeypatch.setitem(STRATEGY_CLASSES, "most-visited", MostVisitedStrategy)
    monkeypatch.setitem(
        LEARNER_KINDS, "frozen", LearnerKind(section="dqn", replay="uniform", psi_min=0.2, build=FrozenDQN)
    )


@pytest.mark.slow
def test_a_registered_strategy_and_learner_run_a_whole_esr_run(registered):
    stage = StageConfig(
        method="eidp", strategy="most-visited", limit="single", W=100, L=100, U=100, evaluation="exact"
    )
    config = RunConfig(
        map="barto-small", noise=0.1, episodes=300, seeds=2, snapshot_every=100, learner="frozen",
        stage=stage, dqn=DQNConfig(eps_decay=0.99, capacity=1 << 12, batch_size=64),
    )  # fmt: skip
    run = Run(config)
    assert isinstance(run.learner, FrozenDQN)
    state = run.init(jax.random.key(0))
    before = jax.tree.leaves(run.all_seeds(state).learner.params)
    results = [result for _, result in run.calls(state)]
    final = run.all_seeds(state)
    for got, start in zip(jax.tree.leaves(final.learner.params), before, strict=True):
        np.testing.assert_array_equal(np.asarray(got), np.asarray(start))  # the toy learner never stepped
    pseudo = np.concatenate([r.selections["pseudo"] for r in results if len(r.selections["pseudo"])])
    # the first U-stage (episode 100): the toy strategy's one state per seed, no earlier set to top up from
    first = pseudo[0]  # [S, B]
    assert ((first >= 0).sum(-1) == 1).all()
    assert not np.isin(first[first >= 0], np.asarray(run.hooks.orig_index)).any()  # a visited state, no start


def test_unregistered_names_are_refused_naming_the_registry():
    with pytest.raises(
        ValueError, match=r"strategy must be one of \('random', 'crash', 'value', 'novelty', 'frontier'\)"
    ):
        StageConfig(method="eidp", strategy="most-visited", limit="single")
    with pytest.raises(ValueError, match=r"learner must be one of \('dqn', 'dqnpr', 'ppo'\)"):
        RunConfig(learner="frozen")
