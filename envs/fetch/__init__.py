"""MJX Fetch tasks (FetchReach, FetchPush, FetchSlide, FetchPickAndPlace); see README.md here.

    env = envs.make("FetchPush")            # config fields: see FetchConfig
    state = env.reset(key)                  # or env.reset_to(object_xy, goal)
    state = env.step(state, action)         # action in [-1, 1]^4
"""

from envs.fetch.env import (FetchConfig, FetchEnv, FetchPickAndPlace, FetchPush, FetchReach,
                            FetchSim, FetchSlide)

__all__ = ["FetchConfig", "FetchEnv", "FetchPickAndPlace", "FetchPush", "FetchReach", "FetchSim",
           "FetchSlide"]
