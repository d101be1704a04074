"""Batched deep statistical model checking (thesis section 4.2): the greedy policy's
Markov chain is sampled ``runs`` times from each of N start states in one jitted call."""

from __future__ import annotations

from collections.abc import Callable
from functools import partial

import chex
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from dsmc.bounds import hoeffding_half_width, sample_size
from racetrack_jax import (
    CRASHED,
    GOAL_REACHED,
    N_ACTIONS,
    NOOP_ACTION,
    RUNNING,
    STEP_CAP,
    EnvParams,
    Racetrack,
    prng,
    standing_still_reward,
)
from racetrack_jax.policy import act, as_policy, is_stochastic, is_timed

METRICS = ("grp", "return")
DEFAULT_CHUNK = 1 << 13
SUMS = ("goal", "crash", "cap", "ret", "ret_sq", "length")


@struct.dataclass
class EvalResult:
    """Per start state (arrays of shape [N]); ``half_width``: the Hoeffding eps the runs
    guarantee at confidence 1 - kappa for the chosen metric."""

    grp: jax.Array
    mean_return: jax.Array
    return_var: jax.Array
    crash_prob: jax.Array
    cap_prob: jax.Array
    mean_length: jax.Array
    runs: int = struct.field(pytree_node=False)
    half_width: float = struct.field(pytree_node=False)


def _check_actions(invalid: int) -> None:
    if invalid:
        raise ValueError(
            f"the policy returned actions outside 0..8 in {invalid} steps: a policy's actions are integers in 0..8"
        )


def metric_range(metric: str, params: EnvParams) -> float:
    """Width of the values the metric averages: 1 for GRP; for returns, goal - crash reward
    widened by what max_steps steps of step reward and standing-still penalty can add."""
    if metric not in METRICS:
        raise ValueError(f"metric must be one of {METRICS}, got {metric!r}")
    if metric == "grp":
        return 1.0
    penalty = float(standing_still_reward(True, params))
    steps = int(params.max_steps) * (abs(float(params.step_reward)) + abs(penalty))
    return float(params.goal_reward - params.crash_reward) + steps


def start_states(env: Racetrack) -> tuple[np.ndarray, np.ndarray]:
    """The track's start cells at rest: (pos, vel) int32[N, 2]."""
    pos = env.track.start_cells
    return pos, np.zeros_like(pos)


def free_states(env: Racetrack) -> tuple[np.ndarray, np.ndarray]:
    """Every free (non-terminal) cell at rest, for global heatmaps: (pos, vel) int32[N, 2]."""
    pos = env.track.free_cells
    return pos, np.zeros_like(pos)


def given_states(env: Racetrack, pos, vel) -> tuple[np.ndarray, np.ndarray]:
    """Arbitrary states (pseudo initial states carry velocities), checked against the env."""
    pos, vel = np.asarray(pos, np.int32).reshape(-1, 2), np.asarray(vel, np.int32).reshape(-1, 2)
    if pos.shape != vel.shape:
        raise ValueError(f"pos and vel disagree in shape: {pos.shape} vs {vel.shape}")
    env.check_states(pos, vel)
    return pos, vel


