"""The seed-vmapped training loop for any learner, with pluggable start regions, a
transition observer and a per-seed boundary function (ESR's stages, ``dsmc.esr``).

Seeds step together (every per-seed piece is ``jax.vmap``-ed inside one
``lax.while_loop`` whose body is a chunk of K environment steps, a ``lax.scan``, and then
the gradient update: the every-K-steps cadence is the loop's structure, so the update is
never a select computed on every step). But no seed waits for another:

- each seed counts its own episodes and has its own boundaries (every ``block`` episodes);
  a seed that reaches one is paused for the rest of its chunk, then ``on_boundary`` runs for
  that seed alone, in a sequential loop over the seeds with a ``lax.cond`` per seed (not
  vmapped, so a real branch: a stage costs once per seed-stage);
- a jitted call (``advance``) ends as soon as any seed reaches its ``target`` (its next
  snapshot boundary); the others are mid-episode and go on in the next call;
- a seed already at its target does not move and does not end a call: it stays in the
  batch, so a run's seeds make one program, until the driver (``dsmc.esr.Run``) has
  handed out its last call.

Per chunk of K steps, one fused PRNG call (``sampling.split_words``) draws every uniform
the steps need and the update's words, and the K transitions reach the learner (and the
records their arrays) in one write: on CPU the cost of a step is mostly its number of
kernels (``python -m experiments.bench train`` counts them). The parts of a chunk carry
the names ``draw``, ``env_step``, ``store`` and ``update`` in profiles.

A seed's run depends on its key only: chunks are aligned to the loop's steps, the same for
every seed, and a seed's draws come from its own key chain.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, Protocol

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from agents import sampling
from agents.starts import Starts
from racetrack_jax import EnvParams, EnvState, Racetrack

RECORD_DTYPES = {
    "discounted_return": jnp.float32,
    "length": jnp.int32,
    "outcome": jnp.int32,
    "region": jnp.int32,
}
RECORDS = tuple(RECORD_DTYPES)
# A chunk of at most this many steps is unrolled (about 10% faster per gradient step at
# the thesis's K = 4, docs/measurements.md); a longer one is a rolled scan, since the
# unrolled program, and its compile time, grow with K.
UNROLL_MAX_STEPS = 16


class Learner(Protocol):
    """What the loop and the stages need of a learner (``agents.dqn.DQN``, ``agents.ppo.PPO``).
    ``act`` gets ``act_uniforms`` uniforms in [0, 1) and ``update`` ``update_words`` uint32
    words instead of a key (``agents.sampling``). Its state has ``considered`` (int32[H *
    W]: the states its updates used, per cell; ESR's frontier log reads it)."""

    config: Any  # its hyperparameters: ``cap_terminal`` (the value strategy reads it), ``gamma``
    update_every: int
    act_uniforms: int
    update_words: int

    def init(self, key: jax.Array) -> Any: ...
    def act(self, state: Any, obs: jax.Array, u: jax.Array) -> tuple[jax.Array, dict]: ...
    def store(self, state, items: Transition, info: dict, priority, active) -> Any: ...  # [K] leaves
    def update(self, state: Any, words: jax.Array, active: jax.Array, progress: jax.Array) -> Any: ...
    def end_episode(self, state: Any, finished: jax.Array) -> Any: ...
    def policy(self, state: Any) -> Any: ...  # the greedy policy (``racetrack_jax.policy``)
    def value(self, state: Any, obs: jax.Array) -> jax.Array: ...  # V(s)
    def reset_metrics(self, state: Any) -> Any: ...
    def diagnostics(self, state: Any) -> dict: ...  # loss, q_abs_max, params_finite


@struct.dataclass
class ObservedStep:
    """What an observer sees of one step of one seed."""

    item: Transition
    info: dict  # the learner's ``act`` output: "value" V(s), and its own keys
    learner_state: Any  # the learner's state before the step
    active: jax.Array  # bool: the seed moved on this step (else the step is a no-op)
    u: jax.Array  # float32[observer.uniforms]: the observer's own uniforms in [0, 1)


class Observer(Protocol):
    """Sees every transition of a seed (ESR's candidate collection), with ``uniforms``
    uniforms in [0, 1) of its own per step."""

    uniforms: int

    def observe(self, state: Any, step: ObservedStep) -> Any: ...


@struct.dataclass
class StepDraws:
    """One step's uniforms in [0, 1), in the order they are drawn (``layout``): the
    learner's action draws, the noise event, the start region of a restart, then the
    observer's."""

    act: jax.Array  # float32[learner.act_uniforms]
    noise: jax.Array  # float32
    restart: jax.Array  # float32
    observer: jax.Array  # float32[observer.uniforms]

    @staticmethod
    def size(learner: Learner, observer: Observer | None) -> int:
        return learner.act_uniforms + 2 + (0 if observer is None else observer.uniforms)

    @staticmethod
    def layout(u: jax.Array, learner: Learner) -> StepDraws:
        n = learner.act_uniforms
        return StepDraws(act=u[:n], noise=u[n], restart=u[n + 1], observer=u[n + 2 :])


@struct.dataclass
class StepOutput:
    """What one step of one seed hands to the chunk's single write (``chunk_end``)."""

    item: Transition
    info: dict  # the learner's ``act`` output
    priority: jax.Array  # float32: the start region's replay priority (EPR)
    moved: jax.Array  # bool: the seed moved on this step
    record: dict  # the finished episode's RECORDS and "at", its index (past the end: none)


@struct.dataclass
class Transition:
    """One environment step as the loop sees it (leading axes: steps, seeds): what the
    learner stores and the observer sees."""

    pos: jax.Array  # int[2]
    vel: jax.Array
    action: jax.Array  # int32: the action the learner chose
    noisy: jax.Array  # bool: the noise replaced it by the no-op
    next_pos: jax.Array
    next_vel: jax.Array
    outcome: jax.Array  # env outcome after the step (racetrack_jax.RUNNING, ...)
    region: jax.Array | None  # start region of the episode (caller's label); None when sampled


@struct.dataclass
class Episode:
    """The running episode of one seed."""

    env_state: EnvState
    region: jax.Array  # int32: its start region
    ret: jax.Array  # float32: discounted return so far
    discount: jax.Array  # float32: gamma^t
    waiting: jax.Array  # bool: ended at a boundary or target; starts afresh when the seed goes on


@struct.dataclass
class LoopState:
    """Everything a run carries, per seed (leading axis S on every leaf)."""

    learner: Any
    hook_state: Any  # the state of the run's hooks (observer, on_boundary): the ESR state; None without
    starts: Starts
    episode: Episode
    key: jax.Array
    episodes: jax.Array  # int32: episodes finished
    steps: jax.Array  # int32: environment steps taken (the seed's useful work)
    due: jax.Array  # bool: at a boundary whose on_boundary has not run yet
    records: dict  # per-episode records [E] of the whole run: RECORDS


@struct.dataclass
class Spec:
    """The static parts of a loop (hashable by identity, for jit)."""

    env: Racetrack = struct.field(pytree_node=False)
    params: EnvParams = struct.field(pytree_node=False)
    learner: Learner = struct.field(pytree_node=False)
    observer: Observer | None = struct.field(pytree_node=False)
    block: int | None = struct.field(pytree_node=False)  # episodes between boundaries (None: none)
    episodes: int = struct.field(pytree_node=False)  # episodes of the run (the records' length)
    # hook_state -> float32 in [0, 1]: the run's progress, which the learner's schedules may
    # follow (ESR: the start line's mean E(J_O)); None: 0
    progress: Callable | None = struct.field(pytree_node=False, default=None)


def fresh_episode(env: Racetrack, starts: Starts, u: jax.Array) -> Episode:
    """A new episode in a region drawn from ``starts`` with one uniform."""
    region = sampling.from_cdf(starts.cdf, u)
    _, state = env.reset_to(starts.pos[region], starts.vel[region])
    return Episode(
        env_state=state, region=region, ret=jnp.float32(0), discount=jnp.float32(1), waiting=jnp.bool_(False)
    )


def next_episode(env: Racetrack, starts: Starts, key: jax.Array) -> tuple[jax.Array, Episode]:
    """(the key after one draw, a fresh episode from ``starts`` drawn with it)."""
    key, words = sampling.split_words(key, 1)
    return key, fresh_episode(env, starts, sampling.to_uniform(words[0]))


def seed_keys(key: jax.Array, seeds) -> jax.Array:
    """Seed i's key is fold_in(key, i): a seed's run does not depend on the others."""
    return jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.asarray(seeds, jnp.int32))


