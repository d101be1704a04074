"""The run driver: one training run, plain or with DSMC stages, planned as calls that end
at snapshot boundaries (and at W and the selection points), stepped by jitted calls of the
seed-vmapped loop (``agents.loop``), handed out one call at a time once every seed has
finished it (``Run.calls`` / ``Run.run``). ``dsmc.esr.whole_run`` runs a config whole.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Iterator

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

import dsmc
from agents import loop
from agents.starts import uniform_starts
from dsmc.esr.config import RunConfig
from dsmc.esr.hooks import ESRHooks
from racetrack_jax import Racetrack, load_track

# Seeds done with the run leave the batch once they would otherwise sit in it for this many
# seed-steps (their number x the steps the slowest seed still training has to go): at DQN's
# cost per seed-step about one compilation of the loop, which leaving pays (docs/measurements.md).
LEAVE_AFTER_STEPS = 100_000


@dataclasses.dataclass(frozen=True)
class Call:
    """One planned call: episodes (start, end]; ``snapshot``: whether its parameters are a
    policy snapshot of the run."""

    start: int
    end: int
    snapshot: bool


@dataclasses.dataclass(frozen=True)
class CallResult:
    """What one planned call hands out, every seed stacked in seed order: ``records``
    (per block [blocks, S, L]: discounted_return, length, outcome, region; e_orig
    [blocks, S, R_O] and psi [blocks, S] in staged runs, NaN in pre-training; per seed [S]:
    loss, q_abs_max, params_finite), ``selections`` ([n, S, ...] for the n U-stages in the
    call: ``dsmc.esr.hooks.Selections``' fields; ``episode`` [n]), ``params`` (the snapshot:
    the policy's parameter leaves [S, ...]), and the work since the last call was handed
    out: ``useful_steps`` (environment steps the seeds took) and ``computed_steps`` (seed
    slots the jitted calls computed)."""

    records: dict
    selections: dict
    params: list
    useful_steps: int
    computed_steps: int

    @property
    def useful_fraction(self) -> float:
        return self.useful_steps / max(self.computed_steps, 1)


@struct.dataclass
class SeedCall:
    """One seed's results of one planned call (numpy), kept until every seed has it."""

    records: dict  # per block [blocks, L] of loop.RECORDS; per call: loss, q_abs_max, params_finite
    params: list  # the policy's parameter leaves
    selections: dict  # [n, ...] per Selections field ({} without restarts)
    selection_episode: np.ndarray  # int64[n]


@dataclasses.dataclass
class RunState:
    """A run between jitted calls: every seed's loop state (``loop``, one row each, seed
    ``rows[i]``; a seed done with the run stays in the batch without moving, so that the
    batch keeps its shape and its compiled program), the final state of the seeds that are
    done, where each seed is in the plan, the results of calls some seeds have not
    finished yet, and the work counters."""

    loop: loop.LoopState
    rows: list[int]
    done: dict[int, loop.LoopState]
    position: dict[int, int]  # seed -> index of the planned call it is in
    pending: dict[int, dict[int, SeedCall]]  # call -> seed -> its results
    emitted: int = 0  # calls handed out
    useful: int = 0  # seed-steps taken since the last call was handed out
    computed: int = 0  # seed slots computed since then


@struct.dataclass
class Checkpoint:
    """A RunState as one pytree (what a run folder saves and loads generically): every
    seed's loop state in seed order, and the bookkeeping as arrays and typed results."""

    seeds: loop.LoopState
    seed_ids: np.ndarray  # int64[S]
    position: np.ndarray  # int64[S]
    pending: tuple  # ((call, seed, SeedCall), ...)
    work: np.ndarray  # int64[3]: emitted, useful, computed


def _take(tree, index):
    return jax.tree.map(lambda x: x[np.asarray(index)], tree)


def _stack(rows: list):
    return jax.tree.map(lambda *xs: jnp.concatenate(xs), *rows)


class Run:
    """Builds the environment, learner, ESR hooks and jitted calls of a RunConfig, and
    drives them."""

    def __init__(self, config: RunConfig):
        self.config = cfg = config
        self.env = Racetrack(load_track(cfg.map))
        self.env_params = cfg.env_params
        self.learner = cfg.build_learner(self.env, self.env_params)
        self.staged = cfg.stage.staged
        self.hooks = ESRHooks(cfg, self.env, self.env_params, self.learner) if self.staged else None
        track = self.env.track
        self.original_pos = cfg.original_cells(track)
        self.n_orig = len(self.original_pos)
        self.block = cfg.stage.block
        self.restarts = self.staged and cfg.stage.restarts
        self.schedule = cfg.schedule
        self.spec = loop.Spec(
            env=self.env,
            params=self.env_params,
            learner=self.learner,
            observer=None if self.hooks is None else self.hooks.observer,
            block=self.block if self.staged else None,
            episodes=cfg.episodes,
            progress=None if self.hooks is None else self.hooks.progress,
        )
        on_boundary = None if self.hooks is None else self.hooks.on_boundary
        # the loop state is donated: replay buffers are updated in place, never copied per call
        self._advance = jax.jit(functools.partial(loop.advance, self.spec, on_boundary), donate_argnums=0)
        self._reset_metrics = jax.jit(self._reset_metrics_impl, donate_argnums=0)
        # every seed's diagnostics and policy parameters: the replay is not read, not copied
        self._snapshot = jax.jit(
            jax.vmap(lambda ls: (self.learner.diagnostics(ls), self.learner.policy(ls).params))
        )

    @functools.cached_property
    def space(self) -> dsmc.StateSpace:
        """The run's exact state space: a staged run's is its hooks' (ESR's tables live on
        it); a plain run builds it when asked."""
        return (
            self.hooks.space
            if self.hooks is not None
            else dsmc.state_space(self.env, self.env_params.collision)
        )

    # --- the plan ------------------------------------------------------------------------
    def plan(self) -> list[Call]:
        """The run as planned calls: they end at the snapshot boundaries and, in staged runs,
        at W and at every selection point W + jU. A staged run's other calls are no
        snapshots, so that every method of a grid picks its best policy from as many
        snapshots as the others."""
        cfg = self.config
        ends = self.schedule.call_ends(cfg.snapshot_every)
        return [
            Call(start, end, end % cfg.snapshot_every == 0 or end == cfg.episodes)
            for start, end in zip([0, *ends[:-1]], ends, strict=True)
        ]

    # --- state ---------------------------------------------------------------------------
    def init(self, key: jax.Array, seeds=None) -> RunState:
        """A fresh run of ``seeds`` (default: 0 .. seeds-1; seed i uses fold_in(key,
        first_seed + i), so that a run with ``first_seed = 3`` trains what seeds 3.. of a
        larger run would: seed batches of one experiment run apart and add up)."""
        seeds = list(range(self.config.seeds)) if seeds is None else list(seeds)
        if (
            not seeds
            or len(set(seeds)) != len(seeds)
            or not all(isinstance(s, int | np.integer) and s >= 0 for s in seeds)
        ):
            raise ValueError(f"seeds must be distinct whole numbers >= 0, at least one, got {seeds!r}")
        starts = self.hooks.initial_starts() if self.staged else uniform_starts(self.original_pos)
        esr_init = self.hooks.init if self.staged else None
        keyed = [self.config.first_seed + s for s in seeds]
        state = loop.init_state(self.spec, key, keyed, starts, esr_init)
        if self.staged and self.config.stage.W == 0:  # the stage point at e = 0, before training
            state = jax.vmap(self._stage_point_before_training)(state)
        if self.config.shard_seeds:
            state = loop.shard_seeds(state, len(seeds))
        return RunState(loop=state, rows=seeds, done={}, position=dict.fromkeys(seeds, 0), pending={})

    def _stage_point_before_training(self, s: loop.LoopState) -> loop.LoopState:
        esr, starts, key, episode = loop.after_boundary(self.spec, self.hooks.on_boundary, s)
        return s.replace(hook_state=esr, starts=starts, key=key, episode=episode)

    def all_seeds(self, state: RunState) -> loop.LoopState:
        """Every seed's loop state, in seed order (the done ones and any still training)."""
        rows = {seed: _take(state.loop, [i]) for i, seed in enumerate(state.rows) if seed not in state.done}
        rows |= state.done
        return _stack([rows[s] for s in sorted(rows)])

    def checkpoint(self, state: RunState) -> Checkpoint:
        """``state`` as one pytree: what ``resume`` takes back."""
        seeds = sorted(state.position)
        pending = tuple(
            (c, s, r) for c, per_seed in sorted(state.pending.items()) for s, r in sorted(per_seed.items())
        )
        return Checkpoint(
            seeds=self.all_seeds(state),
            seed_ids=np.array(seeds, np.int64),
            position=np.array([state.position[s] for s in seeds], np.int64),
            pending=pending,
            work=np.array([state.emitted, state.useful, state.computed], np.int64),
        )

    def resume(self, ckpt: Checkpoint) -> RunState:
        """The RunState of a ``checkpoint``."""
        seeds = [int(s) for s in ckpt.seed_ids]
        position = dict(zip(seeds, (int(p) for p in ckpt.position), strict=True))
        pending: dict[int, dict[int, SeedCall]] = {}
        for call, seed, result in ckpt.pending:
            pending.setdefault(int(call), {})[int(seed)] = result
        n_calls = len(self.plan())
        emitted, useful, computed = (int(x) for x in ckpt.work)
        state = ckpt.seeds
        if self.config.shard_seeds:
            state = loop.shard_seeds(state, len(seeds))
        return RunState(
            loop=state,
            rows=seeds,
            done={s: _take(ckpt.seeds, [i]) for i, s in enumerate(seeds) if position[s] == n_calls},
            position=position,
            pending=pending,
            emitted=emitted,
            useful=useful,
            computed=computed,
        )

    # --- the driver ----------------------------------------------------------------------
    def calls(self, state: RunState) -> Iterator[tuple[int, CallResult]]:
        """The run from ``state`` on, one planned call at a time: yields (index, result)
        once every seed has finished the call; ``state`` is updated in place (checkpoint it
        in the consumer). Seeds never wait: each jitted call steps until some seed reaches
        the end of its current planned call; that seed's results are kept and it goes on;
        a seed done with the run stays in the batch without moving (one program for the
        whole run, where a smaller batch would compile another) until it would sit there
        for ``LEAVE_AFTER_STEPS`` seed-steps or more: then it leaves the batch
        (``_leave_batch``), which pays for one compilation."""
        plan = self.plan()
        while state.emitted < len(plan):
            if all(state.position[s] > state.emitted for s in state.position):
                result = self._gather(state.pending.pop(state.emitted), state.useful, state.computed)
                state.emitted += 1
                state.useful = state.computed = 0
                yield state.emitted - 1, result
                continue
            self._leave_batch(state, plan)
            self._step(state, plan)

    def _leave_batch(self, state: RunState, plan: list[Call]) -> None:
        """Drop the rows of seeds done with the run from the batch when they would otherwise
        sit there for ``LEAVE_AFTER_STEPS`` seed-steps or more: their number times the steps
        the slowest seed still training has to go (its episodes to go at its mean episode
        length so far). A seed's episodes can run several times as long as another's (a
        policy that waits at the step cap against one that crashes at once: PPO on
        river-deadend, DQN at noise 0), so the seeds drift apart in episodes. The decision
        depends on the run's state only, so a resumed run (whose checkpoint holds every
        seed) leaves the same way."""
        done = [i for i, seed in enumerate(state.rows) if state.position[seed] == len(plan)]
        if not done or len(done) == len(state.rows):
            return
        episodes, steps = np.asarray(state.loop.episodes), np.asarray(state.loop.steps)
        keep = [i for i in range(len(state.rows)) if i not in done]
        to_go = max(
            (plan[-1].end - int(episodes[i])) * int(steps[i]) / max(int(episodes[i]), 1) for i in keep
        )
        if len(done) * to_go < LEAVE_AFTER_STEPS:
            return
        state.loop = _take(state.loop, keep)
        if self.config.shard_seeds:
            state.loop = loop.shard_seeds(state.loop, len(keep))
        state.rows = [state.rows[i] for i in keep]

    def run(self, state: RunState, on_call: Callable | None = None) -> RunState:
        """The whole run from ``state``: ``on_call(index, result, state)`` after each call."""
        for index, result in self.calls(state):
            if on_call is not None:
                on_call(index, result, state)
        return state

    def _step(self, state: RunState, plan: list[Call]) -> None:
        """One jitted call over the seeds still training (a seed done with the run has its
        own episode count as its target: it does not move), and the bookkeeping after it."""
        parked = np.array([state.position[s] == len(plan) for s in state.rows])
        target = np.array([plan[min(state.position[s], len(plan) - 1)].end for s in state.rows], np.int32)
        steps_before = int(np.asarray(state.loop.steps).sum())
        state.loop, chunks = self._advance(state.loop, jnp.asarray(target))
        episodes = np.asarray(state.loop.episodes)
        state.useful += int(np.asarray(state.loop.steps).sum()) - steps_before
        state.computed += int(chunks) * self.learner.update_every * len(state.rows)
        finished_call = (episodes >= target) & ~parked
        snapshot = self._snapshot(state.loop.learner) if finished_call.any() else None
        for i in np.flatnonzero(finished_call):
            seed, call = state.rows[i], state.position[state.rows[i]]
            state.pending.setdefault(call, {})[seed] = self._seed_results(state.loop, i, plan[call], snapshot)
            state.position[seed] = call + 1
        state.loop = self._reset_metrics(state.loop, jnp.asarray(finished_call))
        for i in np.flatnonzero(finished_call):  # its final state, before the others go on
            if state.position[state.rows[i]] == len(plan):
                state.done[state.rows[i]] = _take(state.loop, [i])

    def _reset_metrics_impl(self, s: loop.LoopState, mask: jax.Array) -> loop.LoopState:
        def one(learner_state, m):
            # the metrics only: not a select over the replay
            fresh = self.learner.reset_metrics(learner_state).metrics
            return learner_state.replace(
                metrics=jax.tree.map(lambda a, b: jnp.where(m, a, b), fresh, learner_state.metrics)
            )

        return s.replace(learner=jax.vmap(one)(s.learner, mask))

    def _seed_results(self, s: loop.LoopState, i: int, call: Call, snapshot) -> SeedCall:
        """Row ``i``'s results of one planned call (numpy); ``snapshot``: ``self._snapshot``
        of ``s``."""
        block = self.block
        records = {
            k: np.asarray(s.records[k][i, call.start : call.end]).reshape(-1, block) for k in loop.RECORDS
        }
        diagnostics, params = snapshot
        records |= {k: np.asarray(v[i]) for k, v in diagnostics.items()}
        if self.staged:
            blocks = slice(call.start // block + 1, call.end // block + 1)
            records["e_orig"] = np.asarray(s.hook_state.e_orig_log[i, blocks])
            records["psi"] = np.asarray(s.hook_state.psi_log[i, blocks])
        selections, episodes = {}, np.zeros(0, np.int64)
        if self.restarts:
            js = self.schedule.selections_in(call.start, call.end)
            selections = {k: np.asarray(v[i])[js] for k, v in s.hook_state.selections.as_dict().items()}
            episodes = np.array([self.schedule.selections[j] for j in js], np.int64)
        leaves = [np.asarray(p[i]) for p in jax.tree.leaves(params)]
        return SeedCall(records=records, params=leaves, selections=selections, selection_episode=episodes)

    def _gather(self, per_seed: dict[int, SeedCall], useful: int, computed: int) -> CallResult:
        """One call's results of every seed, stacked in seed order."""
        rows = [per_seed[s] for s in sorted(per_seed)]
        per_block = set(loop.RECORDS) | ({"e_orig", "psi"} if self.staged else set())
        records = {
            k: np.stack([r.records[k] for r in rows], 1 if k in per_block else 0) for k in rows[0].records
        }
        selections = {}
        if self.restarts:
            selections = {k: np.stack([r.selections[k] for r in rows], 1) for k in rows[0].selections}
            selections["episode"] = rows[0].selection_episode
        params = [np.stack(leaves) for leaves in zip(*(r.params for r in rows), strict=True)]
        return CallResult(records, selections, params, useful, computed)
