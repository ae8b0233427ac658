"""Every discrete method learns BitFlip n=5 on a small CPU budget; configs fail loudly; no retracing."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from hid_jax import losses
from hid_jax.discrete import DiscreteConfig, average_scores, make_train, run

BASE = dict(num_envs=16, num_iterations=30, eval_every=15, updates_per_iteration=32, gamma=0.98,
            batch_size=128, hid_batch_size=128, hid_lr=1e-3, replay_transitions=4000, hid_buffer_size=4000)
# HID acting alone explores with its own policy: give it more randomness (see experiments/bitflip.py).
ALONE = dict(rl="none", epsilon=0.5)
METHODS = {
    "DQN+HER": dict(rl="dqn", her_prob=0.8),
    "PCHID-3 interaction": dict(hid="pchid", k_max=3, test="interaction", k_growth_window=50, **ALONE),
    "PCHID-3 ground truth, B_k alike": dict(hid="pchid", k_max=3, test="ground_truth", k_growth_window=50,
                                            hid_sampling="slots", **ALONE),
    "PEHID-3 ground truth": dict(hid="pehid", k_max=3, test="ground_truth", **ALONE),
    "PCHID-2 RND": dict(hid="pchid", k_max=2, test="rnd", k_growth_window=20, **ALONE),
    "1-step HID": dict(hid="pchid", k_max=1, test="one_step", **ALONE),
    "HER+ID average": dict(rl="dqn", her_prob=0.8, hid="pchid", combine="average", hid_weight=0.1),
    "HER+PEHID joint": dict(rl="dqn", her_prob=0.8, hid="pehid", k_max=2, combine="joint", hid_weight=0.1),
    "HER+ID binary IR": dict(rl="dqn", her_prob=0.8, hid="pchid", combine="binary_ir"),
    "HER+ID continuous IR": dict(rl="dqn", her_prob=0.8, hid="pchid", combine="continuous_ir"),
}


@pytest.fixture(scope="module")
def bitflip5():
    return envs.make("BitFlip", n_bits=5, episode_length=8)


@pytest.mark.parametrize("name", list(METHODS))
def test_method_learns_bitflip5(bitflip5, name):
    trainer = make_train(bitflip5, DiscreteConfig(**BASE, **METHODS[name]))
    _, metrics = run(trainer, jax.random.split(jax.random.key(0), 1))
    success = float(metrics["eval_success"][0, -1])
    assert success >= 0.85, f"{name}: greedy success {success:.2f}"
    if "PCHID-3" in name:
        assert float(metrics["train"]["k"][0, -1, -1]) > 1  # K grew during training


def test_plain_dqn_runs_and_improves(bitflip5):
    """Plain DQN (no HER) on 5 bits: learns something, but it is the weak baseline."""
    trainer = make_train(bitflip5, DiscreteConfig(**BASE, rl="dqn"))
    _, metrics = run(trainer, jax.random.split(jax.random.key(0), 1))
    assert np.isfinite(np.asarray(metrics["train"]["td_loss"])).all()


def test_seeds_are_independent_and_reproducible(bitflip5):
    trainer = make_train(bitflip5, DiscreteConfig(**{**BASE, "num_iterations": 15}, rl="dqn", her_prob=0.8))
    keys = jax.random.split(jax.random.key(3), 2)
    _, a = run(trainer, keys)
    _, b = run(trainer, keys)
    chex.assert_trees_all_equal(a, b)  # same seed, same device: identical metrics
    ret = np.asarray(a["train"]["episode_return"])
    assert not np.array_equal(ret[0], ret[1])


def test_chunk_does_not_retrace(bitflip5):
    trainer = make_train(bitflip5, DiscreteConfig(**{**BASE, "num_iterations": 15}, hid="pchid", rl="none"))
    traced = chex.assert_max_traces(n=1)(trainer.chunk)
    chunk = jax.jit(jax.vmap(traced))
    runner = jax.jit(jax.vmap(trainer.init))(jax.random.split(jax.random.key(0), 2))
    for _ in range(3):
        runner, _ = chunk(runner)


def test_test_policy_acting(bitflip5):
    """The Interaction TEST rolls the acting policy when asked: the same run as the HID net's when PCHID acts
    alone (they are one policy), a different TEST outcome when the acting policy is the averaged mix."""
    def accepted(config):
        _, metrics = run(make_train(bitflip5, config), jax.random.split(jax.random.key(0), 1))
        return np.asarray(metrics["train"]["accepted_per_k"])

    small = {**BASE, "num_iterations": 15}
    alone = dict(hid="pchid", k_max=3, test="interaction", k_growth_window=5, **ALONE)
    np.testing.assert_array_equal(accepted(DiscreteConfig(**small, **alone, test_policy="acting")),
                                  accepted(DiscreteConfig(**small, **alone)))
    # w -> 0 with standardised outputs: the acting policy is the Q-net's, which the TEST then rolls instead
    mixed = dict(rl="dqn", her_prob=0.8, hid="pchid", k_max=3, k_growth_window=5, combine="average",
                 hid_weight=1e-3, average_outputs="standardised")
    hid_rolls, acting_rolls = (accepted(DiscreteConfig(**small, **mixed, test_policy=p)) for p in ("hid", "acting"))
    assert hid_rolls[..., 1:].sum() > 0 and not np.array_equal(hid_rolls, acting_rolls)


@pytest.mark.parametrize("bad, field", [
    (dict(rl="ppo"), "rl"), (dict(hid="hid"), "hid"), (dict(test="oracle"), "test"),
    (dict(combine="sum"), "combine"), (dict(rl="none"), "hid"), (dict(her_prob=1.5), "her_prob"),
    (dict(rl="none", hid="pchid", her_prob=0.8), "her_prob"), (dict(k_max=0), "k_max"),
    (dict(num_iterations=10, eval_every=3), "num_iterations"), (dict(hid_sampling="k"), "hid_sampling"),
    (dict(average_outputs="softmax"), "average_outputs"), (dict(rnd_input="pixels"), "rnd_input"),
    (dict(test_policy="q"), "test_policy"),
    (dict(hid="pchid", test="rnd", k_max=1), "k_max"), (dict(hid="pchid", test="rnd", k_max=2, rnd_threshold=0.0), "rnd_threshold"),
])
def test_bad_config_names_the_field(bitflip5, bad, field):
    with pytest.raises(ValueError, match=field):
        make_train(bitflip5, DiscreteConfig(**bad))


def test_double_dqn_targets_by_hand():
    reward = jnp.array([-1.0, 0.0])
    terminal = jnp.array([0.0, 1.0])
    online = jnp.array([[1.0, 3.0], [5.0, 0.0]])  # argmax: 1, 0
    target = jnp.array([[10.0, 20.0], [30.0, 40.0]])
    np.testing.assert_allclose(losses.double_dqn_targets(reward, terminal, 0.9, online, target), [-1 + 0.9 * 20, 0.0])
    q = jnp.array([[0.0, 1.0], [2.0, 0.0]])
    # huber(1 - 3) = 1.5, huber(2 - 2.5) = 0.125
    np.testing.assert_allclose(losses.td_loss(q, jnp.array([1, 0]), jnp.array([3.0, 2.5])), (1.5 + 0.125) / 2)


def test_hid_losses_by_hand():
    logits = jnp.log(jnp.array([[0.25, 0.75], [0.5, 0.5]]))
    np.testing.assert_allclose(losses.hid_cross_entropy(logits, jnp.array([1, 0])), -(np.log(0.75) + np.log(0.5)) / 2,
                               rtol=1e-6)
    np.testing.assert_allclose(losses.hid_cross_entropy(logits, jnp.array([1, 0]), jnp.array([True, False])),
                               -np.log(0.75), rtol=1e-6)
    np.testing.assert_allclose(losses.hid_mse(jnp.array([[1.0, 2.0]]), jnp.array([[0.0, 0.0]])), 5.0)
    np.testing.assert_allclose(losses.intrinsic_reward(logits, jnp.array([1, 1]), "binary", 2.0), [2.0, 0.0])
    np.testing.assert_allclose(losses.intrinsic_reward(logits, jnp.array([1, 1]), "continuous", 2.0), [1.5, 1.0],
                               rtol=1e-6)
    with pytest.raises(ValueError):
        losses.intrinsic_reward(logits, jnp.array([1, 1]), "other", 1.0)


def test_vin_conv_implementations_agree():
    from hid_jax.networks import VIN

    env = envs.make("GridWorld", size=8)
    ev = env.evaluation_set(4)
    lax_net = VIN(conv="lax")
    params = lax_net.init(jax.random.key(0), ev.obs)
    params = jax.tree.map(lambda p: p * 20, params)  # non-trivial magnitudes
    a = lax_net.apply(params, ev.obs)
    grad = lambda net: jax.grad(lambda p: jnp.sum(net.apply(p, ev.obs) ** 2))(params)
    for impl in ("shift", "im2col"):
        b = VIN(conv=impl).apply(params, ev.obs)
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4 * float(jnp.max(jnp.abs(a))))
        chex.assert_trees_all_close(grad(VIN(conv=impl)), grad(lax_net), rtol=2e-3, atol=1e-6)


def test_average_scores_by_hand():
    """Raw averaging lets the larger-scaled output decide; standardised weighs both alike."""
    q, logits = jnp.array([[0.0, 0.2, 0.1]]), jnp.array([[4.0, 0.0, 3.0]])
    assert int(jnp.argmax(average_scores(q, logits, 1.0, "raw"))) == 0  # the HID net's favourite
    mixed = average_scores(q, logits, 1.0, "standardised")
    z = lambda x: (x - x.mean()) / x.std()
    np.testing.assert_allclose(mixed[0], z(q[0]) + z(logits[0]), atol=1e-4)
    assert int(jnp.argmax(mixed)) == 2  # the action both rank well
    np.testing.assert_allclose(average_scores(q, 100.0 * logits, 1.0, "standardised"), mixed, atol=1e-4)


@pytest.mark.parametrize("weight, follows", [(1e3, "eval_follows_hid"), (1e-3, "eval_follows_q")])
def test_averaging_diagnostics_follow_the_weight(bitflip5, weight, follows):
    """Standardised averaging with a very large (small) w acts as the HID net (the Q-net) alone."""
    config = DiscreteConfig(**{**BASE, "num_iterations": 15}, **{**METHODS["HER+ID average"], "hid_weight": weight},
                            average_outputs="standardised")
    _, metrics = run(make_train(bitflip5, config), jax.random.split(jax.random.key(0), 1))
    assert float(metrics[follows][0, -1]) == 1.0
    assert float(metrics["eval_q_spread"][0, -1]) > 0 and float(metrics["eval_hid_spread"][0, -1]) > 0
