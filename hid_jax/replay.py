"""Replay buffers as pure ``init / add / sample`` functions over pytrees (flashbax style).

* :class:`EpisodeReplay` keeps whole episodes (for DQN, DDPG and HER): sampling picks a
  transition ``(episode, t)`` uniformly over all stored ones and, with probability ``her_prob``, relabels the goal
  to a future achieved goal of the same episode ("future" strategy, HER).
  :func:`relabel_whole_episodes` is on-policy HER (PPO): one goal per episode.
* :class:`ItemBuffer` keeps ``num_slots`` independent ring buffers of flat items,
  each insertion masked; PCHID uses one slot per k (B_1..B_K), PEHID one slot.

Both store env ``sim`` pytrees rather than observations, and rebuild the
observation for whatever goal is needed with ``env.observe``, except where the env
``stores_observations`` (goal-free observations that are costly to recompute, as on
Fetch): the episode replay then keeps each state's observation instead of its sim and
relabels by setting ``desired_goal``, so a gradient step re-observes nothing (the HID
buffer does the same: ``hid.hid_items``).  Written by hand
rather than with flashbax: the masked, per-slot insertion and the episode-level
HER sampling are a few lines here and would need wrappers around its buffers.
"""

from __future__ import annotations

from typing import Any, Dict, Tuple

import jax
import jax.numpy as jnp
from flax import struct

from envs.core import GoalEnv
from hid_jax.parallel import shard_batch
from hid_jax.rollout import Episodes, goal_free_obs


# --------------------------------------------------------------------------- episodes
@struct.dataclass
class EpisodeReplay:
    sharded_axis = 0  # over several devices the data is split along the episode axis (hid_jax.parallel)
    data: Episodes  # leading axis: capacity (episodes)
    insert: jax.Array  # next slot to write
    size: jax.Array  # filled episodes


def _stored(episodes: Episodes) -> Episodes:
    """What the replay keeps of ``episodes``: the sims are dropped where observations are stored."""
    return episodes if episodes.observation is None else episodes.replace(sim=None)


def episode_replay_init(example: Episodes, capacity: int) -> EpisodeReplay:
    """An empty buffer of ``capacity`` episodes shaped like one row of ``example`` (episodes or
    their ``jax.eval_shape``)."""
    data = jax.tree.map(lambda x: jnp.zeros((capacity,) + x.shape[1:], x.dtype), _stored(example))
    return EpisodeReplay(data=data, insert=jnp.zeros((), jnp.int32), size=jnp.zeros((), jnp.int32))


def episode_replay_add(buf: EpisodeReplay, episodes: Episodes) -> EpisodeReplay:
    capacity = buf.data.length.shape[0]
    n = episodes.length.shape[0]
    if n > capacity:
        raise ValueError(f"adding {n} episodes to a replay of capacity {capacity}")
    idx = (buf.insert + jnp.arange(n)) % capacity
    data = jax.tree.map(lambda d, x: d.at[idx].set(x), buf.data, _stored(episodes))
    return EpisodeReplay(data=data, insert=(buf.insert + n) % capacity, size=jnp.minimum(buf.size + n, capacity))


@struct.dataclass
class Transitions:
    obs: Dict[str, jax.Array]
    action: jax.Array
    reward: jax.Array
    next_obs: Dict[str, jax.Array]
    terminal: jax.Array  # 1.0 where the next state achieves the (relabelled) goal and the env terminates there
    goal: jax.Array


HER_STRATEGIES = ("future", "final")


def _check_her_strategy(strategy: str) -> None:
    if strategy not in HER_STRATEGIES:
        raise ValueError(f"HER strategy must be one of {HER_STRATEGIES}, got {strategy!r}")


def uniform_transitions(buf: EpisodeReplay, key: jax.Array, batch: int) -> Tuple[jax.Array, jax.Array]:
    """``(episode, step)`` indices of ``batch`` transitions drawn uniformly over every stored one.

    An episode is drawn in proportion to its length, as from a replay of transitions (the
    authors' DQN): drawing the episode first would favour the steps of short (successful)
    episodes on tasks that end on success.  Episodes of length 0 are never drawn; an empty
    buffer gives index 0.
    """
    capacity = buf.data.length.shape[0]
    lengths = jnp.where(jnp.arange(capacity) < buf.size, buf.data.length, 0)
    ends = jnp.cumsum(lengths)  # transitions of episodes 0..e
    u = jax.random.randint(key, (batch,), 0, jnp.maximum(ends[-1], 1))
    # the unrolled binary search: ~log2(capacity) fused steps, no loop on the GPU
    ep = jnp.minimum(jnp.searchsorted(ends, u, side="right", method="scan_unrolled"), capacity - 1)
    return ep, u - (ends[ep] - lengths[ep])


