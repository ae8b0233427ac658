"""Continuous control: PointReach, the DDPG / HID losses by hand, the normaliser, and every
continuous method solving PointReach on a small CPU budget; configs fail loudly; no retracing."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from hid_jax import hid as hidlib
from hid_jax import losses, sweep
from hid_jax.continuous import (ContinuousConfig, make_train, normalize, normalizer_init, normalizer_std,
                                normalizer_update, run)
from hid_jax.losses import actor_loss, critic_loss, critic_targets
from hid_jax.rollout import collect_episodes, first_success_step
from tests.compile_apart_check import assert_compiled_apart_equals_one_program
from tests.inert_point import InertDimPointReach, output_columns
from tests.normaliser_reference import assert_normaliser_fits
from tests.storing import StoringPointReach

BASE = dict(num_envs=16, num_iterations=200, eval_every=50, updates_per_iteration=40, batch_size=128,
            hid_batch_size=128, hidden=(64, 64), replay_transitions=20_000, hid_buffer_size=20_000)
HER = dict(her_prob=0.8)
METHODS = {  # name -> (config, iterations)
    "DDPG+HER": (HER, 200),
    "PEHID-3 interaction": (dict(rl="none", hid="pehid", k_max=3, test="interaction"), 100),
    "PEHID-3 ground truth": (dict(rl="none", hid="pehid", k_max=3, test="ground_truth"), 100),
    # beyond the paper: the pairs also need an effect of a_t (a move of the point under 2 cm has none)
    "PEHID-3 interaction effect": (dict(rl="none", hid="pehid", k_max=3, test="interaction",
                                        effect_tolerance=0.02), 100),
    "PCHID-3 interaction": (dict(rl="none", hid="pchid", k_max=3, test="interaction", k_growth_window=20), 100),
    "HER+PEHID joint": (dict(HER, hid="pehid", k_max=3, combine="joint", hid_weight=0.1), 200),
    "HER+PEHID average": (dict(HER, hid="pehid", k_max=3, combine="average", hid_weight=0.5), 200),
    "HER+PEHID joint alternate": (dict(HER, hid="pehid", k_max=3, combine="joint", hid_weight=0.5,
                                       joint_update="alternate"), 200),
}


@pytest.fixture(scope="module")
def point():
    return envs.make("PointReach")


# --------------------------------------------------------------------------- the env
def test_point_reach_dynamics_reward_and_ground_truth(point):
    assert point.spec.action_space.shape == (2,) and point.spec.episode_length == 20
    assert not point.terminate_on_success
    s = point.restore(point.reset(jax.random.key(0)).sim.replace(pos=jnp.array([0.0, 0.0])), jnp.array([0.5, 0.0]))
    assert float(s.reward) == -1.0 and float(s.info["is_success"]) == 0.0
    # the displacement is capped at max_step (0.2) and the position clipped to the box
    s1 = point.step(s, jnp.array([1.0, 1.0]))
    np.testing.assert_allclose(s1.sim.pos, [0.2 / np.sqrt(2)] * 2, rtol=1e-6)
    s2 = point.step(s, jnp.array([5.0, 0.0]))  # clipped to the action box first
    np.testing.assert_allclose(s2.sim.pos, [0.2, 0.0], rtol=1e-6)
    corner = point.step(point.restore(s.sim.replace(pos=jnp.array([0.95, -0.95]))), jnp.array([1.0, -1.0]))
    np.testing.assert_allclose(corner.sim.pos, [1.0, -1.0])
    # distance 0.5, threshold 0.05: two steps get to 0.1, the third below 0.05
    assert int(point.steps_to(s.sim, s.sim.goal)) == 3
    for _ in range(2):
        s = point.step(s, jnp.array([1.0, 0.0]))
        assert float(s.info["is_success"]) == 0.0
    s = point.step(s, jnp.array([0.5, 0.0]))  # a full step would overshoot to distance 0.1
    assert float(s.info["is_success"]) == 1.0 and float(s.reward) == 0.0 and float(s.done) == 0.0
    assert int(point.steps_to(s.sim, s.sim.goal)) == 0


def test_point_reach_steps_to_matches_straight_line_rollouts(point):
    starts = jax.vmap(point.reset)(jax.random.split(jax.random.key(1), 64))
    truth = np.asarray(jax.vmap(point.steps_to)(starts.sim, starts.sim.goal))
    state, first = starts, np.where(np.asarray(starts.info["is_success"]) > 0, 0, -1)
    for step in range(1, 21):
        toward = state.sim.goal - state.sim.pos
        # full steps toward the goal, the last one landing on it
        toward = toward / jnp.maximum(jnp.linalg.norm(toward, axis=-1, keepdims=True), 0.2)
        state = jax.vmap(point.step)(state, toward.astype(jnp.float32))
        first = np.where((first < 0) & (np.asarray(state.info["is_success"]) > 0), step, first)
    np.testing.assert_array_equal(first, truth)
    assert truth.max() <= 15  # every goal is reachable within an episode


@pytest.mark.parametrize("field, value", [("episode_length", 0), ("max_step", 0.0), ("threshold", -1.0),
                                          ("threshold", "0.05")])
def test_point_reach_bad_config_names_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        envs.make("PointReach", **{field: value})


def test_candidates_carry_continuous_actions(point):
    eps = collect_episodes(point, lambda p, obs, k: jax.random.uniform(k, (obs["observation"].shape[0], 2),
                                                                       minval=-1, maxval=1),
                           None, jax.random.key(0), 3)
    cands = hidlib.make_candidates(point, eps, 4, jnp.asarray(4))
    assert cands.action.shape == (3 * 20 * 4, 2)
    np.testing.assert_array_equal(cands.action.reshape(3, 20, 4, 2)[:, :, 2], eps.action)


def test_interaction_per_k_rollouts_equal_the_plain_test_continuous(point):
    """On continuous actions too: each k rolled k - 1 steps == every candidate rolled k_max - 1."""
    k_max = 4
    eps = collect_episodes(point, lambda p, obs, k: jax.random.uniform(k, (obs["observation"].shape[0], 2),
                                                                       minval=-1, maxval=1),
                           None, jax.random.key(1), 6)
    cands = hidlib.make_candidates(point, eps, k_max, jnp.asarray(k_max))

    def toward_goal(params, obs, key):  # a deterministic controller: full speed toward the goal
        d = obs["desired_goal"] - obs["achieved_goal"]
        return d / jnp.maximum(jnp.linalg.norm(d, axis=-1, keepdims=True), 1e-6)

    fast = np.asarray(hidlib.interaction_test(point, toward_goal, None, jax.random.key(2), cands, k_max))
    states = jax.vmap(point.restore)(cands.sim, cands.goal)
    plain = np.asarray(first_success_step(point, toward_goal, None, jax.random.key(0), states, k_max - 1) >= cands.k)
    np.testing.assert_array_equal(fast, plain)
    usable = np.asarray(cands.valid & ~cands.trivial)
    assert 0 < plain[usable].sum() < usable.sum()  # some pairs kept, some solved sooner


# --------------------------------------------------------------------------- losses and normaliser
def test_critic_targets_by_hand():
    reward = jnp.array([-1.0, 0.0, -1.0, -1.0])
    terminal = jnp.array([0.0, 1.0, 0.0, 0.0])
    next_q = jnp.array([-10.0, -30.0, 5.0, -100.0])
    # gamma 0.9: clip range [-10, 0]
    y = critic_targets(reward, terminal, 0.9, next_q)
    np.testing.assert_allclose(y, [-1 - 9.0, 0.0, 0.0, -10.0], rtol=1e-6)
    np.testing.assert_allclose(critic_targets(reward, terminal, 0.9, next_q, clip_target=False),
                               [-10.0, 0.0, 3.5, -91.0], rtol=1e-6)
    np.testing.assert_allclose(critic_loss(jnp.array([-9.0, 1.0, 0.0, -8.0]), y), (1 + 1 + 0 + 4) / 4)
    grad = jax.grad(lambda t: critic_loss(jnp.zeros(4), t))(y)
    np.testing.assert_array_equal(grad, 0.0)  # targets are fixed


def test_actor_loss_with_action_penalty_by_hand():
    q_pi = jnp.array([-2.0, -4.0])
    u = jnp.array([[0.5, -1.0], [0.0, 0.5]])
    # -mean(q) = 3; mean(u^2) = (0.25 + 1 + 0 + 0.25) / 4 = 0.375
    np.testing.assert_allclose(actor_loss(q_pi, u, 1.0), 3.0 + 0.375)
    np.testing.assert_allclose(actor_loss(q_pi, u, 0.0), 3.0)


def test_hid_mse_by_hand():
    pred = jnp.array([[0.5, -1.0], [0.0, 0.5]])
    target = jnp.array([[0.0, 0.0], [1.0, 0.5]])
    np.testing.assert_allclose(losses.hid_mse(pred, target), (1.25 + 1.0) / 2)
    np.testing.assert_allclose(losses.hid_mse(pred, target, jnp.array([False, True])), 1.0)
    # dims: the squared error of the dims weighted 0 is left out (row 0: 1.0 of 1.25; row 1: 1.0 of 1.0)
    np.testing.assert_allclose(losses.hid_squared_error(pred, target, jnp.array([0.0, 1.0])), [1.0, 0.0])
    np.testing.assert_allclose(losses.hid_mse(pred, target, dims=jnp.array([1.0, 0.0])), (0.25 + 1.0) / 2)


def test_fitted_action_dims_skip_only_what_the_env_marks_inert(point):
    inert = InertDimPointReach().spec.action_space
    assert losses.fitted_action_dims(inert, "fit") is None
    np.testing.assert_array_equal(losses.fitted_action_dims(inert, "skip"), [1.0, 1.0, 0.0])
    with pytest.raises(ValueError, match="marks no dim inert"):  # nothing to skip is an error, not a no-op
        losses.fitted_action_dims(point.spec.action_space, "skip")
    with pytest.raises(ValueError, match="hid_inert_actions must be one of"):
        losses.fitted_action_dims(inert, "drop")
    with pytest.raises(ValueError, match=r"Box.inert must be distinct indices in \[0, 3\)"):
        envs.core.Box(-1.0, 1.0, (3,), inert=(3,))
    with pytest.raises(ValueError, match="Box.inert"):
        envs.core.Box(-1.0, 1.0, (3,), inert=(1, 1))


@pytest.mark.parametrize("method", [dict(rl="none", hid="pehid", k_max=2),
                                    dict(HER, hid="pehid", k_max=2, combine="average", hid_weight=0.5)])
def test_skipped_inert_dim_gets_no_hid_gradient(method):
    """``hid_inert_actions="skip"``: the HID net's output for the dim the dynamics ignore is never
    trained (its output-layer weights stay as initialised, the other dims' move); with "fit" it
    trains too."""
    env = InertDimPointReach()
    small = {**BASE, "num_iterations": 2, "eval_every": 2, "updates_per_iteration": 3}
    for inert_actions in ("skip", "fit"):
        trainer = make_train(env, ContinuousConfig(**small, **method, test="interaction",
                                                   hid_inert_actions=inert_actions))
        start = trainer.init(jax.random.key(0))
        end, metrics = jax.jit(trainer.chunk)(start)
        assert float(jnp.sum(metrics["train"]["accepted_per_k"])) > 0  # HID trained on kept pairs
        moved = [not np.array_equal(a, b) for a, b in zip(output_columns(start.hid_params, 3, 2),
                                                          output_columns(end.hid_params, 3, 2))]
        assert moved == ([False, False] if inert_actions == "skip" else [True, True]), inert_actions
        assert all(not np.array_equal(a, b) for a, b in zip(output_columns(start.hid_params, 3, 0),
                                                            output_columns(end.hid_params, 3, 0)))
    with pytest.raises(ValueError, match="marks no dim inert"):
        make_train(envs.make("PointReach"), ContinuousConfig(**small, **method, hid_inert_actions="skip"))


def test_normalizer_matches_numpy():
    rng = np.random.default_rng(0)
    chunks = [rng.normal(3.0, 2.0, (n, 3)).astype(np.float32) for n in (5, 40, 1, 17)]
    masks = [rng.random(len(x)) < 0.7 for x in chunks]
    norm = normalizer_init(3)
    update = jax.jit(normalizer_update)
    for x, m in zip(chunks, masks):
        norm = update(norm, jnp.asarray(x), jnp.asarray(m))
    kept = np.concatenate([x[m] for x, m in zip(chunks, masks)])
    assert float(norm.count) == len(kept)
    np.testing.assert_allclose(norm.mean, kept.mean(0), rtol=1e-5)
    np.testing.assert_allclose(normalizer_std(norm, 1e-2), kept.std(0), rtol=1e-4)
    x = jnp.array([[3.0, 3.0, 1000.0]])
    expected = np.clip((np.asarray(x) - kept.mean(0)) / kept.std(0), -5, 5)
    np.testing.assert_allclose(normalize(norm, x, 5.0, 1e-2), expected, rtol=1e-4)
    assert float(normalize(norm, x, 5.0, 1e-2)[0, 2]) == 5.0
    # a constant feature is scaled by the eps floor, not divided by zero
    const = normalizer_update(normalizer_init(1), jnp.ones((4, 1)))
    np.testing.assert_allclose(normalize(const, jnp.array([[1.5]]), 5.0, 0.01), [[5.0]])
    empty = normalizer_update(normalizer_init(2), jnp.ones((3, 2)), jnp.zeros(3, bool))
    assert float(empty.count) == 0 and np.isfinite(np.asarray(empty.mean)).all()


@pytest.mark.parametrize("method", ["DDPG", "DDPG+HER", "HID alone"])
def test_goal_normaliser_fits_the_goals_training_uses(point, method):
    """Goal stats as baselines' HER: DDPG's are the desired goals alone; DDPG+HER's mix desired
    goals (1 - her_prob) with the future achieved goals HER draws; HID alone's are every real
    achieved goal (the goals it relabels to) and the desired goal.  Checked by brute force."""
    extra = {"DDPG": {}, "DDPG+HER": HER, "HID alone": dict(rl="none", hid="pehid", k_max=2)}[method]
    config = ContinuousConfig(**{**BASE, "num_iterations": 1, "eval_every": 1}, **extra)
    trainer = make_train(point, config)
    runner, episodes, _ = jax.jit(trainer.stages["collect"])(trainer.init(jax.random.key(0)), jax.random.key(1))
    achieved, desired, lengths = (np.asarray(x, np.float64) for x in (episodes.achieved, episodes.goal, episodes.length))
    goals, weights = [], []
    for e, length in enumerate(lengths.astype(int)):
        goals.append(desired[e])
        weights.append({"DDPG": length, "DDPG+HER": 0.2 * length, "HID alone": 1.0}[method])
        for j in range(length + 1):
            if method == "HID alone":
                w = 1.0
            else:  # transition t draws each later index alike
                w = 0.8 * sum(1.0 / (length - t) for t in range(j)) if method == "DDPG+HER" else 0.0
            goals.append(achieved[e, j])
            weights.append(w)
    assert_normaliser_fits(runner.goal_norm, goals, weights)


# --------------------------------------------------------------------------- training
@pytest.mark.parametrize("name", list(METHODS))
def test_method_solves_point_reach(point, name):
    extra, iterations = METHODS[name]
    trainer = make_train(point, ContinuousConfig(**{**BASE, "num_iterations": iterations}, **extra))
    _, metrics = run(trainer, jax.random.split(jax.random.key(0), 1))
    success = float(metrics["eval_success"][0, -1])
    assert success >= 0.9, f"{name}: deterministic last-step success {success:.2f}"
    if "PCHID" in name:
        assert float(metrics["train"]["k"][0, -1, -1]) > 1  # K grew during training
    if "interaction" in name:  # the TEST is checked against PointReach's exact steps_to
        last_chunk = {k: v[0, -1] for k, v in metrics["train"].items()}
        assert hidlib.pooled_test_quality(last_chunk)["test_accuracy"] > 0.5
    if "effect" in name:  # every point move is the action's own: few of the TEST's pairs lack an effect
        rejected = float(np.sum(metrics["train"]["effect_rejected"][0]))
        accepted = float(np.sum(metrics["train"]["accepted_per_k"][0]))
        assert 0 < accepted and rejected < 0.1 * accepted, (rejected, accepted)


def test_ddpg_without_her_stays_low(point):
    """Sparse rewards: plain DDPG rarely sees a success on this budget (the HER paper's point)."""
    trainer = make_train(point, ContinuousConfig(**BASE))
    _, metrics = run(trainer, jax.random.split(jax.random.key(0), 1))
    assert np.isfinite(np.asarray(metrics["train"]["critic_loss"])).all()
    assert float(metrics["eval_success"][0, -1]) < 0.5


def test_seeds_are_independent_and_reproducible(point):
    config = ContinuousConfig(**{**BASE, "num_iterations": 10, "eval_every": 5}, her_prob=0.8)
    trainer = make_train(point, config)
    keys = jax.random.split(jax.random.key(3), 2)
    _, a = run(trainer, keys)
    _, b = run(trainer, keys)
    chex.assert_trees_all_equal(a, b)  # same seed, same device: identical metrics
    ret = np.asarray(a["train"]["critic_loss"])
    assert not np.array_equal(ret[0], ret[1])


@pytest.mark.parametrize("every, polyak, synced", [(4, 0.0, True), (3, 0.0, False), (1000, 0.5, None)])
def test_targets_follow_every_n_gradient_steps(point, every, polyak, synced):
    """The targets move once per ``target_update_every`` gradient steps: with polyak 0 they equal the
    online nets right after an update (step 4 of 4), not one step later (3 of 4); never, they stay at init."""
    config = ContinuousConfig(**{**BASE, "num_iterations": 1, "eval_every": 1, "updates_per_iteration": 4},
                              her_prob=0.8, polyak=polyak, target_update_every=every)
    trainer = make_train(point, config)
    start = trainer.init(jax.random.key(0))
    runner, _ = trainer.chunk(start)
    if synced is None:
        chex.assert_trees_all_equal(runner.actor_target, start.actor)
        chex.assert_trees_all_equal(runner.critic_target, start.critic)
        return
    same = jax.tree.leaves(jax.tree.map(lambda t, p: bool(jnp.array_equal(t, p)), runner.critic_target, runner.critic))
    assert all(same) if synced else not any(same)


@pytest.mark.parametrize("method", ["HER+PEHID joint"])
def test_stored_observations_train_exactly_as_reobserved_sims(point, method):
    """Episodes keep the observations, the replay and the HID buffer drop the sims and swap goals:
    same samples, same training, bit for bit, as re-observing stored sims."""
    storing = StoringPointReach(point.config)
    eps = collect_episodes(storing, lambda p, obs, k: jax.random.uniform(k, (8, 2), minval=-1, maxval=1), None,
                           jax.random.key(1), 8)
    assert eps.observation is not None and eps.observation.shape == (8, 21, 2)
    np.testing.assert_array_equal(np.asarray(eps.observation), np.asarray(eps.sim.pos))
    config = ContinuousConfig(**{**BASE, "num_iterations": 4, "eval_every": 2, "updates_per_iteration": 8},
                              **METHODS[method][0])
    keys = jax.random.split(jax.random.key(5), 2)
    runner_a, a = run(make_train(point, config), keys)
    runner_b, b = run(make_train(storing, config), keys)
    assert runner_b.replay.data.sim is None and runner_a.replay.data.observation is None
    assert set(runner_a.hid_buffer.data) == {"sim", "goal", "action", "k"}
    assert set(runner_b.hid_buffer.data) == {"observation", "achieved", "goal", "action", "k"}
    assert int(runner_b.hid_buffer.size.sum()) > 0
    chex.assert_trees_all_equal(a, b)
    chex.assert_trees_all_equal(runner_a.actor, runner_b.actor)


def test_stages_compose_to_one_iteration(point):
    """``trainer.stages`` (what benchmarks time) chained with the iteration's key splits give the
    chunk's iteration: same buffers, same parameters, same evaluation."""
    config = ContinuousConfig(**{**BASE, "num_iterations": 1, "eval_every": 1, "updates_per_iteration": 3},
                              her_prob=0.8, hid="pehid", k_max=2, test="interaction")
    trainer = make_train(point, config)
    start = trainer.init(jax.random.key(0))
    runner, metrics = jax.jit(trainer.chunk)(start)
    st = {name: jax.jit(fn) for name, fn in trainer.stages.items()}
    key, k_roll, k_test, k_upd = jax.random.split(start.key, 4)
    r, episodes, _ = st["collect"](start.replace(key=key), k_roll)
    r, test_metrics = st["relabel_test_store"](r, episodes, k_test)
    r, _ = st["update"](r, k_upd)
    assert int(r.replay.size) == int(runner.replay.size) == config.num_envs
    np.testing.assert_array_equal(np.asarray(r.hid_buffer.size), np.asarray(runner.hid_buffer.size))
    np.testing.assert_array_equal(np.asarray(test_metrics["accepted_per_k"]),
                                  np.asarray(metrics["train"]["accepted_per_k"][0]))
    chex.assert_trees_all_close(r.actor, runner.actor, atol=1e-6)
    chex.assert_trees_all_close(r.critic, runner.critic, atol=1e-6)
    assert float(st["evaluate"](r)["eval_success"]) == float(metrics["eval_success"])


@pytest.mark.parametrize("combine", ["joint", "average"])
def test_fresh_hid_error_is_the_hid_nets_error_on_the_pairs_just_kept(point, combine, tmp_path):
    """``hid_fresh_error``: the squared error, before any update, of the net HID trains (the shared
    actor when joint, the HID net under averaged outputs) on exactly the pairs the TEST kept; the
    metrics log pools it over the chunk as ``train_hid_loss_fresh``."""
    from hid_jax.continuous import Actor
    from hid_jax.runs import MetricsLog

    config = ContinuousConfig(**{**BASE, "num_iterations": 1, "eval_every": 1, "updates_per_iteration": 2},
                              her_prob=0.8, hid="pehid", k_max=2, test="interaction", combine=combine,
                              hid_weight=0.5)
    trainer = make_train(point, config)
    start = trainer.init(jax.random.key(0))
    st = {name: jax.jit(fn) for name, fn in trainer.stages.items()}
    r, episodes, _ = st["collect"](start, jax.random.key(1))
    r, m = st["relabel_test_store"](r, episodes, jax.random.key(2))
    n = int(r.hid_buffer.size[0])  # the buffer was empty: it holds exactly this iteration's pairs
    np.testing.assert_array_equal(np.asarray(m["hid_fresh_pairs"]), np.asarray(m["accepted_per_k"]))
    assert n > 0 and float(np.sum(m["hid_fresh_pairs"])) == n
    items = jax.tree.map(lambda x: x[0, :n], r.hid_buffer.data)
    obs = hidlib.item_obs(point, items)
    x = jnp.concatenate([normalize(r.obs_norm, obs["observation"], config.norm_clip, config.norm_eps),
                         normalize(r.goal_norm, obs["desired_goal"], config.norm_clip, config.norm_eps)], axis=-1)
    net = r.actor if combine == "joint" else r.hid_params
    u = Actor(2, tuple(config.hidden)).apply(net, x)
    error = np.sum((np.asarray(u) - np.asarray(items["action"])) ** 2, axis=-1)  # the box is [-1, 1]^2
    k = np.asarray(items["k"])
    assert set(k.tolist()) == {1, 2}  # both k kept: the split is tested
    per_k = [error[k == j].sum() for j in (1, 2)]  # the buffer holds each kept pair once, with its k
    np.testing.assert_allclose(np.asarray(m["hid_fresh_error"]), per_k, rtol=1e-4, atol=1e-6)
    _, chunk = jax.jit(trainer.chunk)(start)
    line = MetricsLog(tmp_path, "m", config.num_envs, config.num_envs * point.spec.episode_length).record(
        0, jax.tree.map(lambda v: v[None], chunk))
    train = chunk["train"]
    np.testing.assert_allclose(line["train_hid_loss_fresh"],
                               float(np.sum(train["hid_fresh_error"]) / np.sum(train["hid_fresh_pairs"])), rtol=1e-6)
    per_k = line["train_hid_loss_fresh_per_k"]
    sums, pairs = np.sum(train["hid_fresh_error"], axis=0), np.sum(train["hid_fresh_pairs"], axis=0)
    assert len(per_k) == 2 and [v is None for v in per_k] == list(pairs == 0)
    np.testing.assert_allclose(line["train_hid_fresh_pairs_per_k"], pairs)  # what each entry stands on
    np.testing.assert_allclose([v for v in per_k if v is not None], (sums / pairs)[pairs > 0], rtol=1e-6)


def test_chunk_does_not_retrace(point):
    config = ContinuousConfig(**{**BASE, "num_iterations": 6, "eval_every": 2, "updates_per_iteration": 2},
                              her_prob=0.8, hid="pchid", k_max=2, test="interaction", combine="joint")
    trainer = make_train(point, config)
    traced = chex.assert_max_traces(n=1)(trainer.chunk)
    chunk = jax.jit(jax.vmap(traced))
    runner = jax.jit(jax.vmap(trainer.init))(jax.random.split(jax.random.key(0), 2))
    for _ in range(3):
        runner, _ = chunk(runner)


@pytest.mark.parametrize("bad, field", [
    (dict(rl="ppo"), "rl"), (dict(hid="hid"), "hid"), (dict(test="rnd"), "test"),
    (dict(combine="binary_ir"), "combine"), (dict(rl="none"), "hid"), (dict(her_prob=1.5), "her_prob"),
    (dict(rl="none", hid="pehid", her_prob=0.8), "her_prob"), (dict(k_max=0), "k_max"),
    (dict(num_iterations=10, eval_every=3), "num_iterations"), (dict(eval_episodes=10), "eval_episodes"),
    (dict(polyak=1.0), "polyak"), (dict(gamma=1.0), "gamma"), (dict(random_eps=1.5), "random_eps"),
    (dict(hid="pehid", combine="average", hid_weight=2.0), "hid_weight"), (dict(noise_eps=-0.1), "noise_eps"),
    (dict(batch_size=0), "batch_size"), (dict(hidden=()), "hidden"), (dict(actor_lr=0.0), "actor_lr"),
    (dict(target_update_every=0), "target_update_every"), (dict(hid="pehid", test_fraction=0.0), "test_fraction"),
    (dict(hid="pchid", hid_sampling="k"), "hid_sampling"), (dict(joint_update="both"), "joint_update"),
    (dict(her_prob=0.8, joint_update="alternate"), "joint_update"),
    (dict(hid="pehid", combine="average", joint_update="alternate"), "joint_update"),
    (dict(hid="pehid", hid_inert_actions="drop"), "hid_inert_actions"), (dict(hid_inert_actions="skip"), "hid_inert_actions"),
])
def test_bad_config_names_the_field(point, bad, field):
    with pytest.raises(ValueError, match=field):
        make_train(point, ContinuousConfig(**bad))


def test_alternate_joint_update_is_a_hid_adam_step_after_the_ddpg_step(point):
    """``joint_update="alternate"``: the DDPG step, then a HID step of its own Adam, learning rate
    hid_lr * hid_weight, on the same actor.  Against weight 0 (the DDPG step alone, bit for bit the
    same), one gradient step moves the critic not at all and each actor weight by at most that
    rate: a first Adam step is lr * g / (|g| + eps).  Two weights vmapped equal separate runs."""
    def config(w):
        return ContinuousConfig(**{**BASE, "num_iterations": 1, "eval_every": 1, "updates_per_iteration": 1},
                                **HER, hid="pehid", k_max=3, combine="joint", joint_update="alternate", hid_weight=w)
    lr = config(0.5).hid_lr * 0.5
    key = jax.random.key(2)
    ddpg_trainer, both_trainer = make_train(point, config(0.0)), make_train(point, config(0.5))
    ddpg_only, _ = ddpg_trainer.chunk(ddpg_trainer.init(key))
    both, metrics = both_trainer.chunk(both_trainer.init(key))
    assert float(jnp.sum(metrics["train"]["accepted_per_k"])) > 0  # the HID step had pairs
    chex.assert_trees_all_equal(both.critic, ddpg_only.critic)
    moved = np.concatenate([np.abs(np.ravel(a - b)) for a, b in zip(jax.tree.leaves(both.actor),
                                                                     jax.tree.leaves(ddpg_only.actor))])
    assert moved.max() <= lr * (1 + 1e-4), (moved.max(), lr)
    assert np.mean(moved > 0.5 * lr) > 0.5  # most weights took a near-full-size step
    configs = [config(0.5), config(0.1)]
    keys = jax.random.split(jax.random.key(0), 2)
    _, stacked = run(sweep.vmap_configs(lambda c: make_train(point, c), configs), keys)
    for got, c in zip(sweep.split(stacked, 2), configs):
        _, alone = run(make_train(point, c), keys)
        np.testing.assert_allclose(got["train"]["hid_loss"], alone["train"]["hid_loss"], rtol=2e-4, atol=1e-6)


def test_needs_a_box_action_space():
    with pytest.raises(ValueError, match="Box"):
        make_train(envs.make("BitFlip", n_bits=3), ContinuousConfig())


@pytest.mark.parametrize("method", ["HER+PEHID joint", "PCHID-3 interaction"])
def test_compile_apart_trains_as_one_program(point, method):
    """``run(compile_apart=True)``: the iteration's three parts and the evaluation as separate programs,
    the iterations called from the host, train as the one-program chunk does (seeds vmapped)."""
    config = ContinuousConfig(**{**BASE, "num_iterations": 4, "eval_every": 2, "updates_per_iteration": 4},
                              **METHODS[method][0])
    trainer = make_train(point, config)
    assert len(trainer.iteration_parts) == 3
    runner, _ = assert_compiled_apart_equals_one_program(trainer, jax.random.split(jax.random.key(7), 2))
    assert int(runner.hid_buffer.size.sum()) > 0
