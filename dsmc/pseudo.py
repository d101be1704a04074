"""Pseudo initial states (thesis sections 5.2-5.4, Algorithms 8-11): candidate collection
in fixed-size tables, the four selection strategies and the four distance limits.

Candidates live in per-state tables over the track's reachable state space (``dsmc.exact``):
a count (random, crash) and the best qualification seen (value, novelty) per state. This
is exact for the thesis's algorithms wherever a state's duplicates cannot matter: sorted
by qualification, a state's later copies are rejected by every distance limit, so only its
best copy counts; the crash strategy's random group member is drawn in proportion to the
states' counts, as a draw from the candidate list is. The random strategy's walk (each
candidate, in random order, kept with probability 1/2 while the limit allows) is drawn
from the counts at selection time: a state with k candidates joins the walk at the first
of Binomial(k, 1/2) kept copies, i.e. at time 1 - U^(1/h) for h kept copies, and the walk
visits states in that order, so the selected set has the thesis's distribution. Ties in
qualification are broken by the lower state index (by the cell index for crash groups),
where the thesis leaves the order of its list open.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from agents.rnd import RND, RNDState
from dsmc.stages import StageConfig
from racetrack_jax import CRASHED, is_terminal, outcome_reward

NEG = -jnp.inf


@struct.dataclass
class StageState:
    """The ESR state of one seed, threaded through the training scan as a pytree."""

    count: jax.Array  # int32[S]: candidates per state (random, crash)
    qual: jax.Array  # float32[S]: best qualification per state (value, novelty); -inf if none
    ring: jax.Array  # int32[n]: the episode's last n states (crash)
    ep_t: jax.Array  # int32: steps into the running episode
    key: jax.Array
    rnd: RNDState | None
    pseudo: jax.Array  # int32[B]: state indices of the current pseudo initial states, -1 empty
    pseudo_qual: jax.Array  # float32[B]
    e_pseudo: jax.Array  # float32[B]: E(J_P)
    archive: jax.Array  # int32[A]: every earlier pseudo set, -1 empty
    archive_qual: jax.Array  # float32[A]
    sets: jax.Array  # int32: pseudo sets selected so far
    e_orig: jax.Array  # float32[R_O]: E(J_O)
    psi: jax.Array  # float32
    considered_mark: jax.Array  # int32[H * W]: the learner's considered counts at the last U-stage


# --- selection under a distance limit -------------------------------------------------
def _first_valid(picks: jax.Array, size: int) -> jax.Array:
    """The first ``size`` entries of ``picks`` that are >= 0, padded with -1."""
    valid = picks >= 0
    slot = jnp.where(valid, jnp.cumsum(valid) - 1, size)
    return jnp.full(size + 1, -1, picks.dtype).at[slot].set(picks, mode="drop")[:size]


def _best_per_group(scores, group, n_groups):
    """(best score, lowest state index attaining it) per group; -inf / -1 for empty groups."""
    best = jax.ops.segment_max(scores, group, n_groups)
    state = jnp.arange(scores.shape[0])
    hit = jnp.isfinite(scores) & (scores == best[group])
    member = jax.ops.segment_min(jnp.where(hit, state, scores.shape[0]), group, n_groups)
    member = jnp.where(jnp.isfinite(best), member, -1)
    return jnp.where(jnp.isfinite(best), best, NEG), member


def _top(scores, members, k):
    """Members of the k best groups (descending, lower index first on ties), -1 if fewer."""
    k = min(k, scores.shape[0])
    best, order = jax.lax.top_k(scores, k)
    return jnp.where(jnp.isfinite(best), members[order], -1)


def select_states(scores, cells, features, limit: str, budget: int, shape: tuple[int, int]) -> jax.Array:
    """int32[budget] state indices (-1 padded) chosen by descending ``scores`` (-inf: no
    candidate) under a distance limit (section 5.4):
    ``single``: at most one per cell; ``regions2`` / ``regions3``: the best of each 2x2 / 3x3
    block of cells laid from the map's origin first, topped up under the single-cell limit;
    ``max``: greedy farthest point in ``features`` (x, y, vx, vy) from the best candidate."""
    height, width = shape
    n_cells = height * width
    cell_best, cell_member = _best_per_group(scores, cells, n_cells)
    if limit == "single":
        return _first_valid(_top(cell_best, cell_member, budget), budget)
    if limit in ("regions2", "regions3"):
        k = 2 if limit == "regions2" else 3
        rows, cols = jnp.arange(n_cells) // width, jnp.arange(n_cells) % width
        region = (rows // k) * ((width + k - 1) // k) + cols // k
        n_regions = ((height + k - 1) // k) * ((width + k - 1) // k)
        region_best, region_cell = _best_per_group(cell_best, region, n_regions)
        chosen_cells = _top(region_best, region_cell, budget)
        first = jnp.where(chosen_cells >= 0, cell_member[jnp.maximum(chosen_cells, 0)], -1)
        used = jnp.zeros(n_cells, bool).at[chosen_cells].set(chosen_cells >= 0, mode="drop")
        rest = _top(jnp.where(used, NEG, cell_best), cell_member, budget)
        return _first_valid(jnp.concatenate([first, rest]), budget)
    if limit == "max":
        candidate = jnp.isfinite(scores)
        start = jnp.argmax(jnp.where(candidate, scores, NEG))
        dist = jnp.sqrt(((features - features[start]) ** 2).sum(-1))
        dist = jnp.where(candidate, dist, NEG).at[start].set(NEG)

        def pick(carry, _):
            dist = carry
            nxt = jnp.argmax(dist)
            ok = jnp.isfinite(dist[nxt])
            new = jnp.sqrt(((features - features[nxt]) ** 2).sum(-1))
            dist = jnp.where(ok, jnp.minimum(dist, new).at[nxt].set(NEG), dist)
            return dist, jnp.where(ok, nxt, -1)

        _, rest = jax.lax.scan(pick, dist, None, length=budget - 1)
        first = jnp.where(candidate.any(), start, -1)
        return jnp.concatenate([first[None], rest]).astype(jnp.int32)
    raise ValueError(f"unknown distance limit {limit!r}")


def crash_scores(count, cells, n_cells, key):
    """Crash strategy (Algorithm 9): groups are cells, scored by their size; one random
    member per group, drawn in proportion to the states' candidate counts."""
    size = jax.ops.segment_sum(count, cells, n_cells)
    gumbel = jax.random.gumbel(key, count.shape)
    pick = jnp.where(count > 0, jnp.log(jnp.maximum(count, 1)) + gumbel, NEG)
    _, member = _best_per_group(pick, cells, n_cells)
    # one member per non-empty group, scored by the group's size; ties: lower cell first
    tie = 1.0 - (jnp.arange(n_cells) + 1.0) / (n_cells + 1.0)
    score = jnp.full(count.shape, NEG).at[member].set(size + tie, mode="drop")
    return jnp.where(count > 0, score, NEG)


