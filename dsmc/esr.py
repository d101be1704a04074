"""One training run, plain or with DSMC evaluation stages (EID, EPR) and restarts (EIDP,
EPRP; thesis Algorithm 7), as a few jitted calls for all seeds at once.

Schedule (episodes e, common to all seeds): W pre-training episodes in blocks of L with no
stage; at e = W the first stage point (evaluate the originals, update psi; with restarts,
select and evaluate the first pseudo set); then groups of U / L blocks, each block followed
by the L-stage and each group by the U-stage. A group is one jitted call: a scan over its
blocks, with the stages on the carry at the block boundaries.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from agents.dqn import DQN, DQNConfig
from agents.ppo import PPO, PPOConfig
from dsmc.exact import state_space
from dsmc.pseudo import PseudoStates, distance_quantiles
from dsmc.stages import (
    Evaluator,
    StageConfig,
    eid_probs,
    eidp_probs,
    epr_priority,
    eprp_priority,
    eprp_probs,
    psi_of,
)
from dsmc.training import Carry, Starts, Trainer
from racetrack_jax import COLLISION_RULES, EnvParams, Racetrack, load_track

DIVERGENCE_ACTIONS = ("stop", "mark")


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """A whole run: task, budget, seeds, learner hyperparameters and the stage method."""

    map: str = "maze"
    noise: float = 0.25
    random_start: bool = False
    max_steps: int = 100
    episodes: int = 100_000
    seeds: int = 5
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
        if self.collision not in COLLISION_RULES:
            raise ValueError(f"collision must be one of {COLLISION_RULES}, got {self.collision!r}")
        if self.on_divergence not in DIVERGENCE_ACTIONS:
            raise ValueError(f"on_divergence must be one of {DIVERGENCE_ACTIONS}, got {self.on_divergence!r}")
        block = self.stage.interval
        if self.episodes % block:
            raise ValueError(f"episodes ({self.episodes}) must be a multiple of L ({block})")
        if self.snapshot_every % block:
            raise ValueError(f"snapshot_every ({self.snapshot_every}) must be a multiple of L ({block})")


def replay_memory(config: RunConfig) -> float:
    """Bytes of replay memory of a whole run (every seed), without building the run."""
    if config.stage.learner == "ppo":
        return 0.0
    env = Racetrack(load_track(config.map))
    params = EnvParams(max_steps=config.max_steps)
    dqn = dataclasses.replace(config.dqn, replay=config.stage.replay)
    return config.seeds * DQN(env, params, dqn, config.episodes).replay_bytes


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
        if stage.learner == "ppo":
            self.learner = PPO(self.env, self.env_params, cfg.ppo, cfg.episodes)
        else:
            dqn = dataclasses.replace(cfg.dqn, replay=stage.replay)
            self.learner = DQN(self.env, self.env_params, dqn, cfg.episodes)
        originals = track.free_cells if cfg.random_start else track.start_cells
        self.original_pos = originals
        self.n_orig = len(originals)
        self.block = stage.interval
        self.budget = stage.pseudo_capacity(len(track.free_cells)) if stage.restarts else 0
        self.staged = stage.staged
        self.n_cells = track.grid.size
        self.goal_distance = track.goal_distance.ravel()
        self.pseudo = None
        if self.staged:
            self.space = state_space(self.env, self.env_params.collision)
            self.orig_index = self.space.index(jnp.asarray(originals), jnp.zeros_like(jnp.asarray(originals)))
            original_mask = np.zeros(self.space.size, bool)
            original_mask[np.asarray(self.orig_index)] = True
            self.evaluator = Evaluator(self.env, self.env_params, self.space, stage)
            n_sets = max(1, math.ceil(max(cfg.episodes - stage.W, 0) / stage.U) + 1)
            self.pseudo = PseudoStates(
                self.env, self.env_params, self.space, stage, max(self.budget, 1), n_sets, original_mask
            )
        self.trainer = Trainer(
            self.env, self.env_params, self.learner, self.pseudo if stage.restarts else None
        )
        # the carry is donated: replay buffers are updated in place, never copied per call
        self._group = jax.jit(
            self._group_impl, static_argnames=("n_blocks", "stages", "select"), donate_argnums=0
        )
        self._point = jax.jit(self._stage_point, donate_argnums=0)

    # --- the start table ---------------------------------------------------------------
    def initial_starts(self) -> Starts:
        pos = np.zeros((self.n_orig + self.budget, 2), np.int32)
        pos[: self.n_orig] = self.original_pos
        prob = np.zeros(self.n_orig + self.budget, np.float32)
        prob[: self.n_orig] = 1.0 / self.n_orig
        stage = self.config.stage
        priority = np.ones_like(prob)
        if stage.method in ("epr", "eprp"):  # before the first evaluation, E = 0 everywhere
            priority[:] = (1 + stage.eps_p) ** stage.alpha
        return Starts(
            pos=jnp.asarray(pos),
            vel=jnp.zeros_like(jnp.asarray(pos)),
            prob=jnp.asarray(prob),
            priority=jnp.asarray(priority),
        )

    def refresh_starts(self, starts: Starts, hs) -> Starts:
        """The start distribution and transition priorities after a stage (one seed)."""
        stage = self.config.stage
        beta = jnp.full(self.n_orig, 1.0 / self.n_orig)
        valid = hs.pseudo >= 0
        if stage.method == "eid":
            return starts.replace(prob=eid_probs(hs.e_orig, beta, stage.eps_p))
        if stage.method == "epr":
            return starts.replace(priority=epr_priority(hs.e_orig, stage.eps_p, stage.alpha))
        state = jnp.maximum(hs.pseudo, 0)
        pos = starts.pos.at[self.n_orig :].set(jnp.asarray(self.space.pos)[state])
        vel = starts.vel.at[self.n_orig :].set(jnp.asarray(self.space.vel)[state])
        starts = starts.replace(pos=pos, vel=vel)
        if stage.method == "eidp":
            probs = eidp_probs(hs.e_orig, beta, hs.e_pseudo, valid, hs.psi, stage.eps_p, stage.eidp_share)
            return starts.replace(prob=probs)
        prio = eprp_priority(hs.e_orig, hs.e_pseudo, hs.psi, stage.eps_p, stage.alpha)
        return starts.replace(prob=eprp_probs(beta, valid), priority=prio)

    # --- stages (one seed; vmapped over seeds) -----------------------------------------
    def _l_stage(self, lstate, hs, starts, key):
        """Evaluate the original regions and update psi (Algorithm 7 lines 20-23)."""
        e_orig = self.evaluator(self.learner.policy(lstate), self.orig_index, key)
        stage = self.config.stage
        hs = hs.replace(e_orig=e_orig, psi=psi_of(e_orig, stage.psi_lower, stage.psi_max))
        return hs, self.refresh_starts(starts, hs)

    def _u_stage(self, lstate, hs, starts, key):
        """Select, top up and evaluate the next pseudo set, clear C (lines 24-31); and the
        frontier: goal distances of the new pseudo states and of the states the learner
        considered since the last U-stage."""
        hs = self.pseudo.select(hs)
        e_pseudo = self.evaluator(self.learner.policy(lstate), jnp.maximum(hs.pseudo, 0), key)
        valid = hs.pseudo >= 0
        pseudo_cells = jnp.where(valid, self.pseudo.cells[jnp.maximum(hs.pseudo, 0)], self.n_cells)
        per_cell = jnp.zeros(self.n_cells, jnp.int32).at[pseudo_cells].add(1, mode="drop")
        frontier = {
            "frontier_pseudo": distance_quantiles(per_cell, self.goal_distance),
            "frontier_considered": distance_quantiles(
                lstate.considered - hs.considered_mark, self.goal_distance
            ),
        }
        hs = hs.replace(e_pseudo=jnp.where(valid, e_pseudo, 0.0), considered_mark=lstate.considered)
        return hs, self.refresh_starts(starts, hs), frontier

    def _stages(self, carry: Carry, evaluate: bool, select: bool) -> tuple[Carry, dict]:
        """The L-stage (``evaluate``), then the U-stage (``select``), for all seeds."""
        keys = jax.vmap(lambda k: jax.random.split(k, 3))(carry.key)
        hs, starts, record = carry.hook, carry.starts, {}
        if evaluate:
            hs, starts = jax.vmap(self._l_stage)(carry.learner, hs, starts, keys[:, 1])
            record.update(e_orig=hs.e_orig, psi=hs.psi)
        if select:
            hs, starts, frontier = jax.vmap(self._u_stage)(carry.learner, hs, starts, keys[:, 2])
            record.update(pseudo=hs.pseudo, pseudo_qual=hs.pseudo_qual, e_pseudo=hs.e_pseudo, **frontier)
        return carry.replace(hook=hs, starts=starts, key=keys[:, 0]), record

    def _stage_point(self, carry: Carry):
        return self._stages(carry, True, self.config.stage.restarts)

    def _group_impl(self, carry: Carry, n_blocks: int, stages: bool, select: bool):
        carry = carry.replace(learner=jax.vmap(self.learner.reset_metrics)(carry.learner))

        def one(carry, _):
            carry, records = self.trainer.block(carry, self.block)
            if stages:
                carry, stage_record = self._stages(carry, True, False)
                records = {**records, **stage_record}
            return carry, records

        carry, records = jax.lax.scan(one, carry, None, length=n_blocks)
        records = {**records, **jax.vmap(self.learner.diagnostics)(carry.learner)}  # [S] each
        extra = {}
        if select:
            carry, extra = self._stages(carry, False, True)
        return carry, records, extra

    # --- the run -----------------------------------------------------------------------
    def init(self, key: jax.Array) -> Carry:
        hook_init = None
        if self.staged:
            hook_init = lambda k: self.pseudo.init(k, self.n_orig)
        return self.trainer.init(
            key, self.config.seeds, self.initial_starts(), hook_init, shard=self.config.shard_seeds
        )

    def plan(self) -> list[dict]:
        """The run as a list of jitted calls, each ending at a snapshot boundary, at W, or
        at a selection point W + kU: {"blocks", "stages", "select", "end"}; the stage point
        at W is {"point": True, "end": W}."""
        cfg, stage, block = self.config, self.config.stage, self.block
        ends = set(range(cfg.snapshot_every, cfg.episodes + 1, cfg.snapshot_every)) | {cfg.episodes}
        selections = set()
        if self.staged:
            ends.add(min(stage.W, cfg.episodes))
            if stage.restarts:
                selections = set(range(stage.W + stage.U, cfg.episodes, stage.U))
                ends |= selections
        calls, start = [], 0
        for end in sorted(e for e in ends if e > 0):
            staged_call = self.staged and start >= stage.W
            calls.append(
                {
                    "blocks": (end - start) // block,
                    "stages": staged_call,
                    "select": end in selections,
                    "end": end,
                }
            )
            if self.staged and end == stage.W:
                calls.append({"point": True, "end": end})
            start = end
        if self.staged and stage.W == 0:
            calls.insert(0, {"point": True, "end": 0})
        return calls

    def call(self, carry: Carry, step: dict):
        """Run one planned call: returns the carry, block records [blocks, S, L] (with the
        learner's per-call diagnostics ``loss``, ``q_abs_max``, ``params_finite``: [S]) and the
        stage records (per block for the L-stage, once for a selection, with the frontier
        ``frontier_pseudo`` / ``frontier_considered``: [S, 3] goal distances, min / 10th
        percentile / median). ``carry`` is donated: use the returned one."""
        if step.get("point"):
            carry, record = self._point(carry)
            return carry, {}, record
        return self._group(carry, n_blocks=step["blocks"], stages=step["stages"], select=step["select"])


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


def train(config: RunConfig, key: jax.Array) -> tuple[Carry, dict]:
    """A whole run, ``config.seeds`` seeds vmapped: the final carry and the records of every
    call, concatenated along the episode axis ([S, episodes] for the per-episode ones);
    ``stages``: each call's stage records; ``calls``: each training call's diagnostics
    (mean loss, max |Q|, finite parameters, per seed). A seed whose learner goes
    non-finite raises DivergenceError (``on_divergence="stop"``) or is listed in
    ``diverged_seeds`` (``"mark"``)."""
    run = Run(config)
    carry = run.init(key)
    episodes, stages, calls, marked = [], [], [], {}
    start = 0
    for step in run.plan():
        carry, records, extra = run.call(carry, step)
        if records:
            episodes.append(
                {k: np.asarray(records[k]) for k in ("discounted_return", "length", "outcome", "region")}
            )
            calls.append({k: np.asarray(records[k]) for k in ("loss", "q_abs_max", "params_finite")})
            for seed, what in diverged(records).items():
                if config.on_divergence == "stop":
                    raise DivergenceError(f"seed {seed} diverged in episodes {start}-{step['end']}: {what}")
                marked.setdefault(seed, step["end"])
        stages.append(jax.tree.map(np.asarray, extra))
        start = step["end"]
    per_episode = {
        k: np.concatenate([np.concatenate(list(r[k]), axis=-1) for r in episodes], -1) for k in episodes[0]
    }
    return carry, {**per_episode, "stages": stages, "calls": calls, "diverged_seeds": sorted(marked)}
