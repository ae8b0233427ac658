"""Acting: collect whole episodes from a batch of environments, on device.

Episodes are stored aligned and unpadded-in-shape: every env runs exactly
``episode_length`` steps from a fresh reset; steps after the episode ended are
kept but masked by ``Episodes.length``.  That keeps every shape static and makes
hindsight relabelling a matter of indexing (``t + k <= length``).
"""

from __future__ import annotations

from typing import Any, Callable, Dict, Optional, Tuple

import jax
import jax.numpy as jnp
from flax import struct

from envs.core import GoalEnv, State
from hid_jax.parallel import shard_batch

# (params, obs_batch, key) -> actions (B,) discrete or (B, A) continuous
Policy = Callable[[Any, dict, jax.Array], jax.Array]


@struct.dataclass
class Episodes:
    """A batch of ``E`` episodes of ``T = episode_length`` steps.

    sim:      (E, T+1, ...) env sim pytrees s_0 .. s_T (everything needed to restore)
    achieved: (E, T+1, G)  achieved goals m(s_t)
    goal:     (E, G)       the episode's desired goal
    action:   (E, T, ...)  action taken at s_t ((E, T) discrete, (E, T, A) continuous)
    reward:   (E, T)       reward of transition t -> t+1
    length:   (E,)         number of real steps L: states 0..L and actions 0..L-1 are valid
    success:  (E,)         is_success at the episode's last real state L (Plappert et al.'s metric:
              an episode that touched the goal and left it counts 0 on never-terminal envs)
    observation: (E, T+1, ...) ``obs["observation"]`` of every state where the env
              ``stores_observations`` (goal-free and costly to recompute), else None
    """

    sim: Any
    achieved: jax.Array
    goal: jax.Array
    action: jax.Array
    reward: jax.Array
    length: jax.Array
    success: jax.Array
    observation: Optional[jax.Array] = None

    @property
    def num_steps(self) -> int:
        return self.action.shape[1]

    def valid_steps(self) -> jax.Array:
        """(E, T) mask of real transitions."""
        return jnp.arange(self.num_steps)[None, :] < self.length[:, None]

    def observed(self, env: GoalEnv, goal: jax.Array) -> Dict[str, jax.Array]:
        """(E, T+1, ...) observation dicts of every state, relabelled to each episode's ``goal``
        (E, G): from the stored observations where there are some, else re-observed."""
        if self.observation is None:
            return jax.vmap(jax.vmap(env.observe, in_axes=(0, None)))(self.sim, goal)
        return goal_free_obs(self.observation, self.achieved, jnp.broadcast_to(goal[:, None], self.achieved.shape))

    def observations(self, env: GoalEnv) -> jax.Array:
        """(E, T+1, ...) ``obs["observation"]`` of every state."""
        return self.observed(env, self.goal)["observation"]

    def returns(self) -> jax.Array:
        """(E,) undiscounted return of each episode over its real steps."""
        return jnp.sum(self.reward * self.valid_steps(), axis=1)


def epsilon_greedy(greedy: Policy, epsilon, num_actions: int) -> Policy:
    """Discrete-action behaviour: a uniformly random action with probability ``epsilon``, else
    the action of ``greedy`` (a deterministic policy: it is given no key)."""
    def policy(params, obs, key):
        action = greedy(params, obs, None)
        k_coin, k_rand = jax.random.split(key)
        b = action.shape[0]
        random_action = jax.random.randint(k_rand, (b,), 0, num_actions)
        explore = jax.random.uniform(k_coin, (b,)) < epsilon
        return jnp.where(explore, random_action, action).astype(jnp.int32)

    return policy


def goal_free_obs(observation: jax.Array, achieved: jax.Array, goal: jax.Array) -> Dict[str, jax.Array]:
    """The observation dict of a stored state relabelled to ``goal``, for envs that
    ``stores_observations`` (the goal enters only as ``desired_goal``)."""
    return {"observation": observation, "achieved_goal": achieved, "desired_goal": goal.astype(achieved.dtype)}


def collect_episodes(env: GoalEnv, policy: Policy, params: Any, key: jax.Array, num_envs: int) -> Episodes:
    """Reset ``num_envs`` envs and roll ``policy`` for one full episode each (``lax.scan``)."""
    k_reset, k_act = jax.random.split(key)
    state = jax.vmap(env.reset)(jax.random.split(k_reset, num_envs))
    state = shard_batch(state, "num_envs")  # the env batch over the devices (identity without a mesh)
    return rollout_from(env, policy, params, k_act, state, env.spec.episode_length)


def rollout_from(env: GoalEnv, policy: Policy, params: Any, key: jax.Array, state: State, num_steps: int) -> Episodes:
    """Roll ``policy`` for ``num_steps`` from a batch of states; the episode ends at the first ``done``."""

    keep_obs = getattr(env, "stores_observations", False)  # an optional capability (envs.core.GoalEnv)

    def step(carry, k):
        state, alive = carry
        action = policy(params, state.obs, k)
        nxt = jax.vmap(env.step)(state, action)
        seen = (state.sim, state.obs["achieved_goal"], state.obs["observation"] if keep_obs else None)
        return (nxt, alive * (1.0 - nxt.done)), (seen, action, nxt.reward, alive)

    alive0 = jnp.ones(state.reward.shape, jnp.float32)
    (last, _), (seen, actions, rewards, alive) = jax.lax.scan(
        step, (state, alive0), jax.random.split(key, num_steps)
    )
    to_batch_major = lambda x: jnp.swapaxes(x, 0, 1)
    last_seen = (last.sim, last.obs["achieved_goal"], last.obs["observation"] if keep_obs else None)
    # states 0..T: the scanned ones, then the last
    sims, achieved, observation = jax.tree.map(
        lambda seq, fin: jnp.concatenate([to_batch_major(seq), fin[:, None]], axis=1), seen, last_seen)
    alive = to_batch_major(alive)
    length = jnp.sum(alive, axis=1).astype(jnp.int32)  # alive[t] == 1 for t < L
    idx = jnp.arange(achieved.shape[0])
    final_achieved = achieved[idx, length]
    success = env.is_success(final_achieved, state.obs["desired_goal"])
    return Episodes(
        sim=sims,
        achieved=achieved,
        goal=state.obs["desired_goal"],
        action=to_batch_major(actions),
        reward=to_batch_major(rewards),
        length=length,
        success=success,
        observation=observation,
    )


def first_success_step(env: GoalEnv, policy: Policy, params: Any, key: jax.Array, state: State, num_steps: int) -> jax.Array:
    """Roll ``policy`` up to ``num_steps`` from a batch of states; return, per state, the
    first step count at which the goal is achieved (0 if already achieved), or
    ``num_steps + 1`` if never.  Used by the Interaction TEST and evaluation."""
    first = jnp.where(state.info["is_success"] > 0, 0, num_steps + 1).astype(jnp.int32)

    def step(carry, inp):
        state, first = carry
        j, k = inp
        action = policy(params, state.obs, k)
        state = jax.vmap(env.step)(state, action)
        first = jnp.where((state.info["is_success"] > 0) & (first > num_steps), j, first)
        return (state, first), None

    if num_steps == 0:
        return first
    (_, first), _ = jax.lax.scan(
        step, (state, first), (jnp.arange(1, num_steps + 1), jax.random.split(key, num_steps))
    )
    return first
