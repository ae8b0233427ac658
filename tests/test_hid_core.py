"""HID core: k-step relabelling, the TESTs, buffers, PCHID's K, on hand-built cases with known answers."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs.gridworld import ACTION_DELTAS, GridWorldSim, bfs_distances
from hid_jax import hid as hidlib
from hid_jax import replay
from hid_jax.rollout import first_success_step, rollout_from

E, N, S, W, SE = 2, 0, 1, 3, 6  # GridWorld action indices


def open_room(env, position, goal):
    """A map with only the border wall."""
    s = env.config.size
    idx = jnp.arange(s)
    border = (idx[:, None] == 0) | (idx[:, None] == s - 1) | (idx[None, :] == 0) | (idx[None, :] == s - 1)
    sim = GridWorldSim(obstacles=border, position=jnp.array(position, jnp.int32), goal=jnp.array(goal, jnp.int32))
    return env.restore(sim)


def _roll_actions(env, state, actions):
    """Roll a fixed action sequence (integers: discrete; floats: continuous) from a batch of one
    start state; returns Episodes."""
    from hid_jax.rollout import Episodes

    actions = jnp.asarray(actions)

    def step(s, a):
        nxt = jax.vmap(env.step)(s, a[None])
        return nxt, (s.sim, s.obs["achieved_goal"], a[None], nxt.reward, 1.0 - s.done)

    last, (sims, achieved, acts, rewards, alive) = jax.lax.scan(step, state, actions)
    bm = lambda x: jnp.swapaxes(x, 0, 1)
    sims = jax.tree.map(lambda seq, fin: jnp.concatenate([bm(seq), fin[:, None]], axis=1), sims, last.sim)
    achieved = jnp.concatenate([bm(achieved), last.obs["achieved_goal"][:, None]], axis=1)
    length = jnp.full((1,), actions.shape[0], jnp.int32)
    return Episodes(sim=sims, achieved=achieved, goal=state.obs["desired_goal"], action=bm(acts),
                    reward=bm(rewards), length=length, success=jnp.zeros((1,)))


def oracle_policy(env):
    """Greedy w.r.t. true BFS distance: an optimal GridWorld policy."""

    def policy(params, obs, key):
        def one(image, pos, goal):
            dist = bfs_distances(image[..., 0] > 0, goal)
            nxt = jnp.clip(pos[None] + ACTION_DELTAS, 0, image.shape[0] - 1)
            blocked = image[nxt[:, 0], nxt[:, 1], 0] > 0
            nxt = jnp.where(blocked[:, None], pos[None], nxt)
            return jnp.argmin(dist[nxt[:, 0], nxt[:, 1]]).astype(jnp.int32)

        return jax.vmap(one)(obs["observation"], obs["position"], obs["desired_goal"])

    return policy


def stay_policy(params, obs, key):
    """Never moves (always walks into the north wall from row 1)."""
    return jnp.full(obs["position"].shape[:1], N, jnp.int32)


@pytest.fixture(scope="module")
def grid():
    return envs.make("GridWorld", size=8)


def test_candidates_of_a_straight_path(grid):
    start = open_room(grid, (1, 1), (6, 6))
    eps = _roll_actions(grid, jax.tree.map(lambda x: x[None], start), [E, E, E, E])
    cands = hidlib.make_candidates(grid, eps, k_max=3, k_active=jnp.int32(3))
    k = np.asarray(cands.k).reshape(4, 3)
    goal = np.asarray(cands.goal).reshape(4, 3, 2)
    valid = np.asarray(cands.valid).reshape(4, 3)
    # (t, k) is valid iff t + k <= 4, and g' = m(s_{t+k}) = (1, 1 + t + k)
    for t in range(4):
        for kk in range(1, 4):
            assert valid[t, kk - 1] == (t + kk <= 4)
            if valid[t, kk - 1]:
                assert tuple(goal[t, kk - 1]) == (1, 1 + t + kk)
    assert (np.asarray(cands.action) == E).all()
    # On a straight open path every valid pair truly needs k steps.
    gt = np.asarray(hidlib.ground_truth_test(grid, cands)).reshape(4, 3)
    assert (gt[valid]).all()
    # k_active limits the candidates.
    c1 = hidlib.make_candidates(grid, eps, k_max=3, k_active=jnp.int32(1))
    assert (np.asarray(c1.valid).reshape(4, 3)[:, 1:] == False).all()


def test_tests_on_a_detour(grid):
    # E then S reaches (2, 2) from (1, 1): two steps taken, but one diagonal step suffices.
    # E then W returns to the start: the 2-step goal is trivially achieved.
    start = open_room(grid, (1, 1), (6, 6))
    for actions, truth_k2, trivial_k2 in (([E, S], False, False), ([E, W], False, True), ([E, E], True, False)):
        eps = _roll_actions(grid, jax.tree.map(lambda x: x[None], start), actions)
        cands = hidlib.make_candidates(grid, eps, k_max=2, k_active=jnp.int32(2))
        row = 1  # (t=0, k=2)
        assert bool(cands.trivial[row]) == trivial_k2
        assert bool(hidlib.ground_truth_test(grid, cands)[row]) == (truth_k2 and not trivial_k2)
        oracle = hidlib.interaction_test(grid, oracle_policy(grid), None, jax.random.key(0), cands, 2)
        assert bool(oracle[row]) == truth_k2
        # A policy that never moves cannot solve anything sooner: it accepts every non-trivial pair.
        lazy = hidlib.interaction_test(grid, stay_policy, None, jax.random.key(0), cands, 2)
        assert bool(lazy[row]) == (not trivial_k2)
        assert bool(hidlib.one_step_test(cands)[row]) is False


def test_relabel_test_store_keeps_what_each_test_accepts(grid):
    # Path E, E, S from (1, 1) visits (1, 2), (1, 3), (2, 3).  From s_0 the first two are 1 and 2
    # moves away (k-step), (2, 3) is 2 moves away, not 3; from s_1, (2, 3) is one diagonal move.
    start = open_room(grid, (1, 1), (6, 6))
    eps = _roll_actions(grid, jax.tree.map(lambda x: x[None], start), [E, E, S])
    buf0 = replay.item_buffer_init(hidlib.hid_item_shapes(grid, eps), num_slots=3, capacity=16)
    store = lambda test, **kw: hidlib.relabel_test_store(grid, buf0, eps, jnp.int32(3), jax.random.key(0), test=test,
                                                         k_max=3, slot_per_k=True, **kw)
    expected = {"ground_truth": [3, 1, 0], "one_step": [3, 0, 0]}  # accepted per k
    for test, per_k in expected.items():
        buf, metrics = store(test)
        np.testing.assert_array_equal(np.asarray(metrics["accepted_per_k"]), per_k)
        np.testing.assert_array_equal(np.asarray(buf.size), per_k)
    # The Interaction TEST with an optimal policy accepts what ground truth does.
    buf, metrics = store("interaction", greedy=oracle_policy(grid))
    np.testing.assert_array_equal(np.asarray(metrics["accepted_per_k"]), expected["ground_truth"])
    assert hidlib.pooled_test_quality(metrics) == {"test_accuracy": 1.0, "test_recall": 1.0}
    with pytest.raises(ValueError, match="needs the greedy policy"):
        store("interaction")
    with pytest.raises(ValueError, match="needs novelty"):
        store("rnd")
    with pytest.raises(ValueError, match="unknown test"):
        store("oracle")


def test_interaction_with_optimal_policy_equals_ground_truth(grid):
    """Property: with an optimal policy, Interaction == ground truth on random episodes and maps."""
    k_max = 4
    key = jax.random.key(1)
    starts = jax.vmap(grid.reset)(jax.random.split(key, 16))

    def random_policy(params, obs, k):
        return jax.random.randint(k, obs["position"].shape[:1], 0, 8)

    eps = rollout_from(grid, random_policy, None, jax.random.key(2), starts, 12)
    cands = hidlib.make_candidates(grid, eps, k_max, jnp.int32(k_max))
    usable = np.asarray(cands.valid & ~cands.trivial)
    inter = np.asarray(hidlib.interaction_test(grid, oracle_policy(grid), None, jax.random.key(3), cands, k_max))
    truth = np.asarray(hidlib.ground_truth_test(grid, cands))
    assert usable.sum() > 100
    np.testing.assert_array_equal(inter[usable], truth[usable])
    q = hidlib.test_quality(jnp.asarray(inter), jnp.asarray(truth), jnp.asarray(usable))
    assert hidlib.pooled_test_quality(q) == {"test_accuracy": 1.0, "test_recall": 1.0}


def interaction_reference(env, policy, cands, k_max):
    """The TEST as the paper states it, written plainly: every candidate rolls k_max - 1 steps,
    kept when its goal is first reached at step >= k (or never)."""
    states = jax.vmap(env.restore)(cands.sim, cands.goal)
    return first_success_step(env, policy, None, jax.random.key(0), states, k_max - 1) >= cands.k


def hashed_policy(params, obs, key):
    """Deterministic but far from optimal: reaches some goals early, others late or never."""
    p, g = obs["position"], obs["desired_goal"]
    return ((3 * p[:, 0] + 5 * p[:, 1] + g[:, 0] + 2 * g[:, 1]) % 8).astype(jnp.int32)


@pytest.mark.parametrize("policy_name", ["oracle", "hashed"])
def test_interaction_one_rollout_for_every_k_equals_the_plain_test(grid, policy_name):
    """The k >= 2 pairs rolled together (1-step pairs not rolled) give the plain TEST's answer on every row."""
    k_max = 5
    policy = oracle_policy(grid) if policy_name == "oracle" else hashed_policy
    starts = jax.vmap(grid.reset)(jax.random.split(jax.random.key(4), 48))
    random_policy = lambda params, obs, k: jax.random.randint(k, obs["position"].shape[:1], 0, 8)
    eps = rollout_from(grid, random_policy, None, jax.random.key(5), starts, 12)
    cands = hidlib.make_candidates(grid, eps, k_max, jnp.int32(k_max))
    fast = np.asarray(hidlib.interaction_test(grid, policy, None, jax.random.key(6), cands, k_max))
    plain = np.asarray(interaction_reference(grid, policy, cands, k_max))
    np.testing.assert_array_equal(fast, plain)
    usable = np.asarray(cands.valid & ~cands.trivial).reshape(-1, k_max)
    by_k = plain.reshape(-1, k_max)
    assert usable.sum() > 100
    if policy_name == "hashed":  # the oracle shortcuts random walks; this one keeps and rejects k >= 2 pairs
        assert by_k[:, 1:][usable[:, 1:]].sum() > 20 and (~by_k[:, 1:][usable[:, 1:]]).sum() > 20


