"""BitFlip: invariants, determinism, vmap/jit behaviour and step-by-step agreement
with the independent NumPy reference (tests/reference_envs.py)."""

from __future__ import annotations

import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

import envs
from envs.core import auto_reset_step
from tests.reference_envs import NumpyBitFlip

FAST = settings(max_examples=10, deadline=None, derandomize=True)


@functools.lru_cache(maxsize=None)
def _env(n_bits: int = 11, episode_length=None):
    """One env (and its jitted batched functions) per config, compiled once per process."""
    env = envs.make("BitFlip", n_bits=n_bits, episode_length=episode_length)
    reset = jax.jit(jax.vmap(env.reset))
    step = jax.jit(jax.vmap(env.step))
    with_goal = jax.jit(jax.vmap(env.with_goal))
    return env, reset, step, with_goal


def _keys(seed: int, n: int):
    return jax.random.split(jax.random.key(seed), n)


def _rollout(n_bits, episode_length, seed, batch, steps, invalid_actions=True):
    """JAX rollout with random actions (some out of range); returns stacked states and actions."""
    env, reset, step, _ = _env(n_bits, episode_length)
    rng = np.random.default_rng(seed)
    lo, hi = (-2, n_bits + 2) if invalid_actions else (0, n_bits)
    actions = rng.integers(lo, hi, (steps, batch)).astype(np.int32)
    state = reset(_keys(seed, batch))
    states = [state]
    for t in range(steps):
        state = step(state, jnp.asarray(actions[t]))
        states.append(state)
    return env, states, actions


@pytest.mark.parametrize("n_bits", [1, 2, 11, 64])
def test_reset_goal_differs_from_start(n_bits):
    env, reset, _, _ = _env(n_bits)
    s = reset(_keys(n_bits, 4096))
    bits, goal = np.asarray(s.sim.bits), np.asarray(s.sim.goal)
    assert bits.shape == goal.shape == (4096, n_bits)
    assert not np.any(np.all(bits == goal, axis=1))
    assert np.all(np.asarray(s.info["is_success"]) == 0)
    assert np.all(np.asarray(s.done) == 0) and np.all(np.asarray(s.info["steps"]) == 0)
    assert np.all(np.asarray(s.reward) == -1.0)
    if n_bits >= 11:  # start and goal are (close to) uniform
        assert 0.45 < bits.mean() < 0.55 and 0.45 < goal.mean() < 0.55


@pytest.mark.parametrize("n_bits,episode_length", [(11, None), (64, 67), (5, 3)])
def test_matches_numpy_reference_step_by_step(n_bits, episode_length):
    """Same start, same actions -> same bits, reward, done, success, truncation, steps."""
    batch, steps = 64, (episode_length or n_bits) + 6  # run past the time limit
    env, states, actions = _rollout(n_bits, episode_length, 7, batch, steps)
    ref = NumpyBitFlip(n_bits, episode_length)
    r = ref.from_arrays(states[0].sim.bits, states[0].sim.goal)
    for t in range(steps):
        r, out = ref.step(r, actions[t])
        s = states[t + 1]
        np.testing.assert_array_equal(np.asarray(s.sim.bits), r["bits"], err_msg=f"step {t}")
        np.testing.assert_array_equal(np.asarray(s.obs["observation"]), r["bits"].astype(np.float32))
        np.testing.assert_array_equal(np.asarray(s.obs["desired_goal"]), r["goal"].astype(np.float32))
        np.testing.assert_array_equal(np.asarray(s.reward), out["reward"])
        np.testing.assert_array_equal(np.asarray(s.done), out["done"])
        np.testing.assert_array_equal(np.asarray(s.info["is_success"]), out["success"])
        np.testing.assert_array_equal(np.asarray(s.info["truncation"]), out["truncation"])
        np.testing.assert_array_equal(np.asarray(s.info["invalid_action"]), out["invalid"])
        np.testing.assert_array_equal(np.asarray(s.info["steps"]), r["steps"].astype(np.float32))


def test_states_stay_valid_under_random_actions():
    n = 11
    env, states, _ = _rollout(n, None, 3, 128, 30)
    for s in states:
        bits = np.asarray(s.sim.bits)
        assert bits.dtype == np.bool_ and bits.shape == (128, n)
        np.testing.assert_array_equal(np.asarray(s.obs["achieved_goal"]), bits.astype(np.float32))
        for k in ("reward", "done"):
            assert np.asarray(getattr(s, k)).dtype == np.float32
        assert set(np.unique(np.asarray(s.reward))) <= {-1.0, 0.0}
        for k in ("is_success", "truncation", "invalid_action"):
            assert set(np.unique(np.asarray(s.info[k]))) <= {0.0, 1.0}
        # success <-> reward 0, done when success or time up, never both success and truncation
        np.testing.assert_array_equal(np.asarray(s.reward) == 0, np.asarray(s.info["is_success"]) == 1)
        assert np.all(np.asarray(s.info["is_success"]) * np.asarray(s.info["truncation"]) == 0)
        assert np.all(np.asarray(s.done) >= np.asarray(s.info["is_success"]))


