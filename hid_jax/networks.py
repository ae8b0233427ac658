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


def conv3x3(x: jax.Array, w: jax.Array, impl: str = "lax") -> jax.Array:
    """'SAME' 3x3 convolution, NHWC input and HWIO kernel.

    ``impl="lax"`` calls the library convolution; ``impl="shift"`` writes it as nine
    shifted products, which XLA fuses with the surrounding elementwise work into one
    kernel (VIN's convolutions have 1-3 input channels, so a library call per
    convolution is mostly launch overhead on a GPU); ``impl="im2col"`` stacks the nine
    shifted windows as channels and does one matmul.  All compute the same function.
    """
    if impl == "lax":
        return jax.lax.conv_general_dilated(x, w, (1, 1), "SAME", dimension_numbers=("NHWC", "HWIO", "NHWC"))
    if impl not in ("shift", "im2col"):
        raise ValueError(f"conv impl must be 'lax', 'shift' or 'im2col', got {impl!r}")
    h, wd = x.shape[1], x.shape[2]
    padded = jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)))
    if impl == "im2col":
        patches = jnp.concatenate([padded[:, dr:dr + h, dc:dc + wd] for dr in range(3) for dc in range(3)], axis=-1)
        return patches @ w.reshape(-1, w.shape[-1])
    out = 0.0
    for dr in range(3):
        for dc in range(3):
            window = padded[:, dr:dr + h, dc:dc + wd]
            out = out + jnp.sum(window[..., :, None] * w[dr, dc], axis=-2)
    return out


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
    conv: str = "auto"  # "lax", "shift", "im2col", or "auto": shift on GPU, lax elsewhere (see conv3x3)

    @nn.compact
    def __call__(self, obs: Obs) -> jax.Array:
        impl = self.conv if self.conv != "auto" else ("shift" if jax.default_backend() == "gpu" else "lax")
        image = obs["observation"].astype(jnp.float32)
        obstacle, goal = image[..., 0], image[..., 1]
        reward_map = jnp.where(goal > 0, 9.98, jnp.where(obstacle > 0, -2.0, -0.02))
        x = jnp.concatenate([image, reward_map[..., None]], axis=-1)
        # VIN's h = conv3x3(x; l_h channels) followed by the linear r = conv1x1(h; 1).
        # Both are linear, so r = conv3x3(x; W_h @ W_r) + b_h @ W_r exactly: the same
        # function of the same parameters (hence the same gradients), at 1/l_h of the cost.
        # Weights start as N(0, 0.01^2), as in the original VIN: larger kernels make the
        # 20 value-iteration steps blow the Q-values up by orders of magnitude at init.
        init = nn.initializers.normal(0.01)
        c_in = x.shape[-1]
        w_h = self.param("h_kernel", init, (3, 3, c_in, self.l_h))
        b_h = self.param("h_bias", nn.initializers.zeros, (self.l_h,))
        w_r = self.param("r_kernel", init, (1, 1, self.l_h, 1))
        r = conv3x3(x, jnp.einsum("hwcl,lo->hwco", w_h, w_r[0, 0]), impl) + b_h @ w_r[0, 0]
        w_qr = self.param("q_r_kernel", init, (3, 3, 1, self.l_q))
        w_qv = self.param("q_v_kernel", init, (3, 3, 1, self.l_q))
        qr = conv3x3(r, w_qr, impl)  # the reward term is the same every iteration
        q = qr
        for _ in range(self.iterations + 1):
            v = jnp.max(q, axis=-1, keepdims=True)
            q = qr + conv3x3(v, w_qv, impl)
        pos = obs["position"]
        q_at = q[jnp.arange(q.shape[0]), pos[:, 0], pos[:, 1]]  # (B, l_q) attention on the agent's cell
        return nn.Dense(self.num_outputs, use_bias=False, kernel_init=init, name="out")(q_at)


class Embedding(nn.Module):
    """MLP embedding used by the RND TEST (fixed random target and trained predictors), on the
    feature rows of ``hid.rnd_features``."""

    features: int = 32
    hidden: Sequence[int] = (256, 256)

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for width in self.hidden:
            x = nn.relu(nn.Dense(width)(x))
        return nn.Dense(self.features)(x)


def make_network(env_name: str, num_actions: int, hidden: Sequence[int] = (256,), vin_conv: str = "auto") -> nn.Module:
    """The paper's network for ``env_name``: VIN for GridWorld, an MLP otherwise."""
    if env_name == "GridWorld":
        return VIN(num_outputs=num_actions, conv=vin_conv)
    return MLP(num_outputs=num_actions, hidden=tuple(hidden))
