"""DSMC evaluation stages (thesis sections 4.3 and 5.2, Algorithms 5-7): the run
configuration, the start distributions p / p' / mu', the priorities delta / delta', psi,
and the evaluation engine E(J) (statistical, the thesis's choice, or exact)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from dsmc.bounds import sample_size
from dsmc.esr.pseudo import LIMITS, STRATEGY_CLASSES
from dsmc.exact import policy_values
from dsmc.smc import rollout_sums
from racetrack_jax.fields import Choice, Number, check_fields
from racetrack_jax.policy import TablePolicy

METHODS = ("none", "eid", "epr", "eidp", "eprp")
PROPERTIES = ("grp", "return")
ENGINES = ("smc", "exact")
MAX_EPISODES = 10**8  # the most episodes a stage schedule may name (the thesis's runs: 4 x 10^5)
EIDP_SHARES = ("psi", "joint", "joint-floor", "joint-to-psi")
CANDIDATE_SETS = ("set", "multiset")


@dataclasses.dataclass(frozen=True)
class StageConfig:
    """One DSMC (ES / ESR) configuration; defaults from Appendix A.1.

    ``method``: ``none`` (plain baseline), ``eid``, ``epr``, ``eidp``, ``eprp``; ``prop``:
    ``grp`` or ``return`` (subscripts G and R: E(J) is then the expected return rescaled
    from [crash reward, goal reward] to [0, 1]). ``B`` = None means |free cells| / 4;
    ``L``, ``eps`` and ``psi_min`` = None mean 100 / 500, 0.05 / 4 (G / R) and 0.2 / 0.4
    (DQN / PPO). ``evaluation``: ``smc`` or ``exact``. ``strategy``: the thesis's four,
    or ``frontier``, the project's (``dsmc.esr.pseudo.FrontierStrategy``).

    Readings of the thesis where its text allows more than one (the defaults are the
    text's; the ``thesis-*`` presets run them):
    ``eidp_share``: ``psi`` (default) normalises p(J) within the original and within the
    pseudo regions, then scales them by 1 - psi and psi (section 5.2). The text's p'(J) is a
    distribution as written only so, and the text's purpose for psi is that "the
    utilization of the pseudo initial state regions [is] proportional to the average
    evaluation value in the original initial state regions" (section 5.2, and section 8):
    the pseudo states get exactly the share psi. ``joint`` (the project's option; on hansen-bigger,
    3 seeds each, its seeds' bests were 0.799 / 0.827 / 0.828 against psi's 0.098 / 0.840 /
    0.773: steadier, not better by the every-seed rule, and first at half the optimum at
    54-66k episodes against 72k, 83k and never: docs/reproduction.md) computes p(J) as in EID over all regions
    together, each pseudo region with beta = 1 and each original with beta = 1 / n (a choice
    the text does not make), then scales by 1 - psi and psi and renormalises; the many
    pseudo regions then take most of the starts whatever psi is.
    ``joint-floor`` (the project's option) is ``joint`` with the originals' share raised to
    at least psi_max where it falls below: the guarantee the text's clip of psi gives them
    ("to ensure exploration and avoid instability", section 5.2). Under ``joint`` the
    start line of hansen-bigger took about 1% of the starts from the first selection to the
    end (its curves' pseudo share: 0.99 per seed), so the policy was trained from where it
    is judged almost only through pseudo states; with the floor, 0.8 of the starts stay
    pseudo states (four times the text's 0.2 while E(J_O) is 0) and 0.2 the start line.
    Screened there (3 seeds), it did not help: 0.68 / 0.82 / 0.78 of the optimum against
    joint's 0.81 / 0.83 / 0.83, half of it reached later (docs/esr-plus.md).
    ``joint-to-psi`` (the project's option) mixes the two readings by how well the start
    line does: (1 - w) joint + w psi, w = mean E(J_O) in [0, 1]. While the start line is
    unsolved (E(J_O) near 0) it is the joint share, whose discovery was earliest on
    hansen-bigger; once it is solved, the text's share, which gives the start line back
    1 - psi of the starts. On river-deadend, where the start line is solved within 5,000
    episodes, the joint share left it about 10% of the starts and lowered every seed's best
    (0.92-0.93 of the optimum against the text's 0.945-0.951; docs/esr-plus.md).
    ``candidates``: ``set`` (default) holds each visited state once, as Algorithm 7 line 1
    and section 5.2 say ("initialize set of candidates C", "add it to the set"): the
    random strategy's chance to pick a state and the crash strategy's group sizes do not
    grow with repeated visits; ``multiset`` keeps one entry per kept visit (per crash).
    """

    method: str = "none"
    prop: str = "grp"
    strategy: str | None = None
    limit: str | None = None
    W: int = 10_000
    L: int | None = None
    U: int = 10_000
    B: int | None = None
    psi_min: float | None = None
    psi_max: float = 0.2
    eps_p: float = 0.2
    alpha: float = 1.0
    crash_n: int = 5
    eps: float | None = None
    kappa: float = 0.05
    evaluation: str = "smc"
    eidp_share: str = "psi"
    candidates: str = "set"

    def __post_init__(self):
        check_fields(self, STAGE_FIELDS)
        if self.restarts:
            if self.strategy not in STRATEGY_CLASSES:
                raise ValueError(
                    f"{self.method} needs strategy in {tuple(STRATEGY_CLASSES)}, got {self.strategy!r}"
                )
            if self.limit not in LIMITS:
                raise ValueError(f"{self.method} needs limit in {LIMITS}, got {self.limit!r}")
        elif self.strategy is not None or self.limit is not None:
            raise ValueError(
                f"strategy and limit choose pseudo initial states; method {self.method!r} does not restart "
                "(use eidp or eprp)"
            )
        psi_min = self.psi_floor(0.0)  # a learner's default is RunConfig's to check
        if not (0 <= psi_min <= 1 and 0 <= self.psi_max <= 1 and psi_min <= 1 - self.psi_max):
            raise ValueError(
                f"psi bounds must lie in [0, 1] with psi_min <= 1 - psi_max, got {psi_min} and {self.psi_max}"
            )
        if self.block < 1 or self.U % self.block or self.W % self.block:
            raise ValueError(f"W ({self.W}) and U ({self.U}) must be multiples of L ({self.block}), L >= 1")
        if self.restarts and self.U < self.block:
            raise ValueError("U must be at least L")
        if not self.kappa < 1:
            raise ValueError(f"StageConfig.kappa must lie in (0, 1), got {self.kappa}")
        reward_range = 1.0 if self.prop == "grp" else 120.0  # goal - crash reward (section 2.4)
        if sample_size(self.error, self.kappa, reward_range) > 2**31 - 1:
            raise ValueError(
                f"eps = {self.error} and kappa = {self.kappa} need {sample_size(self.error, self.kappa, reward_range):.3g} "
                "runs per state, more than an int32 counts: use a larger eps"
            )

    @property
    def restarts(self) -> bool:
        return self.method in ("eidp", "eprp")

    @property
    def staged(self) -> bool:
        return self.method != "none"

    @property
    def block(self) -> int:
        """L: episodes per block, between evaluations of the original regions (the loop's
        boundaries, ``agents.loop.Spec.block``)."""
        return self.L if self.L is not None else (100 if self.prop == "grp" else 500)

    @property
    def error(self) -> float:
        """eps: DSMC's error bound."""
        return self.eps if self.eps is not None else (0.05 if self.prop == "grp" else 4.0)

    def psi_floor(self, default: float) -> float:
        """psi_min, or the learner's ``default`` where unset (``RunConfig.psi_min``: 0.2 for
        DQN, 0.4 for PPO, Appendix A.1)."""
        return self.psi_min if self.psi_min is not None else default

    def pseudo_capacity(self, n_free_cells: int) -> int:
        return self.B if self.B is not None else max(1, n_free_cells // 4)

    @property
    def needs_region_priorities(self) -> bool:
        """EPR and EPRP set each transition's replay priority from its start region."""
        return self.method in ("epr", "eprp")


STAGE_FIELDS = {
    "method": Choice(METHODS),
    "prop": Choice(PROPERTIES),
    "strategy": Choice(STRATEGY_CLASSES, optional=True),  # the registry: one entry adds a strategy
    "limit": Choice(LIMITS, optional=True),
    "W": Number(0, MAX_EPISODES, whole=True),
    "L": Number(1, MAX_EPISODES, whole=True, optional=True),
    "U": Number(0, MAX_EPISODES, whole=True),
    "B": Number(1, 1 << 20, whole=True, optional=True),
    "psi_min": Number(0.0, 1.0, optional=True),
    "psi_max": Number(0.0, 1.0),
    "eps_p": Number(0.0, 1e3),
    "alpha": Number(0.0, 100.0, open_low=True),
    "crash_n": Number(1, 1 << 16, whole=True),
    "eps": Number(0.0, 1e3, open_low=True, optional=True),
    "kappa": Number(0.0, 1.0, open_low=True),
    "evaluation": Choice(ENGINES),
    "eidp_share": Choice(EIDP_SHARES),
    "candidates": Choice(CANDIDATE_SETS),
}


# --- formulas -------------------------------------------------------------------------
def psi_of(e_orig: jax.Array, psi_min: float, psi_max: float) -> jax.Array:
    """psi = clip(mean E(J_O), psi_min, 1 - psi_max) (section 5.2)."""
    return jnp.clip(jnp.mean(e_orig), psi_min, 1 - psi_max)


def eid_probs(e: jax.Array, beta: jax.Array, eps_p: float, valid: jax.Array | None = None) -> jax.Array:
    """p(J) = (1 - E(J) + eps_p) beta(J) / sum_j (1 - E(J_j) + eps_p) beta(J_j) (section 4.3.1)."""
    weight = (1 - e + eps_p) * beta
    if valid is not None:
        weight = jnp.where(valid, weight, 0.0)
    return weight / jnp.maximum(weight.sum(), 1e-30)


def eidp_probs(
    e_orig, beta_orig, e_pseudo, valid_pseudo, psi, eps_p, share: str = "psi", psi_max: float = 0.2
) -> jax.Array:
    """p'(J) = (1 - psi) p(J) on original, psi p(J) on pseudo regions (section 5.2); all
    mass on the originals while there are no pseudo states. ``share``: ``psi``: p within
    each group (the pseudo share is psi); ``joint``: p over all regions together, then
    scaled and renormalised; ``joint-floor``: ``joint`` with the originals' total at least
    ``psi_max``; ``joint-to-psi``: (1 - w) ``joint`` + w ``psi``, w = mean E(J_O) (see
    ``StageConfig``)."""
    if share == "joint-to-psi":
        w = jnp.clip(jnp.mean(e_orig), 0.0, 1.0)
        mix = lambda s: eidp_probs(e_orig, beta_orig, e_pseudo, valid_pseudo, psi, eps_p, s, psi_max)
        return (1 - w) * mix("joint") + w * mix("psi")
    share_p = jnp.where(valid_pseudo.any(), psi, 0.0)
    if share in ("joint", "joint-floor"):
        beta = jnp.concatenate([beta_orig, jnp.ones_like(e_pseudo)])
        valid = jnp.concatenate([jnp.ones_like(e_orig, bool), valid_pseudo])
        p = eid_probs(jnp.concatenate([e_orig, e_pseudo]), beta, eps_p, valid)
        n = e_orig.shape[0]
        scaled = jnp.concatenate([(1 - share_p) * p[:n], share_p * p[n:]])
        joint = scaled / jnp.maximum(scaled.sum(), 1e-30)
        return _originals_at_least(joint, n, psi_max) if share == "joint-floor" else joint
    p_orig = eid_probs(e_orig, beta_orig, eps_p)
    p_pseudo = eid_probs(e_pseudo, jnp.ones_like(e_pseudo), eps_p, valid_pseudo)
    return jnp.concatenate([(1 - share_p) * p_orig, share_p * p_pseudo])


def _originals_at_least(p: jax.Array, n: int, floor: float) -> jax.Array:
    """``p`` with its first ``n`` entries' total raised to ``floor`` where it is below, each
    group rescaled within itself (no pseudo mass: unchanged)."""
    orig = p[:n].sum()
    target = jnp.maximum(orig, floor)
    return jnp.concatenate(
        [p[:n] * target / jnp.maximum(orig, 1e-30), p[n:] * (1 - target) / jnp.maximum(1 - orig, 1e-30)]
    )


def eprp_probs(mu_orig, valid_pseudo) -> jax.Array:
    """mu'(s0): half from mu, half uniform over the pseudo states, once there are any."""
    n_pseudo = valid_pseudo.sum()
    share = jnp.where(n_pseudo > 0, 0.5, 0.0)
    pseudo = jnp.where(valid_pseudo, share / jnp.maximum(n_pseudo, 1), 0.0)
    return jnp.concatenate([(1 - share) * mu_orig, pseudo])


def epr_priority(e: jax.Array, eps_p: float, alpha: float) -> jax.Array:
    """delta = (1 - E(J) + eps_p)^alpha (section 4.3.2)."""
    return (1 - e + eps_p) ** alpha


def eprp_priority(e_orig, e_pseudo, psi, eps_p, alpha) -> jax.Array:
    """delta' = (1 - psi) delta on original regions, psi delta on pseudo regions (section 5.2)."""
    return jnp.concatenate(
        [(1 - psi) * epr_priority(e_orig, eps_p, alpha), psi * epr_priority(e_pseudo, eps_p, alpha)]
    )


# --- the start rules: each method's Starts after a stage, beside its formulas ---------------
def _eid(cfg, starts, e_orig, beta, pseudo):
    """EID (Algorithm 5): the originals' start probabilities p(J)."""
    return starts.with_prob(eid_probs(e_orig, beta, cfg.eps_p))


def _epr(cfg, starts, e_orig, beta, pseudo):
    """EPR (Algorithm 6): the originals' replay priorities delta(J); starts unchanged."""
    return starts.replace(priority=epr_priority(e_orig, cfg.eps_p, cfg.alpha))


def _placed(starts, pseudo):
    """The start table with the pseudo states written after the originals."""
    n_orig = starts.pos.shape[0] - pseudo.pos.shape[0]
    return starts.replace(
        pos=starts.pos.at[n_orig:].set(pseudo.pos), vel=starts.vel.at[n_orig:].set(pseudo.vel)
    )


def _eidp(cfg, starts, e_orig, beta, pseudo):
    """EIDP (Algorithm 7 with EID): p'(J) over originals and pseudo states."""
    prob = eidp_probs(
        e_orig, beta, pseudo.e, pseudo.valid, pseudo.psi, cfg.eps_p, cfg.eidp_share, cfg.psi_max
    )
    return _placed(starts, pseudo).with_prob(prob)


def _eprp(cfg, starts, e_orig, beta, pseudo):
    """EPRP (Algorithm 7 with EPR): mu' and delta'(J)."""
    prio = eprp_priority(e_orig, pseudo.e, pseudo.psi, cfg.eps_p, cfg.alpha)
    return _placed(starts, pseudo).with_prob(eprp_probs(beta, pseudo.valid)).replace(priority=prio)


START_RULES = {"eid": _eid, "epr": _epr, "eidp": _eidp, "eprp": _eprp}


@struct.dataclass
class PseudoStarts:
    """What the EIDP / EPRP rules read of one seed's pseudo set."""

    pos: jax.Array  # int32[B, 2]
    vel: jax.Array  # int32[B, 2]
    e: jax.Array  # float32[B]: E(J_P)
    valid: jax.Array  # bool[B]
    psi: jax.Array  # float32


def refresh_starts(cfg: StageConfig, starts, e_orig, pseudo: PseudoStarts | None = None):
    """The start table (``agents.starts.Starts``) after a stage; ``pseudo`` for EIDP / EPRP."""
    beta = jnp.full(e_orig.shape[0], 1.0 / e_orig.shape[0])  # beta: uniform over the originals
    return START_RULES[cfg.method](cfg, starts, e_orig, beta, pseudo)


def rescaled_return(mean_return, crash_reward, goal_reward):
    """E(J) of the R configuration: expected return mapped from [crash, goal] to [0, 1]."""
    return jnp.clip((mean_return - crash_reward) / (goal_reward - crash_reward), 0.0, 1.0)


# --- the evaluation engine ------------------------------------------------------------
class Evaluator:
    """E(J) of start states under a policy, inside the training jit (vmap it over seeds).

    ``smc``: ``runs`` = sample_size(eps, kappa, range) episodes per state (rollout_sums);
    ``exact``: backward induction over the track's reachable states (policy_values), then
    a lookup; the same values up to the statistical error.

    Both read the policy's action at every reachable state once per call (one network
    pass over the space): the greedy policy is a function of the state, so the rollouts
    look their actions up (``TablePolicy``) instead of running the network at every step
    of every episode, which were ~runs x episode length passes per state."""

    def __init__(self, env, env_params, space, config: StageConfig):
        self.env, self.env_params, self.space, self.config = env, env_params, space, config
        value_range = 1.0 if config.prop == "grp" else float(env_params.goal_reward - env_params.crash_reward)
        self.runs = sample_size(config.error, config.kappa, value_range)
        self.succ, self.outcome = jnp.asarray(space.succ), jnp.asarray(space.outcome)
        self.obs = space.observations()

    def __call__(self, policy, state_index: jax.Array, key: jax.Array) -> jax.Array:
        """float32[N]: E(J) of the states ``state_index`` (indices into the state space)."""
        cfg, params = self.config, self.env_params
        actions = policy(self.obs)
        if cfg.evaluation == "exact":
            grp, ret, _ = policy_values(self.succ, self.outcome, actions, params)
            values = (
                grp if cfg.prop == "grp" else rescaled_return(ret, params.crash_reward, params.goal_reward)
            )
            return values[state_index]
        pos = jnp.asarray(self.space.pos)[state_index]
        vel = jnp.asarray(self.space.vel)[state_index]
        table = TablePolicy(index=self.space.index, actions=actions)
        sums = rollout_sums(self.env, params, table, pos, vel, key, self.runs)
        if cfg.prop == "grp":
            return sums["goal"] / self.runs
        return rescaled_return(sums["ret"] / self.runs, params.crash_reward, params.goal_reward)
