"""The goal-env protocol as seen by a user: make/names, config validation, specs,
State layout, out-of-range and malformed actions, and exact resumption."""

from __future__ import annotations

import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs.core import Discrete, State


@functools.lru_cache(maxsize=None)
def _jitted(name: str):
    env = envs.make(name, **({"size": 8} if name == "GridWorld" else {}))
    return env, jax.jit(env.reset), jax.jit(env.step)


ENV_NAMES = ["BitFlip", "GridWorld"]


# --- make / names / config ---------------------------------------------------
def test_names_lists_the_registered_envs():
    assert {"BitFlip", "GridWorld"} <= set(envs.names())
    assert envs.names() == sorted(envs.names())


def test_make_unknown_name_lists_valid_names():
    with pytest.raises(ValueError) as e:
        envs.make("NoSuchEnv")
    msg = str(e.value)
    assert "NoSuchEnv" in msg and "BitFlip" in msg and "GridWorld" in msg


@pytest.mark.parametrize("name,field", [("BitFlip", "nbits"), ("GridWorld", "grid_size"), ("GridWorld", "n_bits")])
def test_make_unknown_field_is_named(name, field):
    with pytest.raises(ValueError, match=field):
        envs.make(name, **{field: 3})


@pytest.mark.parametrize(
    "name,field,value",
    [
        ("BitFlip", "n_bits", 0),
        ("BitFlip", "n_bits", -3),
        ("BitFlip", "n_bits", 2.5),
        ("BitFlip", "n_bits", "11"),
        ("BitFlip", "n_bits", 10**6),
        ("BitFlip", "episode_length", 0),
        ("BitFlip", "episode_length", 1.5),
        ("GridWorld", "size", 4),
        ("GridWorld", "size", 1000),
        ("GridWorld", "size", 16.0),
        ("GridWorld", "max_obstacles", -1),
        ("GridWorld", "max_obstacle_side", 0),
        ("GridWorld", "episode_length", 0),
    ],
)
def test_make_invalid_value_names_the_field(name, field, value):
    with pytest.raises(ValueError, match=field):
        envs.make(name, **{field: value})


# --- specs ------------------------------------------------------------------
def test_bitflip_spec():
    spec = envs.make("BitFlip").spec
    assert spec.name == "BitFlip" and spec.observation_shape == (11,) and spec.goal_shape == (11,)
    assert spec.action_space == Discrete(11) and spec.episode_length == 11
    spec = envs.make("BitFlip", n_bits=64, episode_length=67).spec
    assert spec.observation_shape == (64,) and spec.action_space.n == 64 and spec.episode_length == 67


@pytest.mark.parametrize("size", [8, 16, 28])
def test_gridworld_spec(size):
    spec = envs.make("GridWorld", size=size).spec
    assert spec.name == "GridWorld" and spec.observation_shape == (size, size, 2)
    assert spec.goal_shape == (2,) and spec.action_space == Discrete(8) and spec.episode_length == 50
    assert envs.make("GridWorld").spec.observation_shape == (16, 16, 2)  # default size 16


@pytest.mark.parametrize("name", ENV_NAMES)
def test_state_layout_matches_spec(name):
    env, reset, step = _jitted(name)
    s = step(reset(jax.random.key(0)), jnp.int32(0))
    assert isinstance(s, State)
    assert {"observation", "achieved_goal", "desired_goal"} <= set(s.obs)
    assert s.obs["observation"].shape == env.spec.observation_shape
    assert s.obs["achieved_goal"].shape == s.obs["desired_goal"].shape == env.spec.goal_shape
    assert {"is_success", "truncation", "steps", "invalid_action"} <= set(s.info)
    for x in (s.reward, s.done, *(s.info[k] for k in ("is_success", "truncation", "steps", "invalid_action"))):
        assert x.shape == () and x.dtype == jnp.float32
    assert float(s.info["steps"]) == 1.0
    chex.assert_trees_all_equal(env.achieved_goal(s), s.obs["achieved_goal"])
    chex.assert_trees_all_equal(env.desired_goal(s), s.obs["desired_goal"])


