"""PPO, single environment (thesis Algorithm 4): every K steps, M epochs of clipped
policy-gradient and critic steps on those K transitions, with GAE advantages; separate
actor and critic networks and optimizers. Driven by ``agents.loop`` like DQN."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import optax
from flax import struct

from agents import sampling
from agents.diagnostics import LearnerMetrics, diagnostics
from agents.loop import Transition
from agents.networks import MAX_WIDTH, MLP, input_scale
from racetrack_jax import N_ACTIONS, OBS_SIZE, RUNNING, EnvParams, Racetrack, is_terminal, transition_reward
from racetrack_jax.fields import Flag, Number, Sizes, check_fields
from racetrack_jax.policy import GreedyPolicy


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """Appendix A.1 defaults: K = 4, M = 4, clip 0.2, GAE lambda 0.9, gamma 0.99, Adam
    actor 5e-4 and critic 1e-3, entropy weight 1e-3. ``cap_terminal`` (default on, as for
    DQN): the step-cap transition is terminal, no bootstrap from its next state (the thesis:
    after 100 steps the agent "earns a reward of 0, and the episode ends").

    ``normalize_advantages`` (the project's option, off by default as Algorithm 4 has none):
    each update's advantages standardised over its valid steps, as Stable-Baselines3 and
    CleanRL do per minibatch. Adam's step is blind to the loss's scale, so what it changes
    is the entropy bonus's weight beside the advantages (returns here reach 100) and their
    mean. Measured on river-deadend (``experiments.ppo_diagnosis``, docs/reproduction.md):
    it did not help; the actor's entropy at the start cells is near 0 within 2,000 episodes
    with it (entropy weight 1e-3 or 1e-2) as without."""

    actor_lr: float = 5e-4
    critic_lr: float = 1e-3
    update_every: int = 4
    epochs: int = 4
    clip: float = 0.2
    gae_lambda: float = 0.9
    gamma: float = 0.99
    entropy: float = 1e-3
    hidden: tuple[int, ...] = (64, 64)
    scale_inputs: bool = True  # PPO learned clearly worse on raw features (docs/measurements.md)
    cap_terminal: bool = True
    normalize_advantages: bool = False

    def __post_init__(self):
        check_fields(self, PPO_FIELDS)


PPO_FIELDS = {
    "actor_lr": Number(0.0, 1.0, open_low=True),
    "critic_lr": Number(0.0, 1.0, open_low=True),
    "update_every": Number(1, 10_000, whole=True),
    "epochs": Number(1, 1_000, whole=True),
    "clip": Number(0.0, 10.0, open_low=True),
    "gae_lambda": Number(0.0, 1.0),
    "gamma": Number(0.0, 1.0, open_low=True),
    "entropy": Number(0.0, 10.0),
    "hidden": Sizes(1, MAX_WIDTH),
    "scale_inputs": Flag(),
    "cap_terminal": Flag(),
    "normalize_advantages": Flag(),
}


@struct.dataclass
class PPOState:
    actor_params: dict
    critic_params: dict
    actor_opt: optax.OptState
    critic_opt: optax.OptState
    rollout: Transition  # the last K transitions ([K] arrays)
    logp: jax.Array  # float32[K]: log pi_old(a | s)
    valid: jax.Array  # bool[K]
    episodes: jax.Array
    considered: jax.Array  # int32[H * W]: states in updates per map cell
    updates: jax.Array
    metrics: LearnerMetrics  # since the last reset_metrics; q_abs_max: max |V(s)|


def gae(delta: jax.Array, cont: jax.Array, discount: float) -> jax.Array:
    """A_t = delta_t + discount * cont_t * A_{t+1}, backwards over a short rollout."""

    def back(next_adv, x):
        d, c = x
        adv = d + discount * c * next_adv
        return adv, adv

    return jax.lax.scan(back, jnp.float32(0), (delta, cont), reverse=True)[1]


class PPO:
    def __init__(self, env: Racetrack, env_params: EnvParams, config: PPOConfig, episodes: int):
        self.env, self.env_params, self.config = env, env_params, config
        self.episodes = episodes
        self.update_every = config.update_every
        self.act_uniforms = 1
        self.update_words = 0  # full-batch epochs: the update draws nothing
        scale = input_scale(env) if config.scale_inputs else None
        self.actor = MLP(out=N_ACTIONS, hidden=config.hidden, scale=scale)
        self.critic = MLP(out=1, hidden=config.hidden, scale=scale)
        self.actor_opt = optax.adam(config.actor_lr)
        self.critic_opt = optax.adam(config.critic_lr)

    def init(self, key: jax.Array) -> PPOState:
        k_actor, k_critic = jax.random.split(key)
        dummy = jnp.zeros((1, OBS_SIZE))
        actor_params = self.actor.init(k_actor, dummy)
        critic_params = self.critic.init(k_critic, dummy)
        k = self.config.update_every
        pair = jnp.zeros((k, 2), jnp.int32)
        rollout = Transition(
            pos=pair, vel=pair, action=jnp.zeros(k, jnp.int32), noisy=jnp.zeros(k, bool), next_pos=pair,
            next_vel=pair, outcome=jnp.zeros(k, jnp.int32), region=jnp.zeros(k, jnp.int32),
        )  # fmt: skip
        return PPOState(
            actor_params=actor_params,
            critic_params=critic_params,
            actor_opt=self.actor_opt.init(actor_params),
            critic_opt=self.critic_opt.init(critic_params),
            rollout=rollout,
            logp=jnp.zeros(k),
            valid=jnp.zeros(k, bool),
            episodes=jnp.int32(0),
            considered=jnp.zeros(self.env.track.grid.size, jnp.int32),
            updates=jnp.int32(0),
            metrics=LearnerMetrics.zero(),
        )

    def value(self, state: PPOState, obs: jax.Array) -> jax.Array:
        """The critic's V(s) (the value strategy's state value)."""
        return self.critic.apply(state.critic_params, obs)[..., 0]

    def policy(self, state: PPOState) -> GreedyPolicy:
        """The deterministic (argmax) policy that DSMC evaluates."""
        return GreedyPolicy(apply_fn=self.actor.apply, params=state.actor_params)

    def act(self, state: PPOState, obs: jax.Array, u: jax.Array) -> tuple[jax.Array, dict]:
        """a ~ pi(. | s) from one uniform, with {"value": V(s), "logp": log pi(a | s)}."""
        logits = self.actor.apply(state.actor_params, obs)
        log_pi = jax.nn.log_softmax(logits)
        action = sampling.categorical(jnp.exp(log_pi), u[0])
        logp = log_pi[action]
        return action, {"value": self.value(state, obs), "logp": logp}

    def store(self, state: PPOState, items: Transition, info, region_priority, active) -> PPOState:
        """The K transitions of a chunk are the rollout of the next update."""
        rollout = jax.tree.map(lambda column, value: value.astype(column.dtype), state.rollout, items)
        return state.replace(rollout=rollout, logp=info["logp"], valid=active)

    def update(self, state: PPOState, words: jax.Array, active: jax.Array, progress: jax.Array) -> PPOState:
        """M epochs on the rollout (Algorithm 4 lines 7-14); steps of an idle seed are masked.
        ``progress``: the run's (the loop's contract); no schedule of PPO follows it."""
        cfg, env = self.config, self.env
        item, valid = state.rollout, state.valid.astype(jnp.float32)
        obs = env.observation(item.pos, item.vel)
        next_obs = env.observation(item.next_pos, item.next_vel)
        reward = transition_reward(item.outcome, item.vel, item.next_vel, self.env_params)
        value = self.value(state, obs)
        next_value = jnp.where(is_terminal(item.outcome, cfg.cap_terminal), 0.0, self.value(state, next_obs))
        delta = (reward + cfg.gamma * next_value - value) * valid
        cont = (item.outcome == RUNNING).astype(jnp.float32) * valid  # no credit across episodes
        advantage = gae(delta, cont, cfg.gamma * cfg.gae_lambda)
        returns = advantage + value
        weight = valid / jnp.maximum(valid.sum(), 1.0)
        if cfg.normalize_advantages:  # static: the config is part of the compiled program
            mean = jnp.sum(weight * advantage)
            std = jnp.sqrt(jnp.sum(weight * (advantage - mean) ** 2))
            advantage = (advantage - mean) / (std + 1e-8) * valid

        def actor_loss(params):
            logits = self.actor.apply(params, obs)
            logp_all = jax.nn.log_softmax(logits)
            logp = jnp.take_along_axis(logp_all, item.action[:, None], -1)[:, 0]
            ratio = jnp.exp(logp - state.logp)
            clipped = jnp.clip(ratio, 1 - cfg.clip, 1 + cfg.clip)
            surrogate = jnp.minimum(ratio * advantage, clipped * advantage)
            entropy = -(jnp.exp(logp_all) * logp_all).sum(-1)
            return -jnp.sum(weight * (surrogate + cfg.entropy * entropy))

        def critic_loss(params):
            return jnp.sum(weight * (self.critic.apply(params, obs)[:, 0] - returns) ** 2)

        def epoch(carry, _):
            actor_params, critic_params, actor_opt, critic_opt = carry
            a_loss, a_grads = jax.value_and_grad(actor_loss)(actor_params)
            c_loss, c_grads = jax.value_and_grad(critic_loss)(critic_params)
            a_updates, actor_opt = self.actor_opt.update(a_grads, actor_opt, actor_params)
            c_updates, critic_opt = self.critic_opt.update(c_grads, critic_opt, critic_params)
            carry = (
                optax.apply_updates(actor_params, a_updates),
                optax.apply_updates(critic_params, c_updates),
                actor_opt,
                critic_opt,
            )
            return carry, a_loss + c_loss

        carry = (state.actor_params, state.critic_params, state.actor_opt, state.critic_opt)
        (actor_params, critic_params, actor_opt, critic_opt), losses = jax.lax.scan(
            epoch, carry, None, length=cfg.epochs
        )
        width = env.track.shape[1]
        cells = item.pos[:, 0] * width + item.pos[:, 1]
        new = state.replace(
            actor_params=actor_params,
            critic_params=critic_params,
            actor_opt=actor_opt,
            critic_opt=critic_opt,
            valid=jnp.zeros_like(state.valid),
            considered=state.considered.at[cells].add(state.valid.astype(jnp.int32)),
            updates=state.updates + 1,
            metrics=LearnerMetrics(
                loss_sum=state.metrics.loss_sum + losses.mean(),
                steps=state.metrics.steps + 1,
                q_abs_max=jnp.maximum(state.metrics.q_abs_max, jnp.abs(value).max()),
            ),
        )
        ready = jnp.any(state.valid)
        return jax.tree.map(lambda a, b: jnp.where(ready, a, b), new, state)

    def end_episode(self, state: PPOState, finished: jax.Array) -> PPOState:
        return state.replace(episodes=state.episodes + finished)

    def reset_metrics(self, state: PPOState) -> PPOState:
        return state.replace(metrics=LearnerMetrics.zero())

    def diagnostics(self, state: PPOState) -> dict:
        """Mean actor + critic loss, max |V|, finite parameters (``agents.diagnostics``)."""
        return diagnostics(state.metrics, (state.actor_params, state.critic_params))
