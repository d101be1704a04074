"""Where a policy loses against a reference policy: the exact performance-difference
decomposition of their start line values over the states the policy visits.

For a policy pi and a deterministic stationary reference rho (the return-optimal policy,
say) in the chain of section 2.4 with step cap T, the performance-difference lemma holds
exactly with values indexed by the steps left k (``policy_values``' induction):

    V^rho_T(s0) - V^pi_T(s0) = sum_t E_pi[ V^rho_{T-t}(s_t) - Q^rho_{T-t}(s_t, pi(s_t)) ]

(for the return with gamma^t inside the sum), where Q^rho_k(s, a) takes a once, then rho,
and the expectation runs over the states pi's episodes from the start line are in, still
running, after t steps. So each state's term, its expected visits times the one-step loss
of pi's action there, says how much of the gap it holds: a few states with a large loss
(a wrong turn) or many with a small one (a precision the network lacks). One backward
induction over k for rho's values and one forward pass over t for pi's visits; float32[T, S]
of one-step losses (hansen-bigger: 100 x 51,173).
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from dsmc.exact import action_values, exact, policy_actions, state_space
from racetrack_jax import NOOP_ACTION, RUNNING, EnvParams, Racetrack
from racetrack_jax.policy import as_policy, is_stochastic, is_timed


@struct.dataclass
class Regret:
    """Per reachable state (float32[S], the order of ``dsmc.state_space``'s states):
    ``visits``, the expected number of steps pi's episodes from the start line spend there;
    ``grp_loss`` and ``return_loss``, its terms of the decomposition (summed over the steps,
    the return's discounted); ``grp_step_loss`` and ``return_step_loss``, the one-step loss
    of pi's action there in a fresh episode (T steps left: rho's value minus that of pi's
    action once, then rho); ``actions`` and ``reference_actions``, int32[S];
    ``policy_returns``, pi's expected return of a fresh episode from each state (``dsmc.exact``).
    ``policy_grp`` and so on: the start line's mean values (exact), whose differences the
    terms sum to."""

    visits: jax.Array
    grp_loss: jax.Array
    return_loss: jax.Array
    grp_step_loss: jax.Array
    return_step_loss: jax.Array
    actions: jax.Array
    reference_actions: jax.Array
    policy_returns: jax.Array
    policy_grp: float
    reference_grp: float
    policy_return: float
    reference_return: float


@partial(jax.jit, static_argnames="horizon")
def _decompose(succ, outcome, actions, reference, start, params: EnvParams, horizon: int):
    n_states = succ.shape[0]
    rows = jnp.arange(n_states)
    zeros = jnp.zeros(n_states)

    def backward(values, k):  # values: rho's with k steps left -> with k + 1 left
        g, r, _ = action_values(succ, outcome, (*values, zeros), k == 0, params)
        v = (g[rows, reference], r[rows, reference])
        return v, (v[0] - g[rows, actions], v[1] - r[rows, actions], v[0], v[1])

    # row k: k + 1 steps left
    _, (loss_g, loss_r, ref_g, ref_r) = jax.lax.scan(backward, (zeros, zeros), jnp.arange(horizon))
    prob = jnp.stack([1.0 - params.noise_prob, params.noise_prob])
    moves = jnp.stack([actions, jnp.full_like(actions, NOOP_ACTION)], -1)
    nxt, out = succ[rows[:, None], moves], outcome[rows[:, None], moves]
    running = out == RUNNING

    def forward(carry, t):  # carry: the mass still running after t steps
        mass, visits, g, r = carry
        left = horizon - 1 - t  # row of the steps left
        visits, g = visits + mass, g + mass * loss_g[left]
        r = r + params.discount**t * mass * loss_r[left]
        flow = jnp.where(running & (left > 0), mass[:, None] * prob, 0.0)
        mass = jnp.zeros(n_states).at[jnp.maximum(nxt, 0).ravel()].add(flow.ravel())
        return (mass, visits, g, r), None

    mass0 = jnp.zeros(n_states).at[start].add(1.0 / start.shape[0])
    (_, visits, g, r), _ = jax.lax.scan(forward, (mass0, zeros, zeros, zeros), jnp.arange(horizon))
    return visits, g, r, loss_g[-1], loss_r[-1], ref_g[-1][start].mean(), ref_r[-1][start].mean()


def regret(env: Racetrack, params: EnvParams, policy, reference) -> Regret:
    """The decomposition of ``reference``'s start line GRP and return minus ``policy``'s
    (both deterministic and stationary, e.g. a greedy network and ``OptimalValues.
    return_policy``) over the states ``policy`` visits from rest at the start line."""
    for p, name in ((policy, "policy"), (reference, "reference")):
        if is_stochastic(p) or is_timed(p):
            raise ValueError(f"the {name} must be deterministic and stationary (actions per observation)")
    space = state_space(env, params.collision)
    obs = space.observations()
    actions = policy_actions(as_policy(policy), obs)
    reference_actions = policy_actions(as_policy(reference), obs)
    cells = env.track.start_cells
    start = space.index(jnp.asarray(cells), jnp.zeros_like(jnp.asarray(cells)))
    succ, outcome = jnp.asarray(space.succ), jnp.asarray(space.outcome)
    visits, grp_loss, return_loss, grp_step, return_step, ref_grp, ref_ret = _decompose(
        succ, outcome, actions, reference_actions, start, params, int(params.max_steps)
    )
    own = exact(env, params, policy)
    return Regret(
        visits=visits, grp_loss=grp_loss, return_loss=return_loss, grp_step_loss=grp_step,
        return_step_loss=return_step, actions=actions, reference_actions=reference_actions,
        policy_returns=own.ret, policy_grp=float(own.grp[start].mean()), reference_grp=float(ref_grp),
        policy_return=float(own.ret[start].mean()), reference_return=float(ref_ret),
    )  # fmt: skip


def concentration(loss: np.ndarray, shares=(0.5, 0.9)) -> list[int]:
    """How many states, the largest terms first, hold each share of the positive terms' sum."""
    positive = np.sort(np.asarray(loss)[np.asarray(loss) > 0])[::-1]
    if positive.size == 0:
        return [0 for _ in shares]
    cum = np.cumsum(positive) / positive.sum()
    return [int(np.searchsorted(cum, s) + 1) for s in shares]