def test_interaction_budget_tests_the_pairs_that_can_pass_first(grid):
    """With ``fraction`` < 1 each k rolls at most ceil(fraction * rows) pairs, usable ones first: exact while
    they fit; beyond, a subset of the plain TEST's accepted pairs, the rest counted by untested_pairs."""
    k_max = 4
    starts = jax.vmap(grid.reset)(jax.random.split(jax.random.key(7), 32))
    random_policy = lambda params, obs, k: jax.random.randint(k, obs["position"].shape[:1], 0, 8)
    eps = rollout_from(grid, random_policy, None, jax.random.key(8), starts, 12)
    cands = hidlib.make_candidates(grid, eps, k_max, jnp.int32(k_max))
    usable = np.asarray(cands.valid & ~cands.trivial)
    plain = np.asarray(interaction_reference(grid, hashed_policy, cands, k_max)) & usable
    rows = usable.size // k_max
    need = usable.reshape(rows, k_max)[:, 1:].sum(axis=0)  # per k >= 2
    assert need.min() > 20
    fits = need.max() / rows  # budget == the most usable pairs of any k: every one is tested
    got = np.asarray(hidlib.interaction_test(grid, hashed_policy, None, jax.random.key(9), cands, k_max, fits)) & usable
    np.testing.assert_array_equal(got, plain)
    assert float(hidlib.untested_pairs(cands, k_max, fits)) == 0.0
    small = 10 / rows
    got = np.asarray(hidlib.interaction_test(grid, hashed_policy, None, jax.random.key(9), cands, k_max, small))
    got = got & usable
    assert not (got & ~plain).any()  # never accepts what the full TEST rejects
    np.testing.assert_array_equal(got.reshape(rows, k_max)[:, 0], plain.reshape(rows, k_max)[:, 0])  # k = 1: no rollout
    assert (got.reshape(rows, k_max)[:, 1:].sum(axis=0) <= 10).all()
    assert float(hidlib.untested_pairs(cands, k_max, small)) == float(np.maximum(need - 10, 0).sum())
    with pytest.raises(ValueError, match="fraction"):
        hidlib.interaction_test(grid, hashed_policy, None, jax.random.key(9), cands, k_max, 0.0)