def init_state(spec: Spec, key: jax.Array, seeds, starts: Starts, observer_init=None) -> LoopState:
    """The loop state of ``seeds`` (their indices: seed i uses fold_in(key, i))."""
    keys = seed_keys(key, seeds)
    init_keys, run_keys = jax.vmap(jax.random.split)(keys).transpose(1, 0)

    def one(init_key, run_key):
        run_key, episode = next_episode(spec.env, starts, run_key)
        return LoopState(
            learner=spec.learner.init(init_key),
            hook_state=None if observer_init is None else observer_init(init_key),
            starts=starts,
            episode=episode,
            key=run_key,
            episodes=jnp.int32(0),
            steps=jnp.int32(0),
            due=jnp.bool_(False),
            records={name: jnp.zeros(spec.episodes, dtype) for name, dtype in RECORD_DTYPES.items()},
        )

    return jax.vmap(one)(init_keys, run_keys)


def seed_step(spec: Spec, s: LoopState, target: jax.Array, u: jax.Array) -> tuple[LoopState, StepOutput]:
    """One environment step of one seed, with its uniforms ``u`` (``StepDraws``). It moves
    unless it is at its target or at a boundary still to handle; what it stores or records
    is returned and written once per chunk (``chunk_end``)."""
    env, params, learner = spec.env, spec.params, spec.learner
    draws = StepDraws.layout(u, learner)
    ep = s.episode
    moves = (s.episodes < target) & ~s.due
    obs = env.get_obs(ep.env_state)
    action, info = learner.act(s.learner, obs, draws.act)
    noisy = env.noise_event(draws.noise, params)
    _, next_state, reward, done, _ = env.step_with_noise(ep.env_state, action, noisy, params)
    item = Transition(
        pos=ep.env_state.pos,
        vel=ep.env_state.vel,
        action=action,
        noisy=noisy,
        next_pos=next_state.pos,
        next_vel=next_state.vel,
        outcome=next_state.outcome,
        region=ep.region,
    )
    hook_state = s.hook_state
    if spec.observer is not None:
        step = ObservedStep(item=item, info=info, learner_state=s.learner, active=moves, u=draws.observer)
        hook_state = spec.observer.observe(hook_state, step)
    ret = ep.ret + ep.discount * reward
    finished = moves & done
    record = {
        "at": jnp.where(finished, s.episodes, spec.episodes),  # past the end: nothing to record (dropped)
        "discounted_return": ret,
        "length": next_state.t,
        "outcome": next_state.outcome,
        "region": ep.region,
    }
    episodes = s.episodes + finished
    at_boundary = jnp.bool_(False) if spec.block is None else finished & (episodes % spec.block == 0)
    stops = at_boundary | (episodes >= target)
    restart = finished & ~stops
    fresh = fresh_episode(env, s.starts, draws.restart)
    moved = jax.tree.map(lambda a, b: jnp.where(moves, a, b), next_state, ep.env_state)
    episode = Episode(
        env_state=jax.tree.map(lambda a, b: jnp.where(restart, a, b), fresh.env_state, moved),
        region=jnp.where(restart, fresh.region, ep.region),
        ret=jnp.where(restart, 0.0, ret),
        discount=jnp.where(restart, 1.0, ep.discount * params.discount),
        waiting=ep.waiting | (finished & stops),
    )
    s = s.replace(
        learner=learner.end_episode(s.learner, finished),  # epsilon decays before the next step
        hook_state=hook_state,
        episode=episode,
        episodes=episodes,
        steps=s.steps + moves,
        due=s.due | at_boundary,
    )
    out = StepOutput(
        item=item, info=info, priority=s.starts.priority[item.region], moved=moves, record=record
    )
    return s, out


