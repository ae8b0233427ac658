"""PointReach told to store its (goal-free) observations as Fetch does (``GoalEnv.stores_observations``):
training on it must equal training on plain PointReach bit for bit, whatever re-observes nothing."""

import envs


class StoringPointReach(type(envs.make("PointReach"))):
    stores_observations = True
