"""The block-compiled, seed-vmapped training loop that drives any learner, with or without
DSMC evaluation stages.

All seeds advance one environment step together. A *block* ends when every seed has
finished ``n`` episodes; a seed that is done for the block is masked (its state stays)
until the others finish. The loop is written at the batch level: per-seed work is
``jax.vmap``-ed inside one ``lax.while_loop`` whose body is K environment steps (a
``lax.scan``) followed by the gradient update: the every-K-steps cadence is the loop's
structure, common to all seeds, so the update is never a select computed on every step
(nor a cond). The step counter is one scalar. Evaluation stages run between blocks.
Per chunk of K steps, one PRNG call draws every uniform the steps need, and the K
transitions reach the learner (and the episode records their arrays) in one write: on CPU
the cost of a step is mostly its number of kernels (``python -m experiments.bench train``).

Episodes start in a region drawn from the per-seed ``Starts`` table (a categorical over
regions, each a fixed state): the plain baselines use the track's start cells (or every
free cell with random restart), EID / EIDP rewrite the probabilities and add pseudo
initial states between blocks, and each stored transition gets its region's ``priority``
(EPR). A ``hook`` sees every transition (ESR's candidate collection).
"""

from __future__ import annotations

from typing import Any, Protocol

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from agents import sampling
from agents.replay import Transition
from racetrack_jax import EnvParams, EnvState, Racetrack

GAMMA = 0.99


class Learner(Protocol):
    """What the loop needs of a learner (``agents.dqn.DQN``, ``agents.ppo.PPO``).
    ``act`` gets ``act_uniforms`` uniforms in [0, 1) instead of a key (``agents.sampling``)."""

    update_every: int
    act_uniforms: int

    def init(self, key: jax.Array) -> Any: ...
    def act(self, state: Any, obs: jax.Array, u: jax.Array) -> tuple[jax.Array, dict]: ...
    def store(self, state, items: Transition, info: dict, priority, active) -> Any: ...
    def update(self, state: Any, key: jax.Array, active: jax.Array) -> Any: ...
    def end_episode(self, state: Any, finished: jax.Array) -> Any: ...


class Hook(Protocol):
    """Sees every transition of every seed (``dsmc.pseudo`` candidate collection), with
    ``uniforms`` uniforms in [0, 1) of its own per step."""

    uniforms: int

    def observe(
        self, hook_state, learner, learner_state, item: Transition, info: dict, start_region, active, u
    ): ...


@struct.dataclass
class Starts:
    """Start regions of one seed: episode starts draw a region with probability ``prob``
    and start in its state; transitions are stored with the region's ``priority``."""

    pos: jax.Array  # int32[R, 2]
    vel: jax.Array  # int32[R, 2]
    prob: jax.Array  # float32[R], sums to 1
    priority: jax.Array  # float32[R]


def uniform_starts(pos, vel) -> Starts:
    pos, vel = jnp.asarray(pos, jnp.int32), jnp.asarray(vel, jnp.int32)
    n = pos.shape[0]
    return Starts(pos=pos, vel=vel, prob=jnp.full(n, 1.0 / n), priority=jnp.ones(n))


def default_starts(env: Racetrack, params: EnvParams) -> Starts:
    """The task's own initial distribution: start cells at rest, or every free cell at
    rest with random restart (the same distribution as ``Racetrack.reset``)."""
    cells = env.track.free_cells if bool(params.random_start) else env.track.start_cells
    return uniform_starts(cells, np.zeros_like(cells))


@struct.dataclass
class Carry:
    """Everything a run carries between blocks (a checkpoint is this pytree)."""

    learner: Any  # per seed
    hook: Any  # per seed (None without stages)
    starts: Starts  # per seed
    env_state: EnvState  # per seed
    region: jax.Array  # int32[S]: start region of the running episode
    key: jax.Array  # [S] keys
    step: jax.Array  # int32 scalar, common to all seeds
    episodes: jax.Array  # int32 scalar: episodes each seed has finished


def _start(env, starts: Starts, cdf: jax.Array, u: jax.Array):
    """A fresh episode in a region drawn from ``cdf`` (the cumulated ``starts.prob``)."""
    region = sampling.from_cdf(cdf, u)
    _, state = env.reset_to(starts.pos[region], starts.vel[region])
    return region, state


def _fresh_start(env, starts: Starts, key: jax.Array):
    return _start(env, starts, jnp.cumsum(starts.prob), jax.random.uniform(key))


