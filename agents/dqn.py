"""DQN (thesis Algorithm 2) and DQN with proportional prioritized replay (Algorithm 3), as
pure functions of an explicit per-seed state; ``agents.loop`` drives them."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import optax
from flax import struct

from agents import replay as rb
from agents import sampling
from agents.diagnostics import LearnerMetrics, diagnostics
from agents.loop import Transition
from agents.networks import MAX_WIDTH, MLP, input_scale
from racetrack_jax import N_ACTIONS, OBS_SIZE, EnvParams, Racetrack, is_terminal, transition_reward
from racetrack_jax.fields import Choice, Flag, Number, Sizes, check_fields
from racetrack_jax.policy import GreedyPolicy

REPLAY_MODES = ("uniform", "td", "region")
LR_FALLS = ("episodes", "progress")  # what lr_end's fall follows
MAX_CAPACITY = 10**8  # the thesis's |D| (Appendix A.1)


@dataclasses.dataclass(frozen=True)
class DQNConfig:
    """Appendix A.1 defaults. ``replay``: ``uniform`` (DQN), ``td`` (DQNPR: TD-error
    priorities with importance weights) or ``region`` (EPR: caller-set priorities, no
    importance weights). ``capacity``: transitions kept per seed; None (the default) keeps
    every transition the run can produce (episodes x max_steps, at most the thesis's 10^8),
    so the buffer never fills, as the thesis's does not; a smaller buffer is a FIFO ring
    that overwrites its oldest transitions. ``per_refresh``: after each update, set the
    sampled transitions' priorities to their new TD errors (Schaul et al.); the thesis's
    Algorithm 3 sets a priority once, when the transition is stored (lines 7-8), so it is
    off by default. ``cap_terminal`` (default on): the step-cap transition is terminal (target
    r = 0, no bootstrap), as the thesis has it: the agent "earns a reward of 0, and the
    episode ends" (section 2.4) and Algorithm 2's target bootstraps only from non-terminal
    states. Off, it bootstraps (the state holds no time, so the cap is no state of the
    MDP), and standing still, a self-loop whose target is gamma max Q of itself, can keep
    episodes at the cap (docs/esr-hansen.md has the measurements). ``tau``: the soft update
    is the standard theta' = tau theta + (1 - tau) theta' (Lillicrap et al., the thesis's
    reference [21]). The thesis writes theta' = (1 - tau) theta_i + tau theta' (section 3.2,
    Algorithm 2 line 12); with its tau = 0.001 that makes the target network the online one
    to 0.1%, and contradicts the purpose its own text gives the target: that after a
    destructive update "the target network is only partially affected" and "will remain
    sufficiently accurate for multiple iterations". So the formula is read as a transposed
    tau, and the update the text describes is the one run.

    The project's learner options (off by default, the thesis's DQN; issue 34's screening):
    ``double``: double Q-learning's target (van Hasselt et al. 2016), the online network
    choosing the next action and the target network valuing it, y = r + gamma
    Q_target(s', argmax_a' Q(s', a')), against the max target's overestimation (max |Q| of
    135-607 where no return exceeds 100, at noise 0.5). ``layer_norm``: LayerNorm after
    each hidden Dense layer (before its ReLU), which keeps the features' scale fixed as the
    network learns (Ba et al. 2016). ``n_step``: the n-step target (Sutton 1988; Rainbow's
    n = 3, Hessel et al. 2018), y = sum_{j<m} gamma^j r_j + gamma^m max_a' Q_target(s_m, a')
    over the m <= n stored steps that follow the sampled one within its episode (no
    bootstrap when step m - 1 is terminal): the goal's reward reaches the start line in
    1/n of the updates, where hansen-bigger's runs find the goal late and are still rising
    at 100,000 episodes; screened there it made discovery worse, the crash penalty
    travelling back before any goal reward and the policy running out the clock
    (docs/esr-plus.md). The steps are the behaviour policy's, used
    without off-policy correction, as Rainbow does; DQNPR's stored priority stays the
    one-step TD error (the later steps are not known when a transition is stored).
    ``lr_end``: the learning rate falls linearly from ``lr`` at the first episode to
    ``lr_end`` at the run's last (by finished episodes, as DQNPR's beta anneals; None keeps
    ``lr``, the thesis's). Adam's step is linear in its rate, so the update is Adam's at
    ``lr`` scaled by the rate's fall: on hansen-bigger every screened type, once it found
    the goal, plateaued at about 0.8 of the optimum with snapshots 1,000 episodes apart
    moving by up to 0.7 of it (docs/esr-plus.md), the noise a falling rate damps.
    ``lr_fall``: what the fall follows: ``episodes`` (the share of the run's episodes
    finished) or ``progress`` (the run's own progress in [0, 1] that ``update`` is given: ESR's
    mean E(J_O) of the start line at the last L-stage, ``dsmc.esr.hooks``), so that the rate
    falls as the start line is solved and not before: on maze, whose start line is found late
    (71,000-85,000 episodes), the fall by episodes left two seeds of three without it.
    ``advantage_learning``: alpha of the advantage learning operator (Bellemare et al. 2016,
    "Increasing the action gap"), y - alpha (max_b Q_target(s, b) - Q_target(s, a)): it
    widens the gap between the best action's value and the others', so that errors of the
    approximation change the greedy action less; on hansen-bigger the best policies lose
    where another action gains about 1 unit of return and the network's values are 2-3
    off (``experiments.policy_regret``, docs/esr-plus.md). Its fixed point leaves the best
    action's value and puts another's 1 / (1 - alpha) times its gap below it (alpha 0.9: ten
    times), so max |Q| exceeds the returns' bound by design. 0 (the default) is Q-learning."""

    lr: float = 8e-4
    batch_size: int = 512
    update_every: int = 4
    tau: float = 1e-3
    gamma: float = 0.99
    eps_start: float = 1.0
    eps_decay: float = 0.999
    eps_end: float = 0.05
    hidden: tuple[int, ...] = (64, 64)
    replay: str | None = None  # None: "uniform" (a run sets it from its learner and method)
    capacity: int | None = None
    per_refresh: bool = False
    cap_terminal: bool = True
    per_alpha: float = 1.0
    per_eps: float = 1e-6
    beta_start: float = 0.4
    scale_inputs: bool = False  # the thesis's raw features (docs/measurements.md: scaling)
    double: bool = False
    layer_norm: bool = False
    n_step: int = 1
    lr_end: float | None = None
    lr_fall: str = "episodes"
    advantage_learning: float = 0.0

    def __post_init__(self):
        check_fields(self, DQN_FIELDS)
        if self.capacity is not None and self.capacity < self.batch_size:
            raise ValueError(
                f"DQNConfig.capacity must be at least batch_size ({self.batch_size}), got {self.capacity}"
            )
        if self.lr_fall != "episodes" and self.lr_end is None:
            raise ValueError(f"DQNConfig: lr_fall {self.lr_fall!r} needs lr_end, the rate it falls to")
        if not self.eps_end <= self.eps_start:
            raise ValueError(f"DQNConfig: need eps_end <= eps_start, got {self.eps_end} and {self.eps_start}")


