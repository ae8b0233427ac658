"""The goal-environment protocol that every hid-jax environment implements.

An environment is a plain Python object holding *static* configuration and a few
pure functions over an explicit :class:`State` pytree (the gymnax / brax style):

    env = envs.make("BitFlip", n_bits=11)
    state = env.reset(key)                 # State
    state = env.step(state, action)        # State
    g = env.achieved_goal(state)           # the paper's m(s)
    state = env.with_goal(state, g)        # relabel: obs / reward / success recomputed

Both ``reset`` and ``step`` are ``jit``- and ``vmap``-able and never retrace for
inputs of the same shape.  ``State.sim`` holds everything needed to resume the
episode exactly, so storing a ``State`` and calling ``step`` on it later (the
Interaction TEST) continues the episode bit for bit.

Conventions (the gymnasium ``GoalEnv`` ones):
  * ``state.obs`` is a dict with ``observation``, ``achieved_goal`` and
    ``desired_goal`` (environments may add keys, e.g. GridWorld's ``position``);
  * ``state.reward`` is the reward of the transition that produced the state;
  * ``state.done`` is ``terminated | truncated``;
  * ``state.info`` holds at least ``is_success``, ``truncation`` (1.0 when the
    episode ended by the time limit only), ``steps`` (steps taken this episode)
    and ``invalid_action`` (1.0 when the last action was rejected, see below).

Actions.  Discrete actions are integer scalars; an integer outside ``[0, n)`` is
executed as a *no-op* (the state does not change, the step is counted and
``info["invalid_action"]`` is set) so that it can never corrupt the state.
Continuous actions are clipped to the action box (as gymnasium-robotics does) and
NaN entries are replaced by 0 and flagged the same way.  An action of the wrong
shape or dtype raises ``TypeError`` at trace time, naming the expected shape.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Dict, Mapping, Optional, Tuple, Union

import jax
import jax.numpy as jnp
from flax import struct

Array = jax.Array


@struct.dataclass
class State:
    """One environment step, as a pytree.

    Attributes:
      sim: environment-specific pytree with everything needed to resume the
        episode (positions, maps, physics state, the goal ...).
      obs: dict with ``observation``, ``achieved_goal``, ``desired_goal``.
      reward: float32 scalar, reward of the transition that led here.
      done: float32 scalar, 1.0 when the episode has ended.
      info: dict of float32 scalars, at least ``is_success``, ``truncation``,
        ``steps`` and ``invalid_action``.
    """

    sim: Any
    obs: Dict[str, Array]
    reward: Array
    done: Array
    info: Dict[str, Array]


@dataclasses.dataclass(frozen=True)
class Discrete:
    """``n`` actions, given as an integer scalar in ``[0, n)``."""

    n: int

    @property
    def shape(self) -> Tuple[int, ...]:
        return ()


@dataclasses.dataclass(frozen=True)
class Box:
    """Continuous actions in ``[low, high]^shape`` (float32).

    ``inert``: indices (into a flat action) of the dims the dynamics ignore, e.g. the gripper of
    FetchReach / Push / Slide, held shut by ``block_gripper``.  Nothing can be inferred about them
    from a transition, so an inverse-dynamics loss may leave them out (``hid_inert_actions``).
    """

    low: float
    high: float
    shape: Tuple[int, ...]
    inert: Tuple[int, ...] = ()

    def __post_init__(self):
        size = math.prod(self.shape)
        if len(set(self.inert)) != len(self.inert) or any(not 0 <= i < size for i in self.inert):
            raise ValueError(f"Box.inert must be distinct indices in [0, {size}), got {self.inert!r}")


ActionSpace = Union[Discrete, Box]


@dataclasses.dataclass(frozen=True)
class EnvSpec:
    """Static sizes of an environment, for building networks and buffers."""

    name: str
    observation_shape: Tuple[int, ...]
    goal_shape: Tuple[int, ...]
    action_space: ActionSpace
    episode_length: int


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """Base class of the per-environment config dataclasses.

    Subclasses add fields and override :meth:`validate`; ``make`` builds them
    from keyword arguments and reports an unknown or invalid field by name.
    """

    def validate(self) -> None:
        """Raise ``ValueError`` naming the bad field; the base accepts anything."""

    @classmethod
    def from_kwargs(cls, env_name: str, kwargs: Mapping[str, Any]) -> "EnvConfig":
        fields = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(kwargs) - fields)
        if unknown:
            raise ValueError(
                f"{env_name}: unknown config field(s) {unknown}; valid fields are {sorted(fields)}"
            )
        config = cls(**kwargs)
        config.validate()
        return config


class GoalEnv:
    """Base class: the protocol plus the helpers every goal environment shares.

    Subclasses implement ``spec``, ``reset``, ``_transition`` (one step of the
    dynamics, ignoring goals and time limits), ``achieved_goal``, ``desired_goal``,
    ``_set_goal`` (the sim relabelled to a goal), ``compute_reward``, ``is_success``
    and ``_observation``.  ``step`` and
    ``with_goal`` are written once here so that reward, success, ``done`` and
    the time limit are computed identically everywhere.
    """

    config: EnvConfig
    terminate_on_success: bool = True
    # True where ``obs["observation"]`` does not depend on the goal (the goal enters only as
    # ``desired_goal``, and the dict has no other keys) and recomputing it from a sim is costly
    # (MJX kinematics on Fetch): episodes then carry each state's observation, and the replay
    # relabels by swapping ``desired_goal`` instead of re-observing stored sims.
    stores_observations: bool = False

    # --- to implement -----------------------------------------------------
    @property
    def spec(self) -> EnvSpec:
        raise NotImplementedError

    def reset(self, key: Array) -> State:
        raise NotImplementedError

    def achieved_goal(self, state: State) -> Array:
        """The paper's m(s): the goal that ``state`` achieves."""
        raise NotImplementedError

    def desired_goal(self, state: State) -> Array:
        raise NotImplementedError

    def compute_reward(self, achieved_goal: Array, desired_goal: Array) -> Array:
        """Reward for being at ``achieved_goal`` when asked for ``desired_goal``; batched."""
        raise NotImplementedError

    def is_success(self, achieved_goal: Array, desired_goal: Array) -> Array:
        """1.0 where ``achieved_goal`` satisfies ``desired_goal``; batched."""
        raise NotImplementedError

    def _transition(self, sim: Any, action: Array) -> Any:
        """Dynamics only: the next ``sim`` for a *valid* action."""
        raise NotImplementedError

    def _set_goal(self, sim: Any, goal: Array) -> Any:
        """``sim`` with its desired goal replaced."""
        raise NotImplementedError

    def _observation(self, sim: Any) -> Dict[str, Array]:
        raise NotImplementedError

    # --- shared -----------------------------------------------------------
    @property
    def name(self) -> str:
        return self.spec.name

    def _checked_action(self, action: Array) -> Tuple[Array, Array]:
        """Validate the action's shape/dtype (trace time) and sanitise its value.

        Returns ``(action, invalid)`` where ``invalid`` is a float32 flag.  For
        discrete spaces an out-of-range action is returned as-is with the flag
        set (``step`` then executes a no-op); continuous actions are clipped
        and NaNs replaced by zero.
        """
        space = self.spec.action_space
        action = jnp.asarray(action)
        if isinstance(space, Discrete):
            if action.shape != () or not jnp.issubdtype(action.dtype, jnp.integer):
                raise TypeError(
                    f"{self.name}: expected an integer scalar action (shape ()) in [0, {space.n}), "
                    f"got shape {action.shape} dtype {action.dtype}"
                )
            invalid = (action < 0) | (action >= space.n)
            return action, invalid.astype(jnp.float32)
        if action.shape != space.shape or not jnp.issubdtype(action.dtype, jnp.floating):
            raise TypeError(
                f"{self.name}: expected a float action of shape {space.shape}, "
                f"got shape {action.shape} dtype {action.dtype}"
            )
        nan = jnp.isnan(action)
        action = jnp.clip(jnp.where(nan, 0.0, action), space.low, space.high)
        return action.astype(jnp.float32), jnp.any(nan).astype(jnp.float32)

    def _step_observation(self, prev_obs: Dict[str, Array], sim: Any) -> Dict[str, Array]:
        """The observation after a step from a state whose observation was ``prev_obs``.

        Default: rebuilt from ``sim``.  An env whose observation has a large part that
        a step cannot change (GridWorld's map image) overrides this to carry that part
        over instead of rebuilding it: the result must equal ``_observation(sim)``.
        """
        del prev_obs
        return self._observation(sim)

    def _finish(self, sim: Any, steps: Array, invalid: Array, extra_info: Optional[dict] = None,
                obs: Optional[Dict[str, Array]] = None) -> State:
        """Build a State from ``sim``: obs (unless given), reward, success, done and time limit."""
        obs = self._observation(sim) if obs is None else obs
        success = self.is_success(obs["achieved_goal"], obs["desired_goal"])
        reward = self.compute_reward(obs["achieved_goal"], obs["desired_goal"])
        time_up = (steps >= self.spec.episode_length).astype(jnp.float32)
        terminated = success if self.terminate_on_success else jnp.zeros_like(success)
        done = jnp.maximum(terminated, time_up)
        info = {
            "is_success": success,
            "truncation": time_up * (1.0 - terminated),
            "steps": steps.astype(jnp.float32),
            "invalid_action": invalid,
        }
        if extra_info:
            info.update(extra_info)
        return State(sim=sim, obs=obs, reward=reward.astype(jnp.float32), done=done, info=info)

    def step(self, state: State, action: Array) -> State:
        """Advance one step.  Stepping a finished episode keeps counting steps;
        use :func:`auto_reset_step` (or brax's ``AutoResetWrapper``) to restart."""
        action, invalid = self._checked_action(action)
        if isinstance(self.spec.action_space, Discrete):
            safe_action = jnp.where(invalid > 0, 0, action)
            moved = self._transition(state.sim, safe_action)
            sim = jax.tree.map(lambda new, old: jnp.where(invalid > 0, old, new), moved, state.sim)
        else:
            sim = self._transition(state.sim, action)
        return self._finish(sim, state.info["steps"] + 1.0, invalid, obs=self._step_observation(state.obs, sim))

    def observe(self, sim: Any, goal: Optional[Array] = None) -> Dict[str, Array]:
        """The observation dict of ``sim`` (relabelled to ``goal`` if given).

        Buffers store ``sim`` pytrees and rebuild observations for any goal with this (unless
        the env ``stores_observations``: then they keep the goal-free observation instead).
        """
        if goal is not None:
            sim = self._set_goal(sim, jnp.asarray(goal, self.goal_dtype))
        return self._observation(sim)

    def restore(self, sim: Any, goal: Optional[Array] = None, steps: Array = 0.0) -> State:
        """A State that continues exactly from ``sim`` (optionally relabelled to ``goal``)."""
        if goal is not None:
            sim = self._set_goal(sim, jnp.asarray(goal, self.goal_dtype))
        return self._finish(sim, jnp.asarray(steps, jnp.float32), jnp.zeros((), jnp.float32))

    def with_goal(self, state: State, goal: Array) -> State:
        """``state`` relabelled to ``goal``; obs, reward, success and done recomputed."""
        sim = self._set_goal(state.sim, jnp.asarray(goal, self.goal_dtype))
        return self._finish(sim, state.info["steps"], state.info["invalid_action"])

    @property
    def goal_dtype(self):
        return jnp.float32


def auto_reset_step(env: GoalEnv, state: State, action: Array, key: Array) -> Tuple[State, State]:
    """Step, and where the episode ended start a fresh one from ``key``.  One environment, as
    ``step`` and ``reset`` are: ``jax.vmap`` it over a batch.

    Returns ``(stepped, next_state)``: ``stepped`` is the raw result of the step
    (its reward/done/info describe the finished transition, for learning);
    ``next_state`` is what to act from next (a fresh reset where ``done``).
    """
    stepped = env.step(state, action)
    fresh = env.reset(key)
    next_state = jax.tree.map(lambda f, s: jnp.where(stepped.done > 0, f, s), fresh, stepped)
    return stepped, next_state
