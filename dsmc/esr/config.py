"""A whole run's configuration (``RunConfig``): task, budget, seeds, learner and its
hyperparameters, the stage method; and what follows from it without building the run (the
replay a method needs, the replay's memory)."""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable

import jax
import numpy as np

from agents.dqn import DQN, DQNConfig
from agents.ppo import PPO, PPOConfig
from dsmc.esr.schedule import Schedule
from dsmc.esr.stages import MAX_EPISODES, StageConfig
from racetrack_jax import COLLISION_RULES, EnvParams, Racetrack, load_track
from racetrack_jax.env import MAX_STEPS
from racetrack_jax.fields import INT32_MAX, Choice, Flag, Instance, Number, Text, check_fields

DIVERGENCE_ACTIONS = ("stop", "mark")


@dataclasses.dataclass(frozen=True)
class LearnerKind:
    """What a run's ``learner`` name means, in one place: ``section``, the RunConfig field
    of its hyperparameters (``dqn`` or ``ppo``); ``replay``, the DQN replay it stores into
    where no method sets region priorities (None: on-policy, no replay, so no EPR); ``psi_min``,
    its psi floor unless the stage sets one (Appendix A.1: 0.2 for DQN, 0.4 for PPO); and
    ``build(env, env_params, hyperparameters, episodes)``, the learner (``agents.loop.Learner``)."""

    section: str
    replay: str | None
    psi_min: float
    build: Callable


LEARNER_KINDS = {
    "dqn": LearnerKind(section="dqn", replay="uniform", psi_min=0.2, build=DQN),
    "dqnpr": LearnerKind(section="dqn", replay="td", psi_min=0.2, build=DQN),
    "ppo": LearnerKind(section="ppo", replay=None, psi_min=0.4, build=PPO),
}


MAX_SEEDS = 1024  # seeds of one run (one vmapped batch)

RUN_FIELDS = {
    "map": Text(),
    "noise": Number(0.0, 1.0),
    "random_start": Flag(),
    "max_steps": Number(1, MAX_STEPS, whole=True),
    "episodes": Number(1, MAX_EPISODES, whole=True),
    "seeds": Number(1, MAX_SEEDS, whole=True),
    "first_seed": Number(0, INT32_MAX - MAX_SEEDS, whole=True),
    "learner": Choice(LEARNER_KINDS),  # the registry: one entry adds a learner
    "stage": Instance(StageConfig),
    "dqn": Instance(DQNConfig),
    "ppo": Instance(PPOConfig),
    "snapshot_every": Number(1, MAX_EPISODES, whole=True),
    "snapshot_average": Number(1, 1000, whole=True),
    "collision": Choice(COLLISION_RULES),
    "penalize_standing_still": Flag(),
    "on_divergence": Choice(DIVERGENCE_ACTIONS),
    "shard_seeds": Flag(),
}