def chunk_end(spec: Spec, s: LoopState, out: StepOutput, words: jax.Array) -> LoopState:
    """The chunk's K steps (``out``, [K] leaves) into the learner and its finished
    episodes into the records (one scatter each instead of one per step), then the
    gradient update of a seed that moved on the chunk's last step."""
    with jax.named_scope("store"):
        learner_state = spec.learner.store(s.learner, out.item, out.info, out.priority, out.moved)
        record = dict(out.record)
        at = record.pop("at")
        records = {k: s.records[k].at[at].set(v, mode="drop") for k, v in record.items()}
    with jax.named_scope("update"):
        progress = jnp.float32(0.0) if spec.progress is None else spec.progress(s.hook_state)
        learner_state = spec.learner.update(learner_state, words, out.moved[-1], progress)
    return s.replace(learner=learner_state, records=records)


def _row(tree, i):
    return jax.tree.map(lambda x: x[i], tree)


def _set_row(tree, i, row):
    return jax.tree.map(lambda x, r: x.at[i].set(r), tree, row)


def after_boundary(spec: Spec, on_boundary: Callable, s: LoopState):
    """One seed's ``on_boundary(learner, hook_state, starts, key, episodes) -> (hook_state,
    starts, key)`` and its next episode drawn from the new starts: (hook_state, starts,
    key, episode)."""
    hook_state, starts, key = on_boundary(s.learner, s.hook_state, s.starts, s.key, s.episodes)
    key, episode = next_episode(spec.env, starts, key)
    return hook_state, starts, key, episode


