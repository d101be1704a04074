"""The Racetrack MDP as pure, jittable, vmappable ``reset`` / ``step`` (gymnax style).

Semantics are racetrackgym 0.3.0's ``Environment.step`` (thesis section 2.4): the action's
acceleration is added to the velocity (replaced by zero acceleration with probability
``noise_prob``), the car moves by the new velocity, and the cells of the move decide the
outcome. racetrackgym itself has no step cap; ``max_steps`` adds the thesis's one.
"""

from __future__ import annotations

from typing import Any

import chex
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from racetrack_jax import prng
from racetrack_jax.fields import Choice, Flag, Number, check_fields
from racetrack_jax.track import FREE, GOAL, N_FEATURES, WALL, Track

# Action a accelerates by ((a % 3) - 1, (a // 3) - 1): racetrackgym's ``Map.dict``.
ACCELERATIONS = np.array([((a % 3) - 1, (a // 3) - 1) for a in range(9)], dtype=np.int32)
NOOP_ACTION = 4
N_ACTIONS = 9
OBS_SIZE = 4 + N_FEATURES

RUNNING, GOAL_REACHED, CRASHED, STEP_CAP, BEYOND_BOUND = 0, 1, 2, 3, 4
OUTCOME_NAMES = ("running", "goal", "crash", "step cap", "beyond bound")
COLLISION_RULES = ("first-hit", "any-wall")
MAX_STEPS = 100_000  # the step cap's bound: loops over max_steps (exact analysis, rollouts) stay bounded
REWARD_BOUND = 1e6  # |reward| bound: returns over MAX_STEPS steps stay far inside float32


def dense_state_index(pos, vel, width: int, speed: int):
    """Index of (pos, vel) in a dense table over (cell, velocity) with |vel| <= speed on
    each axis: (cell * side + vel_r + speed) * side + vel_c + speed, side = 2 speed + 1,
    cell = ``Track.cell_index``. The outcome tables and the state spaces use it."""
    side = 2 * speed + 1
    cell = pos[..., 0] * width + pos[..., 1]
    return (cell * side + vel[..., 0] + speed) * side + vel[..., 1] + speed


def outcome_reward(outcome: jax.Array, params: EnvParams) -> jax.Array:
    """float32 reward of the step that ended in ``outcome`` (section 2.4): goal 100, crash
    -20, else the step reward; the step that hits the cap earns 0, and so does a move
    beyond the speed bound (it stops the episode without a verdict)."""
    return jnp.select(
        [outcome == GOAL_REACHED, outcome == CRASHED, (outcome == STEP_CAP) | (outcome == BEYOND_BOUND)],
        [params.goal_reward, params.crash_reward, 0.0],
        params.step_reward,
    ).astype(jnp.float32)


def standing_still_reward(stands: jax.Array, params: EnvParams) -> jax.Array:
    """float32 reward added to a step in which the car stood still (``stands``: at rest
    before and after, the acceleration after noise zero, the episode not ended by goal or
    crash): racetrackgym's ``--penalize_standing_still`` (``-pss``), crash_reward / 10 (-2),
    where ``params.penalize_standing_still``; else 0. At rest, the noise alone triggers it.
    racetrackgym knows no step cap, so a standing step that hits the cap is penalised too."""
    share = 0.1 if params.penalize_standing_still else 0.0
    return jnp.where(stands, share * params.crash_reward, 0.0).astype(jnp.float32)


def transition_reward(
    outcome: jax.Array, vel: jax.Array, next_vel: jax.Array, params: EnvParams
) -> jax.Array:
    """float32 reward of a step from velocity ``vel`` to ``next_vel`` (int[..., 2]) that
    ended in ``outcome``: ``outcome_reward`` plus ``standing_still_reward``. Every learner,
    strategy and rollout takes its rewards from here."""
    stands = jnp.all(vel == 0, -1) & jnp.all(next_vel == 0, -1)
    stands &= (outcome == RUNNING) | (outcome == STEP_CAP)
    return outcome_reward(outcome, params) + standing_still_reward(stands, params)


def is_terminal(outcome: jax.Array, cap_terminal: bool = False) -> jax.Array:
    """Whether the step reached a terminal state of the MDP (no bootstrap from the next
    state): goal and crash, and a move beyond the speed bound (no next state to value).
    The step cap ends the episode but not the MDP (time is not in the state), unless
    ``cap_terminal``."""
    ends = (outcome == GOAL_REACHED) | (outcome == CRASHED) | (outcome == BEYOND_BOUND)
    return ends | (outcome == STEP_CAP) if cap_terminal else ends


@struct.dataclass
class EnvParams:
    """Per-run settings; every numeric field may be traced (vmapped over runs).

    ``collision``: ``"first-hit"`` (racetrackgym: the first goal or wall cell along the move
    decides) or ``"any-wall"`` (the thesis's written rule: any wall or off-map cell on the
    move is a crash, even after a goal cell). ``discount``: gamma of the task's returns
    (section 2.4: 0.99), the one discount of the training records and of DSMC's returns;
    static, like ``collision``. ``penalize_standing_still``: racetrackgym's ``-pss`` reward
    option (``standing_still_reward``; off by default, as in racetrackgym and the thesis's
    text); static. racetrackgym's other option, ``-prs`` (penalise revisiting a cell), is not
    offered: its reward depends on the episode's whole path, which is not in the state, so
    neither replay nor the exact analysis could rebuild it.
    """

    noise_prob: float = 0.0
    max_steps: int = 100
    random_start: bool = False
    goal_reward: float = 100.0
    crash_reward: float = -20.0
    step_reward: float = 0.0
    collision: str = struct.field(pytree_node=False, default="first-hit")
    discount: float = struct.field(pytree_node=False, default=0.99)
    penalize_standing_still: bool = struct.field(pytree_node=False, default=False)

    def __post_init__(self):
        # concrete values are checked here (JAX and NumPy scalars and arrays too); traced
        # ones (vmapped over runs) are the caller's
        check_fields(self, ENV_FIELDS, pytree=True)


ENV_FIELDS = {
    "noise_prob": Number(0.0, 1.0),
    "max_steps": Number(1, MAX_STEPS, whole=True),
    "random_start": Flag(),
    "goal_reward": Number(-REWARD_BOUND, REWARD_BOUND),
    "crash_reward": Number(-REWARD_BOUND, REWARD_BOUND),
    "step_reward": Number(-REWARD_BOUND, REWARD_BOUND),
    "collision": Choice(COLLISION_RULES),
    "discount": Number(0.0, 1.0, open_low=True),
    "penalize_standing_still": Flag(),
}


@struct.dataclass
class EnvState:
    """pos, vel: int32[2] (row, col); t: steps taken; done; outcome: one of the OUTCOMEs."""

    pos: jax.Array
    vel: jax.Array
    t: jax.Array
    done: jax.Array
    outcome: jax.Array


class Racetrack:
    """``env = Racetrack(track)``; all methods are pure functions of their arguments.

    ``max_speed`` (|velocity| on either axis) sets the static bound on the cells checked
    per move (``move_cells`` = max_speed + 2); it defaults to the largest speed reachable
    from rest on the track (``Track.max_speed``). A move faster than the bound allows ends
    the episode with outcome ``BEYOND_BOUND`` (4) instead of a silently wrong result.

    ``step`` looks move outcomes up in a table over (cell, velocity) built once from
    ``trace_move`` (one gather instead of tracing the move's cells), where that table
    has at most ``TABLE_LIMIT`` entries; bigger maps trace the cells at every step.
    """

    TABLE_LIMIT = 1 << 22

    def __init__(self, track: Track, max_speed: int | None = None):
        self.track = track
        speed = max(track.max_speed) if max_speed is None else int(max_speed)
        self.max_speed = speed
        self.move_cells = min(speed + 2, max(track.shape) + 1)
        # Checking max(H, W) + 1 cells decides every move from an on-map cell exactly.
        self._bounded = self.move_cells <= max(track.shape)
        height, width = track.shape
        padded = np.pad(track.grid, 1, constant_values=WALL)  # off-map counts as wall
        self._grid = jnp.asarray(padded.ravel(), dtype=jnp.int8)
        feats = np.zeros((height + 2, width + 2, N_FEATURES), np.float32)
        feats[1:-1, 1:-1] = track.features
        self._features = jnp.asarray(feats.reshape(-1, N_FEATURES))
        self._start_cells = jnp.asarray(track.start_cells)
        self._free_cells = jnp.asarray(track.free_cells)
        self._offsets = jnp.arange(self.move_cells, dtype=jnp.int32)
        self._table_speed = speed + 1  # velocities after one acceleration from the bound
        side = 2 * self._table_speed + 1
        self._use_table = self._bounded and height * width * side * side <= self.TABLE_LIMIT
        self._tables: dict[str, jax.Array] = {}

    @property
    def num_actions(self) -> int:
        return N_ACTIONS

    @property
    def default_params(self) -> EnvParams:
        """The task's default parameters (a property, as in gymnax)."""
        return EnvParams()

    # --- observations -----------------------------------------------------------------
    def _flat_index(self, pos: jax.Array) -> jax.Array:
        """Index into the wall-padded, flattened map; off-map positions land on the border."""
        height, width = self.track.shape
        r = jnp.clip(pos[..., 0] + 1, 0, height + 1)
        c = jnp.clip(pos[..., 1] + 1, 0, width + 1)
        return r * (width + 2) + c

    def cell_code(self, pos: jax.Array) -> jax.Array:
        """Cell code at int32[..., 2] positions; off-map is WALL."""
        return self._grid[self._flat_index(pos)]

    def features_at(self, pos: jax.Array) -> jax.Array:
        """float32[..., 11] features at int32[..., 2] positions (zeros off the map)."""
        return self._features[self._flat_index(pos)]

    def observation(self, pos: jax.Array, vel: jax.Array, done: jax.Array | bool = False) -> jax.Array:
        """float32[..., 15]: position, velocity, then the 11 features (0 once done)."""
        feats = jnp.where(jnp.asarray(done)[..., None], 0.0, self.features_at(pos))
        return jnp.concatenate([pos.astype(jnp.float32), vel.astype(jnp.float32), feats], -1)

    def get_obs(self, state: EnvState) -> jax.Array:
        return self.observation(state.pos, state.vel, state.done)

    # --- reset ------------------------------------------------------------------------
    def sample_start_pos(self, key: jax.Array, params: EnvParams, shape: tuple[int, ...] = ()) -> jax.Array:
        """int32[*shape, 2]: uniform start cells (any free cell with ``random_start``)."""
        n_start, n_free = self._start_cells.shape[0], self._free_cells.shape[0]
        idx = jax.random.randint(key, shape, 0, jnp.where(params.random_start, n_free, n_start))
        start = self._start_cells[jnp.minimum(idx, n_start - 1)]
        return jnp.where(jnp.asarray(params.random_start)[..., None], self._free_cells[idx], start)

    def sample_noise(self, key: jax.Array, params: EnvParams, shape: tuple[int, ...] = ()) -> jax.Array:
        """bool[*shape]: whether the noise replaces the action (probability ``noise_prob``)."""
        return self.noise_event(prng.uniform(key, shape), params)  # jax.random.uniform, fused

    def noise_event(self, u: jax.Array, params: EnvParams) -> jax.Array:
        """``sample_noise`` from given uniforms u in [0, 1)."""
        return u < params.noise_prob

    def reset(self, key: jax.Array, params: EnvParams) -> tuple[jax.Array, EnvState]:
        """A fresh episode at rest on a uniform start cell (any free cell with random_start)."""
        return self.reset_to(self.sample_start_pos(key, params), jnp.zeros(2, jnp.int32))

    def reset_to(self, pos: Any, vel: Any) -> tuple[jax.Array, EnvState]:
        """A fresh episode at a chosen state. Concrete inputs are checked against the bound."""
        if not isinstance(pos, jax.core.Tracer) and not isinstance(vel, jax.core.Tracer):
            self.check_states(np.asarray(pos), np.asarray(vel))
        pos = jnp.asarray(pos, jnp.int32)
        vel = jnp.asarray(vel, jnp.int32)
        chex.assert_shape([pos, vel], (..., 2))
        batch = jnp.broadcast_shapes(pos.shape[:-1], vel.shape[:-1])
        state = EnvState(
            pos=pos,
            vel=vel,
            t=jnp.zeros(batch, jnp.int32),
            done=jnp.zeros(batch, bool),
            outcome=jnp.zeros(batch, jnp.int32),
        )
        return self.get_obs(state), state

    def check_states(self, pos: np.ndarray, vel: np.ndarray) -> None:
        """Raise ValueError for start states this environment cannot step exactly."""
        pos, vel = np.asarray(pos), np.asarray(vel)
        if pos.shape[-1:] != (2,) or vel.shape[-1:] != (2,):
            raise ValueError(f"pos and vel must have a trailing axis of 2, got {pos.shape} and {vel.shape}")
        for name, value in (("pos", pos), ("vel", vel)):
            if not (np.issubdtype(value.dtype, np.integer) or np.array_equal(value, np.round(value))):
                raise ValueError(f"{name} must hold whole numbers (cells), got {value.ravel().tolist()[:4]}")
        height, width = self.track.shape
        off = (pos[..., 0] < 0) | (pos[..., 0] >= height) | (pos[..., 1] < 0) | (pos[..., 1] >= width)
        if off.any():
            raise ValueError(f"start position off the {height}x{width} map: {pos[off][0].tolist()}")
        code = self.track.grid[pos[..., 0].astype(int), pos[..., 1].astype(int)]
        for bad, what in ((WALL, "a wall"), (GOAL, "a goal")):
            if (code == bad).any():
                raise ValueError(f"start position on {what} cell: {pos[code == bad][0].tolist()}")
        if self._bounded and np.abs(vel).max(initial=0) > self.max_speed:
            raise ValueError(
                f"start velocity {np.abs(vel).max()} exceeds the speed bound {self.max_speed} "
                f"of track {self.track.name!r}; pass Racetrack(track, max_speed=...)"
            )

    # --- step -------------------------------------------------------------------------
    @staticmethod
    def check_actions(action) -> None:
        """Raise ValueError for concrete actions that are not integers in 0..8 (traced ones
        pass: see ``assert_actions``)."""
        if isinstance(action, jax.core.Tracer):
            return
        values = np.asarray(action)
        if not np.issubdtype(values.dtype, np.integer):
            raise ValueError(
                f"actions must be integers in 0..8, got {values.dtype} {values.ravel()[:4].tolist()}"
            )
        if values.size and (values.min() < 0 or values.max() >= N_ACTIONS):
            bad = values[(values < 0) | (values >= N_ACTIONS)].ravel()[0]
            raise ValueError(f"actions must be integers in 0..8, got {bad}")

    @staticmethod
    def assert_actions(action) -> None:
        """The checked mode for traced actions: inside a function transformed by
        ``jax.experimental.checkify.checkify``, an action outside 0..8 becomes a checkify
        error instead of acting as the nearest valid one."""
        from jax.experimental import checkify

        checkify.check(jnp.all((action >= 0) & (action < N_ACTIONS)), "actions must lie in 0..8")

    def next_state(self, pos, vel, action, noisy) -> tuple[jax.Array, jax.Array]:
        """(pos, vel) after ``action`` (the no-op where ``noisy``), before the outcome is
        decided: vel + acceleration, pos + the new vel. Replay rebuilds next states by it."""
        action = jnp.where(noisy, NOOP_ACTION, action)
        new_vel = vel + jnp.asarray(ACCELERATIONS)[action]
        return pos + new_vel, new_vel

    def move_outcome(self, pos: jax.Array, vel: jax.Array, params: EnvParams) -> jax.Array:
        """Outcome (RUNNING / GOAL_REACHED / CRASHED / BEYOND_BOUND) of moving by ``vel``."""
        if not self._use_table:
            return self.trace_move(pos, vel, params)
        height, width = self.track.shape
        speed = self._table_speed
        on_map = (pos[..., 0] >= 0) & (pos[..., 0] < height) & (pos[..., 1] >= 0) & (pos[..., 1] < width)
        in_range = jnp.all(jnp.abs(vel) <= speed, axis=-1)
        on_pos = jnp.clip(pos, 0, jnp.asarray([height - 1, width - 1]))
        key = dense_state_index(on_pos, jnp.clip(vel, -speed, speed), width, speed)
        found = self._outcome_table(params.collision)[key]
        # off the map, the move's first cell is already a wall (only a traced reset_to gets there)
        return jnp.where(in_range, jnp.where(on_map, found.astype(jnp.int32), CRASHED), BEYOND_BOUND)

    def _outcome_table(self, collision: str) -> jax.Array:
        """int8[H * W * side^2]: ``trace_move`` of every (cell, velocity) in the bound."""
        if collision not in self._tables:
            height, width = self.track.shape
            speed = self._table_speed
            vel = np.mgrid[-speed : speed + 1, -speed : speed + 1].reshape(2, -1).T
            params = EnvParams(collision=collision)
            with jax.ensure_compile_time_eval():
                # one map row at a time keeps the traced cells small: width * side^2 * move_cells
                def row_table(r):
                    pos = jnp.stack([jnp.full(width, r), jnp.arange(width)], -1).astype(jnp.int32)
                    return self.trace_move(pos[:, None, :], jnp.asarray(vel, jnp.int32)[None], params)

                table = jax.jit(lambda: jax.lax.map(row_table, jnp.arange(height)))()
                self._tables[collision] = table.reshape(-1).astype(jnp.int8)
        return self._tables[collision]

    def trace_move(self, pos: jax.Array, vel: jax.Array, params: EnvParams) -> jax.Array:
        """``move_outcome`` from the move's cells: for i = 0..n with n = max(|vel_r|, |vel_c|),
        pos + floor(i * vel / n + 1/2), in exact integer arithmetic (floor division),
        racetrackgym's ``calculate_intermediates``. (Its float version agrees with this
        for n < 22; reachable speeds on its maps stay far below that.)
        """
        n = jnp.max(jnp.abs(vel), axis=-1, keepdims=True)
        i = self._offsets
        steps = (2 * i[:, None] * vel[..., None, :] + n[..., None]) // (2 * jnp.maximum(n, 1))[..., None]
        code = jnp.where(i <= n, self.cell_code(pos[..., None, :] + steps), FREE)
        is_goal, is_wall = code == GOAL, code == WALL
        if params.collision == "first-hit":
            first = jnp.min(jnp.where(is_goal | is_wall, i, self.move_cells), axis=-1)
            goal = jnp.any(is_goal & (i == first[..., None]), axis=-1)
            crash = (first < self.move_cells) & ~goal
        else:
            crash = jnp.any(is_wall, axis=-1)
            goal = ~crash & jnp.any(is_goal, axis=-1)
        outcome = jnp.where(goal, GOAL_REACHED, jnp.where(crash, CRASHED, RUNNING))
        if self._bounded:
            beyond = n[..., 0] >= self.move_cells
            outcome = jnp.where(beyond, BEYOND_BOUND, outcome)
        return outcome

    def step(
        self, key: jax.Array, state: EnvState, action: jax.Array, params: EnvParams
    ) -> tuple[jax.Array, EnvState, jax.Array, jax.Array, dict[str, jax.Array]]:
        """One transition. Stepping a finished episode changes nothing and gives reward 0.

        info: ``outcome`` (the episode's outcome after this step, 0 while running) and
        ``noisy`` (whether the noise replaced the action).
        """
        noisy = self.sample_noise(key, params, jnp.shape(action))
        return self.step_with_noise(state, action, noisy, params)

    def step_with_noise(
        self, state: EnvState, action: jax.Array, noisy: jax.Array, params: EnvParams
    ) -> tuple[jax.Array, EnvState, jax.Array, jax.Array, dict[str, jax.Array]]:
        """``step`` with the noise event given: for exact analysis, and for batches that draw
        all their noise in one call (``sample_noise`` with a shape) instead of a key each.

        ``action``: integers in 0..8. Concrete actions are checked (ValueError); traced ones
        cannot be, and an out-of-range one would act as the nearest valid action (JAX clamps
        the gather): ``check_actions`` inside ``jax.experimental.checkify`` checks them there."""
        self.check_actions(action)
        pos, vel = self.next_state(state.pos, state.vel, action, noisy)
        outcome = self.move_outcome(state.pos, vel, params)
        t = state.t + 1
        outcome = jnp.where((outcome == RUNNING) & (t >= params.max_steps), STEP_CAP, outcome)
        reward = transition_reward(outcome, state.vel, vel, params)
        live = ~state.done
        new_state = EnvState(
            pos=jnp.where(live[..., None], pos, state.pos),
            vel=jnp.where(live[..., None], vel, state.vel),
            t=jnp.where(live, t, state.t),
            done=state.done | (outcome != RUNNING),
            outcome=jnp.where(live, outcome, state.outcome),
        )
        reward = jnp.where(live, reward, 0.0).astype(jnp.float32)
        info = {"outcome": new_state.outcome, "noisy": noisy & live}
        return self.get_obs(new_state), new_state, reward, new_state.done, info