def shard_seeds(tree, n_seeds: int):
    """Lay the seed axis (every leaf's leading axis; scalars are replicated) over all
    local devices when they divide it, so that jitted blocks run the seeds in parallel
    (on CPU: ``XLA_FLAGS=--xla_force_host_platform_device_count=N``). Otherwise as is.
    On a 2-core CPU this measured slower than one device (the seeds synchronise at every
    environment step), so it is opt-in; it is meant for several accelerators."""
    devices = jax.local_devices()
    if len(devices) < 2 or n_seeds % len(devices):
        return tree
    mesh = jax.sharding.Mesh(np.array(devices), ("seed",))
    by_seed = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("seed"))
    replicated = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())
    return jax.tree.map(lambda x: jax.device_put(x, by_seed if jnp.ndim(x) else replicated), tree)


class Trainer:
    """Builds the jitted block function for one (env, params, learner, hook) combination."""

    def __init__(self, env: Racetrack, env_params: EnvParams, learner: Learner, hook: Hook | None = None):
        self.env, self.env_params, self.learner, self.hook = env, env_params, learner, hook

    def init(
        self, key: jax.Array, n_seeds: int, starts: Starts, hook_init=None, shard: bool = False
    ) -> Carry:
        """A fresh carry for ``n_seeds`` seeds from one key (seed i uses fold_in(key, i));
        ``shard`` lays the seed axis over the local devices (``shard_seeds``)."""
        seed_keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(n_seeds))
        init_keys, run_keys = jax.vmap(lambda k: jax.random.split(k))(seed_keys).transpose(1, 0)
        learner = jax.vmap(self.learner.init)(init_keys)
        hook = None if hook_init is None else jax.vmap(hook_init)(init_keys)
        starts = jax.tree.map(lambda x: jnp.broadcast_to(x, (n_seeds, *x.shape)), starts)
        region, env_state = jax.vmap(lambda s, k: _fresh_start(self.env, s, k))(starts, run_keys)
        carry = Carry(
            learner=learner,
            hook=hook,
            starts=starts,
            env_state=env_state,
            region=region,
            key=run_keys,
            step=jnp.int32(0),
            episodes=jnp.int32(0),
        )
        return shard_seeds(carry, n_seeds) if shard else carry

    def block(self, carry: Carry, n: int) -> tuple[Carry, dict]:
        """Every seed finishes ``n`` more episodes. Returns per-seed records [S, n]:
        discounted_return (gamma 0.99), length, outcome, region."""
        env, params, learner, hook = self.env, self.env_params, self.learner, self.hook
        n_seeds, K = carry.region.shape[0], learner.update_every
        n_act = learner.act_uniforms
        n_hook = 0 if hook is None else hook.uniforms
        noise_at, start_at = n_act, n_act + 1  # columns of the per-step uniforms

        def seed_step(lstate, hstate, starts, cdf, env_state, region, ret, discount, count, u):
            """One environment step of one seed; what is stored or recorded is returned
            and written once per chunk of K steps (``seed_chunk_end``)."""
            active = count < n
            obs = env.get_obs(env_state)
            action, info = learner.act(lstate, obs, u[:n_act])
            noisy = env.noise_event(u[noise_at], params)
            _, next_state, reward, done, _ = env.step_with_noise(env_state, action, noisy, params)
            item = Transition(
                pos=env_state.pos,
                vel=env_state.vel,
                action=action,
                noisy=noisy,
                next_pos=next_state.pos,
                next_vel=next_state.vel,
                outcome=next_state.outcome,
                region=region,
            )
            if hook is not None:
                hstate = hook.observe(hstate, learner, lstate, item, info, region, active, u[start_at + 1 :])
            ret = ret + discount * reward
            finished = active & done
            record = {
                "at": jnp.where(finished, count, n),  # n: nothing to record (dropped)
                "discounted_return": ret,
                "length": next_state.t,
                "outcome": next_state.outcome,
                "region": region,
            }
            lstate = learner.end_episode(lstate, finished)  # epsilon decays before the next step
            count = count + finished
            new_region, fresh = _start(env, starts, cdf, u[start_at])
            restart = finished & (count < n)
            keep = lambda new, old: jax.tree.map(
                lambda a, b: jnp.where(active, a, b), new, old
            )  # an idle seed does not move
            env_state = jax.tree.map(
                lambda a, b: jnp.where(restart, a, b), fresh, keep(next_state, env_state)
            )
            region = jnp.where(restart, new_region, region)
            ret = jnp.where(restart, 0.0, ret)
            discount = jnp.where(restart, 1.0, discount * GAMMA)
            stored = (item, info, starts.priority[item.region], active)
            return (lstate, hstate, env_state, region, ret, discount, count), (stored, record)

        def seed_chunk_end(lstate, records, stored, record):
            """The chunk's K transitions into the learner, its finished episodes into the
            records: one scatter each instead of one per step."""
            lstate = learner.store(lstate, *stored)
            at = record.pop("at")
            records = {k: records[k].at[at].set(v, mode="drop") for k, v in record.items()}
            return lstate, records

        def cond(loop):
            return jnp.any(loop["count"] < n)

        def env_step(loop, u):
            c = loop["carry"]
            state = (c.learner, c.hook, c.env_state, c.region, loop["ret"], loop["discount"], loop["count"])
            state, out = jax.vmap(lambda s, starts, cdf, u: seed_step(*s[:2], starts, cdf, *s[2:], u))(
                state, c.starts, loop["cdf"], u
            )
            lstate, hstate, env_state, region, ret, discount, count = state
            c = c.replace(learner=lstate, hook=hstate, env_state=env_state, region=region, step=c.step + 1)
            return {**loop, "carry": c, "ret": ret, "discount": discount, "count": count}, out

        def body(loop):
            # K environment steps, then the gradient update of every seed still active:
            # the update cadence is part of the loop's structure, so no cond is needed.
            # One PRNG call draws the uniforms of all K steps of a seed (agents.sampling).
            c = loop["carry"]
            keys = jax.vmap(lambda k: jax.random.split(k, 3))(c.key)
            u = jax.vmap(lambda k: jax.random.uniform(k, (K, n_act + 2 + n_hook)))(keys[:, 1])
            loop = {**loop, "carry": c.replace(key=keys[:, 0])}
            loop, (stored, record) = jax.lax.scan(
                env_step, loop, u.swapaxes(0, 1), unroll=True
            )  # unrolled: measured ~10% faster per gradient step on CPU
            # scan outputs are [K, S, ...]: per seed [K, ...]
            stored, record = jax.tree.map(lambda x: x.swapaxes(0, 1), (stored, record))
            c = loop["carry"]
            lstate, records = jax.vmap(seed_chunk_end)(c.learner, loop["records"], stored, record)
            lstate = jax.vmap(learner.update)(lstate, keys[:, 2], stored[-1][:, -1])
            return {**loop, "carry": c.replace(learner=lstate), "records": records}

        zeros = lambda dtype: jnp.zeros((n_seeds, n), dtype)
        loop = {
            "carry": carry,
            "cdf": jnp.cumsum(carry.starts.prob, -1),  # the start regions change between blocks only
            "ret": jnp.zeros(n_seeds),
            "discount": jnp.ones(n_seeds),
            "count": jnp.zeros(n_seeds, jnp.int32),
            "records": {
                "discounted_return": zeros(jnp.float32),
                "length": zeros(jnp.int32),
                "outcome": zeros(jnp.int32),
                "region": zeros(jnp.int32),
            },
        }
        loop = jax.lax.while_loop(cond, body, loop)
        carry = loop["carry"]
        # every seed's last episode of the block has ended: start the next block afresh
        keys = jax.vmap(jax.random.split)(carry.key)
        region, env_state = jax.vmap(lambda s, k: _fresh_start(env, s, k))(carry.starts, keys[:, 1])
        carry = carry.replace(env_state=env_state, region=region, key=keys[:, 0], episodes=carry.episodes + n)
        return carry, loop["records"]


def run_blocks(
    trainer: Trainer, carry: Carry, blocks: int, block_episodes: int, on_block=None
) -> tuple[Carry, dict]:
    """Host loop: ``blocks`` jitted blocks of ``block_episodes`` episodes; ``on_block(b,
    carry, records)`` runs between blocks (progress, snapshots, checkpoints, stages).
    Returns the carry and the records stacked over blocks: [S, blocks * block_episodes].
    The carry is donated to each block (the replay buffers are updated in place, not
    copied per call): use only the carry returned, not one passed in."""
    block = jax.jit(trainer.block, static_argnums=1, donate_argnums=0)
    collected = []
    for b in range(blocks):
        carry, records = block(carry, block_episodes)
        collected.append(jax.tree.map(np.asarray, records))
        if on_block is not None:
            carry = on_block(b, carry, records) or carry
    records = (
        {k: np.concatenate([r[k] for r in collected], axis=1) for k in collected[0]} if collected else {}
    )
    return carry, records
