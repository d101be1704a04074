"""Random network distillation (thesis section 5.3.4): novelty(s) is the squared error of a
trained predictor against a fixed, randomly initialised target network of the same shape."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import optax
from flax import struct

from agents.networks import MLP, input_scale
from racetrack_jax import OBS_SIZE, Racetrack


@dataclasses.dataclass(frozen=True)
class RNDConfig:
    embedding: int = 16
    hidden: tuple[int, ...] = (64, 64)
    lr: float = 1e-3


@struct.dataclass
class RNDState:
    target_params: dict
    predictor_params: dict
    opt_state: optax.OptState


class RND:
    def __init__(self, env: Racetrack, config: RNDConfig = RNDConfig()):
        self.config = config
        self.network = MLP(out=config.embedding, hidden=config.hidden, scale=input_scale(env))
        self.optimizer = optax.adam(config.lr)

    def init(self, key: jax.Array) -> RNDState:
        k_target, k_predictor = jax.random.split(key)
        dummy = jnp.zeros((1, OBS_SIZE))
        predictor = self.network.init(k_predictor, dummy)
        return RNDState(
            target_params=self.network.init(k_target, dummy),
            predictor_params=predictor,
            opt_state=self.optimizer.init(predictor),
        )

    def novelty(self, state: RNDState, obs: jax.Array) -> jax.Array:
        """Mean squared prediction error per observation (float32[...])."""
        target = self.network.apply(state.target_params, obs)
        return jnp.mean((self.network.apply(state.predictor_params, obs) - target) ** 2, -1)

    def train(self, state: RNDState, obs: jax.Array, weight: jax.Array | float = 1.0) -> RNDState:
        """One Adam step of the predictor towards the target on visited ``obs`` [..., 15]."""
        weight = jnp.broadcast_to(jnp.asarray(weight, jnp.float32), obs.shape[:-1])

        def loss(params):
            target = self.network.apply(state.target_params, obs)
            err = jnp.mean((self.network.apply(params, obs) - target) ** 2, -1)
            return jnp.sum(weight * err) / jnp.maximum(weight.sum(), 1e-6)

        grads = jax.grad(loss)(state.predictor_params)
        updates, opt_state = self.optimizer.update(grads, state.opt_state, state.predictor_params)
        return state.replace(
            predictor_params=optax.apply_updates(state.predictor_params, updates), opt_state=opt_state
        )
