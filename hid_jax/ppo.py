"""One jitted training loop for PPO, PPO+HER and their combinations with PCHID / PEHID.

    config = PPOConfig(rl="ppo", her_prob=0.8, hid="pchid", k_max=5, combine="joint")
    trainer = make_train(env, config)
    runner, metrics = run(trainer, seed_keys)       # hid_jax.discrete.run: seeds vmapped

A method is a config, as in :mod:`hid_jax.continuous`: ``rl`` in {"ppo", "none"},
``her_prob`` (0.8 = PPO+HER), ``hid`` in {"none", "pchid", "pehid"} with ``test`` and
``k_max``, and when both are on ``combine``:

* ``"joint"``: one shared policy network; its output is both the PPO Gaussian's mean
  and the HID prediction.  After every PPO minibatch step comes one HID MSE step on
  the same network (its own Adam, learning rate ``hid_lr * hid_weight``: Adam does
  not see a loss scale, so the weight scales the step);
* ``"average"``: a separate HID network (one HID step after every PPO minibatch step);
  the Gaussian's mean is ``(1 - hid_weight) * ppo_mean + hid_weight * hid``.  PPO's
  ratio is taken for that acting policy, with the HID output of the batch held fixed.

With ``rl="none"`` the HID network acts alone, exploring with a Gaussian of std
``exp(init_log_std)`` (PPO's initial policy noise), and takes as many HID steps
per iteration as PPO would take minibatch steps (PCHID alone under PPO's budget).
The paper's FetchReach methods (Fig. 4) are: PPO; "PPO r10" (``success_reward=10``:
PPO sees 10 instead of 0 at a successful step; the reported returns stay the env's);
PPO+HER ("HER", ``her_prob=0.8``); PCHID (``rl="none"``); PCHID+PPO; PCHID+HER.

One iteration is

    collect num_envs whole episodes (stochastic policy) -> update the observation/goal
    normaliser -> relabel (all k-step HID pairs) -> TEST -> HID buffer ->
    HER-relabel whole episodes of the on-policy batch -> values, old log-probs, GAE ->
    ``epochs`` x (shuffled minibatches: PPO step [+ one HID step])

inside ``lax.scan``, in three parts (rollout | relabel + TEST | gradient steps) that
``training.run(compile_apart=True)`` compiles as separate programs; ``chunk`` runs
``eval_every`` iterations and evaluates the mean action on a fixed set of
``eval_episodes`` freshly sampled episodes (success = ``is_success`` at the last step),
like :mod:`hid_jax.continuous`.  Configs that differ only in ``PPOConfig.VMAPPABLE``
fields (PPO, PPO+HER, PPO r10) train as one program (:mod:`hid_jax.sweep`).

Policy.  Gaussian in the unit-scaled action box with a state-independent, learned
log-std (with ``final_log_std`` set, the log-std is not learned but scheduled: it moves
linearly from ``init_log_std`` to ``final_log_std`` over the run, for PPO as for
``rl="none"``, and PPO's ratio and entropy use the scheduled value); the mean is a
linear head on a ``hidden`` tanh MLP with layer norm (the authors' FetchReach net: 64-64).
Sampled actions are *not* squashed: the env clips them to the Box (as gymnasium-robotics
does), so the log-prob is the plain Gaussian's
(no tanh Jacobian), and HID learns the *executed* action: its MSE targets are the
stored samples clipped to the Box.  Evaluation and the Interaction TEST act with the
clipped mean.  The critic is a separate network of the same shape with its own Adam
(so no value-loss coefficient is needed); both clip gradients to ``max_grad_norm``.

GAE.  Fetch and PointReach episodes never terminate; they end by the time limit, so
the last transition bootstraps from ``V(s_T)`` (:func:`hid_jax.losses.gae`: ``done``
stops the recursion, only ``terminal`` stops the bootstrap).  Envs that terminate on
success get ``terminal`` where the (relabelled) goal is reached.

PPO+HER.  With probability ``her_prob`` a *whole episode* of the on-policy batch is
relabelled to one goal: ``"future"`` the achieved goal ``m(s_j)`` of a uniformly drawn
state ``j in [1, L]``, ``"final"`` ``m(s_L)``.  Its rewards (and terminals) are
recomputed with ``env.compute_reward`` / ``env.is_success`` for that goal, and values,
old log-probs and GAE are computed *after* relabelling, under the new goal, at the
current parameters.  Why: GAE chains rewards and values along a trajectory, which is
only meaningful for one goal per trajectory (per-transition goals as in off-policy HER
would mix returns of different tasks); and recomputing ``log pi_old(a | s, g')`` makes
the PPO ratio start at 1, so the clipped surrogate acts as a trust region around the
current policy for the relabelled task instead of an importance weight
``pi(a | s, g') / pi(a | s, g)`` that would be huge or tiny (and then clipped to no
gradient).  The relabelled data are off-policy in the goal; the clipping bounds how
far one batch moves the policy, which is what makes the authors' "relabelled into the
on-policy batch" work in practice.  Relabelled episodes replace real ones, so the
batch shape is static.  Plain PPO clipping leaves the ``A < 0`` side unbounded, and with a
shrinking std relabelled rows reach huge ratios: on PointReach PPO+HER learned, then
collapsed (KL ~1e6).  ``dual_clip=3`` (off by default: the authors' PPO) bounds that side
and kept it learning; it is the tested PPO+HER setting.

Minibatches.  A batch has ``N = num_envs * episode_length`` transitions; a minibatch
has ``min(minibatch_size, N)`` rows and an epoch takes ``N // that`` of them from a
fresh permutation (a remainder differs per epoch).  The defaults (5 episodes of 50
steps on FetchReach = 250 steps, one minibatch, 10 epochs) are the authors' 256 steps
per update with minibatch 256.  The clip range decays linearly from ``clip_eps`` to
``clip_eps / num_iterations`` over training (``clip_decay``).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, ClassVar, Dict, Optional, Sequence, Tuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct

from envs.core import Box, GoalEnv
from hid_jax import hid as hidlib
from hid_jax import losses, replay
from hid_jax.continuous import (COMBINE_CHOICES, HID_CHOICES, TEST_CHOICES, Normalizer, episode_normalizer_update,
                                normalize, normalizer_init)
from hid_jax.training import Trainer, chunked_trainer, run  # noqa: F401  (run: same semantics, seeds vmapped)
from hid_jax.hid import MethodFlags
from hid_jax.rollout import collect_episodes, rollout_from

RL_CHOICES = ("ppo", "none")


@dataclasses.dataclass(frozen=True)
class PPOConfig(MethodFlags):
    # --- method
    rl: str = "ppo"
    her_prob: float = 0.0  # 0.8 = PPO+HER: fraction of the batch's episodes relabelled
    her_strategy: str = "future"  # or "final"
    hid: str = "none"
    test: str = "interaction"
    test_fraction: float = 1.0  # Interaction TEST: share of each k's pairs rolled (hid.interaction_test)
    effect_tolerance: float = 0.0  # > 0: keep a pair only if a_t moved its end >= this (hid.action_effect_test)
    hid_inert_actions: str = "fit"  # "skip": the HID loss leaves out the dims the env marks inert (Box.inert)
    k_max: int = 1
    combine: str = "joint"
    hid_weight: float = 1.0  # joint: scales the HID step; average: weight w of the HID action
    # --- data
    num_envs: int = 5  # whole episodes per iteration (5 x 50 = 250 ~ the authors' 256 steps on FetchReach)
    num_iterations: int = 200
    eval_every: int = 10  # iterations per chunk; an evaluation ends every chunk
    eval_episodes: int = 128
    # --- PPO (the authors' FetchReach settings)
    gamma: float = 0.995
    gae_lambda: float = 0.97
    lr: float = 3e-4
    epochs: int = 10
    minibatch_size: int = 256
    clip_eps: float = 0.2
    clip_decay: bool = True  # linear decay of the clip range over training
    ent_coef: float = 0.0
    dual_clip: float = 0.0  # > 1: dual-clip PPO (bounds A < 0 rows with huge ratios; steadies PPO+HER); 0 = off
    max_grad_norm: float = 0.5  # 0 = no gradient clipping
    normalize_advantages: bool = True  # per minibatch
    init_log_std: float = 0.0  # in the unit action scale; also the exploration noise of rl="none"
    # None: PPO learns its log-std (rl="none": it stays init_log_std).  A number: the log-std is
    # scheduled instead, moving linearly from init_log_std to this over the run (PPO does not learn it).
    final_log_std: Optional[float] = None
    success_reward: float = 0.0  # PPO's reward at a successful step (env: 0); 10 = the paper's "PPO r10"
    # --- normalisation
    norm_clip: float = 5.0
    norm_eps: float = 0.01  # floor of the std
    # --- HID
    hid_lr: float = 3e-4
    hid_batch_size: int = 256
    hid_buffer_size: int = 100_000  # per k slot (PCHID) / merged (PEHID)
    hid_sampling: str = "items"  # PCHID's B_1..B_K: "items" uniform over their union, "slots" each B_k alike
    k_growth_threshold: float = hidlib.K_GROWTH_THRESHOLD
    k_growth_window: int = hidlib.K_GROWTH_WINDOW
    # --- networks
    hidden: Tuple[int, ...] = (64, 64)

    # Used by make_train in arithmetic only (hid_jax.sweep.vmap_configs): e.g. PPO, PPO+HER and
    # PPO r10 train as one program.  Not final_log_std: None or a number picks the code path.
    VMAPPABLE: ClassVar[Tuple[str, ...]] = ("her_prob", "success_reward", "hid_weight", "gamma", "gae_lambda", "lr",
                                            "hid_lr", "clip_eps", "ent_coef", "init_log_std", "k_growth_threshold")

    def validate(self) -> None:
        def bad(field, why):
            raise ValueError(f"PPOConfig.{field} {why}, got {getattr(self, field)!r}")

        def number(f):
            v = getattr(self, f)
            return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)

        for f in ("her_prob", "hid_weight", "gamma", "gae_lambda", "clip_eps", "lr", "hid_lr", "ent_coef",
                  "max_grad_norm", "dual_clip", "init_log_std", "success_reward", "norm_clip", "norm_eps",
                  "k_growth_threshold"):
            if not number(f):
                bad(f, "must be a finite number")
        self.validate_method(bad, RL_CHOICES, HID_CHOICES, TEST_CHOICES, COMBINE_CHOICES,
                             "rl='ppo' (HER relabels the PPO batch)")
        for f in ("k_max", "num_envs", "num_iterations", "eval_every", "epochs", "minibatch_size",
                  "hid_batch_size", "hid_buffer_size", "k_growth_window"):
            value = getattr(self, f)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                bad(f, "must be an int >= 1")
        if self.num_iterations % self.eval_every:
            bad("num_iterations", f"must be a multiple of eval_every ({self.eval_every})")
        if self.final_log_std is not None:
            if not number("final_log_std"):
                bad("final_log_std", "must be None or a finite number")
        if not isinstance(self.eval_episodes, int) or isinstance(self.eval_episodes, bool) or self.eval_episodes < 100:
            bad("eval_episodes", "must be an int >= 100 (Plappert et al. evaluate on at least 100 episodes)")
        if not 0.0 <= self.gamma < 1.0:
            bad("gamma", "must be in [0, 1)")
        if not 0.0 <= self.gae_lambda <= 1.0:
            bad("gae_lambda", "must be in [0, 1]")
        if self.dual_clip and not self.dual_clip > 1.0:
            bad("dual_clip", "must be 0 (off) or > 1")
        if not 0.0 < self.clip_eps < 1.0:
            bad("clip_eps", "must be in (0, 1)")
        for f in ("lr", "hid_lr", "norm_clip", "norm_eps"):
            if not getattr(self, f) > 0:
                bad(f, "must be > 0")
        for f in ("ent_coef", "max_grad_norm", "hid_weight"):
            if not getattr(self, f) >= 0:
                bad(f, "must be >= 0")
        if self.combine == "average" and not self.hid_weight <= 1.0:
            bad("hid_weight", "must be in [0, 1] with combine='average' (it mixes the two actions)")
        if not isinstance(self.hidden, tuple) or not self.hidden \
                or any(not isinstance(w, int) or isinstance(w, bool) or w < 1 for w in self.hidden):
            bad("hidden", "must be a non-empty tuple of positive ints")

    def minibatches(self, episode_length: int) -> Tuple[int, int]:
        """``(minibatches per epoch, rows per minibatch)`` for episodes of ``episode_length`` steps."""
        n = self.num_envs * episode_length
        size = min(self.minibatch_size, n)
        return n // size, size


# --------------------------------------------------------------------------- networks
class TanhMLP(nn.Module):
    """``hidden`` x (Dense -> LayerNorm -> tanh), then a linear head of ``num_outputs``
    (LeCun-normal init, the head's scaled by ``head_scale``: 0.01 for a policy mean that
    starts near 0).  Not orthogonal init: its QR decompositions, several under ``vmap``
    over seeds, hung jaxlib 0.10.2's CPU runtime."""

    num_outputs: int
    hidden: Sequence[int] = (64, 64)
    head_scale: float = 1.0

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for width in self.hidden:
            x = nn.tanh(nn.LayerNorm()(nn.Dense(width)(x)))
        head = nn.initializers.variance_scaling(self.head_scale ** 2, "fan_in", "truncated_normal")
        return nn.Dense(self.num_outputs, kernel_init=head)(x)


