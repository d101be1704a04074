import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dsmc.esr.pseudo import crash_scores, random_scores, select_states
from dsmc.esr.stages import (
    StageConfig,
    eid_probs,
    eidp_probs,
    epr_priority,
    eprp_priority,
    eprp_probs,
    psi_of,
    rescaled_return,
)
from dsmc.exact import state_space
from racetrack_jax import Racetrack, load_track


def test_formulas():
    e = jnp.array([0.0, 0.5, 1.0])
    beta = jnp.array([0.5, 0.25, 0.25])
    p = eid_probs(e, beta, 0.2)
    w = np.array([1.2 * 0.5, 0.7 * 0.25, 0.2 * 0.25])
    np.testing.assert_allclose(p, w / w.sum(), rtol=1e-6)
    valid = jnp.array([True, False])
    pp = eidp_probs(e, beta, jnp.array([0.2, 0.9]), valid, 0.3, 0.2)
    np.testing.assert_allclose(pp[:3], 0.7 * w / w.sum(), rtol=1e-6)
    np.testing.assert_allclose(pp[3:], [0.3, 0.0], rtol=1e-6)
    # joint: p over all regions as in EID (the pseudo region's beta is 1), then scaled by psi
    joint = eidp_probs(e, beta, jnp.array([0.2, 0.9]), valid, 0.3, 0.2, share="joint")
    both = np.array([*(0.7 * w), 0.3 * (1 - 0.2 + 0.2) * 1.0, 0.0])
    np.testing.assert_allclose(joint, both / both.sum(), rtol=1e-6)
    # joint-floor: joint, with the originals' total raised to psi_max where it is below
    same = eidp_probs(e, beta, jnp.array([0.2, 0.9]), valid, 0.3, 0.2, share="joint-floor", psi_max=0.2)
    np.testing.assert_allclose(same, joint, rtol=1e-6)  # the originals hold 0.66 >= 0.2
    floored = eidp_probs(e, beta, jnp.array([0.2, 0.9]), valid, 0.3, 0.2, share="joint-floor", psi_max=0.8)
    np.testing.assert_allclose(floored, [*(0.8 * w / w.sum()), 0.2, 0.0], rtol=1e-6)
    alone = eidp_probs(e, beta, jnp.zeros(2), jnp.zeros(2, bool), 0.3, 0.2, share="joint-floor", psi_max=0.8)
    np.testing.assert_allclose(alone, [*(w / w.sum()), 0.0, 0.0], rtol=1e-6)
    # joint-to-psi: the joint share weighted by 1 - mean E(J_O) (here 0.5), the text's by it
    mixed = eidp_probs(e, beta, jnp.array([0.2, 0.9]), valid, 0.3, 0.2, share="joint-to-psi")
    np.testing.assert_allclose(mixed, 0.5 * joint + 0.5 * pp, rtol=1e-6)
    np.testing.assert_allclose(mixed.sum(), 1.0, rtol=1e-6)
    unsolved, solved = jnp.zeros(3), jnp.ones(3)  # E(J_O) 0: the joint share; 1: the text's
    for e_o, share in ((unsolved, "joint"), (solved, "psi")):
        np.testing.assert_allclose(
            eidp_probs(e_o, beta, jnp.array([0.2, 0.9]), valid, 0.3, 0.2, share="joint-to-psi"),
            eidp_probs(e_o, beta, jnp.array([0.2, 0.9]), valid, 0.3, 0.2, share=share),
            rtol=1e-6,
        )
    # no pseudo states yet: everything on the originals
    np.testing.assert_allclose(
        eidp_probs(e, beta, jnp.zeros(2), jnp.zeros(2, bool), 0.3, 0.2)[:3], w / w.sum(), rtol=1e-6
    )
    mu = jnp.array([0.5, 0.5])
    np.testing.assert_allclose(
        eprp_probs(mu, jnp.array([True, True, False, True])), [0.25, 0.25, 1 / 6, 1 / 6, 0, 1 / 6], rtol=1e-6
    )
    np.testing.assert_allclose(eprp_probs(mu, jnp.zeros(3, bool)), [0.5, 0.5, 0, 0, 0])
    np.testing.assert_allclose(epr_priority(e, 0.2, 0.5), np.sqrt([1.2, 0.7, 0.2]), rtol=1e-6)
    d = eprp_priority(jnp.array([0.5]), jnp.array([0.0, 1.0]), 0.25, 0.2, 1.0)
    np.testing.assert_allclose(d, [0.75 * 0.7, 0.25 * 1.2, 0.25 * 0.2], rtol=1e-6)
    assert float(psi_of(jnp.array([0.05, 0.1]), 0.2, 0.2)) == pytest.approx(0.2)
    assert float(psi_of(jnp.array([0.9, 1.0]), 0.2, 0.2)) == pytest.approx(0.8)
    assert float(psi_of(jnp.array([0.4, 0.6]), 0.2, 0.2)) == pytest.approx(0.5)
    assert float(rescaled_return(jnp.float32(40.0), -20.0, 100.0)) == pytest.approx(0.5)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"method": "eid", "strategy": "random", "limit": "single"}, "does not restart"),
        ({"method": "eidp", "limit": "single"}, "needs strategy"),
        ({"method": "eidp", "strategy": "random"}, "needs limit"),
        ({"method": "eidp", "strategy": "random", "limit": "single", "B": 0}, "B must lie in"),
        ({"psi_min": 0.7, "psi_max": 0.5}, "psi bounds"),
        ({"psi_min": -0.1}, "psi_min must lie in"),
        ({"W": 150, "L": 100}, "multiples of L"),
        ({"method": "sometimes"}, "method must be one of"),
    ],
)
def test_impossible_configs_are_rejected(kwargs, message):
    with pytest.raises(ValueError, match=message):
        StageConfig(**kwargs)


