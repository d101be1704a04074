"""One training run, plain or with DSMC evaluation stages (EID, EPR) and restarts (EIDP,
EPRP; thesis Algorithm 7), and its one driver, ``Run.calls`` / ``Run.run``.

Schedule (episodes e, per seed): W pre-training episodes with no stage; at e = W the first
stage point (evaluate the originals, update psi; with restarts, select and evaluate the
first pseudo set); after that, every L episodes the L-stage and every U episodes the
U-stage. Each seed runs its stages when it gets there (``agents.loop``); the run is
planned as calls that end at snapshot boundaries (and at W and the selection points), and a
call's results are handed out when every seed has finished it.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable, Iterator

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from agents import loop
from agents.dqn import DQN, DQNConfig
from agents.ppo import PPO, PPOConfig
from dsmc.esr.pseudo import Candidates, PseudoSet, PseudoStates, distance_quantiles
from dsmc.esr.stages import Evaluator, PseudoStarts, StageConfig, psi_of, refresh_starts
from dsmc.exact import state_space
from racetrack_jax import COLLISION_RULES, EnvParams, Racetrack, load_track

LEARNERS = ("dqn", "dqnpr", "ppo")
DIVERGENCE_ACTIONS = ("stop", "mark")


def replay_mode(learner: str, stage: StageConfig) -> str:
    """The DQN replay a (learner, method) needs: EPR's region priorities, DQNPR's TD ones."""
    if stage.needs_region_priorities:
        return "region"
    return "td" if learner == "dqnpr" else "uniform"


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """A whole run: task, budget, seeds, the learner and its hyperparameters, the stage
    method. ``dqn.replay`` follows from ``learner`` and the method unless set; a setting
    that contradicts them is refused."""

    map: str = "maze"
    noise: float = 0.25
    random_start: bool = False
    max_steps: int = 100
    episodes: int = 100_000
    seeds: int = 5
    learner: str = "dqn"
    stage: StageConfig = StageConfig()
    dqn: DQNConfig = DQNConfig()
    ppo: PPOConfig = PPOConfig()
    snapshot_every: int = 1_000
    collision: str = "first-hit"  # racetrackgym's rule, or "any-wall" (the thesis's written one)
    on_divergence: str = "stop"  # a seed's non-finite parameters stop the run, or "mark" it
    shard_seeds: bool = False  # lay the seed axis over the local devices

    def __post_init__(self):
        if self.episodes < 1 or self.seeds < 1 or self.max_steps < 1 or self.snapshot_every < 1:
            raise ValueError("episodes, seeds, max_steps and snapshot_every must be positive")
        if not 0 <= self.noise <= 1:
            raise ValueError(f"noise must lie in [0, 1], got {self.noise}")
        for name, allowed in (
            ("learner", LEARNERS),
            ("collision", COLLISION_RULES),
            ("on_divergence", DIVERGENCE_ACTIONS),
        ):
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name} must be one of {allowed}, got {getattr(self, name)!r}")
        stage = self.stage
        if stage.needs_region_priorities and self.learner == "ppo":
            raise ValueError(f"{stage.method} needs a replay buffer: use it with dqn or dqnpr, not ppo")
        wanted = replay_mode(self.learner, stage)
        if self.learner != "ppo" and self.dqn.replay not in (None, wanted):
            raise ValueError(
                f"learner {self.learner!r} with method {stage.method!r} needs replay {wanted!r}, "
                f"not {self.dqn.replay!r} (leave it unset)"
            )
        if self.stage.psi_floor(self.learner) > 1 - stage.psi_max:
            raise ValueError(f"psi_min ({stage.psi_floor(self.learner)}) must be at most 1 - psi_max")
        block = stage.interval
        if self.episodes % block:
            raise ValueError(f"episodes ({self.episodes}) must be a multiple of L ({block})")
        if self.snapshot_every % block:
            raise ValueError(f"snapshot_every ({self.snapshot_every}) must be a multiple of L ({block})")

    @property
    def dqn_config(self) -> DQNConfig:
        return dataclasses.replace(self.dqn, replay=replay_mode(self.learner, self.stage))


def replay_memory(config: RunConfig) -> float:
    """Bytes of replay memory of a whole run (every seed), without building the run."""
    if config.learner == "ppo":
        return 0.0
    env = Racetrack(load_track(config.map))
    params = EnvParams(max_steps=config.max_steps)
    return config.seeds * DQN(env, params, config.dqn_config, config.episodes).replay_bytes


@struct.dataclass
class ESRState:
    """The ESR state of one seed, threaded through the loop as its observer state: the
    candidates C, the pseudo set P, E(J_O), psi, and the logs of every stage of the run
    (NaN / -1 where a stage has not run)."""

    candidates: Candidates | None
    pseudo: PseudoSet | None
    e_orig: jax.Array  # float32[R_O]: E(J_O)
    psi: jax.Array  # float32
    considered_mark: jax.Array  # int32[H * W]: the learner's considered counts at the last U-stage
    e_orig_log: jax.Array  # float32[episodes / L + 1, R_O]: E(J_O) at e = b L
    psi_log: jax.Array  # float32[episodes / L + 1]
    selections: dict  # per U-stage j (e = W + j U): pseudo, pseudo_qual, e_pseudo, frontier_*


@dataclasses.dataclass(frozen=True)
class StageContext:
    """What the strategies read: the task, the state space and the originals."""

    env: Racetrack
    env_params: EnvParams
    space: object
    config: StageConfig
    original: jax.Array  # bool[N]: the original initial states
    cells: jax.Array  # int32[N]: each state's cell
    features: jax.Array  # float32[N, 4]: (x, y, vx, vy), for the max distance limit


class CandidateObserver:
    """The loop's observer in ESR runs: candidate collection on the ESR state's C."""

    def __init__(self, pseudo: PseudoStates):
        self.pseudo, self.uniforms = pseudo, pseudo.uniforms

    def observe(self, hs: ESRState, learner, lstate, item, info, active, u) -> ESRState:
        return hs.replace(
            candidates=self.pseudo.observe(hs.candidates, learner, lstate, item, info, active, u)
        )


@dataclasses.dataclass(frozen=True)
class CallResult:
    """What one planned call hands out, every seed stacked in seed order: ``records``
    (per block [blocks, S, L]: discounted_return, length, outcome, region; e_orig
    [blocks, S, R_O] and psi [blocks, S] in staged runs, NaN in pre-training; per seed [S]:
    loss, q_abs_max, params_finite), ``selections`` ([n, S, ...] for the n U-stages in the
    call: pseudo, pseudo_qual, e_pseudo, frontier_pseudo and frontier_considered, goal
    distances min / 10th percentile / median; ``episode`` [n]), ``params`` (the snapshot:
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


@dataclasses.dataclass
class RunState:
    """A run between jitted calls: the seeds still training (``loop``, one row each, seed
    ``rows[i]``), the final state of the seeds that are done, where each seed is in the
    plan, the results of calls some seeds have not finished yet, and the work counters."""

    loop: loop.LoopState
    rows: list[int]
    done: dict[int, loop.LoopState]
    position: dict[int, int]  # seed -> index of the planned call it is in
    pending: dict[int, dict[int, dict]]  # call -> seed -> its results
    emitted: int = 0
    useful: int = 0  # seed-steps taken since the last call was handed out
    computed: int = 0  # seed slots computed since then


def _take(tree, index):
    return jax.tree.map(lambda x: x[np.asarray(index)], tree)


def _stack(rows: list):
    return jax.tree.map(lambda *xs: jnp.concatenate(xs), *rows)


class Run:
    """Builds the environment, learner, stages and jitted calls of a RunConfig."""

    def __init__(self, config: RunConfig):
        self.config = cfg = config
        stage = cfg.stage
        self.env = Racetrack(load_track(cfg.map))
        self.env_params = EnvParams(
            noise_prob=cfg.noise,
            max_steps=cfg.max_steps,
            random_start=cfg.random_start,
            collision=cfg.collision,
        )
        track = self.env.track
        if cfg.learner == "ppo":
            self.learner = PPO(self.env, self.env_params, cfg.ppo, cfg.episodes)
        else:
            self.learner = DQN(self.env, self.env_params, cfg.dqn_config, cfg.episodes)
        self.original_pos = track.free_cells if cfg.random_start else track.start_cells
        self.n_orig = len(self.original_pos)
        self.block = stage.interval
        self.budget = stage.pseudo_capacity(len(track.free_cells)) if stage.restarts else 0
        self.staged = stage.staged
        self.n_cells = track.grid.size
        self.goal_distance = track.goal_distance.ravel()
        self.n_sets = max(1, math.ceil(max(cfg.episodes - stage.W, 0) / stage.U) + 1) if stage.restarts else 1
        self.pseudo = None
        if self.staged:
            self.space = state_space(self.env, self.env_params.collision)
            self.orig_index = self.space.index(
                jnp.asarray(self.original_pos), jnp.zeros_like(jnp.asarray(self.original_pos))
            )
            original = np.zeros(self.space.size, bool)
            original[np.asarray(self.orig_index)] = True
            self.evaluator = Evaluator(self.env, self.env_params, self.space, stage)
            if stage.restarts:
                ctx = StageContext(
                    env=self.env,
                    env_params=self.env_params,
                    space=self.space,
                    config=stage,
                    original=jnp.asarray(original),
                    cells=jnp.asarray(track.cell_index(self.space.pos), jnp.int32),
                    features=jnp.asarray(np.concatenate([self.space.pos, self.space.vel], -1), jnp.float32),
                )
                self.pseudo = PseudoStates(ctx, self.budget, self.n_sets)
        self.spec = loop.Spec(
            env=self.env,
            params=self.env_params,
            learner=self.learner,
            observer=None if self.pseudo is None else CandidateObserver(self.pseudo),
            block=self.block if self.staged else None,
            total=cfg.episodes,
        )
        on_boundary = self.on_boundary if self.staged else None
        # the loop state is donated: replay buffers are updated in place, never copied per call
        self._advance = jax.jit(functools.partial(loop.advance, self.spec, on_boundary), donate_argnums=0)
        self._reset_metrics = jax.jit(self._reset_metrics_impl, donate_argnums=0)
        # every seed's diagnostics and policy parameters: the replay is not read, not copied
        self._snapshot = jax.jit(
            jax.vmap(lambda lstate: (self.learner.diagnostics(lstate), self.learner.policy(lstate).params))
        )

    # --- the ESR state and the stages (one seed) -----------------------------------------
    def initial_starts(self) -> loop.Starts:
        n = self.n_orig + self.budget
        pos = np.zeros((n, 2), np.int32)
        pos[: self.n_orig] = self.original_pos
        prob = np.zeros(n, np.float32)
        prob[: self.n_orig] = 1.0 / self.n_orig
        stage = self.config.stage
        priority = np.ones_like(prob)
        if stage.needs_region_priorities:  # before the first evaluation, E = 0 everywhere
            priority[:] = (1 + stage.eps_p) ** stage.alpha
        return loop.make_starts(pos, np.zeros_like(pos), prob, priority)

    def init_esr(self, key: jax.Array) -> ESRState:
        n_blocks = self.config.episodes // self.block + 1
        n_sel, budget = self.n_sets, max(self.budget, 1)
        return ESRState(
            candidates=None if self.pseudo is None else self.pseudo.strategy.init(key),
            pseudo=None if self.pseudo is None else self.pseudo.init_set(),
            e_orig=jnp.zeros(self.n_orig),
            psi=jnp.float32(0.0),
            considered_mark=jnp.zeros(self.n_cells, jnp.int32),
            e_orig_log=jnp.full((n_blocks, self.n_orig), jnp.nan),
            psi_log=jnp.full(n_blocks, jnp.nan),
            selections={
                "pseudo": jnp.full((n_sel, budget), -1, jnp.int32),
                "pseudo_qual": jnp.zeros((n_sel, budget)),
                "e_pseudo": jnp.zeros((n_sel, budget)),
                "frontier_pseudo": jnp.full((n_sel, 3), jnp.nan),
                "frontier_considered": jnp.full((n_sel, 3), jnp.nan),
            },
        )

    def _refresh(self, hs: ESRState, starts):
        pseudo = None
        if self.pseudo is not None:
            p, state = hs.pseudo, jnp.maximum(hs.pseudo.states, 0)
            space = self.space
            pseudo = PseudoStarts(
                pos=jnp.asarray(space.pos)[state],
                vel=jnp.asarray(space.vel)[state],
                e=p.e,
                valid=p.valid,
                psi=hs.psi,
            )
        return refresh_starts(self.config.stage, starts, hs.e_orig, pseudo)

    def l_stage(self, lstate, hs: ESRState, starts, key, episode):
        """Evaluate the original regions and update psi (Algorithm 7 lines 20-23)."""
        stage = self.config.stage
        e_orig = self.evaluator(self.learner.policy(lstate), self.orig_index, key)
        psi = psi_of(e_orig, stage.psi_floor(self.config.learner), stage.psi_max)
        b = episode // self.block
        hs = hs.replace(
            e_orig=e_orig,
            psi=psi,
            e_orig_log=hs.e_orig_log.at[b].set(e_orig),
            psi_log=hs.psi_log.at[b].set(psi),
        )
        return hs, self._refresh(hs, starts)

    def u_stage(self, lstate, hs: ESRState, starts, key, episode):
        """Select, top up and evaluate the next pseudo set, clear C (lines 24-31), and log
        the frontier: goal distances of the new pseudo states and of the states the
        learner considered since the last U-stage."""
        k_select, k_eval = jax.random.split(key)
        candidates, p = self.pseudo.select(hs.candidates, hs.pseudo, k_select)
        e_pseudo = self.evaluator(self.learner.policy(lstate), jnp.maximum(p.states, 0), k_eval)
        p = p.replace(e=jnp.where(p.valid, e_pseudo, 0.0))
        pseudo_cells = jnp.where(p.valid, self.pseudo.ctx.cells[jnp.maximum(p.states, 0)], self.n_cells)
        per_cell = jnp.zeros(self.n_cells, jnp.int32).at[pseudo_cells].add(1, mode="drop")
        j = (episode - self.config.stage.W) // self.config.stage.U
        logged = {
            "pseudo": p.states,
            "pseudo_qual": p.qual,
            "e_pseudo": p.e,
            "frontier_pseudo": distance_quantiles(per_cell, self.goal_distance),
            "frontier_considered": distance_quantiles(
                lstate.considered - hs.considered_mark, self.goal_distance
            ),
        }
        selections = {k: hs.selections[k].at[j].set(v) for k, v in logged.items()}
        hs = hs.replace(
            candidates=candidates, pseudo=p, considered_mark=lstate.considered, selections=selections
        )
        return hs, self._refresh(hs, starts)

    def on_boundary(self, lstate, hs: ESRState, starts, key, episode):
        """The stages due for one seed that has finished ``episode`` episodes: the L-stage
        from W on, the U-stage at W + jU (before the last episode). Real branches: the loop
        calls this for one seed at a time."""
        stage = self.config.stage
        k_l, k_u, key = jax.random.split(key, 3)
        after_w = episode >= stage.W
        keep = lambda hs, starts: (hs, starts)
        hs, starts = jax.lax.cond(
            after_w, lambda h, s: self.l_stage(lstate, h, s, k_l, episode), keep, hs, starts
        )
        if self.pseudo is not None:
            select = after_w & ((episode - stage.W) % stage.U == 0) & (episode < self.config.episodes)
            hs, starts = jax.lax.cond(
                select, lambda h, s: self.u_stage(lstate, h, s, k_u, episode), keep, hs, starts
            )
        return hs, starts, key

    # --- the plan and the driver -----------------------------------------------------------
    def plan(self) -> list[dict]:
        """The run as planned calls {"start", "end", "snapshot"} (episodes): they end at the
        snapshot boundaries and, in staged runs, at W and at every selection point W + jU.
        ``snapshot``: whether the call's parameters are a snapshot (it ends every
        ``snapshot_every`` episodes, or the run): a staged run's other calls are not, so that
        every method of a grid picks its best policy from as many snapshots as the others."""
        cfg, stage = self.config, self.config.stage
        ends = set(range(cfg.snapshot_every, cfg.episodes + 1, cfg.snapshot_every)) | {cfg.episodes}
        if self.staged:
            ends.add(min(stage.W, cfg.episodes))
            if stage.restarts:
                ends |= set(range(stage.W + stage.U, cfg.episodes, stage.U))
        ends = sorted(e for e in ends if e > 0)
        return [
            {"start": start, "end": end, "snapshot": end % cfg.snapshot_every == 0 or end == cfg.episodes}
            for start, end in zip([0, *ends[:-1]], ends, strict=True)
        ]

    def init(self, key: jax.Array, seeds=None) -> RunState:
        """A fresh run of ``seeds`` (default: 0 .. seeds-1; seed i uses fold_in(key, i))."""
        seeds = list(range(self.config.seeds)) if seeds is None else list(seeds)
        esr_init = self.init_esr if self.staged else None
        state = loop.init_state(self.spec, key, seeds, self.initial_starts(), esr_init)
        if self.staged and self.config.stage.W == 0:  # the stage point at e = 0, before training
            state = jax.vmap(self._point)(state)
        if self.config.shard_seeds:
            state = loop.shard_seeds(state, len(seeds))
        return RunState(loop=state, rows=seeds, done={}, position=dict.fromkeys(seeds, 0), pending={})

    def _point(self, s: loop.LoopState) -> loop.LoopState:
        observer, starts, key, episode = loop.after_boundary(self.spec, self.on_boundary, s)
        return s.replace(observer=observer, starts=starts, key=key, episode=episode)

    def _reset_metrics_impl(self, s: loop.LoopState, mask: jax.Array) -> loop.LoopState:
        def one(lstate, m):
            fresh = self.learner.reset_metrics(
                lstate
            ).metrics  # the metrics only: not a select over the replay
            return lstate.replace(
                metrics=jax.tree.map(lambda a, b: jnp.where(m, a, b), fresh, lstate.metrics)
            )

        return s.replace(learner=jax.vmap(one)(s.learner, mask))

    def _seed_results(self, s: loop.LoopState, i: int, call: dict, snapshot) -> dict:
        """Row ``i``'s results of one planned call (numpy); ``snapshot``: ``self._snapshot``
        of ``s``."""
        start, end, block = call["start"], call["end"], self.block
        out = {k: np.asarray(s.records[k][i, start:end]).reshape(-1, block) for k in loop.RECORDS}
        diagnostics, params = snapshot
        out |= {k: np.asarray(v[i]) for k, v in diagnostics.items()}
        out["params"] = [np.asarray(p[i]) for p in jax.tree.leaves(params)]
        if self.staged:
            blocks = slice(start // block + 1, end // block + 1)
            out["e_orig"] = np.asarray(s.observer.e_orig_log[i, blocks])
            out["psi"] = np.asarray(s.observer.psi_log[i, blocks])
        if self.pseudo is not None:
            stage = self.config.stage
            first = start if start == 0 else start + 1  # the selection at e = 0 belongs to call 0
            js = [
                j
                for j in range(self.n_sets)
                if first <= stage.W + j * stage.U <= end and stage.W + j * stage.U < self.config.episodes
            ]
            out["selections"] = {k: np.asarray(v[i])[js] for k, v in s.observer.selections.items()}
            out["selection_episode"] = np.array([stage.W + j * stage.U for j in js], np.int64)
        return out

    def _gather(self, pending: dict[int, dict]):
        """One call's results of every seed, stacked in seed order."""
        per_seed = [pending[s] for s in sorted(pending)]
        stack = lambda k, axis: np.stack([r[k] for r in per_seed], axis)
        records = {k: stack(k, 1) for k in loop.RECORDS}
        records |= {k: stack(k, 0) for k in ("loss", "q_abs_max", "params_finite")}
        if self.staged:
            records |= {"e_orig": stack("e_orig", 1), "psi": stack("psi", 1)}
        selections = {}
        if self.pseudo is not None:
            selections = {
                k: np.stack([r["selections"][k] for r in per_seed], 1) for k in per_seed[0]["selections"]
            }
            selections["episode"] = per_seed[0]["selection_episode"]
        params = [np.stack(leaves) for leaves in zip(*(r["params"] for r in per_seed), strict=True)]
        return records, selections, params

    def calls(self, state: RunState) -> Iterator[tuple[int, CallResult]]:
        """The run from ``state`` on, one planned call at a time: yields (index, result)
        once every seed has finished the call; ``state`` is updated in place (checkpoint it
        in the consumer). Seeds never wait: each jitted call steps until some seed reaches
        the end of its current planned call; that seed's results are kept and it goes on;
        a seed done with the run leaves the batch."""
        plan = self.plan()
        while state.emitted < len(plan):
            ready = all(state.position[s] > state.emitted for s in state.position)
            if ready:
                records, selections, params = self._gather(state.pending[state.emitted])
                result = CallResult(records, selections, params, state.useful, state.computed)
                del state.pending[state.emitted]
                state.emitted += 1
                state.useful = state.computed = 0
                yield state.emitted - 1, result
                continue
            self._step(state, plan)

    def _step(self, state: RunState, plan: list[dict]) -> None:
        """One jitted call over the seeds still training, and the bookkeeping after it."""
        target = np.array([plan[state.position[s]]["end"] for s in state.rows], np.int32)
        steps_before = int(np.asarray(state.loop.steps).sum())
        state.loop, chunks = self._advance(state.loop, jnp.asarray(target))
        episodes = np.asarray(state.loop.episodes)
        state.useful += int(np.asarray(state.loop.steps).sum()) - steps_before
        state.computed += int(chunks) * self.learner.update_every * len(state.rows)
        finished_call = episodes >= target
        snapshot = self._snapshot(state.loop.learner) if finished_call.any() else None
        for i in np.flatnonzero(finished_call):
            seed, call = state.rows[i], state.position[state.rows[i]]
            state.pending.setdefault(call, {})[seed] = self._seed_results(state.loop, i, plan[call], snapshot)
            state.position[seed] = call + 1
        state.loop = self._reset_metrics(state.loop, jnp.asarray(finished_call))
        leaving = [i for i, s in enumerate(state.rows) if state.position[s] == len(plan)]
        if leaving:  # a seed done with the run leaves the batch: the others do not carry it
            staying = [i for i in range(len(state.rows)) if i not in leaving]
            for i in leaving:
                state.done[state.rows[i]] = _take(state.loop, [i])
            state.loop = _take(state.loop, staying) if staying else None
            state.rows = [state.rows[i] for i in staying]

    def run(self, state: RunState, on_call: Callable | None = None) -> RunState:
        """The whole run from ``state``: ``on_call(index, result, state)`` after each call."""
        for index, result in self.calls(state):
            if on_call is not None:
                on_call(index, result, state)
        return state

    def checkpoint(self, state: RunState) -> tuple[loop.LoopState, dict]:
        """``state`` as (every seed's loop state, in seed order; named numpy arrays): what
        ``resume`` takes back. The results of calls not handed out yet are in the arrays."""
        seeds = sorted(state.position)
        extra = {
            "seeds": np.array(seeds, np.int64),
            "position": np.array([state.position[s] for s in seeds], np.int64),
            "work": np.array([state.emitted, state.useful, state.computed], np.int64),
        }
        for call, per_seed in state.pending.items():
            for seed, res in per_seed.items():
                for name, value in res.items():
                    prefix = f"pending-{call}-{seed}-{name}"
                    if name == "params":
                        extra |= {f"{prefix}.{j}": p for j, p in enumerate(value)}
                    elif name == "selections":
                        extra |= {f"{prefix}.{k}": v for k, v in value.items()}
                    else:
                        extra[prefix] = value
        return self.final(state), extra

    def resume(self, full: loop.LoopState, extra: dict) -> RunState:
        """The RunState of ``checkpoint``'s output."""
        seeds = [int(s) for s in extra["seeds"]]
        position = dict(zip(seeds, (int(p) for p in extra["position"]), strict=True))
        emitted, useful, computed = (int(x) for x in extra["work"])
        pending: dict[int, dict[int, dict]] = {}
        for key in sorted(k for k in extra if k.startswith("pending-")):
            _, call, seed, name = key.split("-", 3)
            res = pending.setdefault(int(call), {}).setdefault(int(seed), {})
            name, _, part = name.partition(".")
            if name == "params":
                res.setdefault("params", {})[int(part)] = extra[key]
            elif name == "selections":
                res.setdefault("selections", {})[part] = extra[key]
            else:
                res[name] = extra[key]
        for per_seed in pending.values():
            for res in per_seed.values():
                res["params"] = [res["params"][j] for j in sorted(res["params"])]
        n_calls = len(self.plan())
        rows = [i for i, s in enumerate(seeds) if position[s] < n_calls]
        done = {s: _take(full, [i]) for i, s in enumerate(seeds) if position[s] == n_calls}
        return RunState(
            loop=_take(full, rows) if rows else None,
            rows=[seeds[i] for i in rows],
            done=done,
            position=position,
            pending=pending,
            emitted=emitted,
            useful=useful,
            computed=computed,
        )

    def final(self, state: RunState) -> loop.LoopState:
        """Every seed's state, in seed order (the done ones and any still training)."""
        rows = dict(state.done)
        for i, seed in enumerate(state.rows):
            rows[seed] = _take(state.loop, [i])
        return _stack([rows[s] for s in sorted(rows)])


class DivergenceError(RuntimeError):
    """A seed's learner went non-finite; the message names the seed, call and values."""


def diverged(records: dict) -> dict[int, str]:
    """{seed: what went non-finite} from a call's diagnostics (empty when all are finite)."""
    if "params_finite" not in records:
        return {}
    out = {}
    for seed, ok in enumerate(np.asarray(records["params_finite"])):
        loss, q = float(records["loss"][seed]), float(records["q_abs_max"][seed])
        what = [name for name, bad in (("network parameters", not ok), ("loss", not math.isfinite(loss)),
                                       ("max |Q|", not math.isfinite(q))) if bad]  # fmt: skip
        if what:
            out[seed] = f"non-finite {', '.join(what)} (mean loss {loss:.3g}, max |Q| {q:.3g})"
    return out


def episode_records(records: list[dict]) -> dict:
    """The per-episode records of calls ([blocks, S, L] each) along one axis: [S, episodes]."""
    return {
        k: np.concatenate([np.concatenate(list(r[k]), axis=-1) for r in records], -1) for k in loop.RECORDS
    }


def train(config: RunConfig, key: jax.Array, seeds=None) -> tuple[loop.LoopState, dict]:
    """A whole run: every seed's final state and the records of every call, concatenated
    along the episode axis ([S, episodes] for the per-episode ones); ``blocks``: E(J_O) and
    psi after each block ([blocks, S, ...], staged runs); ``stages``: each call's selections; ``calls``: each call's diagnostics (mean loss, max |Q|, finite
    parameters, per seed) and ``useful_fraction``. A seed whose learner goes non-finite
    raises DivergenceError (``on_divergence="stop"``) or is listed in ``diverged_seeds``
    (``"mark"``). ``seeds``: which seeds to run (default all; seed i uses fold_in(key, i))."""
    run = Run(config)
    state = run.init(key, seeds)
    plan = run.plan()
    episodes, blocks, stages, calls, marked = [], [], [], [], {}
    for index, result in run.calls(state):
        records = result.records
        episodes.append({k: records[k] for k in loop.RECORDS})
        if run.staged:
            blocks.append({k: records[k] for k in ("e_orig", "psi")})
        calls.append(
            {k: records[k] for k in ("loss", "q_abs_max", "params_finite")}
            | {"useful_fraction": result.useful_fraction}
        )
        for seed, what in diverged(records).items():
            if config.on_divergence == "stop":
                call = plan[index]
                raise DivergenceError(
                    f"seed {seed} diverged in episodes {call['start']}-{call['end']}: {what}"
                )
            marked.setdefault(seed, plan[index]["end"])
        stages.append(result.selections)
    return run.final(state), {
        **episode_records(episodes),
        "blocks": {k: np.concatenate([b[k] for b in blocks]) for k in ("e_orig", "psi")} if blocks else {},
        "stages": stages,
        "calls": calls,
        "useful_fraction": [c["useful_fraction"] for c in calls],
        "diverged_seeds": sorted(marked),
    }