def point_path():
    """PointReach from (0, 0): moves of 0.2, 0, 0.1, 0.08 (up), 0, 0; inside the box, so zeroing a_t
    moves the end of every later step by exactly a_t's own move."""
    from envs.point import PointSim

    env = envs.make("PointReach", episode_length=6)
    start = env.restore(PointSim(pos=jnp.zeros(2), goal=jnp.array([0.9, 0.9])))
    actions = [[1.0, 0.0], [0.0, 0.0], [0.5, 0.0], [0.0, 0.4], [0.0, 0.0], [0.0, 0.0]]
    return env, _roll_actions(env, jax.tree.map(lambda x: x[None], start), actions)


def test_action_effect_test_keeps_the_pairs_whose_action_moved_the_goal():
    env, eps = point_path()
    cands = hidlib.make_candidates(env, eps, 2, 2)
    effect = lambda tol, fraction=1.0: np.asarray(hidlib.action_effect_test(
        env, jax.random.key(0), cands, eps, 2, tol, fraction)).reshape(6, 2)  # (t, k)
    # usable (non-trivial, valid): k = 1 at t = 0, 2, 3; k = 2 at t = 0, 1, 2, 3.  (t = 1, k = 2) reaches
    # g' by a_2 alone (a_1 = 0): no effect.  a_3's move (0.08) is under a tolerance of 0.09.
    np.testing.assert_array_equal(effect(0.05).T, [[1, 0, 1, 1, 0, 0], [1, 0, 1, 1, 0, 0]])
    np.testing.assert_array_equal(effect(0.09).T, [[1, 0, 1, 0, 0, 0], [1, 0, 1, 0, 0, 0]])
    # a budget of ceil(1/6 * 6) * 2 = 2 rolled pairs: two of the six kept ones, the rest rejected
    small = effect(0.05, fraction=1 / 6)
    assert small.sum() == 2 and (small <= effect(0.05)).all()
    # ``among``: only those pairs are tested (here the k = 2 ones)
    k2 = np.asarray(cands.k == 2)
    only_k2 = hidlib.action_effect_test(env, jax.random.key(0), cands, eps, 2, 0.05, among=k2 & ~cands.trivial)
    np.testing.assert_array_equal(np.asarray(only_k2).reshape(6, 2), effect(0.05) * np.array([0, 1]))
    with pytest.raises(ValueError, match="tolerance must be > 0"):
        hidlib.action_effect_test(env, jax.random.key(0), cands, eps, 2, 0.0)
    with pytest.raises(ValueError, match="needs continuous actions"):
        hidlib.action_effect_test(env, jax.random.key(0), cands, eps.replace(action=eps.action.astype(jnp.int32)), 2,
                                  0.05)
    with pytest.raises(ValueError, match="not the 1 x 6 x 3"):
        hidlib.action_effect_test(env, jax.random.key(0), cands, eps, 3, 0.05)


def test_relabel_test_store_with_the_action_effect_test():
    env, eps = point_path()
    buf0 = replay.item_buffer_init(hidlib.hid_item_shapes(env, eps), num_slots=1, capacity=16)
    store = lambda **kw: hidlib.relabel_test_store(env, buf0, eps, jnp.int32(2), jax.random.key(0), test="one_step",
                                                   k_max=2, slot_per_k=False, **kw)
    plain_buf, plain = store()
    assert "effect_rejected" not in plain
    np.testing.assert_array_equal(np.asarray(plain["accepted_per_k"]), [3, 0])
    buf, metrics = store(effect_tolerance=0.09)
    np.testing.assert_array_equal(np.asarray(metrics["accepted_per_k"]), [2, 0])
    assert float(metrics["effect_rejected"]) == 1.0 and int(buf.size[0]) == 2
    # the kept items are those of t = 0 and t = 2, with their own actions as labels
    np.testing.assert_allclose(np.asarray(buf.data["action"][0, :2]), [[1.0, 0.0], [0.5, 0.0]])


