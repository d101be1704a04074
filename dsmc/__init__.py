"""Deep statistical model checking of Racetrack policies: batched statistical evaluation,
exact values of the induced Markov chain, and optimal values (thesis sections 4.2-4.3).
On ``racetrack_jax`` only; ESR, on top of ``agents``, is the subpackage ``dsmc.esr`` (not
imported here), and the heatmaps (matplotlib) are ``dsmc.heatmap``."""

from dsmc.bounds import hoeffding_half_width, sample_size, wilson_interval
from dsmc.exact import (
    ExactValues,
    OptimalValues,
    StateSpace,
    exact,
    mixed_policy_values,
    optimal,
    policy_values,
    state_space,
    state_space_bytes,
)
from dsmc.smc import EvalResult, evaluate, free_states, given_states, rollout_sums, start_states
from racetrack_jax.policy import FunctionPolicy, GreedyPolicy, SampledPolicy, TablePolicy, TimedTablePolicy

__all__ = [
    "EvalResult",
    "ExactValues",
    "FunctionPolicy",
    "GreedyPolicy",
    "OptimalValues",
    "SampledPolicy",
    "StateSpace",
    "TablePolicy",
    "TimedTablePolicy",
    "evaluate",
    "exact",
    "free_states",
    "given_states",
    "hoeffding_half_width",
    "mixed_policy_values",
    "optimal",
    "policy_values",
    "rollout_sums",
    "sample_size",
    "start_states",
    "state_space",
    "state_space_bytes",
    "wilson_interval",
]
