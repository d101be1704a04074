"""The ESR state of one seed and its pure stage hooks (thesis Algorithm 7, lines 19-31):
the loop's observer (candidate collection), the start table of each method, and the
L- and U-stages that one seed runs at its boundaries (``agents.loop``'s ``on_boundary``).

When the stages run is ``dsmc.esr.schedule``'s. Everything here is traced for one seed;
the driver (``dsmc.esr.driver``) vmaps and schedules it.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from agents import loop
from agents.starts import Starts, make_starts
from dsmc.esr.config import RunConfig
from dsmc.esr.pseudo import Candidates, PseudoSet, PseudoStates, distance_quantiles
from dsmc.esr.stages import Evaluator, PseudoStarts, StageConfig, psi_of, refresh_starts
from dsmc.exact import StateSpace, state_space
from racetrack_jax import EnvParams, Racetrack


@struct.dataclass
class Selections:
    """The log of every U-stage j of a run (episode W + j U), one row per stage."""

    pseudo: jax.Array  # int32[n, B]: the selected state indices, -1 empty
    pseudo_qual: jax.Array  # float32[n, B]: their qualifications
    e_pseudo: jax.Array  # float32[n, B]: E(J_P)
    frontier_pseudo: jax.Array  # float32[n, 3]: goal distances of the pseudo states (min / p10 / median)
    frontier_considered: jax.Array  # float32[n, 3]: of the states the updates considered since the last one

    def as_dict(self) -> dict:
        """The fields by name: the run folder's ``stage_*`` arrays."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}


@struct.dataclass
class ESRState:
    """The ESR state of one seed, threaded through the loop as its hook state (``LoopState.hook_state``): the
    candidates C, the pseudo set P, E(J_O), psi, and the logs of every stage of the run
    (NaN / -1 where a stage has not run)."""

    candidates: Candidates | None
    pseudo: PseudoSet | None
    e_orig: jax.Array  # float32[R_O]: E(J_O)
    psi: jax.Array  # float32
    considered_mark: jax.Array  # int32[H * W]: the learner's considered counts at the last U-stage
    e_orig_log: jax.Array  # float32[episodes / L + 1, R_O]: E(J_O) at e = b L
    psi_log: jax.Array  # float32[episodes / L + 1]
    selections: Selections


@dataclasses.dataclass(frozen=True)
class StageContext:
    """What the strategies read: the task, the learner, the state space and the originals."""

    env: Racetrack
    env_params: EnvParams
    learner: loop.Learner
    space: StateSpace
    config: StageConfig
    original: jax.Array  # bool[N]: the original initial states
    cells: jax.Array  # int32[N]: each state's cell
    features: jax.Array  # float32[N, 4]: (x, y, vx, vy), for the max distance limit
    evaluator: Evaluator  # the stages' E(J), for the frontier strategy
    budget: int  # B: pseudo initial states per set


class CandidateObserver:
    """The loop's observer in ESR runs: candidate collection on the ESR state's C."""

    def __init__(self, pseudo: PseudoStates):
        self.pseudo, self.uniforms = pseudo, pseudo.uniforms

    def observe(self, esr: ESRState, step: loop.ObservedStep) -> ESRState:
        return esr.replace(candidates=self.pseudo.observe(esr.candidates, step))