def test_relabel_test_store_reports_the_hid_error_on_the_fresh_pairs():
    """``fresh_error`` is summed over exactly the accepted pairs (here the one-step TEST's t = 0, 2, 3
    at k = 1), on s_t relabelled to g' = m(s_{t+1}) and a_t."""
    env, eps = point_path()
    buf0 = replay.item_buffer_init(hidlib.hid_item_shapes(env, eps), num_slots=1, capacity=16)
    store = lambda error: hidlib.relabel_test_store(env, buf0, eps, jnp.int32(2), jax.random.key(0), test="one_step",
                                                    k_max=2, slot_per_k=False, fresh_error=error)
    # a net that always says 0: the error is |a_t|^2, 1 + 0.25 + 0.16
    _, metrics = store(lambda obs, action: jnp.sum(action ** 2, axis=-1))
    # one entry per k: all three pairs are k = 1
    np.testing.assert_allclose(np.asarray(metrics["hid_fresh_error"]), [1.41, 0.0], rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(metrics["hid_fresh_pairs"]), np.asarray(metrics["accepted_per_k"]))
    assert float(np.sum(metrics["hid_fresh_pairs"])) == 3.0
    np.testing.assert_allclose(hidlib.pooled_ratios(metrics)["hid_loss_fresh"], 1.41 / 3, rtol=1e-6)
    per_k = hidlib.pooled_ratios_per_k(metrics)["hid_loss_fresh"]
    assert per_k[1] is None and np.isclose(per_k[0], 1.41 / 3, rtol=1e-6)
    # the observation is s_t with g' as its goal: g' - m(s_t) is a_t's own move, 0.2, 0.1 and 0.08
    _, metrics = store(lambda obs, action: jnp.sum((obs["desired_goal"] - obs["achieved_goal"]) ** 2, axis=-1))
    np.testing.assert_allclose(np.asarray(metrics["hid_fresh_error"]), [0.04 + 0.01 + 0.0064, 0.0], rtol=1e-5)
    _, plain = store(None)
    assert "hid_fresh_error" not in plain and "hid_loss_fresh" not in hidlib.pooled_ratios(plain)
    assert hidlib.pooled_ratios_per_k(plain) == {}
    # pooled over batches: sums first, per k and over all k; a batch with no fresh pair has no ratio
    none = {"hid_fresh_error": jnp.zeros(2), "hid_fresh_pairs": jnp.zeros(2)}
    assert hidlib.pooled_ratios(none) == {"hid_loss_fresh": None}
    assert hidlib.pooled_ratios_per_k(none) == {"hid_loss_fresh": [None, None]}
    k2 = {"hid_fresh_error": jnp.array([0.0, 0.5]), "hid_fresh_pairs": jnp.array([0.0, 2.0])}
    batches = jax.tree.map(lambda *a: jnp.stack(a), {k: metrics[k] for k in none}, none, k2)
    np.testing.assert_allclose(hidlib.pooled_ratios(batches)["hid_loss_fresh"], (0.0564 + 0.5) / 5, rtol=1e-5)
    np.testing.assert_allclose(hidlib.pooled_ratios_per_k(batches)["hid_loss_fresh"], [0.0564 / 3, 0.25], rtol=1e-5)
    # a seed axis in front (the metrics log's (seeds, iterations, k)) pools the same way
    seeded = jax.tree.map(lambda a: jnp.stack([a, a]), batches)
    np.testing.assert_allclose(hidlib.pooled_ratios_per_k(seeded)["hid_loss_fresh"], [0.0564 / 3, 0.25], rtol=1e-5)


def test_effect_tolerance_is_validated():
    from hid_jax.continuous import ContinuousConfig
    from hid_jax.ppo import PPOConfig

    for cls in (ContinuousConfig, PPOConfig):
        with pytest.raises(ValueError, match="effect_tolerance must be a finite number >= 0"):
            cls(hid="pehid", k_max=2, effect_tolerance=-0.01).validate()
        with pytest.raises(ValueError, match="needs hid"):
            cls(effect_tolerance=0.01).validate()
        cls(hid="pehid", k_max=2, effect_tolerance=0.01).validate()


def test_interaction_rejects_candidates_not_in_rows_of_k_max(grid):
    cands = hidlib.make_candidates(grid, _roll_actions(grid, jax.tree.map(lambda x: x[None], open_room(grid, (1, 1), (6, 6))),
                                                       [E, E, E]), k_max=3, k_active=jnp.int32(3))
    odd = jax.tree.map(lambda x: x[:-1], cands)
    with pytest.raises(ValueError, match="rows of k_max=3"):
        hidlib.interaction_test(grid, stay_policy, None, jax.random.key(0), odd, 3)


def test_test_quality_counts():
    accepted = jnp.array([True, True, False, False, True])
    truth = jnp.array([True, False, True, False, True])
    considered = jnp.array([True, True, True, True, False])
    q = hidlib.test_quality(accepted, truth, considered)
    assert {k: float(v) for k, v in q.items()} == {"test_considered": 4, "test_correct": 2, "test_positives": 2,
                                                  "test_hits": 1}
    assert hidlib.pooled_test_quality(q) == {"test_accuracy": 2 / 4, "test_recall": 1 / 2}
    # pooled over batches: counts summed before dividing; a batch that judged nothing has no ratio
    nothing = hidlib.test_quality(accepted, truth, jnp.zeros_like(considered))
    assert hidlib.pooled_test_quality(nothing) == {"test_accuracy": None, "test_recall": None}
    both = jax.tree.map(lambda a, b: jnp.stack([a, b]), q, nothing)
    assert hidlib.pooled_test_quality(both) == {"test_accuracy": 2 / 4, "test_recall": 1 / 2}