def replay_mode(learner: str, stage: StageConfig) -> str | None:
    """The replay a (learner, method) needs: EPR's region priorities, else the learner's
    own (DQNPR's TD priorities, DQN's uniform draws; None for PPO)."""
    return "region" if stage.needs_region_priorities else LEARNER_KINDS[learner].replay


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """A whole run: task, budget, seeds, the learner and its hyperparameters, the stage
    method. ``dqn.replay`` follows from ``learner`` and the method unless set; a setting
    that contradicts them is refused.

    ``snapshot_average`` (the project's option; 1, the thesis's protocol, by default): the
    final evaluation scores, at each snapshot, the policy of the mean of the network
    parameters stored at it and the ``snapshot_average - 1`` snapshots before it (fewer at
    the start), each seed's own: Polyak-Ruppert averaging of the iterates (Polyak and
    Juditsky 1992; SWA, Izmailov et al. 2018), which training does not see. On
    hansen-bigger the greedy policy of one snapshot to the next, 1,000 episodes apart, moved
    by up to 0.7 of the optimum's initial GRP (docs/esr-plus.md); the mean of nearby
    iterates damps that noise of the last updates. Each snapshot's own policy is scored too
    (the curves' ``snapshot_initial_grp_single``), so one run gives both protocols."""

    map: str = "maze"
    noise: float = 0.25
    random_start: bool = False
    max_steps: int = 100
    episodes: int = 100_000
    seeds: int = 5
    first_seed: int = 0  # the run's seeds are first_seed .. first_seed + seeds - 1 (their keys)
    learner: str = "dqn"
    stage: StageConfig = StageConfig()
    dqn: DQNConfig = DQNConfig()
    ppo: PPOConfig = PPOConfig()
    snapshot_every: int = 1_000
    snapshot_average: int = 1  # the final evaluation's policies: see the class docstring
    collision: str = "first-hit"  # racetrackgym's rule, or "any-wall" (the thesis's written one)
    penalize_standing_still: bool = False  # racetrackgym's -pss reward option (EnvParams)
    on_divergence: str = "stop"  # a seed's non-finite parameters stop the run, or "mark" it
    shard_seeds: bool = False  # lay the seed axis over the local devices

    def __post_init__(self):
        check_fields(self, RUN_FIELDS)
        if self.episodes * self.max_steps > INT32_MAX:
            raise ValueError(
                f"RunConfig: episodes x max_steps ({self.episodes} x {self.max_steps}) must stay within "
                f"{INT32_MAX} (a seed's steps are counted in int32)"
            )
        stage = self.stage
        if self.penalize_standing_still and stage.staged and stage.prop != "grp":
            raise ValueError(
                "penalize_standing_still changes the returns, which R stages rescale from [crash, goal] "
                "reward: use it with prop = 'grp' or without stages"
            )
        kind = self.kind
        if kind.section == "dqn" and self.dqn.lr_fall == "progress" and not stage.staged:
            raise ValueError(
                "lr_fall = 'progress' follows the start line's E(J_O), which only the stages "
                f"measure: use it with a staged method, not {stage.method!r}"
            )
        if stage.needs_region_priorities and kind.replay is None:
            with_replay = ", ".join(n for n, k in LEARNER_KINDS.items() if k.replay is not None)
            raise ValueError(
                f"{stage.method} needs a replay buffer: use it with {with_replay}, not {self.learner}"
            )
        wanted = replay_mode(self.learner, stage)
        if kind.section == "dqn" and self.dqn.replay not in (None, wanted):
            raise ValueError(
                f"learner {self.learner!r} with method {stage.method!r} needs replay {wanted!r}, "
                f"not {self.dqn.replay!r} (leave it unset)"
            )
        if self.psi_min > 1 - stage.psi_max:
            raise ValueError(f"psi_min ({self.psi_min}) must be at most 1 - psi_max")
        block = stage.block
        if self.episodes % block:
            raise ValueError(f"episodes ({self.episodes}) must be a multiple of L ({block})")
        if self.snapshot_every % block:
            raise ValueError(f"snapshot_every ({self.snapshot_every}) must be a multiple of L ({block})")
        if stage.staged and stage.W >= self.episodes:
            raise ValueError(
                f"method {stage.method!r} would never run a stage: its first comes after W = {stage.W} "
                f"episodes (then every L = {block}{f', U = {stage.U}' if stage.restarts else ''}), and the run "
                f"has {self.episodes}; train for more episodes or set a smaller W"
            )

    @property
    def env_params(self) -> EnvParams:
        """The task's parameters; the discount is the learner's gamma, so that training, the
        records and DSMC's returns use one discount."""
        gamma = self.learner_config.gamma
        return EnvParams(
            noise_prob=self.noise,
            max_steps=self.max_steps,
            random_start=self.random_start,
            collision=self.collision,
            discount=gamma,
            penalize_standing_still=self.penalize_standing_still,
        )

    @property
    def schedule(self) -> Schedule:
        """The W / L / U schedule of the run's stages (``dsmc.esr.schedule``)."""
        stage = self.stage
        return Schedule(
            episodes=self.episodes,
            W=stage.W,
            L=stage.block,
            U=stage.U,
            staged=stage.staged,
            restarts=stage.restarts,
        )

    def original_cells(self, track) -> np.ndarray:
        """The cells of the original initial states I, at rest (int32[n, 2]): every free
        cell with ``random_start``, else the start line."""
        return track.free_cells if self.random_start else track.start_cells

    @property
    def kind(self) -> LearnerKind:
        return LEARNER_KINDS[self.learner]

    @property
    def learner_config(self) -> DQNConfig | PPOConfig:
        """The learner's hyperparameters (its section), a DQN's with the replay its method needs."""
        if self.kind.section == "ppo":
            return self.ppo
        return dataclasses.replace(self.dqn, replay=replay_mode(self.learner, self.stage))

    @property
    def psi_min(self) -> float:
        """psi's floor: the stage's, else the learner's default (Appendix A.1)."""
        return self.stage.psi_floor(self.kind.psi_min)

    def build_learner(self, env: Racetrack, env_params: EnvParams):
        """The run's learner (``agents.loop.Learner``)."""
        return self.kind.build(env, env_params, self.learner_config, self.episodes)


def learner_memory(config: RunConfig) -> float:
    """Bytes of every seed's learner state, without allocating it: its networks, their
    optimiser moments and target copies, and its replay buffers, from the shapes of the
    learner's ``init`` (``jax.eval_shape``: traced, not run)."""
    return config.seeds * _seed_state_bytes(
        config.map, config.learner, config.learner_config, config.episodes, config.max_steps
    )


@functools.lru_cache(maxsize=256)  # a grid's agent types share a few learner configurations
def _seed_state_bytes(map_name: str, learner: str, learner_config, episodes: int, max_steps: int) -> float:
    env = Racetrack(load_track(map_name))
    built = LEARNER_KINDS[learner].build(env, EnvParams(max_steps=max_steps), learner_config, episodes)
    shapes = jax.eval_shape(built.init, jax.random.key(0))
    return float(sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(shapes) if hasattr(x, "dtype")))


def records_memory(config: RunConfig) -> float:
    """Bytes of a run's per-episode records (every seed): 4 records of 4 bytes per episode
    on the device, and as much again on the host while a call's results are copied out."""
    return 2 * 16.0 * config.episodes * config.seeds
