"""PointReach with a third action dim that the dynamics ignore (``Box.inert``), as FetchReach, Push
and Slide ignore their blocked gripper's a[3]: for the tests of ``hid_inert_actions``."""

import dataclasses

import envs
from envs.core import Box


class InertDimPointReach(type(envs.make("PointReach"))):
    def __init__(self):
        super().__init__()
        self._spec = dataclasses.replace(self._spec, name="InertDimPointReach",
                                         action_space=Box(-1.0, 1.0, (3,), inert=(2,)))

    def _transition(self, sim, action):
        return super()._transition(sim, action[:2])  # action[2] moves nothing