def test_first_success_step(grid):
    start = open_room(grid, (1, 1), (1, 4))
    states = jax.tree.map(lambda x: x[None], start)
    assert int(first_success_step(grid, oracle_policy(grid), None, jax.random.key(0), states, 5)[0]) == 3
    assert int(first_success_step(grid, oracle_policy(grid), None, jax.random.key(0), states, 2)[0]) == 3  # never: 2 + 1
    at_goal = jax.tree.map(lambda x: x[None], open_room(grid, (1, 4), (1, 4)))
    assert int(first_success_step(grid, stay_policy, None, jax.random.key(0), at_goal, 3)[0]) == 0


def test_item_buffer_slots_and_wraparound():
    buf = replay.item_buffer_init({"x": jnp.zeros(()), "k": jnp.zeros((), jnp.int32)}, num_slots=3, capacity=4)
    # 6 candidate rows into slots of capacity 4: fine, no slot gets more than 4
    items = {"x": jnp.arange(6.0), "k": jnp.array([1, 2, 1, 3, 1, 1], jnp.int32)}
    mask = jnp.array([True, True, True, True, False, True])
    buf = replay.item_buffer_add(buf, items, items["k"] - 1, mask)
    np.testing.assert_array_equal(buf.size, [3, 1, 1])
    np.testing.assert_array_equal(buf.data["x"][0, :3], [0.0, 2.0, 5.0])
    assert float(buf.data["x"][1, 0]) == 1.0 and float(buf.data["x"][2, 0]) == 3.0
    # wrap around slot 0
    buf = replay.item_buffer_add(buf, {"x": jnp.array([10.0, 11.0]), "k": jnp.array([1, 1])}, jnp.array([0, 0]),
                                 jnp.array([True, True]))
    np.testing.assert_array_equal(buf.size, [4, 1, 1])
    np.testing.assert_array_equal(buf.data["x"][0], [11.0, 2.0, 5.0, 10.0])
    # sampling only from active slots
    sample, valid = replay.item_buffer_sample(buf, jax.random.key(0), 256, jnp.array([False, True, False]))
    assert bool(valid.all()) and set(np.asarray(sample["x"]).tolist()) == {1.0}
    sample, _ = replay.item_buffer_sample(buf, jax.random.key(1), 2000, jnp.array([True, True, True]))
    counts = {v: int((np.asarray(sample["x"]) == v).sum()) for v in (1.0, 3.0, 11.0)}
    assert all(c > 150 for c in counts.values())  # uniform over the union: ~2000/6 each
    # by slot: each non-empty active slot a third (slot 0 holds 4 items, slots 1 and 2 one each)
    sample, _ = replay.item_buffer_sample(buf, jax.random.key(1), 3000, jnp.array([True, True, True]), by="slots")
    x = np.asarray(sample["x"])
    shares = [np.isin(x, [11.0, 2.0, 5.0, 10.0]).mean(), (x == 1.0).mean(), (x == 3.0).mean()]
    np.testing.assert_allclose(shares, 1 / 3, atol=0.03)
    sample, _ = replay.item_buffer_sample(buf, jax.random.key(2), 1000, jnp.array([True, False, True]), by="slots")
    assert abs(float((np.asarray(sample["x"]) == 3.0).mean()) - 0.5) < 0.05  # inactive slot 1 never drawn
    with pytest.raises(ValueError, match="by must be one of"):
        replay.item_buffer_sample(buf, jax.random.key(0), 4, jnp.array([True, True, True]), by="k")
    # more than capacity at once: the last `capacity` are kept
    many = replay.item_buffer_init({"x": jnp.zeros(())}, 1, 3)
    many = replay.item_buffer_add(many, {"x": jnp.arange(5.0)}, jnp.zeros(5, jnp.int32), jnp.ones(5, bool))
    assert sorted(np.asarray(many.data["x"][0]).tolist()) == [2.0, 3.0, 4.0] and int(many.size[0]) == 3
    empty = replay.item_buffer_init({"x": jnp.zeros(())}, 2, 4)
    _, valid = replay.item_buffer_sample(empty, jax.random.key(0), 8, jnp.array([True, True]))
    assert not bool(valid.any())
    # a row for a slot that does not exist is not stored and leaves the real slots' rows alone
    two = replay.item_buffer_add(replay.item_buffer_init({"x": jnp.zeros(())}, 2, 4), {"x": jnp.array([1.0, 2.0, 3.0])},
                                 jnp.array([1, 5, 1]), jnp.ones(3, bool))
    np.testing.assert_array_equal(two.size, [0, 2])
    np.testing.assert_array_equal(two.data["x"][1], [1.0, 3.0, 0.0, 0.0])


