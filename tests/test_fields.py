"""Every field of every configuration is checked where the configuration is made: a wrong
type, NaN, an infinity, a huge, negative or zero value gives one ValueError naming it."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from agents.dqn import DQN_FIELDS, DQNConfig
from agents.ppo import PPO_FIELDS, PPOConfig
from dsmc.esr import RunConfig, StageConfig
from dsmc.esr.config import RUN_FIELDS
from dsmc.esr.stages import STAGE_FIELDS
from racetrack_jax import EnvParams
from racetrack_jax.env import ENV_FIELDS
from racetrack_jax.fields import Choice, Number, Text, check_fields

CONFIGS = [(EnvParams, ENV_FIELDS), (DQNConfig, DQN_FIELDS), (PPOConfig, PPO_FIELDS), (StageConfig, STAGE_FIELDS), (RunConfig, RUN_FIELDS)]  # fmt: skip
BAD = [math.nan, math.inf, -math.inf, 2**62, -(2**62), "x", [1.5], object()]


def _cases():
    for cls, contracts in CONFIGS:
        for field in dataclasses.fields(cls):
            contract = contracts[field.name]
            leaf = cls is EnvParams and field.metadata.get("pytree_node", True)  # tree utilities fill leaves
            values = [v for v in BAD if not (isinstance(contract, Text) and isinstance(v, str))]
            values = [v for v in values if not (leaf and type(v) is object)]
            if isinstance(contract, Number):
                if contract.low is not None and contract.low >= 0:
                    values.append(-1)
                if contract.low is not None and (contract.low > 0 or contract.open_low):
                    values.append(0)
                if not contract.whole and contract.high is not None and contract.high < 1e6:
                    values.append(contract.high * 2 + 1)
                if contract.whole:
                    values.append(2.5)
            if isinstance(contract, Choice):
                values.append("not-an-option")
            for value in values:
                yield pytest.param(cls, field.name, value, id=f"{cls.__name__}.{field.name}={value!r:.20}")


@pytest.mark.parametrize("cls, name, value", list(_cases()))
def test_every_field_refuses_what_its_contract_excludes(cls, name, value):
    with pytest.raises(ValueError, match=rf"{cls.__name__}\.{name}\b"):
        cls(**{name: value})


def test_every_field_has_a_contract_and_the_defaults_pass():
    for cls, contracts in CONFIGS:
        assert set(contracts) == {f.name for f in dataclasses.fields(cls)}, cls.__name__
        cls()

    @dataclasses.dataclass(frozen=True)
    class Unlisted:
        a: int = 1
        b: int = 2

    with pytest.raises(ValueError, match="Unlisted.b has no contract"):
        check_fields(Unlisted(), {"a": Number(0, 5, whole=True)})


def test_concrete_jax_and_numpy_values_are_checked_and_traced_ones_pass():
    with pytest.raises(ValueError, match="EnvParams.noise_prob must lie in"):
        EnvParams(noise_prob=jnp.asarray(1.5))
    with pytest.raises(ValueError, match="EnvParams.noise_prob"):
        EnvParams(noise_prob=np.array([0.1, -0.5]))  # one run of a batch out of range
    assert float(EnvParams(noise_prob=jnp.asarray(0.3)).noise_prob) == pytest.approx(0.3)
    batched = jax.vmap(lambda n: EnvParams(noise_prob=n).noise_prob * 2)(jnp.array([0.1, 0.2]))
    np.testing.assert_allclose(batched, [0.2, 0.4])
    assert float(jax.jit(lambda p: p.noise_prob)(EnvParams(noise_prob=0.25))) == 0.25
    marks = jax.tree.map(lambda _: object(), EnvParams())  # a tree utility's own leaves pass
    assert type(marks.noise_prob) is object


def test_a_run_whose_steps_overflow_int32_is_refused():
    with pytest.raises(ValueError, match="episodes x max_steps"):
        RunConfig(episodes=50_000_000, max_steps=100)
