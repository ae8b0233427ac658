"""GridWorld: map-generation invariants, BFS against a deque reference, dynamics
against the NumPy reference, relabelling, determinism, vmap/jit and the fixed
evaluation set."""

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
from envs.gridworld import UNREACHABLE, GridWorldSim, bfs_distances
from tests.reference_envs import NumpyGridWorld, bfs_batch, bfs_reference, vin_map_reference

FAST = settings(max_examples=8, deadline=None, derandomize=True)
SIZES = [8, 16, 28]
# Compiling GridWorld.reset is the slow part of these tests (seconds per shape on a
# CPU), so every batched reset uses this one batch size and is compiled once per size.
B = 64

_bfs_batched = jax.jit(jax.vmap(bfs_distances))


@functools.lru_cache(maxsize=None)
def _env(size: int = 16, **config):
    """One env (and its jitted batched functions) per config, compiled once per process."""
    env = envs.make("GridWorld", size=size, **config)
    reset = jax.jit(jax.vmap(env.reset))
    step = jax.jit(jax.vmap(env.step))
    with_goal = jax.jit(jax.vmap(env.with_goal))
    return env, reset, step, with_goal


def _keys(seed: int, n: int):
    return jax.random.split(jax.random.key(seed), n)


def _ref_dist(obstacles, target):
    """The deque reference with unreachable cells mapped to the env's sentinel."""
    d = bfs_reference(obstacles, target)
    return np.where(d < 0, UNREACHABLE, d)


def _check_map(obstacles, position, goal, size):
    """The generator's promises for one map."""
    assert obstacles.shape == (size, size)
    assert obstacles[0].all() and obstacles[-1].all() and obstacles[:, 0].all() and obstacles[:, -1].all()
    assert not obstacles[goal[0], goal[1]], "goal covered by an obstacle"
    assert not obstacles[position[0], position[1]], "start on an obstacle"
    assert tuple(position) != tuple(goal), "start equals goal"
    assert bfs_reference(obstacles, goal)[position[0], position[1]] > 0, "start cannot reach the goal"


# --- BFS -------------------------------------------------------------------
@pytest.mark.parametrize("size", SIZES)
def test_bfs_matches_deque_reference_on_generated_maps(size):
    env, reset, _, _ = _env(size)
    s = reset(_keys(size, B))
    obstacles, goal, pos = (np.asarray(x) for x in (s.sim.obstacles, s.sim.goal, s.sim.position))
    got = np.asarray(_bfs_batched(s.sim.obstacles, s.sim.goal))
    for i in range(0, B, 2):
        np.testing.assert_array_equal(got[i], _ref_dist(obstacles[i], goal[i]), err_msg=f"map {i}")
    if size == 16:  # the env's ground-truth helpers agree with it too (checked once: compiling is slow)
        helpers = jax.jit(jax.vmap(lambda st: (env.distance_map(st), env.optimal_steps(st))))
        dmap, opt = helpers(s)
        np.testing.assert_array_equal(np.asarray(dmap), got)
        np.testing.assert_array_equal(np.asarray(opt), got[np.arange(B), pos[:, 0], pos[:, 1]])


def test_evaluation_budget_is_vins_rollout_length():
    """VIN's test rollout holds 2 x the optimal path's states: from (1, 1) to (1, 4) in an open
    8x8 room the path is 4 states (3 moves), so the rollout has 8 states, 7 moves."""
    env = envs.make("GridWorld", size=8)
    idx = np.arange(8)
    border = (idx[:, None] % 7 == 0) | (idx[None, :] % 7 == 0)
    room = lambda pos, goal: env.restore(GridWorldSim(obstacles=jnp.asarray(border), position=jnp.array(pos, jnp.int32),
                                                      goal=jnp.array(goal, jnp.int32)))
    assert int(env.optimal_steps(room((1, 1), (1, 4)))) == 3
    assert int(env.evaluation_budget(room((1, 1), (1, 4)))) == 7
    assert int(env.evaluation_budget(room((1, 1), (6, 6)))) == 11  # 5 diagonal moves


@FAST
@given(seed=st.integers(0, 2**31 - 1), size=st.sampled_from(SIZES), density=st.floats(0.0, 0.6))
def test_bfs_matches_deque_reference_on_random_masks(seed, size, density):
    """Arbitrary obstacle masks (no border, targets possibly on obstacles or walled in)."""
    rng = np.random.default_rng(seed)
    obstacles = rng.random((16, size, size)) < density
    targets = rng.integers(0, size, (16, 2))
    got = np.asarray(_bfs_batched(jnp.asarray(obstacles), jnp.asarray(targets, jnp.int32)))
    fast_ref = bfs_batch(obstacles, targets)
    for i in range(16):
        ref = _ref_dist(obstacles[i], targets[i])
        np.testing.assert_array_equal(got[i], ref)
        np.testing.assert_array_equal(np.where(fast_ref[i] < 0, UNREACHABLE, fast_ref[i]), ref)


