"""PPO / PPO+HER / PCHID+PPO: GAE against a loop reference, the PPO losses by hand, configs fail
loudly, no retracing, reproducibility, and each method learning PointReach on a small CPU budget."""

import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from hid_jax import hid, losses, sweep
from hid_jax.ppo import PPOConfig, make_train, run
from tests.compile_apart_check import assert_compiled_apart_equals_one_program
from tests.normaliser_reference import assert_normaliser_fits
from tests.storing import StoringPointReach

# Small-budget PointReach settings (episodes of 20 steps: a shorter horizon than Fetch's gamma wants).
BASE = dict(num_envs=32, minibatch_size=128, gamma=0.98, gae_lambda=0.95, lr=1e-3, init_log_std=-1.0,
            hid_batch_size=128, hid_buffer_size=20_000)


@pytest.fixture(scope="module")
def point():
    return envs.make("PointReach")


def train(env, seed=0, **kw):
    _, metrics = run(make_train(env, PPOConfig(**{**BASE, **kw})), jax.random.split(jax.random.key(seed), 1))
    return jax.tree.map(lambda x: np.asarray(x)[0], metrics)


# --------------------------------------------------------------------------- losses
def gae_reference(reward, value, next_value, terminal, done, gamma, lam):
    adv = np.zeros_like(reward)
    for b in range(reward.shape[0]):
        running = 0.0
        for t in reversed(range(reward.shape[1])):
            if done[b, t]:
                running = 0.0
            bootstrap = 0.0 if terminal[b, t] else gamma * next_value[b, t]
            running = reward[b, t] + bootstrap - value[b, t] + gamma * lam * running
            adv[b, t] = running
    return adv


