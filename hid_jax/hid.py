"""Hindsight Inverse Dynamics: k-step relabelling, the TESTs, and PCHID's growing K.

For an episode s_0 .. s_L with actions a_0 .. a_{L-1}, the k-step HID candidate at
``(t, k)`` is the pair ``(s_t, g' = m(s_{t+k})) -> a_t`` (valid when t + k <= L).
A TEST decides whether the pair really *needs* k steps (the paper's TEST(k, s_t, g')):

* ``interaction``: restore s_t, set goal g', roll the current greedy policy for up
  to k - 1 steps; keep the pair only if the goal is not reached sooner.  All
  candidates at once: batched ``env.restore`` under ``vmap``.
* ``rnd``: a fixed random target net and, per horizon k, a predictor trained on the
  stored pairs with fewer steps; a k-step pair is kept when its novelty (prediction
  error) is above a threshold times that predictor's running training loss, i.e. it
  is unlike what the shorter horizons have taught.
* ``ground_truth``: the env's true shortest distance equals k (GridWorld BFS,
  BitFlip Hamming distance).
* ``one_step``: keep k = 1 only (the plain 1-step HID baseline).

Every TEST also rejects a pair whose goal s_t already achieves (0 steps).  Beyond the paper,
for continuous actions, :func:`action_effect_test` can be required on top of any TEST: the pair
keeps only if replacing a_t by the zero action moves the end of its k steps away from g' (its
label caused the goal; on FetchSlide a gliding puck's pairs mostly did not).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Callable, ClassVar, Dict, List, Optional, Tuple, Union

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from envs.core import GoalEnv
from hid_jax import losses, replay
from hid_jax.networks import flat_features
from hid_jax.rollout import Episodes, Policy, first_success_step, goal_free_obs

TESTS = ("interaction", "rnd", "ground_truth", "one_step")


class MethodFlags:
    """Derived flags shared by the trainers' configs (fields ``rl``, ``hid``, ``combine``)."""

    # Fields that make_train uses only in arithmetic, so configs differing in them can train as
    # one program (hid_jax.sweep.vmap_configs); each trainer's config lists its own.
    VMAPPABLE: ClassVar[Tuple[str, ...]] = ()

    @property
    def uses_rl(self) -> bool:
        return self.rl != "none"

    @property
    def uses_hid(self) -> bool:
        return self.hid != "none"

    @property
    def shared_network(self) -> bool:
        """Joint training: one network trained by the RL and the HID losses."""
        return self.uses_rl and self.uses_hid and self.combine == "joint"

    def validate_method(self, bad, rl_choices, hid_choices, test_choices, combine_choices, her_needs: str) -> None:
        """The checks of the method fields every trainer config shares; ``bad(field, why)`` raises.

        ``her_needs`` completes the message when HER is asked for without RL.
        """
        for f, choices in (("rl", rl_choices), ("hid", hid_choices), ("test", test_choices),
                           ("combine", combine_choices), ("her_strategy", replay.HER_STRATEGIES)):
            if getattr(self, f) not in choices:
                bad(f, f"must be one of {choices}")
        if self.rl == "none" and self.hid == "none":
            bad("hid", "must be set when rl is 'none' (nothing would learn)")
        if not 0.0 <= self.her_prob <= 1.0:
            bad("her_prob", "must be in [0, 1]")
        if not 0.0 < self.test_fraction <= 1.0:
            bad("test_fraction", "must be in (0, 1] (the share of each k's pairs the Interaction TEST rolls)")
        if self.rl == "none" and self.her_prob > 0:
            bad("her_prob", f"needs {her_needs}")
        if self.hid_sampling not in replay.SLOT_SAMPLING:
            bad("hid_sampling", f"must be one of {replay.SLOT_SAMPLING}")
        tolerance = getattr(self, "effect_tolerance", 0.0)  # the continuous trainers' (action_effect_test)
        if not (isinstance(tolerance, (int, float)) and math.isfinite(tolerance) and tolerance >= 0):
            bad("effect_tolerance", "must be a finite number >= 0 (0 = off)")
        if tolerance > 0 and not self.uses_hid:
            bad("effect_tolerance", "filters HID pairs: it needs hid != 'none'")
        inert = getattr(self, "hid_inert_actions", "fit")  # the continuous trainers' (losses.fitted_action_dims)
        if inert not in losses.HID_INERT_ACTIONS:
            bad("hid_inert_actions", f"must be one of {losses.HID_INERT_ACTIONS}")
        if inert != "fit" and not self.uses_hid:
            bad("hid_inert_actions", "shapes the HID loss: it needs hid != 'none'")

    def checked_action_space(self, env: GoalEnv, space_type: type, trainer: str):
        """Validate the config against ``env`` for ``make_train`` of ``trainer``; the action space.

        Raises ValueError for an action space that is not a ``space_type`` or a ground-truth
        TEST on an env without ``steps_to`` (the true distances it needs).  A config with traced
        fields is not validated again: ``sweep.vmap_configs`` validated each of its rows.
        """
        if not any(isinstance(getattr(self, f), jax.core.Tracer) for f in self.VMAPPABLE):
            self.validate()
        space = env.spec.action_space
        if not isinstance(space, space_type):
            raise ValueError(f"make_train ({trainer}) needs a {space_type.__name__} action space, "
                             f"{env.name} has {space}")
        if self.test == "ground_truth" and self.uses_hid and not hasattr(env, "steps_to"):
            raise ValueError(f"test='ground_truth' needs env.steps_to, which {env.name} lacks")
        return space


