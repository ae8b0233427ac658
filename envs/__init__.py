"""hid-jax environments: pure-JAX goal environments behind one protocol.

    import envs
    envs.names()                       # registered environment names
    env = envs.make("GridWorld", size=16)

See :mod:`envs.core` for the protocol (``reset``, ``step``, ``achieved_goal``,
``with_goal``, ``compute_reward``, ``is_success``, ``spec``).
"""

from __future__ import annotations

import importlib
from typing import Any, Dict, List, Tuple

from envs.core import Box, Discrete, EnvConfig, EnvSpec, GoalEnv, State, auto_reset_step

# name -> (module, class).  Modules are imported on first use so that
# ``import envs`` stays cheap (the Fetch tasks pull in MuJoCo).
_REGISTRY: Dict[str, Tuple[str, str]] = {
    "BitFlip": ("envs.bitflip", "BitFlip"),
    "GridWorld": ("envs.gridworld", "GridWorld"),
    "FetchReach": ("envs.fetch", "FetchReach"),
    "FetchPush": ("envs.fetch", "FetchPush"),
    "FetchSlide": ("envs.fetch", "FetchSlide"),
    "FetchPickAndPlace": ("envs.fetch", "FetchPickAndPlace"),
    "PointReach": ("envs.point", "PointReach"),
}


def register(name: str, module: str, cls: str) -> None:
    """Register an environment class under ``name`` (used by ``envs.make``)."""
    _REGISTRY[name] = (module, cls)


def names() -> List[str]:
    """The registered environment names."""
    return sorted(_REGISTRY)


def make(name: str, **config: Any) -> GoalEnv:
    """Build environment ``name`` with config fields ``config``.

    Raises ``ValueError`` for an unknown name (listing the valid ones) or an
    unknown / invalid config field (naming it).
    """
    if name not in _REGISTRY:
        raise ValueError(f"unknown environment {name!r}; valid names are {names()}")
    module, cls = _REGISTRY[name]
    env_cls = getattr(importlib.import_module(module), cls)
    return env_cls(env_cls.Config.from_kwargs(name, config))


__all__ = ["Box", "Discrete", "EnvConfig", "EnvSpec", "GoalEnv", "State", "auto_reset_step",
           "make", "names", "register"]
