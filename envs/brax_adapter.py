"""Drive hid-jax goal environments with brax's wrappers and trainers.

    from envs.brax_adapter import to_brax
    from brax.envs.wrappers import training
    benv = training.wrap(to_brax(envs.make("BitFlip")), episode_length=11)

The adapter keeps our :class:`envs.core.State` as brax's ``pipeline_state`` (so
``AutoResetWrapper`` restores it exactly) and exposes ``obs`` as one flat float32
vector ``[observation, desired_goal]`` (plus any other keys the env observes, e.g.
GridWorld's ``position``), the form brax's trainers take.
``metrics["is_success"]`` carries success.  Brax's trainers are for continuous
actions: use them with ``Box`` environments; discrete environments still work
with brax's wrappers (``action_size`` is then the number of actions).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from brax.envs import base as brax_base

from envs.core import Discrete, GoalEnv, State


GOAL_KEYS = ("achieved_goal", "desired_goal")


def flat_observation(obs) -> jax.Array:
    """``[observation, <other keys, sorted>, desired_goal]`` flattened to one float32 vector.

    The other keys are what the agent sees besides ``observation`` (GridWorld's ``position``:
    its map image does not show the agent); ``achieved_goal`` is left out (a function of the state).
    """
    extra = sorted(k for k in obs if k != "observation" and k not in GOAL_KEYS)
    parts = [obs["observation"]] + [obs[k] for k in extra] + [obs["desired_goal"]]
    return jnp.concatenate([jnp.ravel(x).astype(jnp.float32) for x in parts])


class BraxGoalEnv(brax_base.Env):
    """A :class:`brax.envs.base.Env` view of a :class:`GoalEnv`."""

    def __init__(self, env: GoalEnv):
        self.goal_env = env

    def _wrap(self, s: State) -> brax_base.State:
        return brax_base.State(
            pipeline_state=s,
            obs=flat_observation(s.obs),
            reward=s.reward,
            done=s.done,
            metrics={"is_success": s.info["is_success"]},
            info={},
        )

    def reset(self, rng: jax.Array) -> brax_base.State:
        return self._wrap(self.goal_env.reset(rng))

    def step(self, state: brax_base.State, action: jax.Array) -> brax_base.State:
        new = self._wrap(self.goal_env.step(state.pipeline_state, action))
        # Brax wrappers keep their own keys (steps, truncation, first_*) in info.
        return new.replace(info=state.info)

    @functools.cached_property
    def observation_size(self) -> int:
        """Length of :func:`flat_observation`, from a traced reset (nothing runs; traced once)."""
        flat = jax.eval_shape(lambda key: flat_observation(self.goal_env.reset(key).obs), jax.random.key(0))
        return flat.shape[0]

    @property
    def action_size(self) -> int:
        space = self.goal_env.spec.action_space
        if isinstance(space, Discrete):
            return space.n
        return space.shape[0]

    @property
    def backend(self) -> str:
        return "hid_jax"


def to_brax(env: GoalEnv) -> BraxGoalEnv:
    """Wrap ``env`` as a brax environment."""
    return BraxGoalEnv(env)