@struct.dataclass
class Candidates:
    """All (episode, t, k) HID pairs of a batch of episodes, flattened to N = E*T*K rows."""

    sim: Any  # (N, ...) s_t
    goal: jax.Array  # (N, G) g' = m(s_{t+k})
    action: jax.Array  # (N, ...) a_t: (N,) integers or (N, A) continuous actions
    k: jax.Array  # (N,) int32 horizon, 1..k_max
    valid: jax.Array  # (N,) bool: t + k <= L and k is in the active set
    trivial: jax.Array  # (N,) bool: s_t already achieves g'
    achieved: Optional[jax.Array] = None  # (N, G) m(s_t)
    observation: Optional[jax.Array] = None  # (N, ...) s_t's stored observation (env.stores_observations)

    @property
    def usable(self) -> jax.Array:
        """(N,) bool: the pairs a TEST judges and the buffer may keep (valid, and g' not already achieved at s_t)."""
        return self.valid & ~self.trivial


def make_candidates(env: GoalEnv, episodes: Episodes, k_max: int, k_active: jax.Array) -> Candidates:
    """Every k-step pair for k = 1..k_max; ``valid`` also requires ``k <= k_active``."""
    e, t_len = episodes.action.shape[:2]
    t = jnp.arange(t_len)[None, :, None]
    k = jnp.arange(1, k_max + 1)[None, None, :]
    future = jnp.minimum(t + k, t_len)  # (1, T, K)
    ep = jnp.arange(e)[:, None, None]
    goal = episodes.achieved[ep, future]  # (E, T, K, G)
    valid = (t + k <= episodes.length[:, None, None]) & (k <= k_active)
    shape = (e, t_len, k_max)
    at_t = lambda x: jnp.broadcast_to(x[:, :t_len, None], shape + x.shape[2:])  # s_t for every k
    sim = jax.tree.map(at_t, episodes.sim)
    action = jnp.broadcast_to(episodes.action[:, :, None], shape + episodes.action.shape[2:])
    achieved_t = at_t(episodes.achieved)
    trivial = env.is_success(achieved_t, goal) > 0
    flat = lambda x: x.reshape((-1,) + x.shape[3:])
    observation = None if episodes.observation is None else flat(at_t(episodes.observation))
    return Candidates(
        sim=jax.tree.map(flat, sim),
        goal=flat(goal),
        action=flat(action),
        k=flat(jnp.broadcast_to(k, shape)).astype(jnp.int32),
        valid=flat(jnp.broadcast_to(valid, shape)),
        trivial=flat(trivial),
        achieved=flat(achieved_t),
        observation=observation,
    )


def hid_items(cands: Candidates) -> Dict[str, Any]:
    """What the HID buffer keeps of each candidate: g', a_t, k and s_t, as its stored observation
    (and m(s_t)) where the env ``stores_observations``, else as its sim.  Storing the observation
    spares every HID gradient step the env's observation (forward kinematics on Fetch)."""
    if cands.observation is None:
        state = {"sim": cands.sim}
    else:
        state = {"observation": cands.observation, "achieved": cands.achieved}
    return {**state, "goal": cands.goal, "action": cands.action, "k": cands.k}


