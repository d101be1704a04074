"""Exact values of a policy's Markov chain and optimal values of the MDP, by backward
induction over every state reachable from rest (no statistical error).

The state space is built once per (track, collision rule): every state reachable from any
free cell at rest under any actions (so it contains every policy's closure), with the
successor and move outcome of each of the 9 actions. A policy's induced chain takes its
action with probability 1 - noise_prob and the no-op (action 4) otherwise (section 2.4).
"""

from __future__ import annotations

import dataclasses
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from racetrack_jax import (
    ACCELERATIONS,
    CRASHED,
    GOAL_REACHED,
    N_ACTIONS,
    NOOP_ACTION,
    RUNNING,
    EnvParams,
    Racetrack,
    dense_state_index,
    standing_still_reward,
)
from racetrack_jax.policy import TablePolicy, TimedTablePolicy, as_policy, is_stochastic, is_timed

_UNCOVERED = -2  # a running successor outside the velocity range of the dense index


@struct.dataclass
class StateIndex:
    """(pos, vel) -> index into a StateSpace's states (-1 where absent), as a pytree."""

    dense: jax.Array  # int32[H * W * side^2]
    height: int = struct.field(pytree_node=False)
    width: int = struct.field(pytree_node=False)
    speed: int = struct.field(pytree_node=False)

    def __call__(self, pos: jax.Array, vel: jax.Array) -> jax.Array:
        pos, vel = jnp.asarray(pos, jnp.int32), jnp.asarray(vel, jnp.int32)
        inside = (
            (pos[..., 0] >= 0) & (pos[..., 0] < self.height) & (pos[..., 1] >= 0) & (pos[..., 1] < self.width)
        )
        inside &= jnp.all(jnp.abs(vel) <= self.speed, axis=-1)
        on_pos = jnp.clip(pos, 0, jnp.asarray([self.height - 1, self.width - 1]))
        key = dense_state_index(on_pos, jnp.clip(vel, -self.speed, self.speed), self.width, self.speed)
        return jnp.where(inside, self.dense[key], -1)


@dataclasses.dataclass(frozen=True, eq=False)
class StateSpace:
    """The states reachable from rest, with their transitions under each action.

    pos, vel: int32[S, 2]; succ: int32[S, 9] successor state (-1 when the move ends the
    episode); outcome: int8[S, 9] RUNNING / GOAL_REACHED / CRASHED of each move.
    """

    env: Racetrack
    collision: str
    pos: np.ndarray
    vel: np.ndarray
    succ: np.ndarray
    outcome: np.ndarray
    index: StateIndex

    @property
    def size(self) -> int:
        return self.pos.shape[0]

    def observations(self) -> jax.Array:
        return self.env.observation(jnp.asarray(self.pos), jnp.asarray(self.vel))

    def action_dict(self, actions) -> dict[tuple[tuple[int, int], tuple[int, int]], int]:
        """{((row, col), (v_row, v_col)): action} of int[S] ``actions``, to drive a plain
        Python simulator (racetrackgym) with a table policy."""
        actions = np.asarray(actions).tolist()
        pairs = zip(self.pos.tolist(), self.vel.tolist(), actions, strict=True)
        return {(tuple(p), tuple(v)): a for p, v, a in pairs}


_SPACES: dict[tuple[int, str], StateSpace] = {}

# peak bytes of _build_state_space per candidate (free cell x velocity in the bound): its
# position and velocity, 9 successors' positions, velocities, outcomes and dense indices;
# and per entry of the dense (cell, velocity) index
_BYTES_PER_CANDIDATE = 16 + 9 * (16 + 4 + 1 + 8 + 4)
_BYTES_PER_DENSE = 8 + 4


def state_space_bytes(env: Racetrack) -> int:
    """The peak memory that building ``state_space(env)`` takes (the exact engine's and the
    pseudo tables' cost on this map), without building it: the arrays' bytes times 1.5 for
    the temporaries around them (docs/measurements.md has the measured peak)."""
    height, width = env.track.shape
    side = 2 * env.max_speed + 1
    n_candidates = len(env.track.free_cells) * side * side
    arrays = n_candidates * _BYTES_PER_CANDIDATE + height * width * side * side * _BYTES_PER_DENSE
    return int(1.5 * arrays)


def state_space(env: Racetrack, collision: str = "first-hit") -> StateSpace:
    """The reachable state space of ``env`` (cached per environment and collision rule)."""
    key = (id(env), collision)
    if key not in _SPACES or _SPACES[key].env is not env:
        _SPACES[key] = _build_state_space(env, collision)
    return _SPACES[key]


