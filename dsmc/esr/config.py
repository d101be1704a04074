"""A whole run's configuration (``RunConfig``): task, budget, seeds, learner and its
hyperparameters, the stage method; and what follows from it without building the run (the
replay a method needs, the replay's memory)."""

from __future__ import annotations

import dataclasses

import numpy as np

from agents.dqn import DQN, DQNConfig
from agents.ppo import PPOConfig
from dsmc.esr.stages import MAX_EPISODES, StageConfig
from racetrack_jax import COLLISION_RULES, EnvParams, Racetrack, load_track
from racetrack_jax.env import MAX_STEPS
from racetrack_jax.fields import INT32_MAX, Choice, Flag, Instance, Number, Text, check_fields

LEARNERS = ("dqn", "dqnpr", "ppo")
DIVERGENCE_ACTIONS = ("stop", "mark")


MAX_SEEDS = 1024  # seeds of one run (one vmapped batch)

RUN_FIELDS = {
    "map": Text(),
    "noise": Number(0.0, 1.0),
    "random_start": Flag(),
    "max_steps": Number(1, MAX_STEPS, whole=True),
    "episodes": Number(1, MAX_EPISODES, whole=True),
    "seeds": Number(1, MAX_SEEDS, whole=True),
    "first_seed": Number(0, INT32_MAX - MAX_SEEDS, whole=True),
    "learner": Choice(LEARNERS),
    "stage": Instance(StageConfig),
    "dqn": Instance(DQNConfig),
    "ppo": Instance(PPOConfig),
    "snapshot_every": Number(1, MAX_EPISODES, whole=True),
    "collision": Choice(COLLISION_RULES),
    "penalize_standing_still": Flag(),
    "on_divergence": Choice(DIVERGENCE_ACTIONS),
    "shard_seeds": Flag(),
}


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
    first_seed: int = 0  # the run's seeds are first_seed .. first_seed + seeds - 1 (their keys)
    learner: str = "dqn"
    stage: StageConfig = StageConfig()
    dqn: DQNConfig = DQNConfig()
    ppo: PPOConfig = PPOConfig()
    snapshot_every: int = 1_000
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
        gamma = self.ppo.gamma if self.learner == "ppo" else self.dqn.gamma
        return EnvParams(
            noise_prob=self.noise,
            max_steps=self.max_steps,
            random_start=self.random_start,
            collision=self.collision,
            discount=gamma,
            penalize_standing_still=self.penalize_standing_still,
        )

    def stage_counts(self) -> tuple[int, int]:
        """(L-stages, U-stages) one seed runs (``dsmc.esr.hooks.ESRHooks.on_boundary``'s
        schedule): the L-stage at every e = W + bL <= episodes, the U-stage at every W + jU <
        episodes; (0, 0) without stages."""
        stage = self.stage
        if not stage.staged or self.episodes < stage.W:
            return 0, 0
        n_l = (self.episodes - stage.W) // stage.block + 1
        n_u = -(-(self.episodes - stage.W) // stage.U) if stage.restarts else 0
        return n_l, n_u

    def original_cells(self, track) -> np.ndarray:
        """The cells of the original initial states I, at rest (int32[n, 2]): every free
        cell with ``random_start``, else the start line."""
        return track.free_cells if self.random_start else track.start_cells

    @property
    def dqn_config(self) -> DQNConfig:
        return dataclasses.replace(self.dqn, replay=replay_mode(self.learner, self.stage))


def replay_memory(config: RunConfig) -> float:
    """Bytes of replay memory of a whole run (every seed), without building the run."""
    if config.learner == "ppo":
        return 0.0
    env = Racetrack(load_track(config.map))
    return config.seeds * DQN(env, config.env_params, config.dqn_config, config.episodes).replay_bytes


def records_memory(config: RunConfig) -> float:
    """Bytes of a run's per-episode records (every seed): 4 records of 4 bytes per episode
    on the device, and as much again on the host while a call's results are copied out."""
    return 2 * 16.0 * config.episodes * config.seeds