def item_obs(env: GoalEnv, items: Dict[str, Any]) -> Dict[str, jax.Array]:
    """Observations of a batch of :func:`hid_items` rows, s_t relabelled to g' (the HID network input)."""
    if "observation" in items:
        return goal_free_obs(items["observation"], items["achieved"], items["goal"])
    return jax.vmap(env.observe)(items["sim"], items["goal"])


def hid_item_shapes(env: GoalEnv, example: Episodes) -> Dict[str, jax.ShapeDtypeStruct]:
    """The shapes of one :func:`hid_items` row (no batch axis), from episodes or their shapes, for
    ``replay.item_buffer_init``; nothing is computed."""
    items = jax.eval_shape(lambda e: hid_items(make_candidates(env, e, 1, 1)), example)
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape[1:], x.dtype), items)


def candidate_obs(env: GoalEnv, cands: Candidates) -> Dict[str, jax.Array]:
    """Observations of s_t relabelled to g' (the HID network input)."""
    return item_obs(env, hid_items(cands))


# --------------------------------------------------------------------------- TESTs
def _test_budget(rows: int, fraction: float) -> int:
    if not 0.0 < fraction <= 1.0:
        raise ValueError(f"Interaction TEST: fraction must be in (0, 1], got {fraction!r}")
    return max(1, min(rows, math.ceil(fraction * rows)))


def _first_in_random_order(key: jax.Array, mask: jax.Array, budget: int) -> jax.Array:
    """Indices (last axis) of ``budget`` rows per row of ``mask``: its True entries first, at random among them."""
    _, pick = jax.lax.top_k(mask + 0.5 * jax.random.uniform(key, mask.shape), budget)
    return pick


def interaction_test(env: GoalEnv, greedy: Policy, params: Any, key: jax.Array, cands: Candidates, k_max: int,
                     fraction: float = 1.0) -> jax.Array:
    """Keep (s_t, g') as k-step if the greedy policy from s_t does not reach g' in < k steps.

    ``cands`` in :func:`make_candidates`' layout (k varies fastest).  A 1-step pair needs no
    rollout (it passes unless trivial).  The k >= 2 pairs of every horizon roll together in
    one rollout of k_max - 1 steps: a pair's answer depends only on its first k - 1 steps
    (the first success step is monotone), and one traced env rollout, whatever k_max, keeps
    compile time down (on Fetch each traced MJX rollout is about a minute of GPU compile).

    ``fraction`` < 1 rolls at most ``ceil(fraction * E * T)`` pairs per horizon: those that
    can pass (valid and not trivial) first, at random among them, so the answer is exact
    while they fit; beyond that the untested pairs are rejected
    (:func:`untested_pairs` counts them).  On Fetch most pairs are trivial (the object did
    not move), so a small fraction cuts the TEST's env steps several fold.
    """
    n = cands.k.shape[0]
    if n % k_max:
        raise ValueError(f"interaction_test: {n} candidates do not split into rows of k_max={k_max} "
                         "(pass make_candidates' output)")
    rows = n // k_max
    budget = _test_budget(rows, fraction)
    by_k = lambda x: x.reshape((rows, k_max) + x.shape[1:])
    one_step = ~by_k(cands.trivial)[:, :1]  # (rows, 1)
    if k_max == 1:
        return one_step.reshape(n)
    need = by_k(cands.usable)[:, 1:].T  # (K-1, rows)
    k_pick, k_roll = jax.random.split(key)
    if budget == rows:
        pick = jnp.broadcast_to(jnp.arange(rows), need.shape)
    else:  # the pairs that can pass first, in random order
        pick = _first_in_random_order(k_pick, need, budget)  # (K-1, budget)
    column = jnp.arange(1, k_max)[:, None]  # column j holds k = j + 1
    gather = lambda x: by_k(x)[pick, column].reshape((-1,) + x.shape[1:])
    states = jax.vmap(env.restore)(jax.tree.map(gather, cands.sim), gather(cands.goal))
    first = first_success_step(env, greedy, params, k_roll, states, k_max - 1)  # k_max when never reached
    ok = (first >= jnp.broadcast_to(column + 1, pick.shape).reshape(-1)).reshape(pick.shape)
    longer = jnp.zeros(need.shape, bool).at[jnp.broadcast_to(column - 1, pick.shape), pick].set(ok)
    return jnp.concatenate([one_step, longer.T], axis=1).reshape(n)


