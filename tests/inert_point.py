"""PointReach with a third action dim that the dynamics ignore (``Box.inert``), as FetchReach, Push
and Slide ignore their blocked gripper's a[3]: for the tests of ``hid_inert_actions``."""

import dataclasses

import jax
import numpy as np

import envs
from envs.core import Box


class InertDimPointReach(type(envs.make("PointReach"))):
    def __init__(self):
        super().__init__()
        self._spec = dataclasses.replace(self._spec, name="InertDimPointReach",
                                         action_space=Box(-1.0, 1.0, (3,), inert=(2,)))

    def _transition(self, sim, action):
        return super()._transition(sim, action[:2])  # action[2] moves nothing


def output_columns(params, action_dim: int, dim: int):
    """The output layer's kernel column and bias entry of action ``dim`` (the only leaves ending in action_dim)."""
    leaves = [x for x in jax.tree.leaves(params) if x.shape[-1] == action_dim]
    assert len(leaves) == 2  # kernel and bias of the output layer (the hidden widths differ from action_dim)
    return [np.asarray(x[..., dim]) for x in leaves]
