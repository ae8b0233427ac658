"""MJX Fetch tasks (FetchReach, FetchPush, FetchSlide, FetchPickAndPlace); see README.md here.

    env = envs.make("FetchPush")            # config fields: see FetchConfig
    env = envs.make("FetchPush", **FAST_PHYSICS)  # 2.6x at 16k envs, scripted parity kept (README.md)
    state = env.reset(key)                  # or env.reset_to(object_xy, goal)
    state = env.step(state, action)         # action in [-1, 1]^4
"""

from envs.fetch.env import (FAST_PHYSICS, FetchConfig, FetchEnv, FetchPickAndPlace, FetchPush,
                            FetchReach, FetchSim, FetchSlide)

__all__ = ["FAST_PHYSICS", "FetchConfig", "FetchEnv", "FetchPickAndPlace", "FetchPush", "FetchReach", "FetchSim",
           "FetchSlide"]