def untested_pairs(cands: Candidates, k_max: int, fraction: float) -> jax.Array:
    """How many pairs that could pass the Interaction TEST it left untested (over its budget)."""
    rows = cands.k.shape[0] // k_max
    need = cands.usable.reshape(rows, k_max)[:, 1:]
    return jnp.sum(jnp.maximum(jnp.sum(need, axis=0) - _test_budget(rows, fraction), 0)).astype(jnp.float32)


def action_effect_test(env: GoalEnv, key: jax.Array, cands: Candidates, episodes: Episodes, k_max: int,
                       tolerance: float, fraction: float = 1.0, among: Optional[jax.Array] = None) -> jax.Array:
    """Keep a pair only if its label a_t made a difference to its goal: from a restored s_t, the
    zero action instead of a_t, then a_{t+1..t+k-1} as taken, must end at least ``tolerance``
    (goal-space distance) from g' = m(s_{t+k}).

    Beyond the paper, for continuous actions (zero = no command).  A TEST says whether g' needs
    k steps, not whether a_t brought it: on FetchSlide the puck glides on after a strike whatever
    the arm does, and most non-trivial pairs' labels are exploration noise
    (``benchmarks/fetch_pair_probe.py``).  ``cands`` in :func:`make_candidates`' layout for
    ``episodes``.  ``among``: the pairs to test (default: the valid, non-trivial ones; a TEST's
    accepted ones to spend no rollout on pairs it rejected); each is rolled while ``ceil(fraction *
    E * T) * k_max`` of them fit, at random among them beyond; the unrolled ones are rejected.  One
    traced rollout of ``k_max`` steps (a pair's end is its step k)."""
    e, t_len = episodes.action.shape[:2]
    n = cands.k.shape[0]
    if n != e * t_len * k_max:
        raise ValueError(f"action_effect_test: {n} candidates are not the {e} x {t_len} x {k_max} of make_candidates")
    if tolerance <= 0:
        raise ValueError(f"action_effect_test: tolerance must be > 0, got {tolerance!r}")
    if jnp.issubdtype(episodes.action.dtype, jnp.integer):
        raise ValueError("action_effect_test: needs continuous actions (zero = no command), got integer actions")
    usable = cands.usable if among is None else among
    budget = min(n, _test_budget(e * t_len, fraction) * k_max)
    if budget == n:
        pick = jnp.arange(n)
    else:
        pick = _first_in_random_order(key, usable, budget)
    episode, t = pick // (t_len * k_max), (pick // k_max) % t_len
    states = jax.vmap(env.restore)(jax.tree.map(lambda x: x[pick], cands.sim), cands.goal[pick])
    step_t = jnp.minimum(t[:, None] + jnp.arange(k_max)[None], t_len - 1)  # (B, k_max): a_t .. a_{t+k_max-1}
    actions = episodes.action[episode[:, None], step_t].at[:, 0].set(0.0)

    def step(state, action):
        state = jax.vmap(env.step)(state, action)
        return state, state.obs["achieved_goal"]

    _, achieved = jax.lax.scan(step, states, jnp.swapaxes(actions, 0, 1))  # (k_max, B, G)
    end = achieved[cands.k[pick] - 1, jnp.arange(pick.shape[0])]
    moved = jnp.linalg.norm(end - cands.goal[pick], axis=-1) >= tolerance
    return jnp.zeros(n, bool).at[pick].set(usable[pick] & moved)


def ground_truth_test(env: GoalEnv, cands: Candidates) -> jax.Array:
    """Keep (s_t, g') as k-step if the true shortest distance is exactly k."""
    return jax.vmap(env.steps_to)(cands.sim, cands.goal) == cands.k


def one_step_test(cands: Candidates) -> jax.Array:
    return cands.k == 1


# ---- RND TEST
# What the RND nets see of a pair (s_t, g').  "goal_offset", g' - m(s_t) (what is left to achieve), is
# the default: on GridWorld's fresh maps the whole observation left true k-step pairs and shorter ones
# equally novel (ROC AUC 0.49-0.53 for k = 2..5), the offset separated them (AUC 0.95-1.00 with a
# predictor per horizon; benchmarks/rnd_probe.py, experiments/README.md "The RND TEST").
# "observation": the policy's input.
RND_INPUTS = ("goal_offset", "observation")
RND_SCALE_DECAY = 0.99  # running mean of each predictor's training loss: ~100 gradient steps