def random_scores(count, key, candidates: str = "set"):
    """Random strategy (Algorithm 8): minus the time a state first enters the walk over C
    in random order, each entry kept with probability 1/2. ``set``: a state with a
    candidate entry is in C once (one coin); ``multiset``: once per entry, so it enters at
    the first of its Binomial(count, 1/2) kept entries."""
    k_keep, k_time = jax.random.split(key)
    entries = (
        count.astype(jnp.float32) if candidates == "multiset" else jnp.minimum(count, 1).astype(jnp.float32)
    )
    kept = jax.random.binomial(k_keep, entries, 0.5)
    u = jax.random.uniform(k_time, count.shape, minval=1e-12)
    time = 1 - u ** (1 / jnp.maximum(kept, 1))
    return jnp.where(kept > 0, -time, NEG)


class PseudoStates:
    """Candidate collection (the loop's hook), selection and the archive for one config."""

    def __init__(self, env, env_params, space, config: StageConfig, budget: int, n_sets: int, original):
        self.env, self.env_params, self.space, self.config = env, env_params, space, config
        self.budget, self.n_sets = budget, n_sets
        self.original = jnp.asarray(original)  # bool[S]: the original initial states
        self.cells = jnp.asarray(env.track.cell_index(space.pos), jnp.int32)
        self.features = jnp.asarray(jnp.concatenate([space.pos, space.vel], -1), jnp.float32)
        self.rnd = RND(env) if config.strategy == "novelty" else None
        self.uniforms = 1 if config.strategy == "random" else 0  # the random strategy's coin

    def init(self, key: jax.Array, n_orig: int) -> StageState:
        k_rnd, key = jax.random.split(key)
        size = self.space.size
        return StageState(
            count=jnp.zeros(size, jnp.int32),
            qual=jnp.full(size, NEG),
            ring=jnp.zeros(self.config.crash_n, jnp.int32),
            ep_t=jnp.int32(0),
            key=key,
            rnd=None if self.rnd is None else self.rnd.init(k_rnd),
            pseudo=jnp.full(self.budget, -1, jnp.int32),
            pseudo_qual=jnp.zeros(self.budget),
            e_pseudo=jnp.zeros(self.budget),
            archive=jnp.full(self.budget * self.n_sets, -1, jnp.int32),
            archive_qual=jnp.full(self.budget * self.n_sets, NEG),
            sets=jnp.int32(0),
            e_orig=jnp.zeros(n_orig),
            psi=jnp.float32(0.0),
            considered_mark=jnp.zeros(self.env.track.grid.size, jnp.int32),
        )

    # --- selectCandidate (called on every transition) ---------------------------------
    def observe(self, hs: StageState, learner, lstate, item, info, region, active, u) -> StageState:
        strategy = self.config.strategy
        if strategy is None:
            return hs
        state = self.space.index(item.pos, item.vel)
        fresh = active & (state >= 0) & ~self.original[jnp.maximum(state, 0)]
        state = jnp.maximum(state, 0)
        if strategy == "random":
            keep = fresh & (u[0] < 0.5)
            return hs.replace(count=hs.count.at[state].add(keep.astype(jnp.int32)))
        if strategy == "crash":
            n = self.config.crash_n
            ring = hs.ring.at[hs.ep_t % n].set(state)
            back = jnp.where(hs.ep_t + 1 >= n, ring[(hs.ep_t + 1) % n], ring[0])  # s_{t+1-n}, or s_0
            crashed = active & (item.outcome == CRASHED) & ~self.original[back]
            ended = item.outcome != 0
            return hs.replace(
                count=hs.count.at[back].add(crashed.astype(jnp.int32)),
                ring=jnp.where(active, ring, hs.ring),
                ep_t=jnp.where(active, jnp.where(ended, 0, hs.ep_t + 1), hs.ep_t),
            )
        obs = self.env.observation(item.pos, item.vel)
        if strategy == "value":
            next_obs = self.env.observation(item.next_pos, item.next_vel)
            terminal = is_terminal(item.outcome)
            reward = outcome_reward(item.outcome, self.env_params)
            next_value = jnp.where(terminal, reward, learner.value(lstate, next_obs))
            quality = info["value"] - next_value  # drop(s_t, s_t+1) = V(s_t) - V(s_t+1)
            return hs.replace(qual=hs.qual.at[state].max(jnp.where(fresh, quality, NEG)))
        novelty = self.rnd.novelty(hs.rnd, obs)
        rnd = self.rnd.train(hs.rnd, obs, active.astype(jnp.float32))
        return hs.replace(qual=hs.qual.at[state].max(jnp.where(fresh, novelty, NEG)), rnd=rnd)

    # --- selectPseudos (every U episodes) ----------------------------------------------
    def scores(self, hs: StageState, key: jax.Array) -> jax.Array:
        strategy = self.config.strategy
        if strategy == "random":
            return random_scores(hs.count, key, self.config.candidates)
        if strategy == "crash":
            return crash_scores(hs.count, self.cells, self.env.track.grid.size, key)
        return hs.qual

    def select(self, hs: StageState) -> StageState:
        """P_{j+1} from the candidates, topped up from earlier sets, archived; C cleared."""
        key, sub = jax.random.split(hs.key)
        scores = self.scores(hs, sub)
        picked = select_states(
            scores, self.cells, self.features, self.config.limit, self.budget, self.env.track.shape
        )
        quality = jnp.where(picked >= 0, scores[jnp.maximum(picked, 0)], NEG)
        # top up with the most qualified pseudo states of earlier sets (Algorithm 7 line 27)
        size = self.space.size
        slot_of = lambda states: jnp.where(states >= 0, states, size)  # -1 -> dropped
        archived = jnp.full(size, NEG).at[slot_of(hs.archive)].max(hs.archive_qual, mode="drop")
        qual_of = archived.at[slot_of(picked)].set(quality, mode="drop")
        best, states = jax.lax.top_k(archived.at[slot_of(picked)].set(NEG, mode="drop"), self.budget)
        merged = _first_valid(
            jnp.concatenate([picked, jnp.where(jnp.isfinite(best), states, -1)]), self.budget
        )
        # archive the new set (its own picks) in the next slot
        slot = (hs.sets % self.n_sets) * self.budget
        archive = jax.lax.dynamic_update_slice(hs.archive, picked, (slot,))
        archive_qual = jax.lax.dynamic_update_slice(hs.archive_qual, quality, (slot,))
        return hs.replace(
            key=key,
            pseudo=merged,
            pseudo_qual=jnp.where(merged >= 0, qual_of[jnp.maximum(merged, 0)], 0.0),
            archive=archive,
            archive_qual=archive_qual,
            sets=hs.sets + 1,
            count=jnp.zeros_like(hs.count),
            qual=jnp.full_like(hs.qual, NEG),
        )


# --- the frontier: how close to the goal the pseudo states and the training come --------
FRONTIER_QUANTILES = (0.0, 0.1, 0.5)  # min, 10th percentile, median


def distance_quantiles(weight: jax.Array, distance: np.ndarray) -> jax.Array:
    """float32[3]: the weighted min, 10th percentile and median of the per-cell path
    distance to the goal (``Track.goal_distance``, flat) under per-cell weights int[H*W];
    NaN where every weight is 0 (cells without a path count as unweighted)."""
    order = np.argsort(distance, kind="stable")
    reachable = distance[order] >= 0
    w = jnp.where(reachable, weight[order], 0).astype(jnp.float32)
    cumulative = jnp.cumsum(w)
    total = cumulative[-1]
    at = [jnp.searchsorted(cumulative, jnp.maximum(q * total, 0.5), side="left") for q in FRONTIER_QUANTILES]
    found = jnp.asarray(distance[order], jnp.float32)[jnp.minimum(jnp.stack(at), len(order) - 1)]
    return jnp.where(total > 0, found, jnp.nan)