def _build_state_space(env: Racetrack, collision: str) -> StateSpace:
    height, width = env.track.shape
    speed = env.max_speed
    side = 2 * speed + 1
    cells = env.track.free_cells
    # dense candidates: every free cell with every velocity in the bound
    vgrid = np.mgrid[-speed : speed + 1, -speed : speed + 1].reshape(2, -1).T.astype(np.int32)
    cand_pos = np.repeat(cells, len(vgrid), axis=0)
    cand_vel = np.tile(vgrid, (len(cells), 1))

    def dense_of(pos, vel):
        return dense_state_index(pos, vel, width, speed)

    new_vel = cand_vel[:, None, :] + ACCELERATIONS[None]
    new_pos = cand_pos[:, None, :] + new_vel
    outcome = np.asarray(_move_outcomes(env, cand_pos, new_vel, EnvParams(collision=collision)))
    covered = np.all(np.abs(new_vel) <= speed, axis=-1)
    succ_dense = np.where(
        outcome == RUNNING,
        np.where(covered, dense_of(new_pos, np.clip(new_vel, -speed, speed)), _UNCOVERED),
        -1,
    )
    # breadth-first closure from every free cell at rest, on dense indices
    n_dense = height * width * side * side
    dense_to_cand = np.full(n_dense, -1, np.int64)
    dense_to_cand[dense_of(cand_pos, cand_vel)] = np.arange(len(cand_pos))
    reached = np.zeros(len(cand_pos), bool)
    frontier = dense_to_cand[dense_of(cells, np.zeros_like(cells))]
    while frontier.size:
        reached[frontier] = True
        nxt = succ_dense[frontier].ravel()
        if (nxt == _UNCOVERED).any():
            raise RuntimeError("a reachable move leaves the speed bound: Track.max_speed is wrong")
        nxt = dense_to_cand[np.unique(nxt[nxt >= 0])]
        frontier = nxt[~reached[nxt]]
    states = np.flatnonzero(reached)
    cand_to_state = np.full(len(cand_pos), -1, np.int32)
    cand_to_state[states] = np.arange(len(states))
    succ = np.where(
        succ_dense[states] >= 0, cand_to_state[dense_to_cand[np.maximum(succ_dense[states], 0)]], -1
    )
    dense = np.full(n_dense, -1, np.int32)
    dense[dense_of(cand_pos[states], cand_vel[states])] = np.arange(len(states))
    return StateSpace(
        env=env,
        collision=collision,
        pos=cand_pos[states],
        vel=cand_vel[states],
        succ=succ.astype(np.int32),
        outcome=outcome[states].astype(np.int8),
        index=StateIndex(dense=jnp.asarray(dense), height=height, width=width, speed=speed),
    )


def _move_outcomes(env, pos, vel, params, chunk: int = 1 << 18):
    """env.move_outcome of pos[i] moving by each vel[i, a], jitted over chunks of states."""
    fn = jax.jit(lambda p, v: env.move_outcome(p[:, None, :], v, params))
    out = [
        fn(jnp.asarray(pos[i : i + chunk]), jnp.asarray(vel[i : i + chunk]))
        for i in range(0, len(pos), chunk)
    ]
    return np.concatenate([np.asarray(o) for o in out])


@struct.dataclass
class ExactValues:
    """Exact time-bounded values of a fresh episode (max_steps horizon) per state."""

    grp: jax.Array  # float32[S]
    ret: jax.Array  # expected discounted return
    var: jax.Array  # return variance
    index: StateIndex

    def _at(self, values, pos, vel):
        state = self.index(pos, vel)
        return jnp.where(state >= 0, values[jnp.maximum(state, 0)], jnp.nan)

    def grp_at(self, pos, vel) -> jax.Array:
        """GRP at int32[..., 2] states; NaN for states outside the reachable space."""
        return self._at(self.grp, pos, vel)

    def return_at(self, pos, vel) -> jax.Array:
        return self._at(self.ret, pos, vel)

    def var_at(self, pos, vel) -> jax.Array:
        return self._at(self.var, pos, vel)


