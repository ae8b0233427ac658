"""PointReach: a 2-D point mass that must reach a random goal point (a tiny continuous goal task).

Position and goal lie in ``[-1, 1]^2``.  An action ``a`` in ``[-1, 1]^2`` moves the
point by ``max_step * a`` with the displacement's length capped at ``max_step``
(so one step reaches exactly a disc of radius ``max_step``), and the position is
clipped to the box.  Reward and success follow Fetch: success when the distance
to the goal is below ``threshold``, reward ``-(distance >= threshold)``; the
episode never terminates and lasts ``episode_length`` steps.  Written for the
continuous-control tests: it is solvable in a few seconds of CPU training, and
``steps_to`` gives the exact shortest number of steps (the HID ground-truth TEST).
"""

from __future__ import annotations

import dataclasses
from typing import Dict

import jax
import jax.numpy as jnp
from flax import struct

from envs.core import Box, EnvConfig, EnvSpec, GoalEnv, State


@dataclasses.dataclass(frozen=True)
class PointReachConfig(EnvConfig):
    episode_length: int = 20
    max_step: float = 0.2  # 20 steps of 0.2 cover the box's diagonal (2.83) from any start
    threshold: float = 0.05

    def validate(self) -> None:
        if not isinstance(self.episode_length, int) or isinstance(self.episode_length, bool) \
                or self.episode_length < 1:
            raise ValueError(f"PointReach: episode_length must be a positive int, got {self.episode_length!r}")
        for name in ("max_step", "threshold"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or isinstance(value, bool) or not 0.0 < value <= 2.0:
                raise ValueError(f"PointReach: {name} must be a number in (0, 2], got {value!r}")


@struct.dataclass
class PointSim:
    pos: jax.Array  # (2,) float32
    goal: jax.Array  # (2,) float32


class PointReach(GoalEnv):
    Config = PointReachConfig
    terminate_on_success = False

    def __init__(self, config: PointReachConfig = PointReachConfig()):
        config.validate()
        self.config = config
        self._spec = EnvSpec(
            name="PointReach",
            observation_shape=(2,),
            goal_shape=(2,),
            action_space=Box(low=-1.0, high=1.0, shape=(2,)),
            episode_length=config.episode_length,
        )

    @property
    def spec(self) -> EnvSpec:
        return self._spec

    def reset(self, key: jax.Array) -> State:
        k_pos, k_goal = jax.random.split(key)
        sim = PointSim(pos=jax.random.uniform(k_pos, (2,), jnp.float32, -1.0, 1.0),
                       goal=jax.random.uniform(k_goal, (2,), jnp.float32, -1.0, 1.0))
        return self._finish(sim, jnp.zeros((), jnp.float32), jnp.zeros((), jnp.float32))

    def _transition(self, sim: PointSim, action: jax.Array) -> PointSim:
        norm = jnp.sqrt(jnp.sum(action ** 2))
        move = self.config.max_step * action / jnp.maximum(norm, 1.0)
        return sim.replace(pos=jnp.clip(sim.pos + move, -1.0, 1.0))

    def _set_goal(self, sim: PointSim, goal: jax.Array) -> PointSim:
        return sim.replace(goal=goal.astype(jnp.float32))

    def _observation(self, sim: PointSim) -> Dict[str, jax.Array]:
        return {"observation": sim.pos, "achieved_goal": sim.pos, "desired_goal": sim.goal}

    def achieved_goal(self, state: State) -> jax.Array:
        return state.sim.pos

    def desired_goal(self, state: State) -> jax.Array:
        return state.sim.goal

    def _distance(self, achieved_goal: jax.Array, desired_goal: jax.Array) -> jax.Array:
        return jnp.sqrt(jnp.sum((achieved_goal - desired_goal) ** 2, axis=-1))

    def is_success(self, achieved_goal: jax.Array, desired_goal: jax.Array) -> jax.Array:
        return (self._distance(achieved_goal, desired_goal) < self.config.threshold).astype(jnp.float32)

    def compute_reward(self, achieved_goal: jax.Array, desired_goal: jax.Array) -> jax.Array:
        return self.is_success(achieved_goal, desired_goal) - 1.0

    def steps_to(self, sim: PointSim, goal: jax.Array) -> jax.Array:
        """Shortest number of steps from ``sim`` until the distance to ``goal`` is below the threshold.

        The box is convex, so the straight line is never clipped: n steps get within
        ``d - n * max_step``, hence ``n = floor((d - threshold) / max_step) + 1`` (0 if already there).
        """
        d = self._distance(sim.pos, goal)
        n = jnp.floor((d - self.config.threshold) / self.config.max_step).astype(jnp.int32) + 1
        return jnp.where(d < self.config.threshold, 0, n).astype(jnp.int32)
