"""Bit-flipping (Andrychowicz et al., HER): reach a target bit string by flipping one bit a step.

State and goal are in {0,1}^n; action i flips bit i; reward is -1 until the
state equals the goal, then 0 (HER's convention); the episode ends on success
or after ``episode_length`` steps.  The start state never equals the goal.
"""

from __future__ import annotations

import dataclasses
from typing import Dict, Optional

import jax
import jax.numpy as jnp
from flax import struct

from envs.core import Discrete, EnvConfig, EnvSpec, GoalEnv, State

MAX_BITS = 1024


@dataclasses.dataclass(frozen=True)
class BitFlipConfig(EnvConfig):
    n_bits: int = 11
    episode_length: Optional[int] = None  # None -> n_bits (the authors used n_bits + 3)

    def validate(self) -> None:
        if not isinstance(self.n_bits, int) or not 1 <= self.n_bits <= MAX_BITS:
            raise ValueError(f"BitFlip: n_bits must be an int in [1, {MAX_BITS}], got {self.n_bits!r}")
        if self.episode_length is not None and (
            not isinstance(self.episode_length, int) or self.episode_length < 1
        ):
            raise ValueError(f"BitFlip: episode_length must be a positive int, got {self.episode_length!r}")


@struct.dataclass
class BitFlipSim:
    bits: jax.Array  # (n,) bool
    goal: jax.Array  # (n,) bool


class BitFlip(GoalEnv):
    Config = BitFlipConfig
    terminate_on_success = True

    def __init__(self, config: BitFlipConfig = BitFlipConfig()):
        config.validate()
        self.config = config
        n = config.n_bits
        self._spec = EnvSpec(
            name="BitFlip",
            observation_shape=(n,),
            goal_shape=(n,),
            action_space=Discrete(n),
            episode_length=config.episode_length or n,
        )

    @property
    def spec(self) -> EnvSpec:
        return self._spec

    def reset(self, key: jax.Array) -> State:
        n = self.config.n_bits
        k_start, k_goal, k_fix = jax.random.split(key, 3)
        bits = jax.random.bernoulli(k_start, 0.5, (n,))
        goal = jax.random.bernoulli(k_goal, 0.5, (n,))
        # goal != start: if they coincide, flip one random goal bit.
        same = jnp.all(bits == goal)
        fix = jax.nn.one_hot(jax.random.randint(k_fix, (), 0, n), n, dtype=jnp.bool_)
        goal = jnp.where(same, goal ^ fix, goal)
        sim = BitFlipSim(bits=bits, goal=goal)
        return self._finish(sim, jnp.zeros((), jnp.float32), jnp.zeros((), jnp.float32))

    def _transition(self, sim: BitFlipSim, action: jax.Array) -> BitFlipSim:
        flip = jnp.arange(self.config.n_bits) == action
        return sim.replace(bits=sim.bits ^ flip)

    def _set_goal(self, sim: BitFlipSim, goal: jax.Array) -> BitFlipSim:
        return sim.replace(goal=goal > 0.5)

    def _observation(self, sim: BitFlipSim) -> Dict[str, jax.Array]:
        bits = sim.bits.astype(jnp.float32)
        return {"observation": bits, "achieved_goal": bits, "desired_goal": sim.goal.astype(jnp.float32)}

    def achieved_goal(self, state: State) -> jax.Array:
        return state.sim.bits.astype(jnp.float32)

    def desired_goal(self, state: State) -> jax.Array:
        return state.sim.goal.astype(jnp.float32)

    def is_success(self, achieved_goal: jax.Array, desired_goal: jax.Array) -> jax.Array:
        return jnp.all((achieved_goal > 0.5) == (desired_goal > 0.5), axis=-1).astype(jnp.float32)

    def compute_reward(self, achieved_goal: jax.Array, desired_goal: jax.Array) -> jax.Array:
        return self.is_success(achieved_goal, desired_goal) - 1.0

    def steps_to(self, sim: BitFlipSim, goal: jax.Array) -> jax.Array:
        """True shortest number of steps from ``sim`` to ``goal``: the Hamming distance."""
        return jnp.sum(sim.bits != (goal > 0.5), axis=-1).astype(jnp.int32)