def handle_boundaries(spec: Spec, on_boundary: Callable, s: LoopState) -> LoopState:
    """``after_boundary`` for each seed at a boundary, one seed at a time (a real branch
    per seed)."""

    def one(i, s):
        def run(s):
            # slices of the row that on_boundary does not read (the replay) are never computed
            hook_state, starts, key, episode = after_boundary(spec, on_boundary, _row(s, i))
            return s.replace(
                hook_state=_set_row(s.hook_state, i, hook_state),
                starts=_set_row(s.starts, i, starts),
                key=s.key.at[i].set(key),
                episode=_set_row(s.episode, i, episode),
                due=s.due.at[i].set(False),
            )

        return jax.lax.cond(s.due[i], run, lambda s: s, s)

    return jax.lax.fori_loop(0, s.due.shape[0], one, s)


def restart_waiting(spec: Spec, s: LoopState, target: jax.Array) -> LoopState:
    """A seed whose episode ended at its last target starts a fresh one (it goes on now)."""
    key, fresh = next_episode(spec.env, s.starts, s.key)
    go = s.episode.waiting & (s.episodes < target)
    episode = jax.tree.map(lambda a, b: jnp.where(go, a, b), fresh, s.episode)
    return s.replace(episode=episode, key=jnp.where(go, key, s.key))


def advance(spec: Spec, on_boundary: Callable | None, s: LoopState, target: jax.Array):
    """Step every seed below its ``target`` (int32[S] episodes) until one of them reaches
    it, handling the boundaries on the way; a seed already at its target (one done with
    its run, kept so that S and the compiled program stay the same) does not move. Returns
    the state and the number of chunks computed (the computed seed-steps are chunks x K x
    S; ``steps`` counts the useful ones)."""
    learner = spec.learner
    K, n_u = learner.update_every, StepDraws.size(learner, spec.observer)

    def draw(key):
        """A seed's next key, the chunk's uniforms [K, n_u] and the update's words."""
        key, words = sampling.split_words(key, K * n_u + learner.update_words)
        return key, sampling.to_uniform(words[: K * n_u]).reshape(K, n_u), words[K * n_u :]

    s = jax.vmap(functools.partial(restart_waiting, spec))(s, target)
    active = s.episodes < target

    def body(carry):
        s, chunks = carry
        with jax.named_scope("draw"):
            key, u, update_words = jax.vmap(draw)(s.key)
        s = s.replace(key=key)
        step = jax.named_scope("env_step")(
            lambda s, u: jax.vmap(functools.partial(seed_step, spec))(s, target, u)
        )
        # outputs [K, S, ...]
        s, out = jax.lax.scan(step, s, u.swapaxes(0, 1), unroll=K <= UNROLL_MAX_STEPS)
        out = jax.tree.map(lambda x: x.swapaxes(0, 1), out)
        s = jax.vmap(functools.partial(chunk_end, spec))(s, out, update_words)
        if on_boundary is not None:
            s = jax.lax.cond(s.due.any(), lambda s: handle_boundaries(spec, on_boundary, s), lambda s: s, s)
        return s, chunks + 1

    def cond(carry):
        s, _ = carry
        return jnp.any(active) & jnp.all((s.episodes < target) | ~active)

    return jax.lax.while_loop(cond, body, (s, jnp.int32(0)))


def shard_seeds(tree, n_seeds: int):
    """Lay the seed axis (every leaf's leading axis) over all local devices when they
    divide it, so that jitted calls run the seeds in parallel (on CPU:
    ``XLA_FLAGS=--xla_force_host_platform_device_count=N``). Otherwise as is. Opt-in: the
    seeds synchronise at every environment step, which a 2-core CPU pays for
    (docs/measurements.md); it is meant for several accelerators."""
    devices = jax.local_devices()
    if len(devices) < 2 or n_seeds % len(devices):
        return tree
    mesh = jax.sharding.Mesh(np.array(devices), ("seed",))
    by_seed = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("seed"))
    return jax.tree.map(lambda x: jax.device_put(x, by_seed), tree)