# --------------------------------------------------------------------------- trainer
@struct.dataclass
class Runner:
    """The complete training state of one seed."""

    policy: Any  # {"actor": mean-network params, "log_std": (A,)} or None (rl="none")
    policy_opt: Any
    critic: Any
    critic_opt: Any
    hid_params: Any  # the separate HID network (average, rl="none"), else None
    hid_opt: Any  # over hid_params, or over policy["actor"] when joint
    obs_norm: Normalizer
    goal_norm: Normalizer
    hid_buffer: Any
    schedule: hidlib.KSchedule
    key: jax.Array
    iteration: jax.Array
    gradient_steps: jax.Array


def make_train(env: GoalEnv, config: PPOConfig, eval_key: Optional[jax.Array] = None) -> Trainer:
    """Build ``init(key)`` and ``chunk(runner)`` for ``config`` on ``env`` (a Box action space).

    The evaluation episodes start from ``config.eval_episodes`` resets drawn once from
    ``eval_key`` (default a fixed key), the same set at every evaluation.
    """
    space = config.checked_action_space(env, Box, "ppo")
    c = config
    t_len = env.spec.episode_length
    num_mb, mb_size = c.minibatches(t_len)
    steps_per_iteration = c.epochs * num_mb
    action_dim = int(math.prod(space.shape))
    center, half = (space.high + space.low) / 2.0, (space.high - space.low) / 2.0
    to_unit = lambda a: (a.reshape(a.shape[0], -1) - center) / half
    from_unit = lambda u: (center + half * u).reshape(u.shape[:1] + space.shape)
    hid_dims = losses.fitted_action_dims(space, c.hid_inert_actions)  # None: every dim

    eval_key = jax.random.key(10_007) if eval_key is None else eval_key
    eval_states = jax.vmap(env.reset)(jax.random.split(eval_key, c.eval_episodes))

    mean_net = TanhMLP(action_dim, tuple(c.hidden), head_scale=0.01)
    critic_net = TanhMLP(1, tuple(c.hidden), head_scale=1.0)
    clipped_adam = lambda lr: optax.chain(optax.clip_by_global_norm(c.max_grad_norm), optax.adam(lr)) \
        if c.max_grad_norm > 0 else optax.adam(lr)
    policy_tx, critic_tx = clipped_adam(c.lr), clipped_adam(c.lr)
    hid_tx = optax.adam(c.hid_lr * (c.hid_weight if c.shared_network else 1.0))
    average = c.uses_rl and c.uses_hid and c.combine == "average"
    pchid = c.hid == "pchid"
    num_slots = c.k_max if pchid else 1
    rows = lambda x: x.reshape(x.shape[0], -1)

    def features(obs_norm, goal_norm, obs):
        o = normalize(obs_norm, rows(obs["observation"]), c.norm_clip, c.norm_eps)
        g = normalize(goal_norm, rows(obs["desired_goal"]), c.norm_clip, c.norm_eps)
        return jnp.concatenate([o, g], axis=-1)

    # ---------------------------------------------------------------- acting
    # Policy params: (policy, hid_params, obs_norm, goal_norm); means in the unit action scale.
    def mean_action(bundle, x):
        policy, hid_params, _, _ = bundle
        if not c.uses_rl:
            return mean_net.apply(hid_params, x)
        m = mean_net.apply(policy["actor"], x)
        if average:
            m = (1.0 - c.hid_weight) * m + c.hid_weight * mean_net.apply(hid_params, x)
        return m

    scheduled_std = c.final_log_std is not None

    def exploration_log_std(runner):
        """PPO's learned log-std (rl="none": init_log_std), or its linear schedule to final_log_std."""
        if c.uses_rl and not scheduled_std:
            return runner.policy["log_std"]
        log_std = jnp.asarray(c.init_log_std, jnp.float32)
        if c.final_log_std is not None:
            frac = runner.iteration.astype(jnp.float32) / max(c.num_iterations - 1, 1)
            log_std = log_std + frac * (c.final_log_std - c.init_log_std)
        return jnp.full((action_dim,), log_std, jnp.float32)

    def behaviour(acting, obs, key):
        """A Gaussian sample, unsquashed (the env clips it to the Box); ``acting`` = (bundle, log_std)."""
        bundle, log_std = acting
        m = mean_action(bundle, features(bundle[2], bundle[3], obs))
        return from_unit(m + jnp.exp(log_std) * jax.random.normal(key, m.shape))

    def deterministic(bundle, obs, key):
        del key
        return from_unit(jnp.clip(mean_action(bundle, features(bundle[2], bundle[3], obs)), -1.0, 1.0))

    def hid_policy(bundle, obs, key):
        """The deterministic policy that HID trains (the shared mean when joint): the Interaction TEST's policy."""
        del key
        policy, hid_params, obs_norm, goal_norm = bundle
        params = policy["actor"] if c.shared_network else hid_params
        return from_unit(jnp.clip(mean_net.apply(params, features(obs_norm, goal_norm, obs)), -1.0, 1.0))

    def bundle_of(runner: Runner):
        return (runner.policy, runner.hid_params, runner.obs_norm, runner.goal_norm)

    # ---------------------------------------------------------------- init
    def init(key: jax.Array) -> Runner:
        k_actor, k_critic, k_hid, key = jax.random.split(key, 4)
        example = env.reset(jax.random.key(0))
        obs_dim = rows(example.obs["observation"][None]).shape[1]
        goal_dim = rows(example.obs["desired_goal"][None]).shape[1]
        x = jnp.zeros((1, obs_dim + goal_dim), jnp.float32)
        policy = critic = None
        if c.uses_rl:
            policy = {"actor": mean_net.init(k_actor, x),
                      "log_std": jnp.full((action_dim,), c.init_log_std, jnp.float32)}
            critic = critic_net.init(k_critic, x)
        hid_params = mean_net.init(k_hid, x) if (c.uses_hid and not c.shared_network) else None
        hid_target = policy["actor"] if c.shared_network else hid_params
        obs_norm, goal_norm = normalizer_init(obs_dim), normalizer_init(goal_dim)
        example_eps = jax.eval_shape(  # shapes only: nothing traced into the program
            lambda k: collect_episodes(env, behaviour, ((policy, hid_params, obs_norm, goal_norm),
                                                        jnp.zeros((action_dim,))), k, 1), key)
        return Runner(
            policy=policy,
            policy_opt=policy_tx.init(policy) if c.uses_rl else None,
            critic=critic,
            critic_opt=critic_tx.init(critic) if c.uses_rl else None,
            hid_params=hid_params,
            hid_opt=hid_tx.init(hid_target) if c.uses_hid else None,
            obs_norm=obs_norm,
            goal_norm=goal_norm,
            hid_buffer=(replay.item_buffer_init(hidlib.hid_item_shapes(env, example_eps), num_slots, c.hid_buffer_size)
                        if c.uses_hid else None),
            schedule=hidlib.k_schedule_init(1 if pchid else c.k_max, c.k_growth_window),
            key=key,
            iteration=jnp.zeros((), jnp.int32),
            gradient_steps=jnp.zeros((), jnp.int32),
        )

    # ---------------------------------------------------------------- normaliser, relabel + TEST
    def update_normalizers(runner: Runner, episodes) -> Runner:
        """Observation stats from every real state.  Goal stats from the goals the PPO batch
        trains on (the desired goal, or with ``her_prob`` one achieved goal, per episode; in
        expectation, :func:`replay.whole_episode_goal_weights`), so far desired goals are not
        clipped by stats of achieved goals alone; HID alone: the desired goal and every real
        achieved goal.  With RL the RL's goals alone set the stats, also for the HID net's
        achieved-goal inputs (with ``her_prob = 0`` desired goals only; inputs are clipped)."""
        her_weights = (replay.whole_episode_goal_weights(episodes.length, t_len, c.her_prob, c.her_strategy)
                       if c.uses_rl else None)
        obs_norm, goal_norm = episode_normalizer_update(runner.obs_norm, runner.goal_norm, env, episodes, t_len,
                                                        her_weights)
        return runner.replace(obs_norm=obs_norm, goal_norm=goal_norm)

    def relabel_and_test(runner: Runner, episodes, key):
        return hidlib.relabel_test_store(env, runner.hid_buffer, episodes, runner.schedule.k, key, test=c.test,
                                         k_max=c.k_max, slot_per_k=pchid, greedy=hid_policy,
                                         params=bundle_of(runner), test_fraction=c.test_fraction,
                                         effect_tolerance=c.effect_tolerance)

    # ---------------------------------------------------------------- the PPO batch
    def ppo_batch(runner: Runner, episodes, key) -> Dict[str, jax.Array]:
        """HER-relabel whole episodes, then rewards, values, old log-probs and GAE under the
        (new) goals; flattened to ``N = E * T`` rows."""
        e = episodes.length.shape[0]
        goal = replay.relabel_whole_episodes(episodes.achieved, episodes.goal, episodes.length, key, c.her_prob,
                                             c.her_strategy)
        obs = episodes.observed(env, goal)  # (E, T+1, ...)
        flat_obs = jax.tree.map(lambda x: x.reshape((e * (t_len + 1),) + x.shape[2:]), obs)
        x = features(runner.obs_norm, runner.goal_norm, flat_obs)  # (E*(T+1), D)
        # rewards / success of transition t -> t+1 for the goal of each episode
        nxt = episodes.achieved[:, 1:].reshape(e * t_len, -1)
        goal_t = jnp.repeat(goal, t_len, axis=0)
        success = env.is_success(nxt, goal_t).reshape(e, t_len) > 0
        reward = env.compute_reward(nxt, goal_t).reshape(e, t_len).astype(jnp.float32)
        reward = jnp.where(success, c.success_reward, reward)
        terminal = (success if env.terminate_on_success else jnp.zeros_like(success)).astype(jnp.float32)
        t = jnp.arange(t_len)[None, :]
        valid = (t < episodes.length[:, None]) & ((jnp.cumsum(terminal, axis=1) - terminal) == 0)
        done = jnp.maximum(terminal, (t >= episodes.length[:, None] - 1).astype(jnp.float32))
        value = critic_net.apply(runner.critic, x)[:, 0].reshape(e, t_len + 1)
        adv, ret = losses.gae(reward, value[:, :-1], value[:, 1:], terminal, done, c.gamma, c.gae_lambda)
        x = x.reshape(e, t_len + 1, -1)[:, :-1].reshape(e * t_len, -1)
        u = to_unit(episodes.action.reshape((e * t_len,) + space.shape))
        batch = {"x": x, "u": u, "adv": adv.reshape(-1), "ret": ret.reshape(-1), "valid": valid.reshape(-1)}
        if average:  # the HID half of the acting mean, fixed during the PPO update
            batch["hid_mean"] = mean_net.apply(runner.hid_params, x)
        batch["old_logp"] = policy_log_prob(runner.policy, batch)
        return batch

    def policy_log_prob(policy, batch):
        m = mean_net.apply(policy["actor"], batch["x"])
        if average:
            m = (1.0 - c.hid_weight) * m + c.hid_weight * batch["hid_mean"]
        return losses.gaussian_log_prob(m, policy_log_std(policy), batch["u"])

    def policy_log_std(policy):
        """The log-std PPO's loss sees: a scheduled one (set each iteration) gets no gradient."""
        return jax.lax.stop_gradient(policy["log_std"]) if scheduled_std else policy["log_std"]

    # ---------------------------------------------------------------- gradient steps
    def ppo_loss_fn(params, batch, clip):
        policy, critic = params
        logp = policy_log_prob(policy, batch)
        mask = batch["valid"]
        adv = losses.normalized_advantages(batch["adv"], mask) if c.normalize_advantages else batch["adv"]
        pg = losses.ppo_clip_loss(logp, batch["old_logp"], adv, clip, mask, c.dual_clip)
        vf = losses.value_loss(critic_net.apply(critic, batch["x"])[:, 0], batch["ret"], mask)
        entropy = losses.gaussian_entropy(policy_log_std(policy))
        log_ratio = jnp.clip(logp - batch["old_logp"], -20.0, 20.0)
        aux = {"policy_loss": pg, "value_loss": vf, "entropy": entropy,
               "approx_kl": losses.masked_mean(jnp.exp(log_ratio) - 1.0 - log_ratio, mask),
               "clip_fraction": losses.masked_mean((jnp.abs(jnp.exp(log_ratio) - 1.0) > clip).astype(jnp.float32), mask)}
        return pg + vf - c.ent_coef * entropy, aux

    def ppo_step(runner: Runner, batch, clip):
        grads, aux = jax.grad(ppo_loss_fn, has_aux=True)((runner.policy, runner.critic), batch, clip)
        updates, policy_opt = policy_tx.update(grads[0], runner.policy_opt, runner.policy)
        policy = optax.apply_updates(runner.policy, updates)
        updates, critic_opt = critic_tx.update(grads[1], runner.critic_opt, runner.critic)
        critic = optax.apply_updates(runner.critic, updates)
        return runner.replace(policy=policy, policy_opt=policy_opt, critic=critic, critic_opt=critic_opt), aux

    def hid_loss_fn(params, x, u, valid):
        return losses.hid_mse(mean_net.apply(params, x), u, valid, hid_dims)

    def hid_step(runner: Runner, key):
        active = jnp.arange(num_slots) < (runner.schedule.k if pchid else num_slots)
        items, valid = replay.item_buffer_sample(runner.hid_buffer, key, c.hid_batch_size, active, by=c.hid_sampling)
        x = features(runner.obs_norm, runner.goal_norm, hidlib.item_obs(env, items))
        u = to_unit(jnp.clip(items["action"], space.low, space.high))  # the executed action
        params = runner.policy["actor"] if c.shared_network else runner.hid_params
        loss, grads = jax.value_and_grad(hid_loss_fn)(params, x, u, valid)
        updates, hid_opt = hid_tx.update(grads, runner.hid_opt, params)
        params = optax.apply_updates(params, updates)
        if c.shared_network:
            runner = runner.replace(policy={**runner.policy, "actor": params}, hid_opt=hid_opt)
        else:
            runner = runner.replace(hid_params=params, hid_opt=hid_opt)
        if pchid:
            runner = runner.replace(schedule=hidlib.k_schedule_update(
                runner.schedule, loss, c.k_max, c.k_growth_threshold, valid=valid[0]))
        return runner, loss

    def minibatch_step(runner: Runner, inp, batch, clip):
        idx, key = inp
        metrics = {}
        if c.uses_rl:
            runner, metrics = ppo_step(runner, jax.tree.map(lambda v: v[idx], batch), clip)
        if c.uses_hid:
            runner, metrics["hid_loss"] = hid_step(runner, key)
        return runner.replace(gradient_steps=runner.gradient_steps + 1), metrics

    # ---------------------------------------------------------------- one iteration
    def collect(runner: Runner, key):
        """Roll the behaviour policy; update the normalisers (a ``stages`` entry, as in continuous)."""
        log_std = exploration_log_std(runner)
        episodes = collect_episodes(env, behaviour, (bundle_of(runner), log_std), key, c.num_envs)
        metrics = {"episode_return": jnp.mean(episodes.returns()), "episode_success": jnp.mean(episodes.success)}
        if scheduled_std and not c.uses_rl:  # a scheduled noise is shown (PPO's log-std always, below)
            metrics["log_std"] = jnp.mean(log_std)
        return update_normalizers(runner, episodes), episodes, metrics

    # One iteration as three parts (rollout | relabel + TEST | PPO and HID gradient steps), as in
    # hid_jax.continuous: lax.scan chains them, and training.run(compile_apart=True) compiles each
    # as its own program, so the physics traced in the rollout, the TEST and the evaluation compile
    # at once instead of one after another.
    def collect_part(runner: Runner):
        key, k_roll, k_test, k_her, k_perm, k_hid = jax.random.split(runner.key, 6)
        if c.uses_rl and scheduled_std:  # this iteration's log-std, for acting, old log-probs and the loss
            runner = runner.replace(policy={**runner.policy, "log_std": exploration_log_std(runner)})
        runner, episodes, metrics = collect(runner.replace(key=key), k_roll)
        return runner, episodes, metrics, (k_test, k_her, k_perm, k_hid)

    def relabel_test_store_part(carry):
        runner, episodes, metrics, keys = carry
        if c.uses_hid:
            buf, test_metrics = relabel_and_test(runner, episodes, keys[0])
            runner = runner.replace(hid_buffer=buf)
            metrics = {**metrics, **test_metrics}
        return runner, episodes if c.uses_rl else None, metrics, keys  # the PPO batch needs them

    def update_part(carry):
        runner, episodes, metrics, (_, k_her, k_perm, k_hid) = carry
        n = c.num_envs * t_len
        if c.uses_rl:
            batch = ppo_batch(runner, episodes, k_her)
            perms = jax.vmap(lambda k: jax.random.permutation(k, n)[: num_mb * mb_size])(
                jax.random.split(k_perm, c.epochs))
            idx = perms.reshape(steps_per_iteration, mb_size)
        else:
            batch, idx = {}, jnp.zeros((steps_per_iteration, 1), jnp.int32)
        frac = 1.0 - runner.iteration.astype(jnp.float32) / c.num_iterations if c.clip_decay else 1.0
        clip = c.clip_eps * frac
        runner, upd = jax.lax.scan(lambda r, inp: minibatch_step(r, inp, batch, clip), runner,
                                   (idx, jax.random.split(k_hid, steps_per_iteration)))
        metrics = {**metrics, **{name: jnp.mean(v) for name, v in upd.items()}}
        if c.uses_rl:
            metrics["clip"] = clip * jnp.ones(())
            metrics["log_std"] = jnp.mean(runner.policy["log_std"])
        metrics["k"] = runner.schedule.k.astype(jnp.float32)
        return runner.replace(iteration=runner.iteration + 1), metrics

    def evaluate(runner: Runner) -> Dict[str, jax.Array]:
        episodes = rollout_from(env, deterministic, bundle_of(runner), jax.random.key(0), eval_states, t_len)
        return {"eval_success": jnp.mean(episodes.success)}  # is_success at the last step

    trainer = chunked_trainer(init, (collect_part, relabel_test_store_part, update_part), evaluate, c,
                              policy=lambda runner, obs: deterministic(bundle_of(runner), obs, None))
    return trainer._replace(stages={"collect": collect, "evaluate": evaluate})