def _move_values(outcome, succ, rows, grp, ret, ret_sq, last, params):
    """(GRP, E[G], E[G^2]) of the moves given their outcomes and successors' values; a
    running move from state ``rows`` back to itself stands still (at rest, zero
    acceleration), which ``standing_still_reward`` may penalise."""
    running = outcome == RUNNING
    nxt = jnp.maximum(succ, 0)
    step = jnp.where(last, 0.0, params.step_reward)  # the step-cap step earns 0
    step = step + standing_still_reward(running & (succ == rows), params)
    goal, crash = params.goal_reward, params.crash_reward
    g = jnp.where(running & ~last, grp[nxt], (outcome == GOAL_REACHED).astype(jnp.float32))
    cont = jnp.where(last, 0.0, 1.0)
    gamma = params.discount
    r_run = step + gamma * cont * ret[nxt]
    r2_run = step**2 + 2 * step * gamma * cont * ret[nxt] + gamma**2 * cont * ret_sq[nxt]
    r = jnp.where(
        running, r_run, jnp.where(outcome == GOAL_REACHED, goal, jnp.where(outcome == CRASHED, crash, 0.0))
    )
    r2 = jnp.where(
        running,
        r2_run,
        jnp.where(outcome == GOAL_REACHED, goal**2, jnp.where(outcome == CRASHED, crash**2, 0.0)),
    )
    return g, r, r2


def policy_values(succ, outcome, actions, params: EnvParams):
    """Traceable backward induction for the chain of ``actions``: int32[S] (stationary) or
    int32[T, S] (row t: the action after t steps, ``TimedTablePolicy``): max_steps steps
    of gathers. Returns float32[S] GRP, expected return, return variance of a fresh
    episode from each state."""
    rows = jnp.arange(succ.shape[0])[:, None]
    prob = jnp.stack([1.0 - params.noise_prob, params.noise_prob])
    timed = actions.ndim == 2

    def moves_at(k):
        # the decision with k + 1 steps left is taken after max_steps - 1 - k steps
        chosen = actions[jnp.clip(params.max_steps - 1 - k, 0, actions.shape[0] - 1)] if timed else actions
        moves = jnp.stack([chosen, jnp.full_like(chosen, NOOP_ACTION)], -1)  # [S, 2]: chosen, noise
        return outcome[rows, moves], succ[rows, moves]

    fixed = None if timed else moves_at(0)

    def backward(k, values):
        # iteration k turns the values with k steps left into those with k + 1 left;
        # with one step left (k == 0) a move that does not end the episode hits the cap
        out, nxt = moves_at(k) if timed else fixed
        g, r, r2 = _move_values(out, nxt, rows, *values, k == 0, params)
        return g @ prob, r @ prob, r2 @ prob

    zeros = jnp.zeros(succ.shape[0])
    grp, ret, ret_sq = jax.lax.fori_loop(0, params.max_steps, backward, (zeros, zeros, zeros))
    return grp, ret, jnp.maximum(ret_sq - ret**2, 0.0)


def action_values(succ, outcome, values, last, params: EnvParams):
    """(GRP, E[G], E[G^2]) float32[S, 9] of taking each action in each state, the noise
    mixed in (the action's move with probability 1 - noise_prob, the no-op's otherwise),
    given the successors' ``values`` and whether this is the last step (``last``)."""
    n_states = succ.shape[0]
    rows = jnp.arange(n_states)[:, None]
    acts = jnp.broadcast_to(jnp.arange(N_ACTIONS), (n_states, N_ACTIONS))
    noop = jnp.full((n_states, N_ACTIONS), NOOP_ACTION)
    chosen = _move_values(outcome[rows, acts], succ[rows, acts], rows, *values, last, params)
    noise = _move_values(outcome[rows, noop], succ[rows, noop], rows, *values, last, params)
    p = params.noise_prob
    return tuple((1 - p) * c + p * n for c, n in zip(chosen, noise, strict=True))


def mixed_policy_values(succ, outcome, probs, params: EnvParams):
    """``policy_values`` of a stochastic stationary policy: ``probs`` float32[S, 9], the
    probability of each action per state (``SampledPolicy``). GRP, E[G] and E[G^2] are
    linear in the move probabilities, so each is the policy's mixture of its
    ``action_values``."""

    def backward(k, values):
        return tuple((probs * v).sum(-1) for v in action_values(succ, outcome, values, k == 0, params))

    zeros = jnp.zeros(succ.shape[0])
    grp, ret, ret_sq = jax.lax.fori_loop(0, params.max_steps, backward, (zeros, zeros, zeros))
    return grp, ret, jnp.maximum(ret_sq - ret**2, 0.0)


def policy_actions(policy, obs: jax.Array) -> jax.Array:
    """The actions of ``policy`` at every state of ``obs``: int32[S], or int32[T, S] for a
    time-indexed policy."""
    if is_timed(policy):
        return policy.actions
    return policy(obs)


