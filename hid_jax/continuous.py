"""One jitted training loop for the continuous-action methods: DDPG, DDPG+HER, PCHID/PEHID.

    config = ContinuousConfig(rl="ddpg", her_prob=0.8, hid="pehid", k_max=3, combine="joint")
    trainer = make_train(env, config)
    runner, metrics = run(trainer, seed_keys)       # hid_jax.discrete.run: seeds vmapped

A method is a config, as in :mod:`hid_jax.discrete`: ``rl`` in {"ddpg", "none"},
``her_prob`` (0.8 = DDPG+HER with "future" relabelling), ``hid`` in {"none", "pchid",
"pehid"} with ``test`` in {"interaction", "ground_truth", "one_step"} and ``k_max``,
and when both RL and HID are on ``combine``:

* ``"joint"``: one actor network, trained by the DDPG actor loss plus
  ``hid_weight`` times the HID MSE on HID pairs (``joint_update="sum"``: one Adam step on the
  sum), or by the DDPG actor step followed by a HID MSE step of its own Adam with learning rate
  ``hid_lr * hid_weight`` (``"alternate"``: the authors' FetchReach joint training, and
  :mod:`hid_jax.ppo`'s; the HID step's size then does not depend on the two losses' scales);
* ``"average"``: a separate HID network; the agent acts with
  ``(1 - hid_weight) * actor + hid_weight * hid``.

With ``rl="none"`` the HID network acts alone (plus the same exploration noise).
One iteration is

    rollout (num_envs episodes, behaviour policy) -> update the observation/goal
    normaliser -> add to the episode replay -> relabel (all k-step HID pairs) ->
    TEST -> add to the HID buffer -> ``updates_per_iteration`` gradient steps, with a
    polyak update of the target networks after every ``target_update_every`` of them

inside ``lax.scan``; ``chunk`` runs ``eval_every`` iterations and then evaluates
the deterministic policy on a fixed set of ``eval_episodes`` freshly sampled
episodes, success being ``is_success`` at the last step (Plappert et al. 2018).

DDPG follows the baselines HER settings (reference-facts.md): tanh actor scaled to
the action box, critic on ``[obs, goal, action / max_u]``, running normalisation of
observations and goals clipped to +-5, target Q clipped to ``[-1/(1-gamma), 0]``,
action L2 penalty on the unit-scale action, exploration with probability
``random_eps`` a uniform random action and otherwise actor + N(0, noise_eps),
polyak-averaged targets updated every ``target_update_every`` gradient steps
(baselines: once per cycle of 40 steps).  Counting target updates in gradient steps,
not iterations, keeps the target's pace when an iteration collects thousands of
episodes and takes hundreds of gradient steps: once per iteration, a FetchPush run of
256 envs x 200 updates made 60 target updates in 768k env steps and did not learn.

Update-to-data ratio for parallel envs.  The reference cycle collects 38 episodes
(2 per worker x 19 workers) and then takes 40 gradient steps whose gradients are
averaged over the 19 workers' batches of 256: an effective batch of 4,864, about
``40 * 4864 / (38 * 50) = 102`` sampled transitions per collected transition, and 40
sequential gradient steps per cycle.  The defaults (``num_envs=38``,
``updates_per_iteration=40``, ``batch_size=4864``) are that cycle.  With
thousands of parallel envs, keep ``updates_per_iteration`` at 40 (gradient steps
are sequential, so they set the wall-clock) and scale ``batch_size`` with
``num_envs`` to keep the sampled-per-collected ratio (larger batches are
almost free on a GPU); the number of gradient steps per env step then falls,
which is the deliberate trade: as many env steps per second as possible, the
same data reuse per transition.  ``replay_ratio`` reports the value of a config.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, ClassVar, Dict, NamedTuple, Optional, Sequence, Tuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct

from envs.core import Box, GoalEnv
from hid_jax import hid as hidlib
from hid_jax import losses, replay
from hid_jax.hid import MethodFlags
from hid_jax.training import Trainer, chunked_trainer, run  # noqa: F401  (run: same semantics, seeds vmapped, host work between chunks)
from hid_jax.rollout import collect_episodes, rollout_from

RL_CHOICES = ("ddpg", "none")
HID_CHOICES = ("none", "pchid", "pehid")
TEST_CHOICES = ("interaction", "ground_truth", "one_step")
COMBINE_CHOICES = ("joint", "average")
JOINT_UPDATES = ("sum", "alternate")


@dataclasses.dataclass(frozen=True)
class ContinuousConfig(MethodFlags):
    # --- method
    rl: str = "ddpg"
    her_prob: float = 0.0  # 0.8 = DDPG+HER
    her_strategy: str = "future"  # or "final"
    hid: str = "none"
    test: str = "interaction"
    test_fraction: float = 1.0  # Interaction TEST: share of each k's pairs rolled (hid.interaction_test)
    effect_tolerance: float = 0.0  # > 0: keep a pair only if a_t moved its end >= this (hid.action_effect_test)
    hid_inert_actions: str = "fit"  # "skip": the HID loss leaves out the dims the env marks inert (Box.inert)
    k_max: int = 1
    combine: str = "joint"
    hid_weight: float = 1.0  # joint: weight of the HID loss ("alternate": of its step's rate); average: w
    joint_update: str = "sum"  # joint: one step on actor + hid_weight * HID loss, or "alternate" (above)
    # --- data
    num_envs: int = 38  # episodes collected per iteration (baselines: 2 rollouts x 19 workers)
    num_iterations: int = 500
    updates_per_iteration: int = 40
    eval_every: int = 50  # iterations per chunk; an evaluation ends every chunk
    eval_episodes: int = 128
    # --- DDPG
    gamma: float = 0.98
    actor_lr: float = 1e-3
    critic_lr: float = 1e-3
    batch_size: int = 4864  # baselines: 256 per worker x 19 workers, gradients averaged
    polyak: float = 0.95
    target_update_every: int = 40  # gradient steps between polyak updates (baselines: one cycle)
    action_l2: float = 1.0
    random_eps: float = 0.3
    noise_eps: float = 0.2
    clip_target: bool = True  # target Q clipped to [-1/(1-gamma), 0]
    replay_transitions: int = 1_000_000
    # --- normalisation
    norm_clip: float = 5.0
    norm_eps: float = 0.01  # floor of the std
    # --- HID
    hid_lr: float = 1e-3
    hid_batch_size: int = 256
    hid_buffer_size: int = 100_000  # per k slot (PCHID) / merged (PEHID)
    hid_sampling: str = "items"  # PCHID's B_1..B_K: "items" uniform over their union, "slots" each B_k alike
    k_growth_threshold: float = hidlib.K_GROWTH_THRESHOLD
    k_growth_window: int = hidlib.K_GROWTH_WINDOW
    # --- networks
    hidden: Tuple[int, ...] = (256, 256, 256)

    VMAPPABLE: ClassVar[Tuple[str, ...]] = ("her_prob", "hid_weight", "gamma", "actor_lr", "critic_lr", "polyak",
                                            "action_l2", "random_eps", "noise_eps", "hid_lr", "k_growth_threshold")

    def validate(self) -> None:
        def bad(field, why):
            raise ValueError(f"ContinuousConfig.{field} {why}, got {getattr(self, field)!r}")

        self.validate_method(bad, RL_CHOICES, HID_CHOICES, TEST_CHOICES, COMBINE_CHOICES,
                             "rl='ddpg' (HER relabels the RL replay)")
        for f in ("k_max", "num_envs", "num_iterations", "updates_per_iteration", "target_update_every",
                  "eval_every", "batch_size",
                  "hid_batch_size", "hid_buffer_size", "k_growth_window", "replay_transitions"):
            value = getattr(self, f)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                bad(f, "must be an int >= 1")
        if self.num_iterations % self.eval_every:
            bad("num_iterations", f"must be a multiple of eval_every ({self.eval_every})")
        if not isinstance(self.eval_episodes, int) or self.eval_episodes < 100:
            bad("eval_episodes", "must be an int >= 100 (Plappert et al. evaluate on at least 100 episodes)")
        for f in ("gamma", "polyak"):
            if not 0.0 <= getattr(self, f) < 1.0:
                bad(f, "must be in [0, 1)")
        if not 0.0 <= self.random_eps <= 1.0:
            bad("random_eps", "must be in [0, 1]")
        if self.joint_update not in JOINT_UPDATES:
            bad("joint_update", f"must be one of {JOINT_UPDATES}")
        if self.joint_update == "alternate" and not self.shared_network:
            bad("joint_update", "'alternate' alternates the steps of one shared actor: it needs rl='ddpg', "
                                "hid != 'none' and combine='joint'")
        if self.combine == "average" and not 0.0 <= self.hid_weight <= 1.0:
            bad("hid_weight", "must be in [0, 1] with combine='average' (it mixes the two actions)")
        for f in ("actor_lr", "critic_lr", "hid_lr", "norm_clip", "norm_eps"):
            if not getattr(self, f) > 0:
                bad(f, "must be > 0")
        for f in ("action_l2", "noise_eps", "hid_weight"):
            if not getattr(self, f) >= 0:
                bad(f, "must be >= 0")
        if not self.hidden or any(not isinstance(w, int) or w < 1 for w in self.hidden):
            bad("hidden", "must be a non-empty tuple of positive ints")

    def replay_ratio(self, episode_length: int) -> float:
        """Transitions sampled by the RL updates per transition collected, per iteration."""
        return self.updates_per_iteration * self.batch_size / (self.num_envs * episode_length)


# --------------------------------------------------------------------------- normaliser
@struct.dataclass
class Normalizer:
    """Running mean / variance of feature vectors (Chan et al.'s parallel update), as a pytree."""

    count: jax.Array  # float32 scalar
    mean: jax.Array  # (D,)
    m2: jax.Array  # (D,) sum of squared deviations from the mean


def normalizer_init(size: int) -> Normalizer:
    return Normalizer(count=jnp.zeros((), jnp.float32), mean=jnp.zeros((size,), jnp.float32),
                      m2=jnp.zeros((size,), jnp.float32))


def normalizer_update(norm: Normalizer, x: jax.Array, weight: Optional[jax.Array] = None) -> Normalizer:
    """Fold the rows of ``x`` (N, D) into the statistics, each counted ``weight`` (N,) times
    (a bool mask, or non-negative weights; default 1)."""
    x = x.astype(jnp.float32)
    w = jnp.ones(x.shape[:1], jnp.float32) if weight is None else weight.astype(jnp.float32)
    n_b = jnp.sum(w)
    safe = jnp.maximum(n_b, 1.0)
    mean_b = jnp.sum(w[:, None] * x, axis=0) / safe
    m2_b = jnp.sum(w[:, None] * (x - mean_b) ** 2, axis=0)
    n = norm.count + n_b
    delta = mean_b - norm.mean
    mean = norm.mean + delta * n_b / jnp.maximum(n, 1.0)
    m2 = norm.m2 + m2_b + delta ** 2 * norm.count * n_b / jnp.maximum(n, 1.0)
    return Normalizer(count=n, mean=mean, m2=m2)


def episode_normalizer_update(obs_norm: Normalizer, goal_norm: Normalizer, env: GoalEnv, episodes, t_len: int,
                              goal_weights: Optional[Tuple[jax.Array, jax.Array]] = None
                              ) -> Tuple[Normalizer, Normalizer]:
    """Fold a batch of episodes into both normalisers.  Observations: every real state 0..L.
    Goals: each episode's desired goal and achieved goals ``j`` counted ``goal_weights =
    (desired (N,), achieved (N, T + 1))`` times; default once each, real states only."""
    state_mask = jnp.arange(t_len + 1)[None, :] <= episodes.length[:, None]  # states 0..L
    flat = lambda x: x.reshape(x.shape[0] * x.shape[1], -1)
    obs_norm = normalizer_update(obs_norm, flat(episodes.observations(env)), state_mask.reshape(-1))
    desired_w, achieved_w = goal_weights if goal_weights is not None else (jnp.ones(episodes.goal.shape[:1]), state_mask)
    goals = jnp.concatenate([flat(episodes.achieved), episodes.goal.reshape(episodes.goal.shape[0], -1)])
    weight = jnp.concatenate([achieved_w.reshape(-1), desired_w])
    return obs_norm, normalizer_update(goal_norm, goals, weight)


def normalizer_std(norm: Normalizer, eps: float) -> jax.Array:
    return jnp.maximum(jnp.sqrt(norm.m2 / jnp.maximum(norm.count, 1.0)), eps)


def normalize(norm: Normalizer, x: jax.Array, clip: float, eps: float) -> jax.Array:
    """``(x - mean) / max(std, eps)`` clipped to ``[-clip, clip]``."""
    return jnp.clip((x - norm.mean) / normalizer_std(norm, eps), -clip, clip)


# --------------------------------------------------------------------------- networks
# Glorot-uniform kernels and zero biases, as baselines' HER nets (flax's default is LeCun normal).
_dense = lambda width: nn.Dense(width, kernel_init=nn.initializers.xavier_uniform())


class Actor(nn.Module):
    """ReLU MLP with a tanh head: a unit-scale action in [-1, 1]^A."""

    action_dim: int
    hidden: Sequence[int] = (256, 256, 256)

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for width in self.hidden:
            x = nn.relu(_dense(width)(x))
        return jnp.tanh(_dense(self.action_dim)(x))


class Critic(nn.Module):
    """ReLU MLP Q(x, u) on the features and the unit-scale action; one value per row."""

    hidden: Sequence[int] = (256, 256, 256)

    @nn.compact
    def __call__(self, x: jax.Array, unit_action: jax.Array) -> jax.Array:
        x = jnp.concatenate([x, unit_action], axis=-1)
        for width in self.hidden:
            x = nn.relu(_dense(width)(x))
        return _dense(1)(x)[..., 0]


# --------------------------------------------------------------------------- trainer
@struct.dataclass
class Runner:
    """The complete training state of one seed."""

    actor: Any
    actor_target: Any
    actor_opt: Any
    critic: Any
    critic_target: Any
    critic_opt: Any
    hid_params: Any
    hid_opt: Any  # over hid_params, or over the actor with joint_update="alternate"
    obs_norm: Normalizer
    goal_norm: Normalizer
    replay: Any
    hid_buffer: Any
    schedule: hidlib.KSchedule
    key: jax.Array
    iteration: jax.Array
    gradient_steps: jax.Array


def make_train(env: GoalEnv, config: ContinuousConfig, eval_key: Optional[jax.Array] = None) -> Trainer:
    """Build ``init(key)`` and ``chunk(runner)`` for ``config`` on ``env`` (a Box action space).

    The evaluation episodes start from ``config.eval_episodes`` resets drawn once from
    ``eval_key`` (default a fixed key), the same set at every evaluation.
    ``trainer.policy(runner, obs)`` is the deterministic policy that evaluation uses
    (one seed's runner, a batch of observations).
    """
    space = config.checked_action_space(env, Box, "continuous")
    c = config
    t_len = env.spec.episode_length
    action_dim = int(jnp.prod(jnp.asarray(space.shape)))
    center, half = (space.high + space.low) / 2.0, (space.high - space.low) / 2.0
    to_unit = lambda a: (a - center) / half
    from_unit = lambda u: (center + half * u).reshape(u.shape[:1] + space.shape)
    hid_dims = losses.fitted_action_dims(space, c.hid_inert_actions)  # None: every dim

    eval_key = jax.random.key(10_007) if eval_key is None else eval_key
    eval_states = jax.vmap(env.reset)(jax.random.split(eval_key, c.eval_episodes))

    actor_net = Actor(action_dim, tuple(c.hidden))
    critic_net = Critic(tuple(c.hidden))
    alternate = c.shared_network and c.joint_update == "alternate"
    summed = c.shared_network and not alternate  # the HID loss inside the actor loss
    actor_tx, critic_tx = optax.adam(c.actor_lr), optax.adam(c.critic_lr)
    # alternate: the HID steps of the shared actor, hid_weight scaling their learning rate (Adam
    # normalises a gradient's scale, so a weight on the loss would not change the step)
    hid_tx = optax.adam(c.hid_lr * c.hid_weight if alternate else c.hid_lr)
    pchid = c.hid == "pchid"
    num_slots = c.k_max if pchid else 1
    replay_episodes = max(c.replay_transitions // t_len, c.num_envs)
    rows = lambda x: x.reshape(x.shape[0], -1)

    def features(obs_norm, goal_norm, obs):
        o = normalize(obs_norm, rows(obs["observation"]), c.norm_clip, c.norm_eps)
        g = normalize(goal_norm, rows(obs["desired_goal"]), c.norm_clip, c.norm_eps)
        return jnp.concatenate([o, g], axis=-1)

    # ---------------------------------------------------------------- acting
    # Policy params: (actor, hid_params, obs_norm, goal_norm).
    def mean_action(bundle, obs):
        actor, hid_params, obs_norm, goal_norm = bundle
        x = features(obs_norm, goal_norm, obs)
        if not c.uses_rl:
            return actor_net.apply(hid_params, x)
        u = actor_net.apply(actor, x)
        if c.uses_hid and c.combine == "average":
            u = (1.0 - c.hid_weight) * u + c.hid_weight * actor_net.apply(hid_params, x)
        return u

    def deterministic(bundle, obs, key):
        del key
        return from_unit(mean_action(bundle, obs))

    def behaviour(bundle, obs, key):
        u = mean_action(bundle, obs)
        k_noise, k_coin, k_rand = jax.random.split(key, 3)
        noisy = jnp.clip(u + c.noise_eps * jax.random.normal(k_noise, u.shape), -1.0, 1.0)
        random_u = jax.random.uniform(k_rand, u.shape, minval=-1.0, maxval=1.0)
        explore = jax.random.uniform(k_coin, u.shape[:1]) < c.random_eps
        return from_unit(jnp.where(explore[:, None], random_u, noisy))

    def hid_unit_action(bundle, obs):
        """The unit-box action of the net HID trains (the actor when joint, else the HID net)."""
        actor, hid_params, obs_norm, goal_norm = bundle
        return actor_net.apply(actor if c.shared_network else hid_params, features(obs_norm, goal_norm, obs))

    def hid_policy(bundle, obs, key):
        """The deterministic policy that HID trains (the actor when joint): the Interaction TEST's policy.
        Under averaged outputs it is the HID net alone: the TEST asks whether HID's own policy
        already reaches g' sooner (the acting policy also carries the DDPG actor)."""
        del key
        return from_unit(hid_unit_action(bundle, obs))

    def bundle_of(runner: Runner):
        return (runner.actor, runner.hid_params, runner.obs_norm, runner.goal_norm)

    # ---------------------------------------------------------------- init
    def init(key: jax.Array) -> Runner:
        k_actor, k_critic, k_hid, k_ep, key = jax.random.split(key, 5)
        example = jax.vmap(env.reset)(jax.random.split(jax.random.key(0), 1))
        obs_dim = rows(example.obs["observation"]).shape[1]
        goal_dim = rows(example.obs["desired_goal"]).shape[1]
        x = jnp.zeros((1, obs_dim + goal_dim), jnp.float32)
        u = jnp.zeros((1, action_dim), jnp.float32)
        actor = actor_net.init(k_actor, x) if (c.uses_rl or c.shared_network) else None
        critic = critic_net.init(k_critic, x, u) if c.uses_rl else None
        hid_params = actor_net.init(k_hid, x) if (c.uses_hid and not c.shared_network) else None
        obs_norm, goal_norm = normalizer_init(obs_dim), normalizer_init(goal_dim)
        hid_trained = actor if alternate else hid_params  # what the HID steps' Adam moves, if any
        # Shapes only (jax.eval_shape): an env rollout traced here would cost an MJX compile.
        example_eps = jax.eval_shape(
            lambda k: collect_episodes(env, behaviour, (actor, hid_params, obs_norm, goal_norm), k, 1), k_ep)
        return Runner(
            actor=actor,
            actor_target=actor if c.uses_rl else None,
            actor_opt=actor_tx.init(actor) if c.uses_rl else None,
            critic=critic,
            critic_target=critic,
            critic_opt=critic_tx.init(critic) if c.uses_rl else None,
            hid_params=hid_params,
            hid_opt=hid_tx.init(hid_trained) if hid_trained is not None else None,
            obs_norm=obs_norm,
            goal_norm=goal_norm,
            replay=replay.episode_replay_init(example_eps, replay_episodes) if c.uses_rl else None,
            hid_buffer=(replay.item_buffer_init(hidlib.hid_item_shapes(env, example_eps), num_slots, c.hid_buffer_size)
                        if c.uses_hid else None),
            schedule=hidlib.k_schedule_init(1 if pchid else c.k_max, c.k_growth_window),
            key=key,
            iteration=jnp.zeros((), jnp.int32),
            gradient_steps=jnp.zeros((), jnp.int32),
        )

    # ---------------------------------------------------------------- normaliser, relabel + TEST
    def update_normalizers(runner: Runner, episodes) -> Runner:
        """Observation stats from every real state.  Goal stats as baselines' HER: the goals of the
        transitions the RL updates draw from these episodes (HER-relabelled with ``her_prob``;
        in expectation, :func:`replay.her_goal_weights`), so far desired goals are not clipped by
        stats of achieved goals alone; HID alone: the desired goal and every real achieved goal.
        With RL the RL's draws alone set the stats, also for the HID net's achieved-goal inputs
        (with ``her_prob = 0`` these are desired goals only; inputs are clipped at ``norm_clip`` std)."""
        her_weights = replay.her_goal_weights(episodes.length, t_len, c.her_prob, c.her_strategy) if c.uses_rl else None
        obs_norm, goal_norm = episode_normalizer_update(runner.obs_norm, runner.goal_norm, env, episodes, t_len, her_weights)
        return runner.replace(obs_norm=obs_norm, goal_norm=goal_norm)

    def fresh_error(bundle):
        """Per pair: the HID net's squared error on pairs no gradient step has seen yet (the HID loss's
        own terms), with this iteration's normalisers, as the updates will see them."""
        return lambda obs, action: losses.hid_squared_error(hid_unit_action(bundle, obs), to_unit(rows(action)),
                                                            hid_dims)

    def relabel_and_test(runner: Runner, episodes, key):
        bundle = bundle_of(runner)
        return hidlib.relabel_test_store(env, runner.hid_buffer, episodes, runner.schedule.k, key, test=c.test,
                                         k_max=c.k_max, slot_per_k=pchid, greedy=hid_policy,
                                         params=bundle, test_fraction=c.test_fraction,
                                         effect_tolerance=c.effect_tolerance, fresh_error=fresh_error(bundle))

    # ---------------------------------------------------------------- one gradient step
    def critic_loss_fn(critic, runner: Runner, x, u, reward, terminal, next_x):
        next_u = actor_net.apply(runner.actor_target, next_x)
        targets = losses.critic_targets(reward, terminal, c.gamma, critic_net.apply(runner.critic_target, next_x, next_u),
                                 c.clip_target)
        q = critic_net.apply(critic, x, u)
        return losses.critic_loss(q, targets), jnp.mean(q)

    def actor_loss_fn(actor, critic, x, hid_x, hid_u, hid_valid):
        # One call of the actor on [RL batch (, HID batch)]: fewer, larger kernels.
        b = x.shape[0]
        both = jnp.concatenate([x, hid_x]) if summed else x
        out = actor_net.apply(actor, both)
        pi = out[:b]
        rl = losses.actor_loss(critic_net.apply(critic, x, pi), pi, c.action_l2)
        hid_loss = losses.hid_mse(out[b:], hid_u, hid_valid, hid_dims) if summed else jnp.zeros(())
        return rl + c.hid_weight * hid_loss, (rl, hid_loss)

    def hid_loss_fn(hid_params, x, u, valid):
        return losses.hid_mse(actor_net.apply(hid_params, x), u, valid, hid_dims)

    def polyak_update(due, target, online):
        return jax.tree.map(lambda t, p: jnp.where(due, c.polyak * t + (1.0 - c.polyak) * p, t), target, online)

    def gradient_step(runner: Runner, key):
        k_rl, k_hid = jax.random.split(key)
        metrics = {}
        feats = lambda obs: features(runner.obs_norm, runner.goal_norm, obs)
        hid_loss = jnp.zeros(())
        if c.uses_hid:
            active = jnp.arange(num_slots) < (runner.schedule.k if pchid else num_slots)
            items, valid = replay.item_buffer_sample(runner.hid_buffer, k_hid, c.hid_batch_size, active,
                                                     by=c.hid_sampling)
            hid_x = feats(hidlib.item_obs(env, items))
            hid_u = to_unit(rows(items["action"]))
        if c.uses_rl:
            batch = replay.episode_replay_sample(runner.replay, env, k_rl, c.batch_size, c.her_prob, c.her_strategy)
            x, next_x, u = feats(batch.obs), feats(batch.next_obs), to_unit(rows(batch.action))
            (c_loss, q_mean), c_grads = jax.value_and_grad(critic_loss_fn, has_aux=True)(
                runner.critic, runner, x, u, batch.reward, batch.terminal, next_x)
            # Both gradients at the pre-update parameters, as baselines does.
            args = (hid_x, hid_u, valid) if summed else (x, u, jnp.zeros(x.shape[:1], bool))
            (_, (a_loss, joint_hid)), a_grads = jax.value_and_grad(actor_loss_fn, has_aux=True)(
                runner.actor, runner.critic, x, *args)
            updates, critic_opt = critic_tx.update(c_grads, runner.critic_opt, runner.critic)
            critic = optax.apply_updates(runner.critic, updates)
            updates, actor_opt = actor_tx.update(a_grads, runner.actor_opt, runner.actor)
            actor = optax.apply_updates(runner.actor, updates)
            runner = runner.replace(actor=actor, actor_opt=actor_opt, critic=critic, critic_opt=critic_opt)
            if alternate:  # then the HID step, on the actor the DDPG step just made
                joint_hid, grads = jax.value_and_grad(hid_loss_fn)(runner.actor, hid_x, hid_u, valid)
                updates, hid_opt = hid_tx.update(grads, runner.hid_opt, runner.actor)
                runner = runner.replace(actor=optax.apply_updates(runner.actor, updates), hid_opt=hid_opt)
            due = (runner.gradient_steps + 1) % c.target_update_every == 0
            runner = runner.replace(actor_target=polyak_update(due, runner.actor_target, runner.actor),
                                    critic_target=polyak_update(due, runner.critic_target, runner.critic))
            metrics.update(critic_loss=c_loss, actor_loss=a_loss, q_mean=q_mean)
            hid_loss = joint_hid
        if c.uses_hid and not c.shared_network:
            hid_loss, grads = jax.value_and_grad(hid_loss_fn)(runner.hid_params, hid_x, hid_u, valid)
            updates, hid_opt = hid_tx.update(grads, runner.hid_opt, runner.hid_params)
            runner = runner.replace(hid_params=optax.apply_updates(runner.hid_params, updates), hid_opt=hid_opt)
        if c.uses_hid:
            metrics["hid_loss"] = hid_loss
            if pchid:
                runner = runner.replace(schedule=hidlib.k_schedule_update(
                    runner.schedule, hid_loss, c.k_max, c.k_growth_threshold, valid=valid[0]))
        return runner.replace(gradient_steps=runner.gradient_steps + 1), metrics

    # ---------------------------------------------------------------- one iteration, in stages
    # The stages are also the trainer's ``stages``, so a benchmark times exactly what trains.
    def collect(runner: Runner, key):
        """Roll the behaviour policy; update the normalisers; add the episodes to the replay."""
        episodes = collect_episodes(env, behaviour, bundle_of(runner), key, c.num_envs)
        metrics = {"episode_return": jnp.mean(episodes.returns()), "episode_success": jnp.mean(episodes.success)}
        runner = update_normalizers(runner, episodes)
        if c.uses_rl:
            runner = runner.replace(replay=replay.episode_replay_add(runner.replay, episodes))
        return runner, episodes, metrics

    def relabel_test_store(runner: Runner, episodes, key):
        """HID: relabel every k-step pair, TEST it, add the accepted ones to the HID buffer."""
        if not c.uses_hid:
            return runner, {}
        buf, test_metrics = relabel_and_test(runner, episodes, key)
        return runner.replace(hid_buffer=buf), test_metrics

    def update(runner: Runner, key):
        """``updates_per_iteration`` gradient steps."""
        runner, upd = jax.lax.scan(gradient_step, runner, jax.random.split(key, c.updates_per_iteration))
        return runner, {name: jnp.mean(v) for name, v in upd.items()}

    # One iteration as three parts (rollout | relabel + TEST | gradient steps): lax.scan chains
    # them, and training.run(compile_apart=True) compiles each as its own program.
    def collect_part(runner: Runner):
        key, k_roll, k_test, k_upd = jax.random.split(runner.key, 4)
        runner, episodes, metrics = collect(runner.replace(key=key), k_roll)
        return runner, episodes, metrics, (k_test, k_upd)

    def relabel_test_store_part(carry):
        runner, episodes, metrics, (k_test, k_upd) = carry
        runner, test_metrics = relabel_test_store(runner, episodes, k_test)
        return runner, {**metrics, **test_metrics}, k_upd

    def update_part(carry):
        runner, metrics, k_upd = carry
        runner, upd = update(runner, k_upd)
        metrics = {**metrics, **upd, "k": runner.schedule.k.astype(jnp.float32)}
        return runner.replace(iteration=runner.iteration + 1), metrics

    def evaluate(runner: Runner) -> Dict[str, jax.Array]:
        episodes = rollout_from(env, deterministic, bundle_of(runner), jax.random.key(0), eval_states, t_len)
        return {"eval_success": jnp.mean(episodes.success)}  # is_success at the last step

    trainer = chunked_trainer(init, (collect_part, relabel_test_store_part, update_part), evaluate, c,
                              policy=lambda runner, obs: deterministic(bundle_of(runner), obs, None))
    return trainer._replace(stages={"collect": collect, "relabel_test_store": relabel_test_store,
                                    "update": update, "evaluate": evaluate})