class ESRHooks:
    """The stages of one RunConfig for one seed: ``init`` (the ESR state), ``initial_starts``
    (the start table before any stage), ``observer`` and ``on_boundary`` (for the loop)."""

    def __init__(self, config: RunConfig, env: Racetrack, env_params: EnvParams, learner: loop.Learner):
        self.config, self.env, self.env_params, self.learner = config, env, env_params, learner
        stage, track = config.stage, env.track
        self.original_pos = config.original_cells(track)
        self.n_orig = len(self.original_pos)
        self.block = stage.block  # L
        self.budget = stage.pseudo_capacity(len(track.free_cells)) if stage.restarts else 0  # B
        self.n_cells = track.grid.size
        self.goal_distance = track.goal_distance.ravel()
        self.schedule = config.schedule
        self.n_sets = self.schedule.n_sets
        self.space = state_space(env, env_params.collision)
        self.orig_index = self.space.index(
            jnp.asarray(self.original_pos), jnp.zeros_like(jnp.asarray(self.original_pos))
        )
        if self.budget > self.space.size:
            raise ValueError(
                f"B = {self.budget} pseudo initial states exceed the {self.space.size} states of track "
                f"{track.name!r}; set [stage] B to at most that"
            )
        self.evaluator = Evaluator(env, env_params, self.space, stage)
        self.pseudo = None
        if stage.restarts:
            original = np.zeros(self.space.size, bool)
            original[np.asarray(self.orig_index)] = True
            ctx = StageContext(
                env=env,
                env_params=env_params,
                learner=learner,
                space=self.space,
                config=stage,
                original=jnp.asarray(original),
                cells=jnp.asarray(track.cell_index(self.space.pos), jnp.int32),
                features=jnp.asarray(np.concatenate([self.space.pos, self.space.vel], -1), jnp.float32),
                evaluator=self.evaluator,
                budget=self.budget,
            )
            self.pseudo = PseudoStates(ctx, self.budget, self.n_sets)
        self.observer = None if self.pseudo is None else CandidateObserver(self.pseudo)

    def initial_starts(self) -> Starts:
        """The originals with their task probabilities, and B empty pseudo slots."""
        n = self.n_orig + self.budget
        pos = np.zeros((n, 2), np.int32)
        pos[: self.n_orig] = self.original_pos
        prob = np.zeros(n, np.float32)
        prob[: self.n_orig] = 1.0 / self.n_orig
        stage = self.config.stage
        priority = np.ones_like(prob)
        if stage.needs_region_priorities:  # before the first evaluation, E = 0 everywhere
            priority[:] = (1 + stage.eps_p) ** stage.alpha
        return make_starts(pos, np.zeros_like(pos), prob, priority)

    def init(self, key: jax.Array) -> ESRState:
        n_blocks = self.schedule.n_blocks
        n_sel, budget = self.n_sets, max(self.budget, 1)
        return ESRState(
            candidates=None if self.pseudo is None else self.pseudo.strategy.init(key),
            pseudo=None if self.pseudo is None else self.pseudo.init_set(),
            e_orig=jnp.zeros(self.n_orig),
            psi=jnp.float32(0.0),
            considered_mark=jnp.zeros(self.n_cells, jnp.int32),
            e_orig_log=jnp.full((n_blocks, self.n_orig), jnp.nan),
            psi_log=jnp.full(n_blocks, jnp.nan),
            selections=Selections(
                pseudo=jnp.full((n_sel, budget), -1, jnp.int32),
                pseudo_qual=jnp.zeros((n_sel, budget)),
                e_pseudo=jnp.zeros((n_sel, budget)),
                frontier_pseudo=jnp.full((n_sel, 3), jnp.nan),
                frontier_considered=jnp.full((n_sel, 3), jnp.nan),
            ),
        )

    def _refreshed_starts(self, esr: ESRState, starts: Starts) -> Starts:
        pseudo = None
        if self.pseudo is not None:
            state = jnp.maximum(esr.pseudo.states, 0)
            pseudo = PseudoStarts(
                pos=jnp.asarray(self.space.pos)[state],
                vel=jnp.asarray(self.space.vel)[state],
                e=esr.pseudo.e,
                valid=esr.pseudo.valid,
                psi=esr.psi,
            )
        return refresh_starts(self.config.stage, starts, esr.e_orig, pseudo)

    @staticmethod
    def progress(esr: ESRState) -> jax.Array:
        """The run's progress for the learner's schedules (``DQNConfig.lr_fall``): the start
        line's mean E(J_O) at the last L-stage, in [0, 1] (0 before the first)."""
        return jnp.clip(jnp.mean(esr.e_orig), 0.0, 1.0)

    def l_stage(self, learner_state, esr: ESRState, starts, key, episode):
        """Evaluate the original regions and update psi (Algorithm 7 lines 20-23)."""
        stage = self.config.stage
        e_orig = self.evaluator(self.learner.policy(learner_state), self.orig_index, key)
        psi = psi_of(e_orig, self.config.psi_min, stage.psi_max)
        b = episode // self.block
        esr = esr.replace(
            e_orig=e_orig,
            psi=psi,
            e_orig_log=esr.e_orig_log.at[b].set(e_orig),
            psi_log=esr.psi_log.at[b].set(psi),
        )
        return esr, self._refreshed_starts(esr, starts)

    def u_stage(self, learner_state, esr: ESRState, starts, key, episode):
        """Select, top up and evaluate the next pseudo set, clear C (lines 24-31), and log
        the frontier: goal distances of the new pseudo states and of the states the
        learner considered since the last U-stage."""
        k_select, k_eval = jax.random.split(key)
        policy = self.learner.policy(learner_state)
        candidates, p = self.pseudo.select(esr.candidates, esr.pseudo, k_select, policy)
        e_pseudo = self.evaluator(policy, jnp.maximum(p.states, 0), k_eval)
        p = p.replace(e=jnp.where(p.valid, e_pseudo, 0.0))
        pseudo_cells = jnp.where(p.valid, self.pseudo.ctx.cells[jnp.maximum(p.states, 0)], self.n_cells)
        per_cell = jnp.zeros(self.n_cells, jnp.int32).at[pseudo_cells].add(1, mode="drop")
        j = self.schedule.selection_index(episode)
        logged = Selections(
            pseudo=p.states,
            pseudo_qual=p.qual,
            e_pseudo=p.e,
            frontier_pseudo=distance_quantiles(per_cell, self.goal_distance),
            frontier_considered=distance_quantiles(
                learner_state.considered - esr.considered_mark, self.goal_distance
            ),
        )
        selections = jax.tree.map(lambda log, row: log.at[j].set(row), esr.selections, logged)
        esr = esr.replace(
            candidates=candidates, pseudo=p, considered_mark=learner_state.considered, selections=selections
        )
        return esr, self._refreshed_starts(esr, starts)

    def on_boundary(self, learner_state, esr: ESRState, starts, key, episode):
        """The stages due for one seed that has finished ``episode`` episodes
        (``dsmc.esr.schedule``): the L-stage from W on, the U-stage at W + jU (before the
        last episode). Real branches: the loop calls this for one seed at a time."""
        k_l, k_u, key = jax.random.split(key, 3)
        keep = lambda esr, starts: (esr, starts)
        esr, starts = jax.lax.cond(
            self.schedule.is_l_stage(episode),
            lambda e, s: self.l_stage(learner_state, e, s, k_l, episode),
            keep,
            esr,
            starts,
        )
        if self.pseudo is not None:
            esr, starts = jax.lax.cond(
                self.schedule.is_u_stage(episode),
                lambda e, s: self.u_stage(learner_state, e, s, k_u, episode),
                keep,
                esr,
                starts,
            )
        return esr, starts, key
