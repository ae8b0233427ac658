"""Loss functions, each a pure function of network outputs (easy to check by hand)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax


def double_dqn_targets(reward, terminal, gamma, next_q_online, next_q_target):
    """r + gamma * (1 - terminal) * Q_target(s', argmax_a Q_online(s', a))."""
    best = jnp.argmax(next_q_online, axis=-1)
    bootstrap = jnp.take_along_axis(next_q_target, best[:, None], axis=-1)[:, 0]
    return reward + gamma * (1.0 - terminal) * bootstrap


def td_loss(q, action, targets, mask=None):
    """Huber loss between Q(s, a) and fixed ``targets`` (mean over ``mask``)."""
    q_a = jnp.take_along_axis(q, action[:, None].astype(jnp.int32), axis=-1)[:, 0]
    err = optax.huber_loss(q_a, jax.lax.stop_gradient(targets))
    return masked_mean(err, mask)


def hid_cross_entropy(logits, action, mask=None):
    """HID loss for discrete actions: cross-entropy of the taken action."""
    ce = optax.softmax_cross_entropy_with_integer_labels(logits, action.astype(jnp.int32))
    return masked_mean(ce, mask)


def hid_mse(predicted_action, action, mask=None):
    """HID loss for continuous actions (Eq. 2/3 of the paper): squared error."""
    return masked_mean(jnp.sum((predicted_action - action) ** 2, axis=-1), mask)


def intrinsic_reward(hid_logits, action, kind: str, scale: float):
    """Reward for acting as the HID policy would.

    ``binary``: scale * [a == argmax pi_HID(s, g)];  ``continuous``: scale * pi_HID(a | s, g).
    """
    if kind == "binary":
        agree = (jnp.argmax(hid_logits, axis=-1) == action).astype(jnp.float32)
    elif kind == "continuous":
        agree = jnp.take_along_axis(jax.nn.softmax(hid_logits, axis=-1), action[:, None].astype(jnp.int32), axis=-1)[:, 0]
    else:
        raise ValueError(f"intrinsic reward kind must be 'binary' or 'continuous', got {kind!r}")
    return scale * agree


# --- DDPG (Plappert et al. settings) ---------------------------------------------
def critic_targets(reward, terminal, gamma, next_q_target, clip_target: bool = True):
    """``r + gamma * (1 - terminal) * Q'(s', pi'(s'))``, clipped to ``[-1/(1-gamma), 0]`` (rewards are <= 0)."""
    y = reward + gamma * (1.0 - terminal) * next_q_target
    if clip_target:
        y = jnp.clip(y, -1.0 / (1.0 - gamma), 0.0)
    return y


def critic_loss(q, targets):
    """Mean squared TD error against fixed ``targets``."""
    return jnp.mean((q - jax.lax.stop_gradient(targets)) ** 2)


def actor_loss(q_pi, unit_action, action_l2):
    """``-mean Q(s, pi(s)) + action_l2 * mean(pi(s)^2)`` with the action in unit scale ([-1, 1])."""
    return -jnp.mean(q_pi) + action_l2 * jnp.mean(unit_action ** 2)


def masked_mean(x, mask=None):
    if mask is None:
        return jnp.mean(x)
    mask = mask.astype(x.dtype)
    return jnp.sum(x * mask) / jnp.maximum(jnp.sum(mask), 1.0)