# --- map generation --------------------------------------------------------
def test_map_statistics_match_the_vin_rule():
    """Obstacle share of the interior and the start's optimal distance agree with an
    independent NumPy generator of the VIN rule (1,024 maps each, 16x16)."""
    env, reset, _, _ = _env(16)
    s = jax.tree.map(lambda *x: jnp.concatenate(x), *[reset(_keys(77 + j, B)) for j in range(16)])
    ours = np.asarray(s.sim.obstacles)[:, 1:-1, 1:-1].mean(axis=(1, 2))
    dist = np.asarray(jax.vmap(env.optimal_steps)(s))
    rng = np.random.default_rng(0)
    ref_share, ref_dist = [], []
    while len(ref_share) < len(ours):
        obstacles, goal = vin_map_reference(rng, 16)
        d = bfs_reference(obstacles, goal)
        starts = np.argwhere(d > 0)  # -1: unreachable
        if len(starts):  # the env redraws walled-in goals, as here
            ref_share.append(obstacles[1:-1, 1:-1].mean())
            ref_dist.append(d[tuple(starts[rng.integers(len(starts))])])
    # standard errors over 1,024 maps: ~0.003 (share) and ~0.15 (distance)
    assert abs(ours.mean() - np.mean(ref_share)) < 0.012, (ours.mean(), np.mean(ref_share))
    assert abs(dist.mean() - np.mean(ref_dist)) < 0.6, (dist.mean(), np.mean(ref_dist))
    assert 0.34 < ours.mean() < 0.40  # and not the denser maps of the 1..size-2 placement (~0.42)


@pytest.mark.parametrize("size", SIZES)
def test_generated_maps_are_valid(size):
    env, reset, _, _ = _env(size)
    n = 4 * B
    parts = [reset(_keys(1000 * j + size, B)) for j in range(4)]
    s = jax.tree.map(lambda *x: jnp.concatenate(x), *parts)
    obstacles, goal, pos = (np.asarray(x) for x in (s.sim.obstacles, s.sim.goal, s.sim.position))
    for i in range(n):
        _check_map(obstacles[i], pos[i], goal[i], size)
    # observation image: obstacle channel, one-hot goal channel; positions; fresh episode
    image = np.asarray(s.obs["observation"])
    assert image.shape == (n, size, size, 2) and image.dtype == np.uint8
    np.testing.assert_array_equal(image[..., 0], obstacles.astype(np.uint8))
    assert np.all(image[..., 1].reshape(n, -1).sum(1) == 1)
    np.testing.assert_array_equal(image[np.arange(n), goal[:, 0], goal[:, 1], 1], 1)
    np.testing.assert_array_equal(np.asarray(s.obs["position"]), pos)
    np.testing.assert_array_equal(np.asarray(s.obs["achieved_goal"]), pos)
    np.testing.assert_array_equal(np.asarray(s.obs["desired_goal"]), goal)
    assert np.all(np.asarray(s.done) == 0) and np.all(np.asarray(s.info["is_success"]) == 0)
    # maps are random: obstacles present but not everywhere, and varied
    inner = obstacles[:, 1:-1, 1:-1].mean()
    assert 0.05 < inner < 0.9
    if size >= 16:  # (8x8 maps are often almost full, so repeats happen there)
        assert len({o.tobytes() for o in obstacles}) == n


def test_walled_in_goals_are_redrawn():
    """A very dense generator often walls the goal in; reset must still give valid maps."""
    env, reset, _, _ = _env(8, max_obstacles=120)
    s = reset(_keys(5, B))
    obstacles, goal, pos = (np.asarray(x) for x in (s.sim.obstacles, s.sim.goal, s.sim.position))
    for i in range(B):
        _check_map(obstacles[i], pos[i], goal[i], 8)


# --- dynamics --------------------------------------------------------------
def _rollout(size, seed, batch, steps, lo=-2, hi=10):
    env, reset, step, _ = _env(size)
    rng = np.random.default_rng(seed)
    actions = rng.integers(lo, hi, (steps, batch)).astype(np.int32)
    state = reset(_keys(seed, batch))
    states = [state]
    for t in range(steps):
        state = step(state, jnp.asarray(actions[t]))
        states.append(state)
    return env, states, actions