DQN_FIELDS = {
    "lr": Number(0.0, 1e12, open_low=True),  # 1e12 diverges at once: the divergence tests use it
    "batch_size": Number(1, 1 << 16, whole=True),
    "update_every": Number(1, 10_000, whole=True),
    "tau": Number(1e-6, 1.0),  # smaller vanishes in float32: the target would never move
    "gamma": Number(0.0, 1.0, open_low=True),
    "eps_start": Number(0.0, 1.0),
    "eps_decay": Number(0.0, 1.0, open_low=True),
    "eps_end": Number(0.0, 1.0),
    "hidden": Sizes(1, MAX_WIDTH),
    "replay": Choice(REPLAY_MODES, optional=True),
    "capacity": Number(1, MAX_CAPACITY, whole=True, optional=True),
    "per_refresh": Flag(),
    "cap_terminal": Flag(),
    "per_alpha": Number(0.0, 10.0),
    "per_eps": Number(0.0, 1.0, open_low=True),
    "beta_start": Number(0.0, 1.0),
    "scale_inputs": Flag(),
    "double": Flag(),
    "layer_norm": Flag(),
    "n_step": Number(1, 100, whole=True),
    "lr_end": Number(0.0, 1e12, optional=True),
    "lr_fall": Choice(LR_FALLS),
    "advantage_learning": Number(0.0, 0.99),  # below 1: Bellemare et al.'s condition
}