def test_episode_replay_draws_transitions_uniformly():
    """Every stored transition is equally likely, whatever its episode's length (as a replay of
    transitions), steps stay inside their episode, and rows past ``size`` are never drawn."""
    env = envs.make("BitFlip", n_bits=4, episode_length=5)
    starts = jax.vmap(env.reset)(jax.random.split(jax.random.key(0), 4))
    eps = rollout_from(env, lambda p, obs, k: jax.random.randint(k, obs["observation"].shape[:1], 0, 4), None,
                       jax.random.key(1), starts, 5)
    eps = eps.replace(length=jnp.array([5, 1, 0, 2], jnp.int32))  # one empty episode: never drawn
    buf = replay.episode_replay_add(replay.episode_replay_init(eps, 6), eps)  # capacity 6, 4 filled
    n = 80_000
    ep, t = map(np.asarray, jax.jit(replay.uniform_transitions, static_argnums=2)(buf, jax.random.key(3), n))
    lengths = np.array([5, 1, 0, 2])
    assert ep.max() < 4 and np.all(t >= 0) and np.all(t < lengths[ep])
    counts = np.zeros((4, 5))
    np.add.at(counts, (ep, t), 1)
    real = np.arange(5)[None, :] < lengths[:, None]
    np.testing.assert_allclose(counts[real] / n, 1 / lengths.sum(), atol=0.006)  # 8 transitions, 1/8 each
    assert counts[~real].sum() == 0
    batch = replay.episode_replay_sample(buf, env, jax.random.key(4), 512, her_prob=0.0)
    np.testing.assert_allclose(batch.reward, env.compute_reward(batch.next_obs["achieved_goal"], batch.goal))


def test_her_relabels_to_future_achieved_goals():
    env = envs.make("BitFlip", n_bits=6, episode_length=6)
    starts = jax.vmap(env.reset)(jax.random.split(jax.random.key(0), 4))

    def random_policy(params, obs, k):
        return jax.random.randint(k, obs["observation"].shape[:1], 0, 6)

    eps = rollout_from(env, random_policy, None, jax.random.key(1), starts, 6)
    buf = replay.episode_replay_init(eps, 8)
    buf = replay.episode_replay_add(buf, eps)
    batch = replay.episode_replay_sample(buf, env, jax.random.key(2), 512, her_prob=1.0)
    achieved = np.asarray(eps.achieved)
    # every relabelled goal is an achieved goal of some episode at a step after the transition's
    goals = np.asarray(batch.goal)
    all_achieved = {tuple(r) for r in achieved.reshape(-1, 6)}
    assert all(tuple(g) in all_achieved for g in goals)
    np.testing.assert_allclose(batch.reward, env.compute_reward(batch.next_obs["achieved_goal"], batch.goal))
    np.testing.assert_allclose(batch.obs["desired_goal"], batch.goal)
    plain = replay.episode_replay_sample(buf, env, jax.random.key(3), 256, her_prob=0.0)
    episode_goals = {tuple(r) for r in np.asarray(eps.goal)}
    assert all(tuple(g) in episode_goals for g in np.asarray(plain.goal))
    # relabelled to the very next state -> reward 0 and terminal
    assert float(batch.terminal.max()) == 1.0
    # "final": always the episode's last achieved goal
    final = replay.episode_replay_sample(buf, env, jax.random.key(4), 256, her_prob=1.0, strategy="final")
    last = {tuple(achieved[e, int(eps.length[e])]) for e in range(4)}
    assert all(tuple(g) in last for g in np.asarray(final.goal))
    with pytest.raises(ValueError, match="strategy"):
        replay.episode_replay_sample(buf, env, jax.random.key(4), 8, 1.0, strategy="episode")


@pytest.mark.parametrize("strategy", ["future", "final"])
def test_her_goal_weights_are_the_samplers_goal_mix(strategy):
    """replay.her_goal_weights (the goal normaliser's weights) against the goals that
    episode_replay_sample really draws, and against a brute-force enumeration."""
    env = envs.make("BitFlip", n_bits=4, episode_length=5)
    starts = jax.vmap(env.reset)(jax.random.split(jax.random.key(0), 3))
    eps = rollout_from(env, lambda p, obs, k: jax.random.randint(k, obs["observation"].shape[:1], 0, 4), None,
                       jax.random.key(1), starts, 5)
    eps = eps.replace(length=jnp.array([5, 2, 1], jnp.int32))  # uneven lengths, one of a single step
    # every goal made unique: achieved goal j of episode e is (e, j, 1, 0), its desired goal (e, 0, 0, 1)
    e_idx, j_idx = np.meshgrid(np.arange(3), np.arange(6), indexing="ij")
    achieved = np.stack([e_idx, j_idx, np.ones_like(e_idx), np.zeros_like(e_idx)], -1).astype(np.float32)
    desired = np.stack([np.arange(3), np.zeros(3), np.zeros(3), np.ones(3)], -1).astype(np.float32)
    eps = eps.replace(achieved=jnp.asarray(achieved, eps.achieved.dtype), goal=jnp.asarray(desired, eps.goal.dtype))
    buf = replay.episode_replay_add(replay.episode_replay_init(eps, 3), eps)
    her_prob, n = 0.8, 60_000
    goals = np.asarray(replay.episode_replay_sample(buf, env, jax.random.key(2), n, her_prob, strategy).goal)
    desired_w, achieved_w = replay.her_goal_weights(eps.length, 5, her_prob, strategy)
    lengths = np.asarray(eps.length)
    np.testing.assert_allclose(np.asarray(desired_w) + np.asarray(achieved_w).sum(1), lengths, rtol=1e-6)
    for e in range(3):  # transitions are drawn uniformly: episode e's L weights per sum(L) draws
        share = lambda g: np.mean(np.all(goals == g, axis=1))
        np.testing.assert_allclose(share(desired[e]), desired_w[e] / lengths.sum(), atol=0.006)
        for j in range(6):
            np.testing.assert_allclose(share(achieved[e, j]), achieved_w[e, j] / lengths.sum(), atol=0.006)
        # brute force: transition t relabels to each later index alike ("future") or to index L ("final")
        brute = np.zeros(6)
        for t in range(lengths[e]):
            for j in (range(t + 1, lengths[e] + 1) if strategy == "future" else [lengths[e]]):
                brute[j] += her_prob / (lengths[e] - t if strategy == "future" else 1)
        np.testing.assert_allclose(achieved_w[e], brute, rtol=1e-5, atol=1e-7)
    with pytest.raises(ValueError, match="strategy"):
        replay.her_goal_weights(eps.length, 5, her_prob, "episode")