@pytest.mark.parametrize("size", [8, 16])
def test_matches_numpy_reference_step_by_step(size):
    """Same map and start, same actions -> same positions, rewards, done, success, truncation."""
    batch, steps = B, 56  # past the 50-step limit
    env, states, actions = _rollout(size, 11, batch, steps)
    ref = NumpyGridWorld(size=size)
    s0 = states[0]
    r = ref.from_arrays(s0.sim.obstacles, s0.sim.position, s0.sim.goal)
    np.testing.assert_array_equal(np.asarray(s0.obs["observation"]), ref.observation(r))
    for t in range(steps):
        r, out = ref.step(r, actions[t])
        s = states[t + 1]
        np.testing.assert_array_equal(np.asarray(s.sim.position), r["position"], err_msg=f"step {t}")
        np.testing.assert_array_equal(np.asarray(s.obs["observation"]), ref.observation(r))
        np.testing.assert_array_equal(np.asarray(s.reward), out["reward"])
        np.testing.assert_array_equal(np.asarray(s.done), out["done"])
        np.testing.assert_array_equal(np.asarray(s.info["is_success"]), out["success"])
        np.testing.assert_array_equal(np.asarray(s.info["truncation"]), out["truncation"])
        np.testing.assert_array_equal(np.asarray(s.info["invalid_action"]), out["invalid"])
        np.testing.assert_array_equal(np.asarray(s.info["steps"]), r["steps"].astype(np.float32))
    # the rollout really exercised successes, truncations and blocked moves
    assert np.asarray(states[-1].info["truncation"]).sum() > 0
    assert sum(float(np.asarray(s.info["is_success"]).sum()) for s in states) > 0


def test_obstacles_never_entered_and_moves_are_single_steps():
    env, states, actions = _rollout(16, 4, B, 60, lo=0, hi=8)
    obstacles = np.asarray(states[0].sim.obstacles)
    ar = np.arange(B)
    blocked_moves = 0
    for t, (a, b) in enumerate(zip(states[:-1], states[1:])):
        p, q = np.asarray(a.sim.position), np.asarray(b.sim.position)
        np.testing.assert_array_equal(np.asarray(b.sim.obstacles), obstacles)  # the map never changes
        np.testing.assert_array_equal(np.asarray(b.sim.goal), np.asarray(states[0].sim.goal))
        assert not obstacles[ar, q[:, 0], q[:, 1]].any(), f"obstacle entered at step {t}"
        assert np.all((q >= 1) & (q <= 14))
        step_len = np.abs(q - p).max(axis=1)
        assert np.all(step_len <= 1)
        blocked_moves += int((step_len == 0).sum())
    assert blocked_moves > 0


@FAST
@given(seed=st.integers(0, 2**31 - 1))
def test_with_goal_consistent_with_compute_reward(seed):
    env, reset, step, with_goal = _env(16)
    s = reset(_keys(seed, B))
    rng = np.random.default_rng(seed)
    goals = rng.integers(1, 15, (B, 2)).astype(np.int32)
    goals[:4] = np.asarray(s.sim.position[:4])  # relabel some to the achieved goal
    r = with_goal(s, jnp.asarray(goals))
    np.testing.assert_array_equal(np.asarray(r.obs["desired_goal"]), goals)
    np.testing.assert_array_equal(np.asarray(r.sim.goal), goals)
    np.testing.assert_array_equal(np.asarray(r.sim.position), np.asarray(s.sim.position))
    image = np.asarray(r.obs["observation"])
    np.testing.assert_array_equal(image[..., 0], np.asarray(s.obs["observation"])[..., 0])
    assert np.all(image[..., 1].reshape(B, -1).sum(1) == 1)
    np.testing.assert_array_equal(image[np.arange(B), goals[:, 0], goals[:, 1], 1], 1)
    ag = s.obs["achieved_goal"]
    np.testing.assert_array_equal(np.asarray(r.reward), np.asarray(env.compute_reward(ag, jnp.asarray(goals))))
    np.testing.assert_array_equal(np.asarray(r.info["is_success"]), np.asarray(env.is_success(ag, jnp.asarray(goals))))
    assert np.all(np.asarray(r.reward[:4]) == 10.0) and np.all(np.asarray(r.done[:4]) == 1)
    chex.assert_trees_all_equal(with_goal(s, s.obs["desired_goal"]), s)