def test_gae_matches_a_python_loop_with_truncation_and_terminals():
    rng = np.random.default_rng(0)
    b, t = 6, 13
    reward = rng.normal(size=(b, t)).astype(np.float32)
    value = rng.normal(size=(b, t)).astype(np.float32)
    next_value = rng.normal(size=(b, t)).astype(np.float32)
    terminal = rng.random((b, t)) < 0.1
    done = terminal | (rng.random((b, t)) < 0.15)  # truncations: done but bootstrapped
    done[:, -1] = True  # every row ends by the time limit at the latest
    adv, ret = losses.gae(reward, value, next_value, terminal, done, 0.97, 0.9)
    expected = gae_reference(reward, value, next_value, terminal, done, 0.97, 0.9)
    np.testing.assert_allclose(adv, expected, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(ret, expected + value, rtol=1e-5, atol=1e-5)


def test_gae_by_hand_bootstraps_at_truncation_only():
    # one row of 2 steps, gamma 0.5, lambda 1: A_1 = r_1 + 0.5 V(s_2) - V_1, A_0 = delta_0 + 0.5 A_1
    r, v, nv = np.array([[-1.0, -1.0]]), np.array([[-2.0, -2.0]]), np.array([[-2.0, -4.0]])
    truncated, _ = losses.gae(r, v, nv, np.zeros((1, 2)), np.array([[0.0, 1.0]]), 0.5, 1.0)
    # delta_1 = -1 - 2 + 2 = -1; delta_0 = -1 - 1 + 2 = 0; A_0 = 0 + 0.5 * -1
    np.testing.assert_allclose(truncated, [[-0.5, -1.0]])
    terminal, _ = losses.gae(r, v, nv, np.array([[0.0, 1.0]]), np.array([[0.0, 1.0]]), 0.5, 1.0)
    np.testing.assert_allclose(terminal, [[0.5, 1.0]])  # delta_1 = -1 + 2 = 1 (no bootstrap)


def test_clipped_surrogate_by_hand():
    log_old = jnp.zeros(4)
    log_new = jnp.log(jnp.array([1.5, 0.5, 1.1, 0.5]))
    adv = jnp.array([2.0, 2.0, -1.0, -1.0])
    # clip 0.2: min(1.5*2, 1.2*2) = 2.4; min(0.5*2, 0.8*2) = 1.0; min(-1.1, -1.1) = -1.1; min(-0.5, -0.8) = -0.8
    np.testing.assert_allclose(losses.ppo_clip_loss(log_new, log_old, adv, 0.2), -(2.4 + 1.0 - 1.1 - 0.8) / 4, rtol=1e-6)
    mask = jnp.array([True, False, True, False])
    np.testing.assert_allclose(losses.ppo_clip_loss(log_new, log_old, adv, 0.2, mask), -(2.4 - 1.1) / 2, rtol=1e-6)
    # gradient: zero where the clipped branch is taken (rows 0 and 3), rho * A / n elsewhere
    grad = jax.grad(lambda lp: losses.ppo_clip_loss(lp, log_old, adv, 0.2))(log_new)
    np.testing.assert_allclose(grad, [0.0, -0.5 * 2 / 4, 1.1 / 4, 0.0], rtol=1e-6)
    # dual clip 3: an A < 0 row with rho = 5 contributes max(-5, 3 * -1) = -3 and no gradient
    far = jnp.log(jnp.array([5.0]))
    np.testing.assert_allclose(losses.ppo_clip_loss(far, jnp.zeros(1), jnp.array([-1.0]), 0.2), 5.0, rtol=1e-6)
    np.testing.assert_allclose(losses.ppo_clip_loss(far, jnp.zeros(1), jnp.array([-1.0]), 0.2, dual_clip=3.0), 3.0,
                               rtol=1e-6)
    assert float(jax.grad(lambda lp: losses.ppo_clip_loss(lp, jnp.zeros(1), jnp.array([-1.0]), 0.2,
                                                          dual_clip=3.0))(far)[0]) == 0.0


def test_value_loss_gaussian_and_advantage_normalisation_by_hand():
    np.testing.assert_allclose(losses.value_loss(jnp.array([1.0, -2.0]), jnp.array([0.0, 0.0])), 0.5 * (1 + 4) / 2)
    np.testing.assert_allclose(losses.value_loss(jnp.array([1.0, -2.0]), jnp.zeros(2), jnp.array([1, 0])), 0.5)
    assert float(jax.grad(lambda r: losses.value_loss(jnp.ones(2), r))(jnp.zeros(2)).sum()) == 0.0  # fixed returns
    # N(0, 1) at 0 and N(1, e^2) at 1 + e: -0.5 log(2 pi) and -0.5 - 1 - 0.5 log(2 pi)
    c = 0.5 * np.log(2 * np.pi)
    lp = losses.gaussian_log_prob(jnp.array([[0.0, 1.0]]), jnp.array([0.0, 1.0]), jnp.array([[0.0, 1.0 + np.e]]))
    np.testing.assert_allclose(lp, [-c - 1.5 - c], rtol=1e-6)
    np.testing.assert_allclose(losses.gaussian_entropy(jnp.array([0.0, 1.0])), 2 * (c + 0.5) + 1.0, rtol=1e-6)
    a = losses.normalized_advantages(jnp.array([1.0, 3.0, 100.0]), jnp.array([1, 1, 0]))
    np.testing.assert_allclose(a[:2], [-1.0, 1.0], rtol=1e-5)


# --------------------------------------------------------------------------- configs
@pytest.mark.parametrize("bad, field", [
    (dict(rl="ddpg"), "rl"), (dict(hid="hid"), "hid"), (dict(test="rnd"), "test"), (dict(combine="binary_ir"), "combine"),
    (dict(rl="none"), "hid"), (dict(her_prob=1.5), "her_prob"), (dict(rl="none", hid="pchid", her_prob=0.8), "her_prob"),
    (dict(her_strategy="episode"), "her_strategy"), (dict(k_max=0), "k_max"), (dict(epochs=0), "epochs"),
    (dict(minibatch_size=0), "minibatch_size"), (dict(num_iterations=10, eval_every=3), "num_iterations"),
    (dict(eval_episodes=10), "eval_episodes"), (dict(gamma=1.0), "gamma"), (dict(gae_lambda=1.5), "gae_lambda"),
    (dict(clip_eps=0.0), "clip_eps"), (dict(lr=0.0), "lr"), (dict(hid_lr=-1.0), "hid_lr"), (dict(dual_clip=0.5), "dual_clip"),
    (dict(hid="pehid", combine="average", hid_weight=2.0), "hid_weight"), (dict(ent_coef=-0.1), "ent_coef"),
    (dict(success_reward=float("nan")), "success_reward"), (dict(hidden=()), "hidden"), (dict(num_envs=True), "num_envs"),
    (dict(hid="pchid", hid_sampling="k"), "hid_sampling"),
    (dict(rl="none", hid="pchid", final_log_std=float("inf")), "final_log_std"),
    (dict(hid="pchid", hid_inert_actions="drop"), "hid_inert_actions"), (dict(hid_inert_actions="skip"), "hid_inert_actions"),
])
def test_bad_config_names_the_field(point, bad, field):
    with pytest.raises(ValueError, match=field):
        make_train(point, PPOConfig(**bad))


def test_skipped_inert_dim_gets_no_hid_gradient():
    """PCHID alone under PPO's trainer, ``hid_inert_actions="skip"``: the HID net's output for the dim
    the dynamics ignore keeps its initial weights while the others train; "fit" trains it too."""
    from tests.inert_point import InertDimPointReach, output_columns

    env = InertDimPointReach()
    for inert_actions in ("skip", "fit"):
        trainer = make_train(env, PPOConfig(**{**BASE, "num_envs": 8}, rl="none", hid="pchid", k_max=2,
                                            num_iterations=2, eval_every=2, hid_inert_actions=inert_actions))
        start = trainer.init(jax.random.key(0))
        end, _ = jax.jit(trainer.chunk)(start)
        before, after = output_columns(start.hid_params, 3, 2), output_columns(end.hid_params, 3, 2)
        assert [not np.array_equal(a, b) for a, b in zip(before, after)] == [inert_actions == "fit"] * 2
        assert all(not np.array_equal(a, b) for a, b in zip(output_columns(start.hid_params, 3, 0),
                                                            output_columns(end.hid_params, 3, 0)))


def test_needs_a_box_action_space():
    with pytest.raises(ValueError, match="Box"):
        make_train(envs.make("BitFlip", n_bits=3), PPOConfig())


def test_method_flags():
    assert PPOConfig().uses_rl and not PPOConfig().uses_hid
    assert PPOConfig(hid="pchid").shared_network and not PPOConfig(hid="pchid", combine="average").shared_network
    assert not PPOConfig(rl="none", hid="pchid").uses_rl
    # the authors' 256 steps / minibatch 256 on FetchReach: 5 episodes of 50 steps, one minibatch
    assert PPOConfig().minibatches(50) == (1, 250) and PPOConfig(num_envs=16).minibatches(50) == (3, 256)


def test_pchid_alone_exploration_noise_follows_its_schedule(point):
    """rl="none" with final_log_std: the behaviour's spread moves from exp(init) to exp(final) linearly
    in log-std over the run (the untrained mean is ~0, so the sampled actions' std is the noise's)."""
    config = PPOConfig(**{**BASE, "num_envs": 64, "num_iterations": 5, "eval_every": 5, "init_log_std": 0.0,
                          "final_log_std": float(np.log(0.02))}, rl="none", hid="pchid")
    trainer = make_train(point, config)
    runner = jax.jit(trainer.init)(jax.random.key(0))
    collect = jax.jit(trainer.stages["collect"])
    spreads = []
    for i in (0, 2, 4):
        _, episodes, metrics = collect(runner.replace(iteration=jnp.asarray(i, runner.iteration.dtype)), jax.random.key(i))
        expected = (i / 4) * np.log(0.02)
        assert float(metrics["log_std"]) == pytest.approx(expected, abs=1e-6)
        spreads.append(float(np.std(np.asarray(episodes.action))))
    # std 1 in a [-1, 1] box is clipped (about 0.8 after clipping); the later ones are far inside it
    assert 0.6 < spreads[0] < 1.05
    assert spreads[1] == pytest.approx(np.sqrt(0.02), rel=0.15)
    assert spreads[2] == pytest.approx(0.02, rel=0.15)
    _, fixed = run(make_train(point, dataclasses.replace(config, final_log_std=None)), jax.random.key(0)[None])
    assert "log_std" not in fixed["train"]  # a fixed noise adds no metric (and keeps old checkpoints' layout)


def test_ppo_with_a_scheduled_log_std_follows_it_and_does_not_learn_it(point):
    """rl="ppo" with final_log_std: every iteration acts and trains with the schedule's log-std, which
    no gradient step moves (PPO+HER here, combined with PCHID, as the FetchReach method)."""
    config = PPOConfig(**{**BASE, "num_envs": 8, "num_iterations": 5, "eval_every": 1, "epochs": 2,
                          "init_log_std": 0.0, "final_log_std": -1.0}, her_prob=0.8, hid="pchid", combine="joint")
    runner, metrics = run(make_train(point, config), jax.random.key(0)[None])
    np.testing.assert_allclose(np.asarray(metrics["train"]["log_std"])[0].ravel(), [0.0, -0.25, -0.5, -0.75, -1.0], atol=1e-6)
    np.testing.assert_allclose(np.asarray(runner.policy["log_std"])[0], -1.0, atol=1e-6)
    assert np.all(np.isfinite(np.asarray(metrics["train"]["policy_loss"])))
    _, learned = run(make_train(point, dataclasses.replace(config, final_log_std=None)), jax.random.key(0)[None])
    assert np.all(np.asarray(learned["train"]["log_std"])[0, 1:].ravel() != 0.0)  # without it PPO learns the log-std


# --------------------------------------------------------------------------- jit hygiene, reproducibility
def test_chunk_does_not_retrace(point):
    config = PPOConfig(**{**BASE, "num_envs": 4, "num_iterations": 6, "eval_every": 2, "epochs": 2},
                       her_prob=0.8, hid="pchid", k_max=2, combine="joint")
    trainer = make_train(point, config)
    traced = chex.assert_max_traces(n=1)(trainer.chunk)
    chunk = jax.jit(jax.vmap(traced))
    runner = jax.jit(jax.vmap(trainer.init))(jax.random.split(jax.random.key(0), 2))
    for _ in range(3):
        runner, metrics = chunk(runner)
    assert set(metrics) == {"train", "eval_success"} and metrics["eval_success"].shape == (2,)
    for name in ("episode_return", "episode_success", "k", "policy_loss", "value_loss", "hid_loss", "accepted_per_k"):
        assert name in metrics["train"], name


def test_same_key_same_metrics_and_seeds_differ(point):
    trainer = make_train(point, PPOConfig(**{**BASE, "num_envs": 8, "num_iterations": 4, "eval_every": 2},
                                          her_prob=0.8, hid="pehid", k_max=2, combine="average", hid_weight=0.5))
    keys = jax.random.split(jax.random.key(3), 2)
    _, a = run(trainer, keys)
    _, b = run(trainer, keys)
    chex.assert_trees_all_equal(a, b)  # same seed, same device: identical metrics
    loss = np.asarray(a["train"]["policy_loss"])
    assert np.isfinite(loss).all() and not np.array_equal(loss[0], loss[1])


@pytest.mark.parametrize("overrides", [dict(her_prob=0.8, hid="pchid", k_max=2, combine="joint",
                                            final_log_std=-2.0),
                                       dict(rl="none", hid="pchid", k_max=2)])
def test_compile_apart_trains_as_one_program(point, overrides):
    """``run(compile_apart=True)``: the iteration's three parts (rollout | relabel + TEST | gradient
    steps) and the evaluation as separate programs train as the one-program chunk does."""
    trainer = make_train(point, PPOConfig(**{**BASE, "num_envs": 4, "num_iterations": 4, "eval_every": 2,
                                             "epochs": 2}, **overrides))
    assert len(trainer.iteration_parts) == 3
    runner, _ = assert_compiled_apart_equals_one_program(trainer, jax.random.split(jax.random.key(5), 2))
    assert int(runner.hid_buffer.size.sum()) > 0


def test_vmapped_configs_equal_separate_runs(point):
    """PCHID+PPO joint beside PCHID+HER with PPO r10's success reward (her_prob, success_reward)
    as one program (hid_jax.sweep): each row trains as it does alone."""
    joint = PPOConfig(**{**BASE, "num_envs": 4, "num_iterations": 4, "eval_every": 2, "epochs": 2},
                      hid="pchid", k_max=2, combine="joint")
    configs = [joint, dataclasses.replace(joint, her_prob=0.8, success_reward=10.0)]
    keys = jax.random.split(jax.random.key(2), 2)
    _, stacked = run(sweep.vmap_configs(lambda c: make_train(point, c), configs), keys)
    per_config = sweep.split(stacked, len(configs))
    for config, got in zip(configs, per_config):
        _, alone = run(make_train(point, config), keys)
        for name in ("episode_return", "policy_loss", "value_loss", "hid_loss"):
            np.testing.assert_allclose(got["train"][name], alone["train"][name], rtol=2e-4, atol=1e-5, err_msg=name)
        np.testing.assert_allclose(got["eval_success"], alone["eval_success"], atol=1e-6)
    assert not np.allclose(per_config[0]["train"]["value_loss"], per_config[1]["train"]["value_loss"])


def test_code_path_fields_do_not_vmap(point):
    with pytest.raises(ValueError, match=r"fields \['final_log_std'\] differ"):
        sweep.vmap_configs(lambda c: make_train(point, c), [PPOConfig(**BASE), PPOConfig(**BASE, final_log_std=-1.6)])


def test_stored_observations_train_exactly_as_reobserved_sims(point):
    """PCHID+PPO on an env that stores observations: the HID buffer keeps observations, not sims,
    and training is bit for bit that of re-observing the sims."""
    config = PPOConfig(**{**BASE, "num_envs": 8, "num_iterations": 4, "eval_every": 2},
                       her_prob=0.8, hid="pehid", k_max=2, combine="joint")
    keys = jax.random.split(jax.random.key(4), 2)
    runner_a, a = run(make_train(point, config), keys)
    runner_b, b = run(make_train(StoringPointReach(point.config), config), keys)
    assert "sim" in runner_a.hid_buffer.data and "sim" not in runner_b.hid_buffer.data
    assert int(runner_b.hid_buffer.size.sum()) > 0
    chex.assert_trees_all_equal(a, b)
    chex.assert_trees_all_equal(runner_a.policy, runner_b.policy)


@pytest.mark.parametrize("method", ["PPO", "PPO+HER", "PCHID alone"])
def test_goal_normaliser_fits_the_goals_training_uses(point, method):
    """Goal stats from the goals the PPO batch trains on: plain PPO's desired goals alone;
    PPO+HER's desired goal (1 - her_prob) or one achieved goal of states 1..L per episode; PCHID
    alone's every real achieved goal and the desired goal (the goals HID relabels to)."""
    extra = {"PPO": {}, "PPO+HER": dict(her_prob=0.8), "PCHID alone": dict(rl="none", hid="pchid", k_max=2)}[method]
    trainer = make_train(point, PPOConfig(**{**BASE, "num_envs": 4, "num_iterations": 1, "eval_every": 1}, **extra))
    runner, episodes, _ = jax.jit(trainer.stages["collect"])(trainer.init(jax.random.key(0)), jax.random.key(1))
    achieved, desired, lengths = (np.asarray(x, np.float64) for x in (episodes.achieved, episodes.goal, episodes.length))
    goals, weights = [], []
    for e, length in enumerate(lengths.astype(int)):
        goals += [desired[e]] + list(achieved[e, :length + 1])
        if method == "PCHID alone":
            weights += [1.0] * (length + 2)
        else:  # each step of the episode trains on its one goal
            p = 0.8 if method == "PPO+HER" else 0.0
            weights += [(1 - p) * length, 0.0] + [p] * length
    assert_normaliser_fits(runner.goal_norm, goals, weights)


# --------------------------------------------------------------------------- learning
def test_ppo_learns_an_easier_point_reach():
    """Sparse -1/0 reward; a 0.2 success radius so that random exploration finds it."""
    m = train(envs.make("PointReach", threshold=0.2), num_iterations=40, eval_every=20)
    start, final = float(m["train"]["episode_success"][0, 0]), float(m["eval_success"][-1])
    assert start < 0.25 and final >= 0.8, (start, final)  # seen over 3 seeds: start <= 0.03, final 0.90-0.99
    assert np.isfinite(m["train"]["value_loss"]).all()


def test_ppo_her_learns_point_reach_where_ppo_does_not(point):
    """Radius 0.05: PPO never sees a success; whole-episode HER ('final', dual clip) does."""
    her = train(point, num_iterations=80, eval_every=20, her_prob=0.8, her_strategy="final", dual_clip=3.0)
    assert float(her["eval_success"][-1]) >= 0.5, her["eval_success"]  # seen: 0.62-0.90 over 3 seeds
    ppo = train(point, num_iterations=20, eval_every=20)
    assert float(ppo["eval_success"][-1]) < 0.1


@pytest.mark.parametrize("combine, weight, floor", [("joint", 1.0, 0.6), ("average", 0.5, 0.75)])
def test_pchid_ppo_learns_point_reach(point, combine, weight, floor):
    """PCHID drives it: far above PPO alone (0 on this budget) after 20 iterations.  Three seeds
    in one vmapped program, the median judged: single seeds vary (seen: joint 0.66 / 0.77 / 0.70,
    average 0.52 / 0.97 / 0.88; over 8 seeds run alone, average 0.45-0.99, seven of them >= 0.84)."""
    config = PPOConfig(**{**BASE, "num_iterations": 20, "eval_every": 20, "hid": "pchid", "k_max": 3,
                          "k_growth_window": 20, "combine": combine, "hid_weight": weight})
    _, m = run(make_train(point, config), jax.random.split(jax.random.key(0), 3))
    m = jax.tree.map(np.asarray, m)
    assert np.median(m["eval_success"][:, -1]) >= floor, m["eval_success"]
    assert (m["train"]["k"][:, -1, -1] > 1).all()  # K grew
    # Interaction TEST vs PointReach's steps_to on the k >= 2 candidates: it sharpens as the policy
    # learns (seen in the last iteration: joint 0.42-0.58, average 0.74-0.81; recall 1.0)
    for seed in range(3):
        last = {k: v[seed, -1, -1:] for k, v in m["train"].items()}
        assert hid.pooled_test_quality(last)["test_accuracy"] > 0.3