def rnd_features(obs: Dict[str, jax.Array], rnd_input: str = "goal_offset") -> jax.Array:
    """The RND nets' input rows for observations of pairs (s_t relabelled to g'), as float32."""
    b = obs["desired_goal"].shape[0]
    f = lambda x: x.reshape(b, -1).astype(jnp.float32)
    if rnd_input == "goal_offset":
        return f(obs["desired_goal"]) - f(obs["achieved_goal"])
    if rnd_input == "observation":
        return jnp.concatenate([flat_features(obs)] + ([f(obs["position"])] if "position" in obs else []), axis=-1)
    raise ValueError(f"rnd_features: unknown rnd_input {rnd_input!r}, expected one of {RND_INPUTS}")


@struct.dataclass
class RNDNets:
    """The RND TEST's nets: a fixed random target embedding and ``k_max - 1`` predictors stacked on
    axis 0.  Predictor j - 2 judges the horizon-j pairs and is trained on the stored pairs with k < j:
    the paper's "after training N_B with 1, 2, ..., k - 1 step pairs, k-step pairs lead to larger
    output differences".  ``loss_mean / loss_weight`` is each predictor's running mean training loss
    (a bias-corrected moving average, weight 0 until it has trained): the scale that novelty is
    measured against, so that a threshold does not depend on the embedding's scale."""

    target: Any
    predictors: Any
    opt: Any
    loss_mean: jax.Array  # (k_max - 1,)
    loss_weight: jax.Array  # (k_max - 1,)


def rnd_init(embed: Any, tx: optax.GradientTransformation, key: jax.Array, example_x: jax.Array,
             k_max: int) -> RNDNets:
    """Fresh RND nets for horizons 2..``k_max`` (``embed``: a flax module, e.g. ``networks.Embedding``)."""
    if k_max < 2:
        raise ValueError(f"rnd_init: the RND TEST judges k >= 2 pairs, so k_max must be >= 2, got {k_max}")
    init = embed.init
    k_target, k_pred = jax.random.split(key)
    predictors = jax.vmap(lambda k: init(k, example_x))(jax.random.split(k_pred, k_max - 1))
    zeros = jnp.zeros((k_max - 1,), jnp.float32)
    return RNDNets(target=init(k_target, example_x), predictors=predictors, opt=tx.init(predictors),
                   loss_mean=zeros, loss_weight=zeros)


def rnd_novelty(embed_apply: Callable, target_params: Any, predictor_params: Any, x: jax.Array) -> jax.Array:
    """Per-row RND novelty: mean squared error between predictor and fixed target embeddings."""
    target = jax.lax.stop_gradient(embed_apply(target_params, x))
    return jnp.mean((embed_apply(predictor_params, x) - target) ** 2, axis=-1)


def rnd_novelty_per_predictor(embed_apply: Callable, target_params: Any, predictors: Any, x: jax.Array) -> jax.Array:
    """(J, N) novelty of every row under each of the J stacked predictors (the target embeds once)."""
    return jax.vmap(lambda p: rnd_novelty(embed_apply, target_params, p, x))(predictors)


def rnd_relative_novelty(embed_apply: Callable, nets: RNDNets, x: jax.Array, k: jax.Array) -> jax.Array:
    """Each row's novelty under its horizon's predictor, over that predictor's running training loss
    (0 for k = 1 rows and for a predictor that has not trained yet: nothing is novel to it)."""
    per_predictor = rnd_novelty_per_predictor(embed_apply, nets.target, nets.predictors, x)
    j = jnp.clip(k - 2, 0, per_predictor.shape[0] - 1)
    novelty = jnp.take_along_axis(per_predictor, j[None], axis=0)[0]
    trained = nets.loss_weight[j] > 0
    scale = nets.loss_mean[j] / jnp.maximum(nets.loss_weight[j], 1e-12)  # bias-corrected running loss
    return jnp.where(trained & (k >= 2), novelty / jnp.maximum(scale, 1e-12), 0.0)