def test_compute_reward_and_is_success_are_batched():
    env, *_ = _env(16)
    a = jnp.arange(5 * 3 * 2, dtype=jnp.int32).reshape(5, 3, 2)
    d = a.at[:, 0].add(1)
    np.testing.assert_array_equal(np.asarray(env.is_success(a, d)), np.tile([0.0, 1.0, 1.0], (5, 1)))
    np.testing.assert_allclose(np.asarray(env.compute_reward(a, d)), np.tile([-0.02, 10.0, 10.0], (5, 1)))


def test_deterministic_for_a_fixed_key():
    _, a, _ = _rollout(16, 6, B, 10)
    _, b, _ = _rollout(16, 6, B, 10)
    for x, y in zip(a, b):
        chex.assert_trees_all_equal(x, y)


# Single-env jitted functions kept for the module, traced at most once in each test (tests/conftest.py).
_ENV8 = envs.make("GridWorld", size=8)


@jax.jit
@chex.assert_max_traces(n=1)
def _reset8(key):
    return _ENV8.reset(key)


@jax.jit
@chex.assert_max_traces(n=1)
def _step8(state, action):
    return _ENV8.step(state, action)


def test_no_retracing_across_calls():
    """Many calls with new keys / action values (valid or not) trace each function once."""
    for i in range(4):
        s = _reset8(jax.random.key(i))
        for a in (0, 3, 7, 9, -1):
            s = _step8(s, jnp.int32(a))


def test_vmap_equals_loop_of_single_calls():
    env, reset, step, _ = _env(8)
    keys = _keys(8, B)
    actions = jnp.arange(B, dtype=jnp.int32) % 11 - 2  # includes invalid actions
    batched = step(reset(keys), actions)
    for i in range(8):
        one = _step8(_reset8(keys[i]), actions[i])
        chex.assert_trees_all_equal(jax.tree.map(lambda x: x[i], batched), one)


def test_auto_reset_step_restarts_finished_episodes():
    env = envs.make("GridWorld", size=8, episode_length=3)
    ar = jax.jit(jax.vmap(functools.partial(auto_reset_step, env)))
    reset = _env(8)[1]  # same maps and start states as env.reset (only the time limit differs)
    s = reset(_keys(0, B))
    for t in range(7):
        keys = _keys(200 + t, B)
        stepped, nxt = ar(s, jnp.full((B,), t % 8, jnp.int32), keys)
        fresh, done = reset(keys), np.asarray(stepped.done) > 0
        assert done.any()
        for a, b, c in zip(jax.tree.leaves(nxt), jax.tree.leaves(fresh), jax.tree.leaves(stepped)):
            a, b, c = map(np.asarray, (a, b, c))
            np.testing.assert_array_equal(a[done], b[done])
            np.testing.assert_array_equal(a[~done], c[~done])
        s = nxt
        assert np.all(np.asarray(s.info["steps"]) < 3)


# --- evaluation set -------------------------------------------------------
def test_evaluation_set_is_fixed_and_unseen():
    env = envs.make("GridWorld")
    a = env.evaluation_set()
    b = envs.make("GridWorld").evaluation_set()
    assert a.sim.obstacles.shape == (1000, 16, 16)
    chex.assert_trees_all_equal(a, b)
    obstacles, goal, pos = (np.asarray(x) for x in (a.sim.obstacles, a.sim.goal, a.sim.position))
    for i in range(0, 1000, 50):
        _check_map(obstacles[i], pos[i], goal[i], 16)
    eval_maps = {o.tobytes() for o in obstacles}
    assert len(eval_maps) == 1000
    reset = _env(16)[1]
    train = {o.tobytes() for j in range(4) for o in np.asarray(reset(_keys(j, B)).sim.obstacles)}
    assert not eval_maps & train


def test_carried_observation_image_stays_consistent_after_relabel_and_restore():
    """``step`` carries the map image over instead of rebuilding it (a speed choice): after
    ``with_goal``, ``restore`` and invalid actions it must still equal a fresh ``observe``."""
    env, reset, step, with_goal = _env(16)
    s = reset(_keys(5, B))
    goals = jnp.asarray(np.random.default_rng(5).integers(1, 15, (B, 2)).astype(np.int32))
    s = with_goal(s, goals)
    actions = jnp.asarray(np.random.default_rng(6).integers(-2, 10, (12, B)).astype(np.int32))
    for t in range(12):
        s = step(s, actions[t])
        if t == 5:
            s = jax.vmap(env.restore)(s.sim, goals[::-1])
        fresh = jax.vmap(env.observe)(s.sim)
        chex.assert_trees_all_equal(s.obs, fresh)