@struct.dataclass
class DQNState:
    params: dict
    target_params: dict
    opt_state: optax.OptState
    replay: rb.Replay
    epsilon: jax.Array
    episodes: jax.Array  # episodes finished (beta annealing)
    considered: jax.Array  # int32[H * W]: minibatch states per map cell
    updates: jax.Array  # gradient steps so far
    metrics: LearnerMetrics  # since the last reset_metrics (one jitted call of a run)


def replay_capacity(config: DQNConfig, episodes: int, max_steps: int) -> int:
    """Transitions the replay holds: ``config.capacity`` (the thesis's 10^8 when unset), no
    more than the run can produce (episodes x max_steps), at least a batch."""
    most = episodes * int(max_steps)
    return max(min(config.capacity or MAX_CAPACITY, most), config.batch_size)


def td_loss(
    apply_fn, params, target_params, obs, action, reward, next_obs, terminal, weight, gamma, double=False,
    advantage=0.0,
):  # fmt: skip
    """The weighted squared TD error of Algorithm 2 line 11 / Algorithm 3 line 13 and the
    TD errors: y = r + gamma max_a' Q_target(s', a') (y = r when terminal); with ``double``,
    y = r + gamma Q_target(s', argmax_a' Q_params(s', a')); ``advantage`` (alpha, a Python
    float) subtracts alpha (max_b Q_target(s, b) - Q_target(s, a)). ``gamma`` may be one
    discount per row (n-step targets: gamma^m)."""
    next_q = apply_fn(target_params, next_obs)
    if double:
        choice = jnp.argmax(apply_fn(params, next_obs), -1)
        bootstrap = jnp.take_along_axis(next_q, choice[:, None], -1)[:, 0]
    else:
        bootstrap = next_q.max(-1)
    target = reward + gamma * jnp.where(terminal, 0.0, bootstrap)
    if advantage:  # static: at 0 the thesis's program is unchanged
        here = apply_fn(target_params, obs)
        target = target - advantage * (here.max(-1) - jnp.take_along_axis(here, action[:, None], -1)[:, 0])
    q_sa = jnp.take_along_axis(apply_fn(params, obs), action[:, None], -1)[:, 0]
    td = jax.lax.stop_gradient(target) - q_sa
    return jnp.mean(weight * td**2), (td, q_sa)


