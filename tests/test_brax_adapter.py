"""brax compatibility: ``training.wrap(to_brax(env))`` (VmapWrapper + EpisodeWrapper +
AutoResetWrapper) drives BitFlip under jit and agrees with our own ``step``."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

brax_training = pytest.importorskip("brax.envs.wrappers.training")

import envs  # noqa: E402
from envs.brax_adapter import flat_observation, to_brax  # noqa: E402

BATCH, STEPS = 8, 30


def _brax_rollout(env, episode_length, seed=0):
    """Jitted lax.scan rollout through brax's wrappers; returns the initial and per-step states."""
    benv = brax_training.wrap(to_brax(env), episode_length=episode_length)
    n = env.spec.action_space.n
    actions = jax.random.randint(jax.random.key(seed + 1), (STEPS, BATCH), 0, n)
    # brax's wrappers take legacy uint32 keys (they read rng.shape[:-1] as the batch shape)
    keys = jax.random.split(jax.random.PRNGKey(seed), BATCH)

    @jax.jit
    def run(keys, actions):
        state = benv.reset(keys)

        def body(s, a):
            s = benv.step(s, a)
            return s, s

        _, traj = jax.lax.scan(body, state, actions)
        return state, traj

    first, traj = run(keys, actions)
    return benv, first, traj, actions


def _own_rollout(env, first_state, actions, episode_length):
    """The same rollout with our step, brax's semantics spelled out: the time limit is
    ``episode_length`` and a finished episode restarts from its *first* state."""
    step = jax.jit(jax.vmap(env.step))
    s = first_state
    steps = np.zeros(BATCH)
    out = []
    for t in range(actions.shape[0]):
        s = step(s, actions[t])
        steps += 1
        env_done = np.asarray(s.done) > 0
        time_up = steps >= episode_length
        done = env_done | time_up
        out.append(dict(state=s, done=done.astype(np.float32), truncation=(time_up & ~env_done).astype(np.float32),
                        steps=steps.copy()))
        restart = jnp.asarray(done)
        s = jax.tree.map(lambda f, x: jnp.where(restart.reshape((-1,) + (1,) * (x.ndim - 1)), f, x), first_state, s)
        steps[done] = 0
    return out


@pytest.mark.parametrize("episode_length", [5, 20])  # shorter / longer than BitFlip's own limit (11)
def test_brax_wrappers_drive_bitflip(episode_length):
    env = envs.make("BitFlip")
    benv, first, traj, actions = _brax_rollout(env, episode_length)
    assert benv.observation_size == 22 and benv.action_size == 11
    assert first.obs.shape == (BATCH, 22)
    np.testing.assert_array_equal(np.asarray(first.obs), np.asarray(jax.vmap(flat_observation)(first.pipeline_state.obs)))
    own = _own_rollout(env, first.pipeline_state, actions, episode_length)
    saw_done = 0
    for t, ref in enumerate(own):
        bs = jax.tree.map(lambda x: x[t], traj)
        s = ref["state"]
        # the transition's outputs are those of our own step
        np.testing.assert_array_equal(np.asarray(bs.reward), np.asarray(s.reward), err_msg=f"t={t}")
        np.testing.assert_array_equal(np.asarray(bs.done), ref["done"])
        np.testing.assert_array_equal(np.asarray(bs.info["truncation"]), ref["truncation"])
        np.testing.assert_array_equal(np.asarray(bs.metrics["is_success"]), np.asarray(s.info["is_success"]))
        np.testing.assert_array_equal(np.asarray(bs.info["steps"]), ref["steps"])
        done = ref["done"] > 0
        saw_done += int(done.sum())
        # after the transition, finished episodes hold their first state again (obs too)
        for name in ("bits", "goal"):
            got = np.asarray(getattr(bs.pipeline_state.sim, name))
            np.testing.assert_array_equal(got[~done], np.asarray(getattr(s.sim, name))[~done])
            np.testing.assert_array_equal(got[done], np.asarray(getattr(first.pipeline_state.sim, name))[done])
        np.testing.assert_array_equal(np.asarray(bs.obs)[done], np.asarray(first.obs)[done])
        np.testing.assert_array_equal(
            np.asarray(bs.obs)[~done], np.asarray(jax.vmap(flat_observation)(s.obs))[~done])
    assert saw_done >= BATCH  # every env finished at least one episode in 30 steps


def test_brax_wrapped_gridworld_steps():
    env = envs.make("GridWorld", size=8)
    benv = brax_training.wrap(to_brax(env), episode_length=10)
    size = 8 * 8 * 2 + 2 + 2  # map image (obstacles, goal), the agent's position, the goal
    assert benv.observation_size == size and benv.action_size == 8
    s = jax.jit(benv.reset)(jax.random.split(jax.random.PRNGKey(0), 4))
    step = jax.jit(benv.step)
    for t in range(12):
        s = step(s, jnp.full((4,), t % 8, jnp.int32))
        # the flat vector shows where the agent is (the image does not)
        np.testing.assert_array_equal(np.asarray(s.obs[:, 128:130]), np.asarray(s.pipeline_state.sim.position))
        np.testing.assert_array_equal(np.asarray(s.obs[:, 130:]), np.asarray(s.pipeline_state.sim.goal))
    assert s.obs.shape == (4, size)
    assert np.all(np.asarray(s.info["steps"]) <= 10)