@pytest.mark.parametrize("strategy", ["future", "final"])
def test_whole_episode_goal_weights_are_the_relabellers_goal_mix(strategy):
    """replay.whole_episode_goal_weights (PPO's goal normaliser weights) against the goals
    relabel_whole_episodes really draws, each counted for the episode's L steps."""
    lengths = np.array([5, 2, 1])
    e_idx, j_idx = np.meshgrid(np.arange(3), np.arange(6), indexing="ij")
    achieved = np.stack([e_idx, j_idx, np.ones_like(e_idx)], -1).astype(np.float32)  # unique per (e, j)
    desired = np.stack([np.arange(3), np.zeros(3), np.zeros(3)], -1).astype(np.float32)
    her_prob, draws = 0.8, 20_000
    relabel = jax.vmap(lambda k: replay.relabel_whole_episodes(jnp.asarray(achieved), jnp.asarray(desired),
                                                               jnp.asarray(lengths), k, her_prob, strategy))
    goals = np.asarray(relabel(jax.random.split(jax.random.key(0), draws)))  # (draws, E, G)
    desired_w, achieved_w = (np.asarray(w) for w in replay.whole_episode_goal_weights(jnp.asarray(lengths), 5,
                                                                                      her_prob, strategy))
    np.testing.assert_allclose(desired_w + achieved_w.sum(1), lengths, rtol=1e-6)
    for e in range(3):
        share = lambda g: np.mean(np.all(goals[:, e] == g, axis=1))
        np.testing.assert_allclose(share(desired[e]) * lengths[e], desired_w[e], atol=0.015 * lengths[e])
        for j in range(6):
            np.testing.assert_allclose(share(achieved[e, j]) * lengths[e], achieved_w[e, j], atol=0.015 * lengths[e])
        # by hand: "future" picks each of the states 1..L alike, "final" state L; state 0 never
        expected = np.zeros(6)
        expected[1:lengths[e] + 1] = her_prob if strategy == "future" else 0.0
        expected[lengths[e]] = her_prob * (1 if strategy == "future" else lengths[e])
        np.testing.assert_allclose(achieved_w[e], expected, rtol=1e-6)
    with pytest.raises(ValueError, match="strategy"):
        replay.whole_episode_goal_weights(jnp.asarray(lengths), 5, her_prob, "episode")


def test_k_schedule_grows_only_when_flat():
    sched = hidlib.k_schedule_init(1, window=10)
    for i in range(100):  # steadily falling loss: never converged
        sched = hidlib.k_schedule_update(sched, jnp.asarray(5.0 - 0.05 * i), k_max=5, threshold=0.03)
    assert int(sched.k) == 1
    for _ in range(20):  # flat: grows once a full 2-window has been seen
        sched = hidlib.k_schedule_update(sched, jnp.asarray(0.5), k_max=5, threshold=0.03)
    assert int(sched.k) == 2
    for _ in range(19):
        sched = hidlib.k_schedule_update(sched, jnp.asarray(0.5), k_max=5, threshold=0.03)
    assert int(sched.k) == 2  # needs 20 new losses after growing
    for _ in range(200):
        sched = hidlib.k_schedule_update(sched, jnp.asarray(0.5), k_max=5, threshold=0.03)
    assert int(sched.k) == 5  # capped at k_max


def test_k_schedule_ignores_losses_of_empty_batches():
    """``valid=False`` (a padded batch from an empty buffer) leaves the schedule as it was,
    also under jit with a traced flag; ``valid=True`` equals the default."""
    update = jax.jit(lambda s, loss, v: hidlib.k_schedule_update(s, loss, 5, 0.03, valid=v))
    sched = hidlib.k_schedule_init(1, window=10)
    for _ in range(19):
        sched = update(sched, jnp.asarray(0.5), jnp.asarray(True))
    frozen = sched
    for _ in range(50):  # would grow K on the 20th flat loss if counted
        sched = update(sched, jnp.asarray(0.5), jnp.asarray(False))
    chex.assert_trees_all_equal(sched, frozen)
    sched = update(sched, jnp.asarray(0.5), jnp.asarray(True))
    plain = hidlib.k_schedule_update(frozen, jnp.asarray(0.5), k_max=5, threshold=0.03)
    chex.assert_trees_all_equal(sched, plain)
    assert int(sched.k) == 2


def test_rnd_features_offset_and_observation():
    obs = {"observation": jnp.arange(12.0).reshape(2, 2, 3), "desired_goal": jnp.array([[3, 4], [0, 0]]),
           "achieved_goal": jnp.array([[1, 1], [2, 5]]), "position": jnp.array([[7, 8], [9, 10]])}
    np.testing.assert_array_equal(hidlib.rnd_features(obs), [[2, 3], [-2, -5]])  # g' - m(s_t)
    full = hidlib.rnd_features(obs, "observation")
    np.testing.assert_array_equal(full[0], [0, 1, 2, 3, 4, 5, 3, 4, 7, 8])
    with pytest.raises(ValueError, match="rnd_input"):
        hidlib.rnd_features(obs, "pixels")