def rnd_train_step(embed_apply: Callable, tx: optax.GradientTransformation, nets: RNDNets, x: jax.Array, k: jax.Array,
                   valid: jax.Array) -> Tuple[RNDNets, jax.Array]:
    """One optimiser step of every predictor on the batch rows it learns from (predictor j - 2:
    valid rows with k < j), and its running loss; returns the mean loss over predictors with rows."""
    horizons = jnp.arange(2, nets.loss_mean.shape[0] + 2)
    rows = valid[None, :] & (k[None, :] < horizons[:, None])  # (J, N)
    has_rows = rows.any(axis=1)

    def loss_fn(predictors):
        per = rnd_novelty_per_predictor(embed_apply, nets.target, predictors, x)
        per_predictor = jnp.sum(jnp.where(rows, per, 0.0), 1) / jnp.maximum(jnp.sum(rows, 1), 1)
        return jnp.sum(per_predictor), per_predictor  # independent predictors: the sum's gradients are theirs

    (_, losses_j), grads = jax.value_and_grad(loss_fn, has_aux=True)(nets.predictors)
    updates, opt = tx.update(grads, nets.opt, nets.predictors)
    # A predictor without rows stays put (Adam's momentum would otherwise still move it).
    updates = jax.tree.map(lambda u: jnp.where(has_rows.reshape((-1,) + (1,) * (u.ndim - 1)), u, 0.0), updates)
    d = RND_SCALE_DECAY
    nets = nets.replace(
        predictors=optax.apply_updates(nets.predictors, updates), opt=opt,
        loss_mean=jnp.where(has_rows, d * nets.loss_mean + (1 - d) * losses_j, nets.loss_mean),
        loss_weight=jnp.where(has_rows, d * nets.loss_weight + (1 - d), nets.loss_weight))
    return nets, jnp.sum(losses_j * has_rows) / jnp.maximum(jnp.sum(has_rows), 1)


def rnd_test(relative_novelty: jax.Array, cands: Candidates, threshold: float) -> jax.Array:
    """k = 1 pairs are kept; a k >= 2 pair is kept when its novelty exceeds ``threshold`` times its
    predictor's running training loss (:func:`rnd_relative_novelty`)."""
    return (cands.k == 1) | (relative_novelty > threshold)


# Each TEST quality ratio as (numerator, denominator) of test_quality's counts.  Only counts are
# kept per batch: a batch that judged no pair has no ratio, so ratios are formed after pooling
# the counts over batches (iterations, seeds, windows): pooled_test_quality.
TEST_QUALITY_COUNTS = {"test_accuracy": ("test_correct", "test_considered"),
                       "test_recall": ("test_hits", "test_positives")}


def test_quality(accepted: jax.Array, truth: jax.Array, considered: jax.Array) -> Dict[str, jax.Array]:
    """A TEST's counts against ground truth over the ``considered`` rows: pairs judged, judged
    right, truly k-step, truly k-step and accepted (ratios: :func:`pooled_test_quality`)."""
    f = lambda x: jnp.sum(x).astype(jnp.float32)
    return {
        "test_considered": f(considered),
        "test_correct": f((accepted == truth) & considered),
        "test_positives": f(truth & considered),
        "test_hits": f(accepted & truth & considered),
    }


# Every per-batch (numerator, denominator) pair that is pooled before dividing: the TEST's quality
# and the HID loss of fresh pairs (:func:`relabel_test_store`'s ``fresh_error``).
POOLED_RATIOS = {**TEST_QUALITY_COUNTS, "hid_loss_fresh": ("hid_fresh_error", "hid_fresh_pairs")}


def pooled_ratios(sums: Dict[str, Any], table: Dict[str, Tuple[str, str]] = POOLED_RATIOS
                  ) -> Dict[str, Optional[float]]:
    """Each ratio of ``table`` whose two sums are in ``sums``, both summed over every batch given
    (any array shape) before dividing; None where the denominator is 0."""
    out: Dict[str, Optional[float]] = {}
    for name, (num, den) in table.items():
        if num in sums and den in sums:
            total = float(np.sum(sums[den]))
            out[name] = float(np.sum(sums[num])) / total if total > 0 else None
    return out


# The pooled ratios whose two sums carry a last axis of one entry per k (1..k_max).
PER_K_RATIOS = {"hid_loss_fresh": POOLED_RATIOS["hid_loss_fresh"]}


def sum_per_k(values: Any) -> np.ndarray:
    """A per-k sum (last axis k) summed over every other axis (batches, seeds), in float64."""
    values = np.asarray(values, np.float64)
    return values.reshape(-1, values.shape[-1]).sum(axis=0)