_actions_jit = jax.jit(policy_actions)
_values_jit = jax.jit(policy_values)
_mixed_values_jit = jax.jit(mixed_policy_values)
_probabilities_jit = jax.jit(lambda policy, obs: policy.probabilities(obs))  # once: a new lambda recompiles


def exact(env: Racetrack, params: EnvParams, policy) -> ExactValues:
    """Exact GRP, expected discounted return and return variance of ``policy`` from every
    state reachable from rest (a fresh episode of at most max_steps steps from each).
    ``policy`` is deterministic (actions) or a ``SampledPolicy`` (action probabilities)."""
    space = state_space(env, params.collision)
    if is_stochastic(policy):
        probs = _probabilities_jit(policy, space.observations())
        succ, outcome = jnp.asarray(space.succ), jnp.asarray(space.outcome)
        grp, ret, var = _mixed_values_jit(succ, outcome, probs, params)
        return ExactValues(grp=grp, ret=ret, var=var, index=space.index)
    actions = _actions_jit(as_policy(policy), space.observations())
    bad = np.asarray((actions < 0) | (actions >= N_ACTIONS))
    if bad.any():
        raise ValueError(
            f"the policy returned actions outside 0..8 at {int(bad.sum())} states, e.g. "
            f"{int(np.asarray(actions)[bad][0])}: a policy's actions are integers in 0..8"
        )
    grp, ret, var = _values_jit(jnp.asarray(space.succ), jnp.asarray(space.outcome), actions, params)
    return ExactValues(grp=grp, ret=ret, var=var, index=space.index)


@struct.dataclass
class OptimalValues(ExactValues):
    """Maximum GRP within max_steps (``grp``) and maximum expected return (``ret``) per
    state, with a policy that attains each; ``var`` is the return variance of
    ``return_policy``.

    ``grp_policy`` attains ``grp`` exactly: the GRP maximum needs a plan that depends on
    the time left (with many steps left dawdling costs no GRP, near the cap it does), so it
    is a ``TimedTablePolicy``; among actions within 1e-6 of the maximum GRP it takes the one
    best in the optimal return. ``return_policy`` is stationary, greedy in the optimal
    return (ties broken by GRP), and attains ``ret``."""

    grp_policy: TimedTablePolicy = None
    return_policy: TablePolicy = None


@partial(jax.jit, static_argnames="horizon")
def _optimal_jit(succ, outcome, params, horizon: int):
    zeros = jnp.zeros(succ.shape[0])

    def backward(carry, k):  # k steps left before this decision, as in policy_values
        best_grp, best_ret = carry
        q_grp = action_values(succ, outcome, (best_grp, zeros, zeros), k == 0, params)[0]
        q_ret = action_values(succ, outcome, (zeros, best_ret, zeros), k == 0, params)[1]
        top = q_grp >= q_grp.max(-1, keepdims=True) - 1e-6
        grp_action = jnp.argmax(jnp.where(top, q_ret, -jnp.inf), -1).astype(jnp.int32)
        return (q_grp.max(-1), q_ret.max(-1)), (grp_action, q_grp, q_ret)

    (best_grp, best_ret), (grp_actions, q_grp, q_ret) = jax.lax.scan(
        backward, (zeros, zeros), jnp.arange(horizon)
    )
    q_grp, q_ret = q_grp[-1], q_ret[-1]  # a fresh episode: horizon steps left
    top = q_ret >= q_ret.max(-1, keepdims=True) - 1e-4
    ret_actions = jnp.argmax(jnp.where(top, q_grp, -jnp.inf), -1).astype(jnp.int32)
    # scan row k decides with k + 1 steps left, i.e. after horizon - 1 - k steps
    return best_grp, best_ret, grp_actions[::-1], ret_actions


def optimal(env: Racetrack, params: EnvParams) -> OptimalValues:
    """Value iteration over the MDP (all 9 actions): the maximum GRP within max_steps and
    the maximum expected discounted return from every reachable state, with policies that
    attain them (``grp_policy``, ``return_policy``)."""
    space = state_space(env, params.collision)
    succ, outcome = jnp.asarray(space.succ), jnp.asarray(space.outcome)
    grp, ret, grp_actions, ret_actions = _optimal_jit(succ, outcome, params, int(params.max_steps))
    grp_policy = TimedTablePolicy(index=space.index, actions=grp_actions)
    return_policy = TablePolicy(index=space.index, actions=ret_actions)
    _, _, var = jax.jit(policy_values)(succ, outcome, ret_actions, params)
    return OptimalValues(
        grp=grp, ret=ret, var=var, index=space.index, grp_policy=grp_policy, return_policy=return_policy
    )