def episode_replay_sample(buf: EpisodeReplay, env: GoalEnv, key: jax.Array, batch: int, her_prob: float,
                          strategy: str = "future") -> Transitions:
    """Sample ``batch`` transitions, uniformly over every stored one (:func:`uniform_transitions`);
    with prob ``her_prob`` relabel the goal (HER).

    ``strategy="future"``: to the achieved goal of a uniformly drawn later state of
    the same episode; ``"final"``: to the episode's last achieved goal.
    """
    _check_her_strategy(strategy)
    k_tr, k_f, k_her = jax.random.split(key, 3)
    ep, t = uniform_transitions(buf, k_tr, batch)
    length = jnp.maximum(buf.data.length[ep], 1)
    # future index in [t + 1, length]
    future = t + 1 + jnp.floor(jax.random.uniform(k_f, (batch,)) * (length - t)).astype(jnp.int32)
    if strategy == "final":
        future = length
    relabel = jax.random.uniform(k_her, (batch,)) < her_prob
    achieved = buf.data.achieved
    goal = jnp.where(relabel[:, None], achieved[ep, future], buf.data.goal[ep])
    next_achieved = achieved[ep, t + 1]
    reward = env.compute_reward(next_achieved, goal)
    success = env.is_success(next_achieved, goal)
    terminal = success if env.terminate_on_success else jnp.zeros_like(success)

    def observe(step):
        if buf.data.observation is not None:  # stored, goal-free: relabel by swapping desired_goal
            return goal_free_obs(buf.data.observation[ep, step], achieved[ep, step], goal)
        return jax.vmap(env.observe)(jax.tree.map(lambda x: x[ep, step], buf.data.sim), goal)

    out = Transitions(
        obs=observe(t),
        action=buf.data.action[ep, t],
        reward=reward.astype(jnp.float32),
        next_obs=observe(t + 1),
        terminal=terminal,
        goal=goal,
    )
    return shard_batch(out, "batch_size")  # data-parallel gradient steps over several devices


def her_goal_weights(length: jax.Array, t_len: int, her_prob: float, strategy: str = "future"
                     ) -> Tuple[jax.Array, jax.Array]:
    """The expected goal mix of :func:`episode_replay_sample`'s draws from each episode.

    Returns ``(desired (N,), achieved (N, T + 1))``: how many of ``length`` transitions drawn
    from an episode have its desired goal, or its achieved goal ``j``, as their (relabelled)
    goal; each episode's weights sum to its length.  Baselines' HER fits its goal normaliser to
    such draws from every new episode; these weights are the draws' expectation (no sampling
    noise, no extra random numbers).
    """
    _check_her_strategy(strategy)
    span = length.astype(jnp.float32)[:, None]  # (N, 1)
    j = jnp.arange(t_len + 1)[None, :]
    if strategy == "future":
        # transition t (uniform in [0, L - 1]) relabels to an index uniform in [t + 1, L]:
        # index j is drawn sum_{t < j} 1 / (L - t) times per L transitions
        t = jnp.arange(t_len)[None, :]
        per_t = jnp.where(t < span, 1.0 / jnp.maximum(span - t, 1.0), 0.0)
        reach = jnp.concatenate([jnp.zeros_like(span), jnp.cumsum(per_t, axis=1)], axis=1)
        achieved = jnp.where(j <= span, reach, 0.0)
    else:
        achieved = jnp.where(j == span, span, 0.0)
    return (1.0 - her_prob) * span[:, 0], her_prob * achieved


def relabel_whole_episodes(achieved: jax.Array, goal: jax.Array, length: jax.Array, key: jax.Array,
                           her_prob: float, strategy: str = "future") -> jax.Array:
    """On-policy HER (PPO+HER): with prob ``her_prob`` an episode's one goal becomes an achieved
    goal of its own, ``m(s_j)`` with ``j`` uniform in ``[1, L]`` ("future") or ``j = L`` ("final").

    ``achieved`` (E, T + 1, G), ``goal`` (E, G), ``length`` (E,); returns the goals (E, G).
    """
    _check_her_strategy(strategy)
    e = length.shape[0]
    k_coin, k_idx = jax.random.split(key)
    length = jnp.maximum(length, 1)
    if strategy == "future":
        j = 1 + jnp.floor(jax.random.uniform(k_idx, (e,)) * length).astype(jnp.int32)  # in [1, L]
    else:
        j = length
    relabel = jax.random.uniform(k_coin, (e,)) < her_prob
    return jnp.where(relabel[:, None], achieved[jnp.arange(e), jnp.minimum(j, length)], goal)


