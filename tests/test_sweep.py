"""Configs vmapped as one program (hid_jax.sweep) reproduce the runs made one by one."""

import dataclasses

import jax
import numpy as np
import pytest

import envs
from hid_jax import sweep
from hid_jax.discrete import DiscreteConfig, make_train, run
from tests.compile_apart_check import assert_compiled_apart_equals_one_program

BASE = dict(num_envs=8, num_iterations=8, eval_every=4, updates_per_iteration=8, gamma=0.98, batch_size=64,
            hid_batch_size=64, hid_lr=1e-3, replay_transitions=2000, hid_buffer_size=2000)


@pytest.fixture(scope="module")
def bitflip5():
    return envs.make("BitFlip", n_bits=5, episode_length=8)


def test_vmapped_configs_equal_separate_runs(bitflip5):
    """DQN, DQN+HER and HER+ID(w) with two weights: four configs, one program, the same numbers."""
    configs = [DiscreteConfig(**BASE, rl="dqn", hid="pchid", combine="average", her_prob=p, hid_weight=w)
               for p, w in ((0.0, 0.1), (0.8, 0.1), (0.8, 0.03), (0.8, 0.1))]
    keys = jax.random.split(jax.random.key(0), 2)
    trainer = sweep.vmap_configs(lambda c: make_train(bitflip5, c), configs)
    _, stacked = run(trainer, keys)
    assert stacked["eval_success"].shape == (2, 2, 4)  # seeds, chunks, configs
    per_config = sweep.split(stacked, len(configs))
    for config, got in zip(configs, per_config):
        _, alone = run(make_train(bitflip5, config), keys)
        for name in ("episode_return", "td_loss", "hid_loss"):
            np.testing.assert_allclose(got["train"][name], alone["train"][name], rtol=2e-4, atol=1e-5, err_msg=name)
        np.testing.assert_allclose(got["eval_success"], alone["eval_success"], atol=1e-6)
    # Equal hyperparameters, shared seed keys: identical runs; different ones really differ.
    np.testing.assert_array_equal(per_config[1]["train"]["td_loss"], per_config[3]["train"]["td_loss"])
    assert not np.allclose(per_config[0]["train"]["td_loss"], per_config[1]["train"]["td_loss"])


def test_only_vmappable_fields_may_differ(bitflip5):
    build = lambda c: make_train(bitflip5, c)
    with pytest.raises(ValueError, match=r"fields \['k_max'\] differ"):
        sweep.vmap_configs(build, [DiscreteConfig(**BASE, hid="pchid", k_max=1), DiscreteConfig(**BASE, hid="pchid", k_max=3)])
    with pytest.raises(ValueError, match="at least one"):
        sweep.vmap_configs(build, [])


def test_each_row_is_validated(bitflip5):
    good = DiscreteConfig(**BASE, rl="dqn")
    with pytest.raises(ValueError, match="her_prob"):
        sweep.vmap_configs(lambda c: make_train(bitflip5, c), [good, dataclasses.replace(good, her_prob=1.5)])


def test_differing_fields_in_declaration_order():
    a = DiscreteConfig(rl="dqn")
    b = dataclasses.replace(a, epsilon=0.3, her_prob=0.8)
    assert sweep.differing_fields([a, b]) == ["her_prob", "epsilon"]
    assert sweep.differing_fields([a, a]) == []


def test_identical_configs_stack_too(bitflip5):
    """No field differs (nothing to map over): still one runner per config, on the configs axis."""
    config = DiscreteConfig(**BASE, rl="dqn")
    trainer = sweep.vmap_configs(lambda c: make_train(bitflip5, c), [config, config, config])
    runner = jax.eval_shape(trainer.init, jax.random.key(0))
    assert runner.iteration.shape == (3,) and trainer.stacked_axes == 1
    assert jax.eval_shape(trainer.chunk, runner)[1]["eval_success"].shape == (3,)


def test_rnd_thresholds_vmapped_equal_separate_runs(bitflip5):
    """PCHID RND at two thresholds as one program (as experiments.gridworld's "PCHID RND 5/10/20"):
    each row trains as it does alone, and the lower threshold keeps more k-step pairs."""
    rnd = DiscreteConfig(**BASE, rl="none", epsilon=0.5, hid="pchid", test="rnd", k_max=2, k_growth_window=4)
    configs = [dataclasses.replace(rnd, rnd_threshold=t) for t in (2.0, 50.0)]
    keys = jax.random.split(jax.random.key(1), 1)
    _, stacked = run(sweep.vmap_configs(lambda c: make_train(bitflip5, c), configs), keys)
    per_config = sweep.split(stacked, len(configs))
    for config, got in zip(configs, per_config):
        _, alone = run(make_train(bitflip5, config), keys)
        for name in ("hid_loss", "rnd_loss", "accepted_per_k"):
            np.testing.assert_allclose(got["train"][name], alone["train"][name], rtol=2e-4, atol=1e-5, err_msg=name)
    kept = [float(np.sum(c["train"]["accepted_per_k"][..., 1])) for c in per_config]  # k = 2 pairs kept
    assert kept[0] > kept[1] >= 0, kept


def test_vmapped_configs_compiled_apart_equal_one_program(bitflip5):
    """A vmapped group's iteration parts and evaluation (stacked over the configs) compiled apart
    train as its one-program chunk: the iteration axis lands after seeds and configs."""
    configs = [DiscreteConfig(**BASE, rl="dqn", hid="pchid", combine="average", her_prob=0.8, hid_weight=w)
               for w in (0.1, 0.03)]
    trainer = sweep.vmap_configs(lambda c: make_train(bitflip5, c), configs)
    _, metrics = assert_compiled_apart_equals_one_program(trainer, jax.random.split(jax.random.key(1), 2))
    assert metrics["train"]["td_loss"].shape == (2, 2, 2, 4)  # seeds, chunks, configs, iterations
