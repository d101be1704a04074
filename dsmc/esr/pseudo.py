"""Pseudo initial states (thesis sections 5.2-5.4, Algorithms 8-11): candidate collection
in fixed-size tables, one object per selection strategy, and the four distance limits.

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
from racetrack_jax import CRASHED, is_terminal, transition_reward

NEG = -jnp.inf
LIMITS = ("single", "regions2", "regions3", "max")  # the distance limits (section 5.4)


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
    # the Gumbel-max draw: argmax of log(count) + Gumbel noise picks a state of the group
    # with probability count / group size, all groups at once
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


# --- the four strategies: candidate step (selectCandidate) and selection scores ----------
@struct.dataclass
class Candidates:
    """C of one seed as per-state tables (fields a strategy does not use stay empty)."""

    count: jax.Array  # int32[N]: candidate entries per state (random, crash)
    qual: jax.Array  # float32[N]: best qualification per state (value, novelty); -inf if none
    ring: jax.Array  # int32[n]: the episode's last n states (crash)
    ep_t: jax.Array  # int32: steps into the running episode (crash)
    rnd: RNDState | None  # the novelty network (novelty)


class Strategy:
    """One pseudo-state strategy: ``observe(c, step, state, fresh)`` adds the candidate of
    one observed step (``agents.loop.ObservedStep``; ``state``: its state index, ``fresh``:
    whether it may be a candidate, i.e. the seed moved and the state is no original) to C;
    ``scores(c, key, policy)`` ranks C's states for the distance-limited selection (higher
    first, -inf: not in C; ``policy``: the learner's current greedy policy, which only the
    frontier strategy reads). ``uniforms``: uniforms per step that ``observe`` needs."""

    uniforms = 0

    def __init__(self, ctx):
        self.ctx = ctx  # a dsmc.esr.hooks.StageContext

    def init(self, key) -> Candidates:
        size = self.ctx.space.size
        return Candidates(
            count=jnp.zeros(size, jnp.int32),
            qual=jnp.full(size, NEG),
            ring=jnp.zeros(self.ctx.config.crash_n, jnp.int32),
            ep_t=jnp.int32(0),
            rnd=None,
        )

    def clear(self, c: Candidates) -> Candidates:
        return c.replace(count=jnp.zeros_like(c.count), qual=jnp.full_like(c.qual, NEG))


class RandomStrategy(Strategy):
    """Algorithm 8: each visited state enters C with probability 1/2 (one coin per step);
    the selection walks C in random order (``random_scores``)."""

    uniforms = 1

    def observe(self, c, step, state, fresh):
        keep = fresh & (step.u[0] < 0.5)
        return c.replace(count=c.count.at[state].add(keep.astype(jnp.int32)))

    def scores(self, c, key, policy):
        return random_scores(c.count, key, self.ctx.config.candidates)


class CrashStrategy(Strategy):
    """Algorithm 9: a crash adds the state n steps before it (s_0 if the episode is
    shorter); groups are cells scored by their size (``crash_scores``). With ``candidates
    = "set"`` (the default) C is a set, as for every strategy (Algorithm 7 line 1): a group's
    size is the number of distinct states in it that preceded a crash, and its random
    member is drawn uniformly among them; ``multiset`` counts every crash."""

    def observe(self, c, step, state, fresh):
        n, original, item, active = self.ctx.config.crash_n, self.ctx.original, step.item, step.active
        ring = c.ring.at[c.ep_t % n].set(state)
        back = jnp.where(c.ep_t + 1 >= n, ring[(c.ep_t + 1) % n], ring[0])  # s_{t+1-n}, or s_0
        crashed = active & (item.outcome == CRASHED) & ~original[back]
        ended = item.outcome != 0
        return c.replace(
            count=c.count.at[back].add(crashed.astype(jnp.int32)),
            ring=jnp.where(active, ring, c.ring),
            ep_t=jnp.where(active, jnp.where(ended, 0, c.ep_t + 1), c.ep_t),
        )

    def scores(self, c, key, policy):
        ctx = self.ctx
        count = c.count if ctx.config.candidates == "multiset" else jnp.minimum(c.count, 1)
        return crash_scores(count, ctx.cells, ctx.env.track.grid.size, key)


class ValueStrategy(Strategy):
    """Algorithm 10: a state's qualification is its value drop V(s_t) - V(s_t+1), the best
    copy kept per state, V = max_a Q (DQN) or the critic (PPO). Where s_t+1 is terminal
    (by the learner's own rule: ``cap_terminal`` decides the step cap) it has no value to
    estimate, and V(s_t+1) is taken as the reward the step earned: the drop is then
    V(s_t) - r, which is high for a crash (-20) and low for the goal (100), as the text
    wants of it ("a significant drop ... indicates that the agent became unlikely to reach a
    goal state"); a terminal value of 0 would rank a goal step among the largest drops."""

    def observe(self, c, step, state, fresh):
        env, params, learner, item = self.ctx.env, self.ctx.env_params, self.ctx.learner, step.item
        next_obs = env.observation(item.next_pos, item.next_vel)
        reward = transition_reward(item.outcome, item.vel, item.next_vel, params)
        terminal = is_terminal(item.outcome, learner.config.cap_terminal)
        next_value = jnp.where(terminal, reward, learner.value(step.learner_state, next_obs))
        quality = step.info["value"] - next_value
        return c.replace(qual=c.qual.at[state].max(jnp.where(fresh, quality, NEG)))

    def scores(self, c, key, policy):
        return c.qual


class NoveltyStrategy(Strategy):
    """Algorithm 11: a state's qualification is its RND novelty; the RND predictor trains
    on every visited state."""

    def __init__(self, ctx):
        super().__init__(ctx)
        self.rnd = RND(ctx.env)

    def init(self, key):
        return super().init(key).replace(rnd=self.rnd.init(key))

    def observe(self, c, step, state, fresh):
        obs = self.ctx.env.observation(step.item.pos, step.item.vel)
        novelty = self.rnd.novelty(c.rnd, obs)
        rnd = self.rnd.train(c.rnd, obs, step.active.astype(jnp.float32))
        return c.replace(qual=c.qual.at[state].max(jnp.where(fresh, novelty, NEG)), rnd=rnd)

    def scores(self, c, key, policy):
        return c.qual


FRONTIER_POOL = 4  # candidates evaluated per pseudo state to select


class FrontierStrategy(RandomStrategy):
    """The project's strategy (issue 34, not the thesis's): pseudo states at the frontier
    of competence, where reverse-curriculum methods put their starts (Florensa et al. 2017:
    starts the policy succeeds from neither always nor never). C is the random strategy's
    (each visited state kept with probability 1/2); at selection, a uniformly random pool
    of ``FRONTIER_POOL`` x B of C's states (each state once) is evaluated with the stage's
    own engine (E(J_s) under the current greedy policy) and scored E (1 - E): highest at
    1/2, 0 where the policy surely reaches the goal from s or surely does not. Ties (many
    states at 0 early on) go in the pool's random order, so with no state at the frontier
    the selection is a uniform draw from C. The pool's evaluation costs FRONTIER_POOL times
    a pseudo set's evaluation, once per U-stage."""

    def __init__(self, ctx):
        super().__init__(ctx)
        self.pool = min(FRONTIER_POOL * ctx.budget, ctx.space.size)

    def scores(self, c, key, policy):
        k_walk, k_eval = jax.random.split(key)
        order = jnp.where(c.count > 0, jax.random.uniform(k_walk, c.count.shape), NEG)
        rank, pool = jax.lax.top_k(order, self.pool)  # a uniform draw of C's states
        e = self.ctx.evaluator(policy, pool, k_eval)
        score = e * (1 - e) + 1e-4 * rank  # the draw's order breaks ties
        return jnp.full(c.count.shape, NEG).at[pool].set(jnp.where(jnp.isfinite(rank), score, NEG))


STRATEGY_CLASSES = {  # the registry: a strategy is a Strategy subclass and its entry here
    "random": RandomStrategy,
    "crash": CrashStrategy,
    "value": ValueStrategy,
    "novelty": NoveltyStrategy,
    "frontier": FrontierStrategy,
}


@struct.dataclass
class PseudoSet:
    """The current pseudo initial states P of one seed and the archive of earlier sets."""

    states: jax.Array  # int32[B]: state indices, -1 empty
    qual: jax.Array  # float32[B]
    e: jax.Array  # float32[B]: E(J_P)
    archive: jax.Array  # int32[A]: every earlier set's own picks, -1 empty
    archive_qual: jax.Array  # float32[A]
    sets: jax.Array  # int32: sets selected so far

    @property
    def valid(self):
        return self.states >= 0


class PseudoStates:
    """Candidate collection (the loop's observer) and selectPseudos (Algorithm 7 lines
    24-28) for one configuration, under a distance limit."""

    def __init__(self, ctx, budget: int, n_sets: int):
        self.ctx, self.budget, self.n_sets = ctx, budget, n_sets
        self.strategy = STRATEGY_CLASSES[ctx.config.strategy](ctx)
        self.uniforms = self.strategy.uniforms

    def init_set(self) -> PseudoSet:
        archive = self.budget * self.n_sets
        return PseudoSet(
            states=jnp.full(self.budget, -1, jnp.int32),
            qual=jnp.zeros(self.budget),
            e=jnp.zeros(self.budget),
            archive=jnp.full(archive, -1, jnp.int32),
            archive_qual=jnp.full(archive, NEG),
            sets=jnp.int32(0),
        )

    def observe(self, c: Candidates, step) -> Candidates:
        """selectCandidate: the observed step's state (``agents.loop.ObservedStep``), if it
        is no original initial state."""
        state = self.ctx.space.index(step.item.pos, step.item.vel)
        fresh = step.active & (state >= 0) & ~self.ctx.original[jnp.maximum(state, 0)]
        return self.strategy.observe(c, step, jnp.maximum(state, 0), fresh)

    def select(self, c: Candidates, p: PseudoSet, key, policy) -> tuple[Candidates, PseudoSet]:
        """P_{j+1} from the candidates, topped up from earlier sets, archived; C cleared
        (``policy``: the learner's greedy policy now, for the strategies that read it).

        The top-up (Algorithm 7 line 27: "add the B - |P_{j+1}| most qualified s in P_j,
        ..., P_0") takes the most qualified earlier states that are not in P_{j+1}, with no
        distance limit: the text puts none on it, and its example (Figure 5.2) tops up a
        set that the limit left short. So a topped-up state may share a cell with a new
        pick under the single-cell limit."""
        ctx = self.ctx
        scores = self.strategy.scores(c, key, policy)
        picked = select_states(
            scores, ctx.cells, ctx.features, ctx.config.limit, self.budget, ctx.env.track.shape
        )
        quality = jnp.where(picked >= 0, scores[jnp.maximum(picked, 0)], NEG)
        # top up with the most qualified pseudo states of earlier sets (Algorithm 7 line 27)
        size = ctx.space.size
        slot_of = lambda states: jnp.where(states >= 0, states, size)  # -1 -> dropped
        archived = jnp.full(size, NEG).at[slot_of(p.archive)].max(p.archive_qual, mode="drop")
        qual_of = archived.at[slot_of(picked)].set(quality, mode="drop")
        best, states = jax.lax.top_k(archived.at[slot_of(picked)].set(NEG, mode="drop"), self.budget)
        merged = _first_valid(
            jnp.concatenate([picked, jnp.where(jnp.isfinite(best), states, -1)]), self.budget
        )
        # archive the new set (its own picks) in the next slot
        slot = (p.sets % self.n_sets) * self.budget
        p = p.replace(
            states=merged,
            qual=jnp.where(merged >= 0, qual_of[jnp.maximum(merged, 0)], 0.0),
            archive=jax.lax.dynamic_update_slice(p.archive, picked, (slot,)),
            archive_qual=jax.lax.dynamic_update_slice(p.archive_qual, quality, (slot,)),
            sets=p.sets + 1,
        )
        return self.strategy.clear(c), p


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