def test_greedy_policy_succeeds_at_64_bits():
    """Flipping the differing bits reaches the goal in exactly Hamming-distance steps."""
    n = 64
    env, reset, step, _ = _env(n)
    s = reset(_keys(0, 32))
    hamming = np.sum(np.asarray(s.sim.bits) != np.asarray(s.sim.goal), axis=1)
    assert np.all(hamming >= 1)
    if hasattr(env, "steps_to"):  # the env's own ground truth agrees
        np.testing.assert_array_equal(np.asarray(jax.vmap(env.steps_to)(s.sim, s.obs["desired_goal"])), hamming)
    first_success = np.full(32, -1)
    for t in range(n):
        diff = np.asarray(s.sim.bits) != np.asarray(s.sim.goal)
        act = np.where(diff.any(1), diff.argmax(1), n + 5).astype(np.int32)  # no-op once solved
        s = step(s, jnp.asarray(act))
        succ = np.asarray(s.info["is_success"]) > 0
        first_success[(first_success < 0) & succ] = t + 1
    np.testing.assert_array_equal(first_success, hamming)


@FAST
@given(seed=st.integers(0, 2**31 - 1), n_bits=st.sampled_from([3, 11, 64]))
def test_with_goal_consistent_with_compute_reward(seed, n_bits):
    env, reset, step, with_goal = _env(n_bits)
    s = reset(_keys(seed, 16))
    goals = jax.random.bernoulli(jax.random.key(seed + 1), 0.5, (16, n_bits)).astype(jnp.float32)
    # make a few goals equal to the achieved one
    goals = goals.at[:4].set(s.obs["achieved_goal"][:4])
    r = with_goal(s, goals)
    np.testing.assert_array_equal(np.asarray(r.obs["desired_goal"]), np.asarray(goals))
    np.testing.assert_array_equal(np.asarray(r.sim.bits), np.asarray(s.sim.bits))
    np.testing.assert_array_equal(np.asarray(r.reward),
                                  np.asarray(env.compute_reward(s.obs["achieved_goal"], goals)))
    np.testing.assert_array_equal(np.asarray(r.info["is_success"]),
                                  np.asarray(env.is_success(s.obs["achieved_goal"], goals)))
    assert np.all(np.asarray(r.info["is_success"][:4]) == 1)
    assert np.all(np.asarray(r.reward[:4]) == 0) and np.all(np.asarray(r.done[:4]) == 1)
    np.testing.assert_array_equal(np.asarray(r.info["steps"]), np.asarray(s.info["steps"]))
    # relabelling to the state's own goal is the identity
    same = with_goal(s, s.obs["desired_goal"])
    chex.assert_trees_all_equal(same, s)


def test_compute_reward_and_is_success_are_batched():
    env, *_ = _env(11)
    a = jax.random.bernoulli(jax.random.key(0), 0.5, (5, 7, 11)).astype(jnp.float32)
    d = a.at[:, :3].set(1.0 - a[:, :3])
    assert env.compute_reward(a, d).shape == (5, 7)
    np.testing.assert_array_equal(np.asarray(env.is_success(a, d))[:, 3:], 1.0)
    np.testing.assert_array_equal(np.asarray(env.compute_reward(a, d))[:, :3], -1.0)


def test_deterministic_for_a_fixed_key():
    _, a, _ = _rollout(11, None, 5, 32, 15)
    _, b, _ = _rollout(11, None, 5, 32, 15)
    for x, y in zip(a, b):
        chex.assert_trees_all_equal(x, y)
    env, reset, _, _ = _env(11)
    s1, s2 = reset(_keys(1, 64)), reset(_keys(2, 64))
    assert not np.array_equal(np.asarray(s1.sim.bits), np.asarray(s2.sim.bits))


def test_vmap_equals_loop_of_single_calls():
    env, reset, step, _ = _env(11)
    keys = _keys(9, 8)
    actions = jnp.arange(8, dtype=jnp.int32) - 1  # includes an invalid action -1
    batched = step(reset(keys), actions)
    single_reset, single_step = jax.jit(env.reset), jax.jit(env.step)
    for i in range(8):
        one = single_step(single_reset(keys[i]), actions[i])
        chex.assert_trees_all_equal(jax.tree.map(lambda x: x[i], batched), one)


def test_no_retracing_across_calls():
    env = envs.make("BitFlip", n_bits=9)

    @jax.jit
    @chex.assert_max_traces(n=1)
    def reset_bitflip(key):
        return env.reset(key)

    @jax.jit
    @chex.assert_max_traces(n=1)
    def step_bitflip(state, action):
        return env.step(state, action)

    s = reset_bitflip(jax.random.key(0))
    for i in range(5):
        s = reset_bitflip(jax.random.key(i)) if i % 2 else s
        s = step_bitflip(s, jnp.int32(i))
    # a different action value (even an invalid one) must not retrace either
    step_bitflip(s, jnp.int32(100))


def test_auto_reset_step():
    env, reset, _, _ = _env(4, 3)
    ar = jax.jit(jax.vmap(functools.partial(auto_reset_step, env)))
    s = reset(_keys(0, 16))
    for t in range(7):
        keys = _keys(100 + t, 16)
        stepped, nxt = ar(s, jnp.full((16,), t % 4, jnp.int32), keys)
        fresh = reset(keys)
        done = np.asarray(stepped.done) > 0
        for a, b, c in zip(jax.tree.leaves(nxt), jax.tree.leaves(fresh), jax.tree.leaves(stepped)):
            a, b, c = map(np.asarray, (a, b, c))
            np.testing.assert_array_equal(a[done], b[done])
            np.testing.assert_array_equal(a[~done], c[~done])
        s = nxt
        assert np.all(np.asarray(s.info["steps"]) < 3)