def test_rnd_predictor_per_horizon_learns_shorter_pairs_and_flags_longer_ones():
    """Predictor j - 2 trains on rows with k < j only; after training, a horizon-3 row like the
    training rows is not novel, one unlike them is, relative to the running training loss."""
    import optax
    from hid_jax.networks import Embedding

    embed = Embedding(features=8, hidden=(64,))
    tx = optax.adam(1e-2)
    short = jax.random.uniform(jax.random.key(0), (64, 2), minval=-1.0, maxval=1.0)  # offsets within 1
    far, mid = jnp.full((64, 2), 10.0), jnp.full((64, 2), -10.0)
    # k = 3 rows far away, which no predictor learns; k = 2 rows elsewhere, which only horizon 3's learns
    x = jnp.concatenate([short, far, mid])
    k = jnp.concatenate([jnp.ones(64, jnp.int32), jnp.full((64,), 3, jnp.int32), jnp.full((64,), 2, jnp.int32)])
    nets = hidlib.rnd_init(embed, tx, jax.random.key(1), x, k_max=3)
    assert jax.tree.leaves(nets.predictors)[0].shape[0] == 2  # horizons 2 and 3
    # untrained: no predictor has a loss yet, so nothing is novel and every k >= 2 row is rejected
    np.testing.assert_array_equal(hidlib.rnd_relative_novelty(embed.apply, nets, x, k), 0.0)
    step = jax.jit(lambda n: hidlib.rnd_train_step(embed.apply, tx, n, x, k, jnp.ones(192, bool)))
    first, loss = step(nets)  # after one step the bias-corrected running loss is that step's loss
    per_predictor = [float(hidlib.rnd_novelty(embed.apply, nets.target, jax.tree.map(lambda p: p[j], nets.predictors),
                                              x[np.asarray(k) < j + 2]).mean()) for j in range(2)]
    np.testing.assert_allclose(first.loss_mean / first.loss_weight, per_predictor, rtol=1e-5)
    nets = first
    for _ in range(300):
        nets, loss = step(nets)
    assert np.all(np.asarray(nets.loss_weight) > 0)
    # the k = 2 rows: novel to horizon 2's predictor (never trained on them), not to horizon 3's
    rel_mid = [hidlib.rnd_relative_novelty(embed.apply, nets, mid[:4], jnp.full((4,), j, jnp.int32)) for j in (2, 3)]
    assert float(rel_mid[0].min()) > 10.0 and float(rel_mid[1].max()) < 1.0
    probe_k = jnp.full((4,), 3, jnp.int32)
    rel_seen = hidlib.rnd_relative_novelty(embed.apply, nets, short[:2].repeat(2, 0), probe_k)
    rel_far = hidlib.rnd_relative_novelty(embed.apply, nets, jnp.full((4, 2), 10.0), probe_k)
    assert float(rel_far.min()) > 1.0 > float(rel_seen.max()) and float(rel_far.min()) > 100 * float(rel_seen.max())
    # k = 1 rows are never novel; the TEST keeps them and the far horizon-3 rows
    rel = hidlib.rnd_relative_novelty(embed.apply, nets, x[:128], k[:128])
    np.testing.assert_array_equal(rel[:64], 0.0)
    cands = hidlib.Candidates(sim=None, goal=None, action=None, k=k[:128], valid=None, trivial=None)
    assert bool(jnp.all(hidlib.rnd_test(rel, cands, 1.0)))
    # a valid mask that leaves a predictor no rows keeps it and its running loss unchanged
    only_far = (jnp.arange(192) >= 64) & (jnp.arange(192) < 128)  # k = 3 rows only: no predictor learns them
    again, _ = hidlib.rnd_train_step(embed.apply, tx, nets, x, k, only_far)
    np.testing.assert_array_equal(again.loss_mean, nets.loss_mean)
    np.testing.assert_array_equal(again.loss_weight, nets.loss_weight)
    chex.assert_trees_all_equal(again.predictors, nets.predictors)
    with pytest.raises(ValueError, match="k_max must be >= 2"):
        hidlib.rnd_init(embed, tx, jax.random.key(1), x, k_max=1)


def test_trainers_check_the_action_space_and_ground_truth_distances():
    """Every trainer's make_train starts with ``checked_action_space``: the wrong space type,
    or a ground-truth TEST on an env without ``steps_to``, is a ValueError naming both."""
    from envs.core import Box, Discrete
    from hid_jax.discrete import DiscreteConfig

    bitflip, point = envs.make("BitFlip", n_bits=3), envs.make("PointReach")
    assert DiscreteConfig().checked_action_space(bitflip, Discrete, "discrete") is bitflip.spec.action_space
    with pytest.raises(ValueError, match=r"make_train \(discrete\) needs a Discrete action space, PointReach has"):
        DiscreteConfig().checked_action_space(point, Discrete, "discrete")

    class NoDistances:  # an env that cannot say true distances (like Fetch)
        spec, name = bitflip.spec, "NoDistances"

    gt = DiscreteConfig(hid="pchid", test="ground_truth")
    with pytest.raises(ValueError, match="test='ground_truth' needs env.steps_to, which NoDistances lacks"):
        gt.checked_action_space(NoDistances(), Discrete, "discrete")
    assert gt.checked_action_space(bitflip, Discrete, "discrete") is bitflip.spec.action_space
    DiscreteConfig(hid="pchid", test="interaction").checked_action_space(NoDistances(), Discrete, "discrete")
    with pytest.raises(ValueError, match="k_max"):  # the config's own checks run first
        DiscreteConfig(k_max=0).checked_action_space(bitflip, Box, "discrete")