def test_defaults_follow_appendix_a():
    g = StageConfig(method="eidp", strategy="crash", limit="max")
    r = StageConfig(method="eidp", prop="return", strategy="crash", limit="max")
    assert (g.W, g.block, g.U, g.error, g.kappa, g.eps_p, g.crash_n, g.psi_max) == (
        10_000, 100, 10_000, 0.05, 0.05, 0.2, 5, 0.2,
    )  # fmt: skip
    assert (r.block, r.error) == (500, 4.0)
    from dsmc.esr import RunConfig

    psi = lambda learner, **stage: RunConfig(learner=learner, stage=StageConfig(**stage)).psi_min
    assert (psi("dqn"), psi("dqnpr"), psi("ppo"), psi("ppo", psi_min=0.3)) == (0.2, 0.2, 0.4, 0.3)
    with pytest.raises(ValueError, match="psi_min"):  # PPO's floor 0.4 leaves room for psi_max 0.6 at most
        RunConfig(learner="ppo", stage=StageConfig(psi_max=0.7))
    assert g.pseudo_capacity(606) == 151


# --- the NumPy reference of Algorithms 8-11 with the four distance limits ------------------
def _region(cell, width, k):
    r, c = divmod(cell, width)
    return (r // k, c // k)


def np_select_sorted(order, cells, feats, limit, budget, width):
    """Walk candidates (state indices) in the given order under the distance limit."""
    chosen = []
    if limit == "max":
        distinct = list(dict.fromkeys(order))
        if not distinct:
            return chosen
        chosen = [distinct[0]]
        rest = sorted(set(distinct) - {distinct[0]})
        while rest and len(chosen) < budget:
            dmin = [min(np.linalg.norm(feats[s] - feats[p]) for p in chosen) for s in rest]
            best = rest[int(np.argmax(dmin))]  # first maximum: the lowest state index
            chosen.append(best)
            rest.remove(best)
        return chosen
    used_cells = set()
    if limit in ("regions2", "regions3"):
        k = int(limit[-1])
        used_regions = set()
        for s in order:
            reg = _region(cells[s], width, k)
            if reg not in used_regions and len(chosen) < budget:
                chosen.append(s)
                used_regions.add(reg)
                used_cells.add(cells[s])
    for s in order:
        if cells[s] not in used_cells and s not in chosen and len(chosen) < budget:
            chosen.append(s)
            used_cells.add(cells[s])
    return chosen


@pytest.fixture(scope="module")
def space():
    env = Racetrack(load_track("barto-small"))
    return env, state_space(env)


def _stream(space, n, seed):
    env, sp = space
    rng = np.random.default_rng(seed)
    # visits concentrate on a few hundred states, so states recur, as in training
    states = rng.choice(sp.size, 300, replace=False)[rng.integers(0, 300, n)]
    quality = rng.normal(size=n).astype(np.float32)
    return states, quality


def _tables(space):
    env, sp = space
    width = env.track.shape[1]
    cells = sp.pos[:, 0] * width + sp.pos[:, 1]
    feats = np.concatenate([sp.pos, sp.vel], -1).astype(np.float32)
    return cells, feats, width, env.track.shape


@pytest.mark.parametrize("limit", ["single", "regions2", "regions3", "max"])
def test_value_and_novelty_selection_matches_numpy_reference(space, limit):
    states, quality = _stream(space, 2000, 0)
    cells, feats, width, shape = _tables(space)
    budget = 40
    table = np.full(space[1].size, -np.inf, np.float32)
    np.maximum.at(table, states, quality)
    got = np.asarray(
        select_states(jnp.asarray(table), jnp.asarray(cells), jnp.asarray(feats), limit, budget, shape)
    )
    # Algorithms 10 / 11: sort the candidate list by qualification, descending
    order = [int(states[i]) for i in sorted(range(len(states)), key=lambda i: (-quality[i], states[i]))]
    want = np_select_sorted(order, cells, feats, limit, budget, width)
    assert got[got >= 0].tolist() == want and len(want) == budget


@pytest.mark.parametrize("limit", ["single", "regions2", "max"])
def test_crash_selection_matches_numpy_reference(space, limit):
    states, _ = _stream(space, 400, 1)
    cells, feats, width, shape = _tables(space)
    count = np.bincount(states, minlength=space[1].size)
    budget = 25
    scores = crash_scores(jnp.asarray(count), jnp.asarray(cells), shape[0] * shape[1], jax.random.key(0))
    got = np.asarray(select_states(scores, jnp.asarray(cells), jnp.asarray(feats), limit, budget, shape))
    got = got[got >= 0]
    # Algorithm 9: groups are cells, sorted by size (ties: lower cell first), a random member each
    groups = {}
    for s in states:
        groups.setdefault(int(cells[s]), []).append(int(s))
    by_size = sorted(groups, key=lambda c: (-len(groups[c]), c))
    members = {int(cells[s]): int(s) for s in got}
    assert all(members[c] in groups[c] for c in members)  # each pick is a member of its group
    order = [members.get(c, groups[c][0]) for c in by_size]
    want = np_select_sorted(order, cells, feats, limit, budget, width)
    if limit == "max":  # farthest points depend on the drawn members: compare the first pick
        assert got[0] == want[0] and len(got) == budget
    else:
        assert [int(cells[s]) for s in got] == [int(cells[s]) for s in want]


@pytest.mark.parametrize(
    "limit, candidates", [("single", "set"), ("regions2", "set"), ("single", "multiset")]
)
def test_random_selection_matches_numpy_reference_in_distribution(space, limit, candidates):
    states, _ = _stream(space, 300, 2)
    cells, feats, width, shape = _tables(space)
    budget, trials = 20, 1500
    rng = np.random.default_rng(5)
    ref_hits = np.zeros(shape[0] * shape[1])
    for _ in range(trials):
        entries = [int(s) for s in states if rng.random() < 0.5]  # selectCandidate
        if candidates == "set":  # C as a set: each state once, however often it was added
            entries = sorted(set(entries))
        order = list(rng.permutation(entries))
        kept = [s for s in order if rng.random() < 0.5]  # the walk's coin, once per candidate
        for s in np_select_sorted(kept, cells, feats, limit, budget, width):
            ref_hits[cells[s]] += 1
    ours_hits = np.zeros_like(ref_hits)

    @jax.jit
    def draw(key):
        k1, k2 = jax.random.split(key)
        keep = jax.random.uniform(k1, (len(states),)) < 0.5
        count = jnp.zeros(space[1].size, jnp.int32).at[jnp.asarray(states)].add(keep.astype(jnp.int32))
        return select_states(
            random_scores(count, k2, candidates), jnp.asarray(cells), jnp.asarray(feats), limit, budget, shape
        )

    for key in jax.random.split(jax.random.key(9), trials):
        picked = np.asarray(draw(key))
        np.add.at(ours_hits, cells[picked[picked >= 0]], 1)
    assert ours_hits.sum() == ref_hits.sum() == budget * trials
    tv = 0.5 * np.abs(ours_hits / ours_hits.sum() - ref_hits / ref_hits.sum()).sum()
    assert tv < 0.06, tv  # sampling noise ~0.035 here; the other reading of C gives ~0.1


@pytest.mark.parametrize("candidates", ["set", "multiset"])
def test_crash_group_size_counts_distinct_states_when_c_is_a_set(candidates):
    from types import SimpleNamespace

    from dsmc.esr.pseudo import Candidates, CrashStrategy

    # cell 0 holds one state that preceded 5 crashes; cell 1 three states with one crash each
    cells = jnp.array([0, 1, 1, 1])
    count = jnp.array([5, 1, 1, 1], jnp.int32)
    ctx = SimpleNamespace(
        cells=cells,
        env=SimpleNamespace(track=SimpleNamespace(grid=np.zeros((1, 2)))),
        config=StageConfig(method="eidp", strategy="crash", limit="single", candidates=candidates),
    )
    c = Candidates(count=count, qual=jnp.zeros(4), ring=jnp.zeros(5, jnp.int32), ep_t=jnp.int32(0), rnd=None)
    scores = np.asarray(CrashStrategy(ctx).scores(c, jax.random.key(0), None))
    best = int(np.argmax(scores))
    # a set: cell 1's group (3 distinct states) beats cell 0's (1); a multiset counts crashes
    assert (cells[best] == 1) if candidates == "set" else (best == 0)


@pytest.mark.parametrize("cap_terminal", [True, False])
def test_value_drop_at_the_step_cap_follows_the_learners_rule(cap_terminal):
    from types import SimpleNamespace

    from agents.loop import ObservedStep
    from dsmc.esr.pseudo import Candidates, ValueStrategy
    from racetrack_jax import STEP_CAP, EnvParams

    env = Racetrack(load_track("barto-small"))
    learner = SimpleNamespace(
        config=SimpleNamespace(cap_terminal=cap_terminal), value=lambda state, obs: jnp.float32(30.0)
    )
    ctx = SimpleNamespace(env=env, env_params=EnvParams(), learner=learner)
    pos = jnp.asarray(env.track.start_cells[0])
    item = SimpleNamespace(
        vel=jnp.ones(2, jnp.int32),
        next_pos=pos,
        next_vel=jnp.zeros(2, jnp.int32),
        outcome=jnp.int32(STEP_CAP),
    )
    c = Candidates(
        count=jnp.zeros(3, jnp.int32), qual=jnp.full(3, -jnp.inf), ring=jnp.zeros(1, jnp.int32),
        ep_t=jnp.int32(0), rnd=None,
    )  # fmt: skip
    step = ObservedStep(
        item=item,
        info={"value": jnp.float32(50.0)},
        learner_state=None,
        active=jnp.bool_(True),
        u=jnp.zeros(0),
    )
    out = ValueStrategy(ctx).observe(c, step, jnp.int32(1), jnp.bool_(True))
    # terminal cap: V(s) - r = 50 - 0; bootstrapped cap: V(s) - V(s') = 50 - 30
    assert float(out.qual[1]) == (50.0 if cap_terminal else 20.0)


def test_frontier_scores_the_walks_first_candidates_by_their_evaluation():
    from types import SimpleNamespace

    from dsmc.esr.pseudo import FRONTIER_POOL, Candidates, FrontierStrategy

    e_of = jnp.array([0.0, 1.0, 0.5, 0.9, 0.1, 0.45, 0.5, 0.5])  # E(J_s) of states 0-7
    count = jnp.array([1, 1, 1, 1, 1, 1, 0, 0], jnp.int32)  # states 6 and 7 are no candidates

    def strategy(budget):
        ctx = SimpleNamespace(
            config=StageConfig(method="eidp", strategy="frontier", limit="single", B=budget),
            budget=budget,
            space=SimpleNamespace(size=8),
            evaluator=lambda policy, states, key: e_of[states],
        )
        return FrontierStrategy(ctx)

    c = Candidates(count=count, qual=jnp.zeros(8), ring=jnp.zeros(5, jnp.int32), ep_t=jnp.int32(0), rnd=None)
    # B = 2: a pool of 8 holds every candidate, ranked by closeness to E = 1/2
    scores = np.asarray(strategy(2).scores(c, jax.random.key(0), None))
    assert np.isneginf(scores[6:]).all() and np.isfinite(scores[:6]).all()
    assert list(np.argsort(-scores)[:3]) == [2, 5, 3] or list(np.argsort(-scores)[:3]) == [2, 5, 4]
    assert scores[[3, 4]].min() > scores[[0, 1]].max()  # 0.09 beats the sure states' 0
    # B = 1: the pool is the walk's first FRONTIER_POOL candidates, the rest unscored
    for key in range(5):
        scores = np.asarray(strategy(1).scores(c, jax.random.key(key), None))
        assert np.isfinite(scores).sum() == FRONTIER_POOL and np.isneginf(scores[6:]).all()


@pytest.mark.parametrize(
    "episodes, W, L, U, restarts",
    [
        (1400, 200, 100, 400, True),
        (1000, 0, 100, 200, True),
        (600, 100, 100, 100, False),
        (500, 500, 100, 300, True),
    ],
)
def test_the_schedule_counts_what_its_stage_points_run_and_its_calls_hand_out(episodes, W, L, U, restarts):
    from dsmc.esr.schedule import Schedule

    schedule = Schedule(episodes=episodes, W=W, L=L, U=U, staged=True, restarts=restarts)
    points = range(
        0 if W == 0 else L, episodes + 1, L
    )  # the boundaries a seed passes (e = 0: before training)
    n_l = sum(bool(schedule.is_l_stage(e)) for e in points)
    u_points = [e for e in points if schedule.is_u_stage(e)]
    assert schedule.counts() == (n_l, len(u_points)) and u_points == schedule.selections
    assert all(schedule.selection_index(e) == j for j, e in enumerate(u_points))
    assert len(schedule.selections) < schedule.n_sets and schedule.n_blocks == episodes // L + 1
    ends = schedule.call_ends(snapshot_every=300)
    assert ends[-1] == episodes and set(schedule.selections[1:]) <= set(ends) and (W == 0 or W in ends)
    handed = [
        j
        for start, end in zip([0, *ends[:-1]], ends, strict=True)
        for j in schedule.selections_in(start, end)
    ]
    assert handed == list(range(len(schedule.selections)))  # each selection in exactly one call