def pooled_ratios_per_k(sums: Dict[str, Any], table: Dict[str, Tuple[str, str]] = PER_K_RATIOS
                        ) -> Dict[str, List[Optional[float]]]:
    """Each ratio of ``table`` per k: its two sums, whose last axis is k, summed over every other
    axis (batches, seeds) before dividing (:func:`sum_per_k`); None for a k with no pair."""
    out: Dict[str, List[Optional[float]]] = {}
    for name, (num, den) in table.items():
        if num in sums and den in sums:
            out[name] = [float(a / b) if b > 0 else None for a, b in zip(sum_per_k(sums[num]), sum_per_k(sums[den]))]
    return out


def pooled_test_quality(counts: Dict[str, Any]) -> Dict[str, Optional[float]]:
    """Accuracy and recall from :func:`test_quality`'s counts summed over every batch given
    (any array shape); None where no pair was judged (or none was truly k-step)."""
    return pooled_ratios(counts, TEST_QUALITY_COUNTS)


def store_accepted(env: GoalEnv, buffer: replay.ItemBuffer, cands: Candidates, passed: jax.Array, k_max: int,
                   slot_per_k: bool, tested_fraction: Optional[float] = None
                   ) -> Tuple[replay.ItemBuffer, Dict[str, jax.Array]]:
    """Add the usable candidates that ``passed`` the TEST to the HID buffer; report TEST metrics.

    ``slot_per_k``: PCHID's B_1..B_K (slot k - 1); otherwise PEHID's one merged slot.
    Where the env knows true distances (``steps_to``), the TEST's counts against ground truth
    over the k >= 2 candidates are reported too (:func:`test_quality`; ratios only once pooled:
    :func:`pooled_test_quality`).  ``tested_fraction``: the
    Interaction TEST's ``fraction``, to report the pairs it left untested (``test_untested``).
    """
    usable = cands.usable
    accepted = usable & passed
    metrics = {}
    if hasattr(env, "steps_to"):
        truth = ground_truth_test(env, cands)
        metrics.update(test_quality(passed, truth, usable & (cands.k >= 2)))
    per_k = jnp.sum(accepted[:, None] & (cands.k[:, None] == jnp.arange(1, k_max + 1)[None]), axis=0)
    metrics["accepted_per_k"] = per_k.astype(jnp.float32)
    if tested_fraction is not None:
        metrics["test_untested"] = untested_pairs(cands, k_max, tested_fraction)
    items = hid_items(cands)
    slot = cands.k - 1 if slot_per_k else jnp.zeros_like(cands.k)
    return replay.item_buffer_add(buffer, items, slot, accepted), metrics