# --- actions ----------------------------------------------------------------
@pytest.mark.parametrize("name", ENV_NAMES)
@pytest.mark.parametrize(
    "action",
    [np.int32(-1), "n", np.int32(2**31 - 1), np.int32(-(2**31)), np.int8(-128), np.uint8(255), np.int64(-5)],
    ids=["-1", "n", "int32max", "int32min", "int8min", "uint8max", "int64neg"],
)
def test_out_of_range_action_is_a_flagged_noop(name, action):
    env, reset, step = _jitted(name)
    n = env.spec.action_space.n
    if isinstance(action, str):
        action = np.int32(n)
    s0 = step(reset(jax.random.key(3)), jnp.int32(1))  # one valid step first
    s1 = step(s0, jnp.asarray(action))
    chex.assert_trees_all_equal(s1.sim, s0.sim)  # state not corrupted
    assert float(s1.info["invalid_action"]) == 1.0
    assert float(s1.info["steps"]) == float(s0.info["steps"]) + 1  # the step is counted
    chex.assert_trees_all_equal(s1.obs, s0.obs)
    assert float(s1.reward) == float(env.compute_reward(s0.obs["achieved_goal"], s0.obs["desired_goal"]))
    # a later valid action behaves exactly as if the invalid one had not happened (except the count)
    a, b = step(s1, jnp.int32(2)), step(s0, jnp.int32(2))
    chex.assert_trees_all_equal(a.sim, b.sim)
    assert float(a.info["invalid_action"]) == 0.0


@pytest.mark.parametrize("name", ENV_NAMES)
def test_valid_actions_are_not_flagged(name):
    env, reset, step = _jitted(name)
    s = reset(jax.random.key(0))
    assert float(s.info["invalid_action"]) == 0.0
    for a in range(env.spec.action_space.n):
        assert float(step(s, jnp.int32(a)).info["invalid_action"]) == 0.0


@pytest.mark.parametrize("name", ENV_NAMES)
@pytest.mark.parametrize(
    "bad",
    [jnp.zeros((1,), jnp.int32), jnp.zeros((2, 3), jnp.int32), jnp.float32(1.0), jnp.bool_(True),
     jnp.zeros((8,), jnp.float32)],
    ids=["shape1", "shape2x3", "float", "bool", "onehot-float"],
)
def test_wrong_action_shape_or_dtype_fails_at_trace_time(name, bad):
    env, reset, _ = _jitted(name)
    s = reset(jax.random.key(0))
    traced = []

    def step(state, action):
        traced.append(True)
        return env.step(state, action)

    with pytest.raises(TypeError, match=r"shape \(\)"):
        jax.jit(step).lower(s, bad)  # lowering only traces: nothing runs
    assert traced
    with pytest.raises(TypeError, match=r"shape \(\)"):
        env.step(s, bad)


@pytest.mark.parametrize("name", ENV_NAMES)
def test_python_int_action_is_accepted(name):
    env, reset, step = _jitted(name)
    s = reset(jax.random.key(0))
    chex.assert_trees_all_equal(env.step(s, 1), step(s, jnp.int32(1)))


# --- resumption ---------------------------------------------------------------
@pytest.mark.parametrize("name", ENV_NAMES)
def test_stored_state_resumes_exactly(name):
    """A State copied to host memory and back continues the episode bit for bit."""
    env, reset, step = _jitted(name)
    s = reset(jax.random.key(7))
    actions = [jnp.int32(a % env.spec.action_space.n) for a in (3, 1, 4, 1, 5, 9, 2, 6)]
    trajectory = []
    for a in actions:
        trajectory.append(s)
        s = step(s, a)
    final = s
    stored = jax.device_get(trajectory[3])  # numpy leaves
    s = jax.tree.map(jnp.asarray, stored)
    for a in actions[3:]:
        s = step(s, a)
    chex.assert_trees_all_equal(s, final)


def test_bitflip_works_at_64_bits():
    env = envs.make("BitFlip", n_bits=64)
    keys = jax.random.split(jax.random.key(0), 512)
    s = jax.jit(jax.vmap(env.reset))(keys)
    assert s.obs["observation"].shape == (512, 64)
    assert not np.any(np.all(np.asarray(s.sim.bits) == np.asarray(s.sim.goal), axis=1))
    s = jax.jit(jax.vmap(env.step))(s, jnp.full((512,), 63, jnp.int32))
    np.testing.assert_array_equal(np.asarray(s.info["invalid_action"]), 0.0)
    assert env.spec.action_space.n == 64 and env.spec.episode_length == 64