def whole_episode_goal_weights(length: jax.Array, t_len: int, her_prob: float, strategy: str = "future"
                               ) -> Tuple[jax.Array, jax.Array]:
    """The expected goal mix of :func:`relabel_whole_episodes` over an episode's ``L`` steps,
    as :func:`her_goal_weights` gives it for :func:`episode_replay_sample`: ``(desired (N,),
    achieved (N, T + 1))``, each episode's weights summing to its length."""
    _check_her_strategy(strategy)
    span = length.astype(jnp.float32)[:, None]  # (N, 1)
    j = jnp.arange(t_len + 1)[None, :]
    if strategy == "future":  # each of the L later states is the goal of all L steps with prob p / L
        achieved = jnp.where((j >= 1) & (j <= span), 1.0, 0.0)
    else:
        achieved = jnp.where(j == span, span, 0.0)
    return (1.0 - her_prob) * span[:, 0], her_prob * achieved


# --------------------------------------------------------------------------- flat items
@struct.dataclass
class ItemBuffer:
    sharded_axis = 1  # over several devices the data is split along the item axis (hid_jax.parallel)
    data: Any  # pytree, leading axes (num_slots, capacity)
    insert: jax.Array  # (num_slots,)
    size: jax.Array  # (num_slots,)


def item_buffer_init(example_item: Any, num_slots: int, capacity: int) -> ItemBuffer:
    """Empty ``num_slots`` ring buffers of ``capacity`` items shaped like ``example_item`` (no batch
    axis; arrays or ``jax.ShapeDtypeStruct`` leaves)."""
    spec = lambda x: x if hasattr(x, "dtype") else jnp.asarray(x)  # Python scalars too
    data = jax.tree.map(lambda x: jnp.zeros((num_slots, capacity) + spec(x).shape, spec(x).dtype), example_item)
    zeros = jnp.zeros((num_slots,), jnp.int32)
    return ItemBuffer(data=data, insert=zeros, size=zeros)


def item_buffer_add(buf: ItemBuffer, items: Any, slot: jax.Array, mask: jax.Array) -> ItemBuffer:
    """Insert the rows of ``items`` where ``mask``, row i into slot ``slot[i]`` (compacted, in order).

    If one call brings more than ``capacity`` items for a slot, the last ``capacity`` are kept.
    Rows whose slot is outside ``[0, num_slots)`` are not stored (and change no other slot).
    """
    num_slots, capacity = buf.insert.shape[0], jax.tree.leaves(buf.data)[0].shape[1]
    one_hot = (slot[:, None] == jnp.arange(num_slots)[None, :]) & mask[:, None]  # (n, num_slots)
    rank = jnp.cumsum(one_hot, axis=0) - 1  # position among this call's items of the same slot
    pos_in_slot = jnp.sum(jnp.where(one_hot, rank, 0), axis=1)
    added = jnp.sum(one_hot, axis=0).astype(jnp.int32)
    slot_c = jnp.clip(slot, 0, num_slots - 1)
    keep = mask & one_hot.any(axis=1) & (pos_in_slot >= added[slot_c] - capacity)
    index = (buf.insert[slot_c] + pos_in_slot) % capacity
    row = jnp.where(keep, slot_c, num_slots)  # out of range -> dropped
    data = jax.tree.map(lambda d, x: d.at[row, index].set(x, mode="drop"), buf.data, items)
    return ItemBuffer(data=data, insert=(buf.insert + added) % capacity, size=jnp.minimum(buf.size + added, capacity))


SLOT_SAMPLING = ("items", "slots")


def item_buffer_sample(buf: ItemBuffer, key: jax.Array, batch: int, active_slots: jax.Array,
                       by: str = "items") -> Tuple[Any, jax.Array]:
    """Sample ``batch`` items of the ``active_slots`` (bool mask (num_slots,)).

    ``by="items"``: uniformly over the union of those slots (a slot in proportion to its size);
    ``by="slots"``: each non-empty active slot equally often, uniformly within it (PCHID's
    rarer long-horizon buffers B_k then weigh as much as B_1).
    Returns ``(items, valid)``; ``valid`` is all-false while those slots are empty.
    """
    if by not in SLOT_SAMPLING:
        raise ValueError(f"item_buffer_sample: by must be one of {SLOT_SAMPLING}, got {by!r}")
    k_slot, k_idx = jax.random.split(key)
    sizes = jnp.where(active_slots, buf.size, 0)
    total = jnp.sum(sizes)
    weight = jnp.log(jnp.maximum(sizes, 1).astype(jnp.float32)) if by == "items" else jnp.zeros(sizes.shape)
    logits = jnp.where(sizes > 0, weight, -jnp.inf)
    logits = jnp.where(total > 0, logits, 0.0)
    slot = jax.random.categorical(k_slot, logits, shape=(batch,))
    idx = jnp.floor(jax.random.uniform(k_idx, (batch,)) * jnp.maximum(buf.size[slot], 1)).astype(jnp.int32)
    items = jax.tree.map(lambda d: d[slot, idx], buf.data)
    valid = jnp.broadcast_to(total > 0, (batch,))
    return shard_batch((items, valid), "hid_batch_size")  # data-parallel gradient steps over several devices