def relabel_test_store(env: GoalEnv, buffer: replay.ItemBuffer, episodes: Episodes, k_active: jax.Array,
                       key: jax.Array, *, test: str, k_max: int, slot_per_k: bool,
                       greedy: Optional[Policy] = None, params: Any = None, test_fraction: float = 1.0,
                       novelty: Optional[Callable[[Dict[str, jax.Array], jax.Array], jax.Array]] = None,
                       rnd_threshold: float = 0.0, effect_tolerance: float = 0.0,
                       fresh_error: Optional[Callable[[Dict[str, jax.Array], jax.Array], jax.Array]] = None
                       ) -> Tuple[replay.ItemBuffer, Dict[str, jax.Array]]:
    """One iteration's HID data, as every trainer makes it: the k-step candidates of ``episodes``
    (k <= ``k_active``), ``test`` on them, the accepted ones into ``buffer`` (:func:`store_accepted`).

    ``greedy`` / ``params``: the policy the Interaction TEST rolls; ``novelty(obs, k)``: the RND TEST's
    per-row relative novelty of candidate observations (:func:`rnd_relative_novelty` with its nets bound).
    ``effect_tolerance`` > 0 also requires :func:`action_effect_test` (continuous actions; the
    pairs it removes from those the TEST passed are reported as ``effect_rejected``).
    ``fresh_error(obs, action)``: the HID net's per-row loss on candidate observations (s_t relabelled
    to g') and their actions; its sum over the accepted pairs of each k (a ``(k_max,)`` vector),
    before any gradient step has seen them, is reported as ``hid_fresh_error`` beside their counts
    ``hid_fresh_pairs`` (pooled: ``hid_loss_fresh`` over all k, :func:`pooled_ratios`, and per k,
    :func:`pooled_ratios_per_k`).  Next to the training HID loss, drawn from pairs trained on
    before, it shows whether the net generalises to new pairs or memorises its buffer (a training
    loss far below it; the fresh pairs come from the current behaviour only).  Per k, because the
    Interaction TEST keeps a k >= 2 pair only where the policy it rolls fails, so under joint
    training those fresh pairs are chosen as ones the net gets wrong; k = 1 pairs are not chosen so.
    """
    cands = make_candidates(env, episodes, k_max, k_active)
    if test == "interaction":
        if greedy is None:
            raise ValueError("relabel_test_store: test='interaction' needs the greedy policy to roll")
        passed = interaction_test(env, greedy, params, key, cands, k_max, test_fraction)
    elif test == "rnd":
        if novelty is None:
            raise ValueError("relabel_test_store: test='rnd' needs novelty (the RND nets)")
        passed = rnd_test(novelty(candidate_obs(env, cands), cands.k), cands, rnd_threshold)
    elif test == "ground_truth":
        passed = ground_truth_test(env, cands)
    elif test == "one_step":
        passed = one_step_test(cands)
    else:
        raise ValueError(f"relabel_test_store: unknown test {test!r}, expected one of {TESTS}")
    extra = {}  # the effect filter's and the fresh pairs' figures
    if effect_tolerance > 0:
        # a key of its own, folded in so that the TEST's draws stay those of a run without it
        among = cands.usable & passed
        effect = action_effect_test(env, jax.random.fold_in(key, 1), cands, episodes, k_max, effect_tolerance,
                                    test_fraction, among=among)
        extra["effect_rejected"] = jnp.sum(among & ~effect).astype(jnp.float32)
        passed = effect
    if fresh_error is not None:
        accepted = cands.usable & passed  # what store_accepted keeps
        error = fresh_error(candidate_obs(env, cands), cands.action)
        per_k = accepted[:, None] & (cands.k[:, None] == jnp.arange(1, k_max + 1)[None])  # (pairs, k_max)
        extra["hid_fresh_error"] = jnp.sum(jnp.where(per_k, error[:, None], 0.0), axis=0)
        extra["hid_fresh_pairs"] = jnp.sum(per_k, axis=0).astype(jnp.float32)
    buffer, metrics = store_accepted(env, buffer, cands, passed, k_max, slot_per_k,
                                     tested_fraction=test_fraction if test == "interaction" else None)
    return buffer, {**metrics, **extra}


# --------------------------------------------------------------------------- PCHID's K
# Algorithm 1's rule as the paper gives it: K grows once two windows of 100 HID losses differ by < 0.03.
K_GROWTH_WINDOW = 100
K_GROWTH_THRESHOLD = 0.03


@struct.dataclass
class KSchedule:
    """Algorithm 1's growing K: add max(K) + 1 when the HID loss has converged.

    ``losses`` is a ring of the last ``2 * window`` HID losses; convergence is
    |mean(loss[-2w:-w]) - mean(loss[-w:])| < threshold (the paper: w = 100, 0.03),
    checked once ``2 * window`` losses have been seen since K last grew.
    """

    k: jax.Array  # current K (int32)
    losses: jax.Array  # (2 * window,)
    count: jax.Array  # losses recorded since K last grew


def k_schedule_init(k_start: int, window: int) -> KSchedule:
    return KSchedule(k=jnp.asarray(k_start, jnp.int32), losses=jnp.zeros((2 * window,)), count=jnp.zeros((), jnp.int32))


def k_schedule_update(sched: KSchedule, loss: jax.Array, k_max: int, threshold: float,
                      valid: Union[jax.Array, bool] = True) -> KSchedule:
    """Record one HID loss and grow K (up to ``k_max``) if the loss has flattened.

    Where ``valid`` is false (the loss came from an empty buffer's padding, not real
    pairs) the schedule is returned unchanged: only real losses count towards convergence.
    """
    if valid is not True:
        new = k_schedule_update(sched, loss, k_max, threshold)
        return jax.tree.map(lambda n, o: jnp.where(valid, n, o), new, sched)
    n = sched.losses.shape[0]
    window = n // 2
    pos = sched.count % n
    losses = sched.losses.at[pos].set(loss)
    count = sched.count + 1
    # Oldest-to-newest view of the ring.
    order = (count + jnp.arange(n)) % n
    ordered = losses[order]
    older, newer = jnp.mean(ordered[:window]), jnp.mean(ordered[window:])
    grow = (count >= n) & (jnp.abs(older - newer) < threshold) & (sched.k < k_max)
    return KSchedule(
        k=sched.k + grow.astype(jnp.int32),
        losses=losses,
        count=jnp.where(grow, 0, count),
    )