def rollout_sums(env, params, policy, pos, vel, key, runs: int, chunk: int = DEFAULT_CHUNK):
    """Traceable core of ``evaluate``: per-state sums over ``runs`` episodes each.

    A pool of ``chunk`` slots steps episodes together; a slot whose episode ends adds its
    results to its start state's sums and takes the next episode (episode e starts in
    state e // runs), so finished episodes cost nothing and the loop ends when the last
    episode does. Memory is the pool, about ``chunk`` x (120 bytes + the policy's
    activations) (1 MiB + activations at the default 2^13), plus 24 bytes per state.

    A standstill ends at once: at rest, a stationary policy that chooses the no-op stays in
    its state whatever the noise does (the noise replaces an action by the no-op), so the
    episode can only reach the step cap, earning nothing on the way when the step reward
    is 0 and standing still is not penalised. Such an episode is recorded as capped after ``max_steps`` steps, as stepping it
    out would record it, without the steps (early in training most greedy policies stand
    still at the start, and every run from there took ``max_steps`` steps).
    Returns dict of float32[N]: goal, crash, cap, ret, ret_sq, length; and ``invalid``, the
    number of steps whose action lay outside 0..8 (the environment would act on a clamped one:
    ``evaluate`` refuses such a policy).
    """
    n_states = pos.shape[0]
    total = n_states * runs
    slots = min(chunk, total)
    stationary = not is_timed(policy)  # a timed policy may leave a state it stood in
    costless = (params.step_reward == 0) & (not params.penalize_standing_still)  # standing earns nothing
    chex.assert_shape([pos, vel], (n_states, 2))

    def fresh(episode):
        """State, return and discount of the episodes ``episode`` (-1: an idle slot)."""
        start = jnp.clip(episode // runs, 0, n_states - 1)
        _, state = env.reset_to(pos[start], vel[start])
        return state.replace(done=episode < 0), jnp.zeros(slots), jnp.ones(slots)

    def cond(carry):
        return jnp.any(carry["episode"] >= 0)

    def body(carry):
        state, episode = carry["state"], carry["episode"]
        action = act(policy, env.get_obs(state), state.t)
        noisy = env.sample_noise(prng.fold_in(key, carry["t"]), params, (slots,))
        stands = stationary & costless & (action == NOOP_ACTION) & (state.vel == 0).all(-1)
        invalid = carry["invalid"] + jnp.sum(((action < 0) | (action >= N_ACTIONS)) & ~state.done)
        _, state, reward, _, _ = env.step_with_noise(state, action, noisy, params)
        stands = stands & (state.outcome == RUNNING)
        state = state.replace(
            t=jnp.where(stands, params.max_steps, state.t),
            outcome=jnp.where(stands, STEP_CAP, state.outcome),
            done=state.done | stands,
        )
        done = state.done
        ret = carry["ret"] + carry["discount"] * reward
        finished = (episode >= 0) & done
        results = (
            jnp.stack(
                [
                    state.outcome == GOAL_REACHED,
                    state.outcome == CRASHED,
                    state.outcome == STEP_CAP,
                    ret,
                    ret * ret,
                    state.t,
                ],
                -1,
            )
            * finished[:, None]
        )
        owner = jnp.clip(episode // runs, 0, n_states - 1)
        sums = carry["sums"] + jax.ops.segment_sum(results, owner, n_states)
        # refill finished slots with the next episodes, in slot order
        rank = jnp.cumsum(finished) - 1
        refill = carry["next"] + rank
        refill = jnp.where(refill < total, refill, -1)
        episode = jnp.where(finished, refill, episode)
        new_state, new_ret, new_discount = fresh(episode)
        pick = lambda new, old: jnp.where(finished.reshape((-1,) + (1,) * (old.ndim - 1)), new, old)
        return {
            "state": jax.tree.map(pick, new_state, state),
            "ret": pick(new_ret, ret),
            "discount": pick(new_discount, carry["discount"] * params.discount),
            "episode": episode,
            "next": carry["next"] + finished.sum(),
            "t": carry["t"] + 1,
            "sums": sums,
            "invalid": invalid,
        }

    episode = jnp.arange(slots)
    state, ret, discount = fresh(episode)
    carry = {
        "state": state,
        "ret": ret,
        "discount": discount,
        "episode": episode,
        "next": jnp.int32(slots),
        "t": jnp.int32(0),
        "sums": jnp.zeros((n_states, len(SUMS))),
        "invalid": jnp.int32(0),
    }
    out = jax.lax.while_loop(cond, body, carry)
    return {name: out["sums"][:, k] for k, name in enumerate(SUMS)} | {"invalid": out["invalid"]}


def summarize(sums, runs: int, half_width: float) -> EvalResult:
    mean = {k: v / runs for k, v in sums.items()}
    return EvalResult(
        grp=mean["goal"],
        mean_return=mean["ret"],
        return_var=jnp.maximum(mean["ret_sq"] - mean["ret"] ** 2, 0.0) * runs / max(runs - 1, 1),
        crash_prob=mean["crash"],
        cap_prob=mean["cap"],
        mean_length=mean["length"],
        runs=runs,
        half_width=half_width,
    )


@partial(jax.jit, static_argnames=("env", "runs", "chunk"))
def _evaluate_sums(env, params, policy, pos, vel, key, runs, chunk):
    return rollout_sums(env, params, policy, pos, vel, key, runs, chunk)


def evaluate(
    env: Racetrack,
    params: EnvParams,
    policy,
    pos,
    vel,
    key: jax.Array,
    eps: float = 0.05,
    kappa: float = 0.05,
    runs: int | None = None,
    metric: str = "grp",
    chunk: int = DEFAULT_CHUNK,
    batch: int | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> EvalResult:
    """Statistical evaluation of a deterministic ``policy`` from each (pos[i], vel[i]).

    ``runs`` defaults to ``sample_size(eps, kappa)`` for the metric (GRP: range 1;
    return: range goal - crash reward). Discounted return uses gamma = ``params.discount`` (0.99), the reward
    of step t weighted by gamma^t, as racetrackgym's evaluator does. The same key gives
    the same result; different keys give independent runs.

    ``batch``: evaluate the states ``batch`` at a time (one compiled call each, the last
    padded to the same shape), calling ``progress(states done, states)`` after each; the
    evaluation from every cell of a large map takes minutes, and this is how it reports.
    Batch b draws from ``fold_in(key, b)``, so a result depends on ``batch`` (None: one call,
    every state in it).
    """
    value_range = metric_range(metric, params)
    runs = sample_size(eps, kappa, value_range) if runs is None else int(runs)
    if runs < 1:
        raise ValueError(f"runs must be at least 1, got {runs}")
    if chunk < 1:
        raise ValueError(f"chunk must be at least 1, got {chunk}")
    if batch is not None and batch < 1:
        raise ValueError(f"batch must be at least 1, got {batch}")
    if is_stochastic(policy):
        raise ValueError(
            "DSMC's rollouts evaluate deterministic policies; dsmc.exact evaluates a SampledPolicy"
        )
    pos, vel = given_states(env, pos, vel)
    policy, n_states = as_policy(policy), pos.shape[0]
    if batch is None or batch >= n_states:
        sums = _evaluate_sums(env, params, policy, jnp.asarray(pos), jnp.asarray(vel), key, runs, chunk)
        _check_actions(int(sums.pop("invalid")))
        if progress is not None:
            progress(n_states, n_states)
    else:
        parts = []
        for b, first in enumerate(range(0, n_states, batch)):
            take = np.minimum(np.arange(first, first + batch), n_states - 1)  # the last padded
            part = _evaluate_sums(
                env, params, policy, jnp.asarray(pos[take]), jnp.asarray(vel[take]),
                jax.random.fold_in(key, b), runs, chunk,
            )  # fmt: skip
            _check_actions(int(part.pop("invalid")))
            parts.append({k: np.asarray(v)[: n_states - first] for k, v in part.items()})
            if progress is not None:
                progress(min(first + batch, n_states), n_states)
        sums = {k: jnp.asarray(np.concatenate([part[k] for part in parts])) for k in SUMS}
    return summarize(sums, runs, float(hoeffding_half_width(runs, kappa, value_range)))
