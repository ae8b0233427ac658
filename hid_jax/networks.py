"""Policy / value networks over goal-env observation dicts (always batched).

Every network maps a batched observation dict (``observation``, ``desired_goal``,
optionally ``position``; leading batch axis) to one vector per row: action
logits or Q-values for discrete tasks.  ``make_network`` picks the paper's
choice for each environment: an MLP for BitFlip, a Value Iteration Network for
GridWorld.
"""

from __future__ import annotations

from typing import Dict, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

Obs = Dict[str, jax.Array]


def flat_features(obs: Obs) -> jax.Array:
    """``[observation, desired_goal]`` flattened per row, as float32."""
    b = obs["observation"].shape[0]
    return jnp.concatenate([
        obs["observation"].reshape(b, -1).astype(jnp.float32),
        obs["desired_goal"].reshape(b, -1).astype(jnp.float32),
    ], axis=-1)


class MLP(nn.Module):
    """ReLU MLP on ``[observation, desired_goal]`` (the authors' bit-flip net: one layer of 256)."""

    num_outputs: int
    hidden: Sequence[int] = (256,)

    @nn.compact
    def __call__(self, obs: Obs) -> jax.Array:
        x = flat_features(obs)
        for width in self.hidden:
            x = nn.relu(nn.Dense(width)(x))
        return nn.Dense(self.num_outputs)(x)


def conv3x3(x: jax.Array, w: jax.Array) -> jax.Array:
    """'SAME' 3x3 convolution, NHWC input and HWIO kernel."""
    return jax.lax.conv_general_dilated(x, w, (1, 1), "SAME", dimension_numbers=("NHWC", "HWIO", "NHWC"))


class VIN(nn.Module):
    """Value Iteration Network (Tamar et al. 2016) for GridWorld.

    Input: the ``(H, W, 2)`` map image (obstacles, goal) plus the derived reward
    map the authors fed (goal +9.98, free -0.02, obstacle -2), and the agent's
    cell ``obs["position"]``.  ``iterations`` rounds of value iteration by
    convolution, then the ``l_q`` Q-channels at the agent's cell go through a
    linear layer to the 8 action outputs.
    """

    num_outputs: int = 8
    l_h: int = 150
    l_q: int = 10
    iterations: int = 20

    @nn.compact
    def __call__(self, obs: Obs) -> jax.Array:
        image = obs["observation"].astype(jnp.float32)
        obstacle, goal = image[..., 0], image[..., 1]
        reward_map = jnp.where(goal > 0, 9.98, jnp.where(obstacle > 0, -2.0, -0.02))
        x = jnp.concatenate([image, reward_map[..., None]], axis=-1)
        # VIN's h = conv3x3(x; l_h channels) followed by the linear r = conv1x1(h; 1).
        # Both are linear, so r = conv3x3(x; W_h @ W_r) + b_h @ W_r exactly: the same
        # function of the same parameters (hence the same gradients), at 1/l_h of the cost.
        c_in = x.shape[-1]
        w_h = self.param("h_kernel", nn.initializers.lecun_normal(), (3, 3, c_in, self.l_h))
        b_h = self.param("h_bias", nn.initializers.zeros, (self.l_h,))
        w_r = self.param("r_kernel", nn.initializers.lecun_normal(), (1, 1, self.l_h, 1))
        r = conv3x3(x, jnp.einsum("hwcl,lo->hwco", w_h, w_r[0, 0])) + b_h @ w_r[0, 0]
        w_qr = self.param("q_r_kernel", nn.initializers.lecun_normal(), (3, 3, 1, self.l_q))
        w_qv = self.param("q_v_kernel", nn.initializers.lecun_normal(), (3, 3, 1, self.l_q))
        qr = conv3x3(r, w_qr)  # the reward term is the same every iteration
        q = qr
        for _ in range(self.iterations + 1):
            v = jnp.max(q, axis=-1, keepdims=True)
            q = qr + conv3x3(v, w_qv)
        pos = obs["position"]
        q_at = q[jnp.arange(q.shape[0]), pos[:, 0], pos[:, 1]]  # (B, l_q) attention on the agent's cell
        return nn.Dense(self.num_outputs, use_bias=False, name="out")(q_at)


class Embedding(nn.Module):
    """MLP embedding used by the RND TEST (fixed random target and trained predictor)."""

    features: int = 32
    hidden: Sequence[int] = (256, 256)

    @nn.compact
    def __call__(self, obs: Obs) -> jax.Array:
        x = flat_features(obs)
        if "position" in obs:
            x = jnp.concatenate([x, obs["position"].astype(jnp.float32)], axis=-1)
        for width in self.hidden:
            x = nn.relu(nn.Dense(width)(x))
        return nn.Dense(self.features)(x)


def make_network(env_name: str, num_actions: int, hidden: Sequence[int] = (256,)) -> nn.Module:
    """The paper's network for ``env_name``: VIN for GridWorld, an MLP otherwise."""
    if env_name == "GridWorld":
        return VIN(num_outputs=num_actions)
    return MLP(num_outputs=num_actions, hidden=tuple(hidden))
