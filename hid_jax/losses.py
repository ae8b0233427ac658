"""Loss functions, each a pure function of network outputs (easy to check by hand)."""

from __future__ import annotations

import math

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


def hid_squared_error(predicted_action, action, dims=None):
    """Per row: the squared error summed over the action dims (what :func:`hid_mse` averages);
    ``dims`` (action_dim,) weighs each dim (0 leaves it out, see :func:`fitted_action_dims`)."""
    err = (predicted_action - action) ** 2
    return jnp.sum(err if dims is None else err * dims, axis=-1)


def hid_mse(predicted_action, action, mask=None, dims=None):
    """HID loss for continuous actions (Eq. 2/3 of the paper): squared error."""
    return masked_mean(hid_squared_error(predicted_action, action, dims), mask)


HID_INERT_ACTIONS = ("fit", "skip")


def fitted_action_dims(space, inert_actions: str):
    """The HID loss's ``dims`` weights over the flat action: None (every dim) for ``"fit"``; for
    ``"skip"``, 0 on the dims ``space.inert`` names (the dynamics ignore them, so their label is the
    behaviour's noise, which the HID net can only memorise), 1 elsewhere."""
    if inert_actions not in HID_INERT_ACTIONS:
        raise ValueError(f"hid_inert_actions must be one of {HID_INERT_ACTIONS}, got {inert_actions!r}")
    if inert_actions == "fit":
        return None
    if not space.inert:
        raise ValueError("hid_inert_actions='skip': this env's action space marks no dim inert (Box.inert is "
                         "empty), so nothing would be skipped; use 'fit'")
    return jnp.ones((math.prod(space.shape),), jnp.float32).at[jnp.asarray(space.inert)].set(0.0)  # over the flat action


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


# --- PPO (Schulman et al. 2017; GAE: Schulman et al. 2016) -------------------------
def gaussian_log_prob(mean, log_std, x):
    """Log density of ``x`` under a diagonal Gaussian ``N(mean, exp(log_std)^2)``, summed over the last axis."""
    z = (x - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * z ** 2 - log_std - 0.5 * jnp.log(2.0 * jnp.pi), axis=-1)


def gaussian_entropy(log_std):
    """Entropy of a diagonal Gaussian with log-std ``log_std`` (last axis = action dims)."""
    return jnp.sum(log_std + 0.5 * jnp.log(2.0 * jnp.pi * jnp.e), axis=-1)


def gae(reward, value, next_value, terminal, done, gamma, lam):
    """Generalised advantage estimates and returns for ``(B, T)`` rows of transitions.

    ``delta_t = r_t + gamma * (1 - terminal_t) * next_value_t - value_t`` and
    ``A_t = delta_t + gamma * lam * (1 - done_t) * A_{t+1}``.  ``terminal_t``: transition t
    entered a true terminal state (no bootstrap); ``done_t``: the episode ends after t
    (terminal *or* truncated by the time limit, which still bootstraps from
    ``next_value_t``).  ``done`` must be set wherever ``terminal`` is.  Returns
    ``(advantages, returns = advantages + value)``.
    """
    f = lambda x: jnp.swapaxes(jnp.asarray(x, jnp.float32), 0, 1)  # time-major for the scan

    def step(next_adv, inp):
        r, v, nv, term, d = inp
        adv = r + gamma * (1.0 - term) * nv - v + gamma * lam * (1.0 - d) * next_adv
        return adv, adv

    _, adv = jax.lax.scan(step, jnp.zeros(jnp.shape(reward)[:1], jnp.float32),
                          tuple(map(f, (reward, value, next_value, terminal, done))), reverse=True)
    adv = jnp.swapaxes(adv, 0, 1)
    return adv, adv + value


def normalized_advantages(advantage, mask=None, eps=1e-8):
    """``(A - mean) / (std + eps)`` over the ``mask`` rows (PPO's per-minibatch normalisation)."""
    mean = masked_mean(advantage, mask)
    std = jnp.sqrt(masked_mean((advantage - mean) ** 2, mask))
    return (advantage - mean) / (std + eps)


def ppo_clip_loss(log_prob, old_log_prob, advantage, clip, mask=None, dual_clip=0.0, max_log_ratio=20.0):
    """Clipped surrogate ``-mean min(rho * A, clip(rho, 1 - clip, 1 + clip) * A)``, ``rho = exp(logp - old_logp)``.

    ``dual_clip = c > 1`` (Ye et al. 2020) also bounds the rows with ``A < 0`` from below by
    ``c * A``, so a row whose ratio has run far above 1 stops pushing (off-policy rows, e.g.
    hindsight-relabelled ones, can have huge ratios); 0 = plain PPO.  ``|log rho|`` is capped
    at ``max_log_ratio`` only to keep ``exp`` finite (such a row's gradient is then 0).
    """
    log_ratio = jnp.clip(log_prob - jax.lax.stop_gradient(old_log_prob), -max_log_ratio, max_log_ratio)
    ratio = jnp.exp(log_ratio)
    adv = jax.lax.stop_gradient(advantage)
    surrogate = jnp.minimum(ratio * adv, jnp.clip(ratio, 1.0 - clip, 1.0 + clip) * adv)
    if dual_clip:
        surrogate = jnp.where(adv < 0, jnp.maximum(surrogate, dual_clip * adv), surrogate)
    return -masked_mean(surrogate, mask)


def value_loss(value, returns, mask=None):
    """``0.5 * mean (V - R)^2`` against fixed returns."""
    return 0.5 * masked_mean((value - jax.lax.stop_gradient(returns)) ** 2, mask)