class DQN:
    """``learner = DQN(env, env_params, config, episodes)``; methods are pure."""

    def __init__(self, env: Racetrack, env_params: EnvParams, config: DQNConfig, episodes: int):
        if config.replay is None:
            config = dataclasses.replace(config, replay="uniform")
        self.env, self.env_params, self.config = env, env_params, config
        self.episodes = episodes
        self.update_every = config.update_every
        self.act_uniforms = 2
        self.update_words = config.batch_size
        self.network = MLP(
            out=N_ACTIONS,
            hidden=config.hidden,
            scale=input_scale(env) if config.scale_inputs else None,
            layer_norm=config.layer_norm,
        )
        # Adam over the parameters raveled into one vector: the same arithmetic, one kernel
        # per Adam quantity instead of one per layer's weight and bias (bench train counts them)
        self.optimizer = optax.flatten(optax.adam(config.lr))
        height, width = env.track.shape
        # the int8 bound: a position lies in [0, side) and a velocity within +-max_speed; the
        # margin keeps pos + vel (the next position rebuilt before its collision check) in range
        self.state_dtype = jnp.int8 if max(height, width) + env.max_speed + 2 < 127 else jnp.int16
        self.capacity = replay_capacity(config, episodes, env_params.max_steps)

    @property
    def replay_bytes(self) -> float:
        """Replay memory of one seed, in bytes."""
        per = rb.bytes_per_transition(self.state_dtype, prioritized=self.config.replay != "uniform")
        return self.capacity * per

    def init(self, key: jax.Array) -> DQNState:
        params = self.network.init(key, jnp.zeros((1, OBS_SIZE)))
        cfg = self.config
        return DQNState(
            params=params,
            target_params=jax.tree.map(jnp.copy, params),  # own buffers: the carry is donated
            opt_state=self.optimizer.init(params),
            replay=rb.replay_init(self.capacity, self.state_dtype, prioritized=cfg.replay != "uniform"),
            epsilon=jnp.float32(cfg.eps_start),
            episodes=jnp.int32(0),
            considered=jnp.zeros(self.env.track.grid.size, jnp.int32),
            updates=jnp.int32(0),
            metrics=LearnerMetrics.zero(),
        )

    def q_values(self, params, obs):
        return self.network.apply(params, obs)

    def value(self, state: DQNState, obs: jax.Array) -> jax.Array:
        """V(s) = max_a Q(s, a) (the value strategy's state value)."""
        return self.q_values(state.params, obs).max(-1)

    def policy(self, state: DQNState) -> GreedyPolicy:
        return GreedyPolicy(apply_fn=self.network.apply, params=state.params)

    def act(self, state: DQNState, obs: jax.Array, u: jax.Array) -> tuple[jax.Array, dict]:
        """Epsilon-greedy action for one observation from two uniforms (the epsilon test,
        the random action), and {"value": V(s)}."""
        q = self.q_values(state.params, obs)
        explore = u[0] < state.epsilon
        random_action = sampling.integer(u[1], N_ACTIONS)
        return jnp.where(explore, random_action, jnp.argmax(q)).astype(jnp.int32), {"value": q.max()}

    def _batch(self, item: Transition):
        """The arrays of ``td_loss`` for transitions ``item``: obs, action, reward,
        next_obs, terminal (the environment's reward and terminal rules)."""
        obs = self.env.observation(item.pos, item.vel)
        next_obs = self.env.observation(item.next_pos, item.next_vel)
        reward = transition_reward(item.outcome, item.vel, item.next_vel, self.env_params)
        terminal = is_terminal(item.outcome, self.config.cap_terminal)
        return obs, item.action.astype(jnp.int32), reward, next_obs, terminal

    def _n_step_batch(self, run: Transition, written: jax.Array):
        """The arrays of ``td_loss`` for n-step targets from the runs of stored steps that
        begin at the sampled ones ([batch, n] leaves, ``rb.gather_run``), and the discount
        gamma^m of each row's bootstrap. A run ends after m steps at the first terminal
        step, the newest transition, or a step whose successor does not start where it
        ended (an episode cut at a stage boundary, or a cap that is not terminal)."""
        cfg = self.config
        reward = transition_reward(run.outcome, run.vel, run.next_vel, self.env_params)
        terminal = is_terminal(run.outcome, cfg.cap_terminal)
        follows = (
            (run.pos[:, 1:] == run.next_pos[:, :-1]).all(-1)
            & (run.vel[:, 1:] == run.next_vel[:, :-1]).all(-1)
            & ~terminal[:, :-1]
            & written[:, 1:]
        )
        first = jnp.ones((follows.shape[0], 1), bool)  # the sampled step itself
        used = jnp.concatenate([first, jnp.cumsum(~follows, axis=1) == 0], 1)
        steps = used.sum(1)
        rows, last = jnp.arange(steps.shape[0]), steps - 1
        discounted = (jnp.where(used, reward, 0.0) * cfg.gamma ** jnp.arange(cfg.n_step)).sum(1)
        obs = self.env.observation(run.pos[:, 0], run.vel[:, 0])
        next_obs = self.env.observation(run.next_pos[rows, last], run.next_vel[rows, last])
        batch = (obs, run.action[:, 0].astype(jnp.int32), discounted, next_obs, terminal[rows, last])
        return batch, jnp.float32(cfg.gamma) ** steps

    def new_priority(self, state: DQNState, items: Transition, region_priority: jax.Array) -> jax.Array:
        """Priorities of new transitions (leading axis k): region_priority (EPR, set by the
        caller), or the thesis's TD-based delta = (|Q_target(s, a) - (r + gamma max_a'
        Q(s', a'))| + eps_p)^alpha (DQNPR, Algorithm 3 line 7), or 1 (uniform). In delta
        the networks swap the roles they have in the loss: the target network values
        (s, a) and the online network bootstraps, as the thesis writes it."""
        cfg = self.config
        if cfg.replay == "region":
            return region_priority
        if cfg.replay == "uniform":
            return jnp.ones_like(region_priority)
        obs, action, reward, next_obs, terminal = self._batch(items)
        weight = jnp.ones_like(reward)
        _, (td, _) = td_loss(
            self.q_values, state.target_params, state.params, obs, action, reward, next_obs, terminal,
            weight, cfg.gamma, cfg.double, cfg.advantage_learning,
        )  # fmt: skip
        return (jnp.abs(td) + cfg.per_eps) ** cfg.per_alpha

    def store(self, state: DQNState, items: Transition, info, region_priority, active) -> DQNState:
        """Write the K transitions of a chunk that are ``active`` (``info`` is for
        on-policy learners); the parameters are those that chose the actions."""
        priority = self.new_priority(state, items, region_priority)
        return state.replace(replay=rb.replay_add(state.replay, items, priority, active))

    def update(self, state: DQNState, words: jax.Array, active: jax.Array, progress: jax.Array) -> DQNState:
        """One gradient step on a minibatch drawn with ``words`` (uint32[batch_size])
        (Algorithm 2 lines 9-12, Algorithm 3 lines 10-14) and the soft target update; no
        change unless active and the buffer holds a batch. ``progress`` (float32 in [0, 1]):
        the run's, which ``lr_fall = "progress"`` follows."""
        cfg = self.config
        replay = state.replay
        if cfg.replay == "uniform":
            index, weight = rb.sample_uniform(replay, words), jnp.ones(cfg.batch_size)
        else:
            index, prob = rb.sample_proportional(replay, sampling.to_uniform(words))
            if cfg.replay == "td":
                beta = cfg.beta_start + (1 - cfg.beta_start) * jnp.minimum(
                    state.episodes / self.episodes, 1.0
                )
                weight = (replay.size * jnp.maximum(prob, 1e-30)) ** -beta
                weight = weight / weight.max()
            else:  # EPR: no importance sampling weights (thesis section 4.3.2)
                weight = jnp.ones(cfg.batch_size)
        if cfg.n_step == 1:  # static: the config is part of the compiled program
            item = rb.gather(replay, self.env, index)
            batch, discount = self._batch(item), cfg.gamma
        else:
            run, written = rb.gather_run(replay, self.env, index, cfg.n_step)
            item = jax.tree.map(lambda x: x[:, 0], run)
            batch, discount = self._n_step_batch(run, written)
        loss_fn = lambda params: td_loss(
            self.q_values,
            params,
            state.target_params,
            *batch,
            weight,
            discount,
            cfg.double,
            cfg.advantage_learning,
        )
        (loss, (td, q_sa)), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
        updates, opt_state = self.optimizer.update(grads, state.opt_state, state.params)
        if cfg.lr_end is not None:  # static: without it the thesis's program is unchanged
            fallen = (
                progress if cfg.lr_fall == "progress" else jnp.minimum(state.episodes / self.episodes, 1.0)
            )
            updates = jax.tree.map(lambda u: u * (1.0 + (cfg.lr_end / cfg.lr - 1.0) * fallen), updates)
        params = optax.apply_updates(state.params, updates)
        ready = active & (replay.size >= cfg.batch_size)
        if cfg.replay == "td" and cfg.per_refresh:
            fresh = (jnp.abs(td) + cfg.per_eps) ** cfg.per_alpha
            replay = rb.set_priorities(replay, index, jnp.where(ready, fresh, rb.priorities(replay)[index]))
        cells = self.env.track.cell_index(item.pos)
        # select only the small parts: a select over the buffer would copy it every update
        keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(ready, a, b), new, old)
        # the barrier: the soft update reads the kept parameters instead of recomputing them
        # from the old ones, so the old ones are dead and the update runs in place (no copy)
        params = jax.lax.optimization_barrier(keep(params, state.params))
        target_params = keep(
            optax.incremental_update(params, state.target_params, cfg.tau), state.target_params
        )
        m = state.metrics
        metrics = LearnerMetrics(
            loss_sum=m.loss_sum + jnp.where(ready, loss, 0.0),
            steps=m.steps + ready,
            q_abs_max=jnp.where(ready, jnp.maximum(m.q_abs_max, jnp.abs(q_sa).max()), m.q_abs_max),
        )
        return state.replace(
            params=params,
            target_params=target_params,
            opt_state=keep(opt_state, state.opt_state),
            replay=replay,
            considered=state.considered.at[cells].add(ready.astype(jnp.int32)),
            updates=state.updates + ready,
            metrics=metrics,
        )

    def end_episode(self, state: DQNState, finished: jax.Array) -> DQNState:
        """Epsilon decays once per finished episode (x eps_decay, down to eps_end)."""
        cfg = self.config
        decayed = jnp.maximum(state.epsilon * cfg.eps_decay, cfg.eps_end)
        return state.replace(
            epsilon=jnp.where(finished, decayed, state.epsilon), episodes=state.episodes + finished
        )

    def reset_metrics(self, state: DQNState) -> DQNState:
        return state.replace(metrics=LearnerMetrics.zero())

    def diagnostics(self, state: DQNState) -> dict:
        return diagnostics(state.metrics, state.params)
