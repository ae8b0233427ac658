"""One jitted training loop for every discrete-action method of the paper.

    config = DiscreteConfig(rl="dqn", her_prob=0.8, hid="pchid", k_max=5)
    trainer = make_train(env, config)
    runner = jax.vmap(trainer.init)(seed_keys)          # seeds in parallel
    runner, metrics = jax.jit(jax.vmap(trainer.chunk))(runner)   # eval_every iterations + an evaluation

A method is a config: ``rl`` in {"dqn", "none"} (DQN = double DQN with a target
network and epsilon-greedy), ``her_prob`` (0.8 = DQN+HER, "future" relabelling),
``hid`` in {"none", "pchid", "pehid"} with ``test`` and ``k_max``, and, when both
RL and HID are on, ``combine`` in {"joint", "average", "binary_ir",
"continuous_ir"}.  One iteration is

    rollout (num_envs episodes) -> relabel (all k-step pairs) -> TEST -> add to
    buffers -> ``updates_per_iteration`` gradient steps (RL and HID)

inside ``lax.scan``; ``chunk`` runs ``eval_every`` iterations and then a greedy
evaluation on a fixed set of start states.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, ClassVar, Dict, NamedTuple, Optional, Tuple

import jax
import jax.numpy as jnp
import optax
from flax import struct

from envs.core import Discrete, GoalEnv, State
from hid_jax import hid as hidlib
from hid_jax import losses, replay
from hid_jax.networks import Embedding, make_network
from hid_jax.rollout import collect_episodes, epsilon_greedy, first_success_step
from hid_jax.training import Trainer, chunked_trainer, run  # noqa: F401  (the shared chunk loop, re-exported)

RL_CHOICES = ("dqn", "none")
HID_CHOICES = ("none", "pchid", "pehid")
COMBINE_CHOICES = ("joint", "average", "binary_ir", "continuous_ir")
AVERAGE_OUTPUTS = ("raw", "standardised")
TEST_POLICIES = ("hid", "acting")
VIN_CONVS = ("auto", "lax", "shift", "im2col")


@dataclasses.dataclass(frozen=True)
class DiscreteConfig(hidlib.MethodFlags):
    # --- method
    rl: str = "dqn"
    her_prob: float = 0.0
    her_strategy: str = "future"  # or "final"
    hid: str = "none"
    test: str = "interaction"
    test_fraction: float = 1.0  # Interaction TEST: share of each k's pairs rolled (hid.interaction_test)
    # Interaction TEST: the greedy policy it rolls, "hid" the HID net (Algorithm 1's pi) or "acting" the policy
    # that acts (with averaged outputs the mix of Q and HID; alone, the HID net either way)
    test_policy: str = "hid"
    k_max: int = 1
    combine: str = "joint"
    hid_weight: float = 1.0  # joint: weight of the HID loss; average: weight w of the HID logits
    average_outputs: str = "raw"  # average: what is mixed, see average_scores
    ir_scale: float = 0.1  # intrinsic reward scale
    # --- data
    num_envs: int = 1  # episodes collected per iteration
    num_iterations: int = 500
    updates_per_iteration: int = 50
    eval_every: int = 20  # iterations per chunk; an evaluation ends every chunk
    # --- DQN
    gamma: float = 0.9
    lr: float = 1e-3
    batch_size: int = 32
    epsilon: float = 0.1
    target_update_every: int = 100  # gradient steps
    replay_transitions: int = 30_000
    # --- HID
    hid_lr: float = 3e-4
    hid_batch_size: int = 32
    hid_buffer_size: int = 50_000  # per k slot (PCHID) / merged (PEHID)
    hid_sampling: str = "items"  # PCHID's B_1..B_K: "items" uniform over their union, "slots" each B_k alike
    k_growth_threshold: float = hidlib.K_GROWTH_THRESHOLD
    k_growth_window: int = hidlib.K_GROWTH_WINDOW
    # --- RND TEST (hid.rnd_*): keep a k-step pair whose novelty is above rnd_threshold times its
    # predictor's running training loss; the paper's thresholds (0.25-0.30) are on a scale it does not give
    rnd_threshold: float = 10.0
    rnd_lr: float = 1e-3
    rnd_input: str = "goal_offset"  # what the RND nets see of a pair: hid.RND_INPUTS
    # --- networks
    hidden: Tuple[int, ...] = (256,)
    vin_conv: str = "auto"  # VIN convolution implementation, see hid_jax.networks.conv3x3

    VMAPPABLE: ClassVar[Tuple[str, ...]] = ("her_prob", "hid_weight", "ir_scale", "gamma", "lr", "epsilon",
                                            "hid_lr", "k_growth_threshold", "rnd_threshold", "rnd_lr")

    def validate(self) -> None:
        def bad(field, why):
            raise ValueError(f"DiscreteConfig.{field} {why}, got {getattr(self, field)!r}")

        self.validate_method(bad, RL_CHOICES, HID_CHOICES, hidlib.TESTS, COMBINE_CHOICES,
                             "rl='dqn' (HER relabels the RL replay)")
        for f in ("k_max", "num_envs", "num_iterations", "updates_per_iteration", "eval_every", "batch_size",
                  "hid_batch_size", "target_update_every", "k_growth_window"):
            if int(getattr(self, f)) < 1:
                bad(f, "must be >= 1")
        if self.num_iterations % self.eval_every:
            bad("num_iterations", f"must be a multiple of eval_every ({self.eval_every})")
        if not 0.0 <= self.epsilon <= 1.0:
            bad("epsilon", "must be in [0, 1]")
        if self.vin_conv not in VIN_CONVS:
            bad("vin_conv", f"must be one of {VIN_CONVS}")
        if self.average_outputs not in AVERAGE_OUTPUTS:
            bad("average_outputs", f"must be one of {AVERAGE_OUTPUTS}")
        if self.test_policy not in TEST_POLICIES:
            bad("test_policy", f"must be one of {TEST_POLICIES}")
        if self.rnd_input not in hidlib.RND_INPUTS:
            bad("rnd_input", f"must be one of {hidlib.RND_INPUTS}")
        if self.uses_hid and self.test == "rnd":
            if self.k_max < 2:
                bad("k_max", "must be >= 2 with test='rnd' (it judges the k >= 2 pairs)")
            if not self.rnd_threshold > 0:
                bad("rnd_threshold", "must be > 0 (a multiple of the predictor's running loss)")


@struct.dataclass
class Runner:
    """The complete training state of one seed."""

    q_params: Any
    q_target: Any
    q_opt: Any
    hid_params: Any
    hid_opt: Any
    rnd: Optional[hidlib.RNDNets]
    replay: Any
    hid_buffer: Any
    schedule: hidlib.KSchedule
    key: jax.Array
    iteration: jax.Array
    gradient_steps: jax.Array


def average_scores(q: jax.Array, hid_logits: jax.Array, weight, outputs: str = "raw") -> jax.Array:
    """The action scores of combine="average" (greedy acting takes their argmax).

    ``"raw"``: ``Q + w * logits``, as the authors' code.  The two are on unrelated scales
    (cross-entropy logits grow as the HID net fits its data): on GridWorld the HID logits
    spread ~10 over the actions against Q's ~1-3, and the HID net takes most decisions
    (experiments/README.md, "Averaged outputs").  ``"standardised"``:
    each output is first standardised over the actions of its state (zero mean, unit
    spread), so ``w`` weighs the two policies' preferences on one scale.
    """
    if outputs == "raw":
        return q + weight * hid_logits
    if outputs == "standardised":
        def standardise(x):
            return (x - jnp.mean(x, -1, keepdims=True)) / (jnp.std(x, -1, keepdims=True) + 1e-6)

        return standardise(q) + weight * standardise(hid_logits)
    raise ValueError(f"average outputs must be one of {AVERAGE_OUTPUTS}, got {outputs!r}")


def _greedy(apply_scores):
    def policy(params, obs, key):
        del key
        return jnp.argmax(apply_scores(params, obs), axis=-1).astype(jnp.int32)

    return policy


def make_train(env: GoalEnv, config: DiscreteConfig, eval_states: Optional[State] = None,
               eval_budget: Optional[jax.Array] = None, eval_steps: Optional[int] = None) -> Trainer:
    """Build ``init(key)`` and ``chunk(runner)`` for ``config`` on ``env``.

    ``eval_states`` (a batched State) are the fixed evaluation starts; an episode
    succeeds if greedy acting reaches the goal within ``eval_budget`` steps (per
    state; default the episode length).  Default: 256 fresh starts from a fixed key.
    """
    space = config.checked_action_space(env, Discrete, "discrete")
    n_act = space.n
    c = config
    t_len = env.spec.episode_length

    if eval_states is None:
        eval_states = jax.vmap(env.reset)(jax.random.split(jax.random.key(10_007), 256))
    n_eval = eval_states.reward.shape[0]
    if eval_budget is None:
        eval_budget = jnp.full((n_eval,), t_len, jnp.int32)
    eval_steps = int(eval_steps or int(jnp.max(eval_budget)))

    net = make_network(env.name, n_act, c.hidden, c.vin_conv)
    embed = Embedding()
    q_tx = optax.adam(c.lr)
    hid_tx = optax.adam(c.hid_lr)
    rnd_tx = optax.adam(c.rnd_lr)
    pchid = c.hid == "pchid"
    num_slots = c.k_max if pchid else 1
    replay_episodes = max(c.replay_transitions // t_len, c.num_envs)

    # ---------------------------------------------------------------- acting
    averaging = c.uses_rl and c.uses_hid and c.combine == "average"

    def hid_logits(params_q, params_hid, obs):
        return net.apply(params_q if c.shared_network else params_hid, obs)

    def act_scores(bundle, obs):
        q_params, hid_params = bundle
        if not c.uses_rl:
            return net.apply(hid_params, obs)
        q = net.apply(q_params, obs)
        if averaging:
            q = average_scores(q, net.apply(hid_params, obs), c.hid_weight, c.average_outputs)
        return q

    greedy_act = _greedy(act_scores)
    behaviour = epsilon_greedy(greedy_act, c.epsilon, n_act)
    greedy_hid = _greedy(lambda bundle, obs: hid_logits(bundle[0], bundle[1], obs))
    greedy_test = greedy_act if c.test_policy == "acting" else greedy_hid

    # ---------------------------------------------------------------- init
    def init(key: jax.Array) -> Runner:
        k_q, k_hid, k_rnd, _, k_ep, key = jax.random.split(key, 6)  # six: the other streams as before
        example = env.reset(jax.random.key(0))
        example_obs = jax.tree.map(lambda x: x[None], example.obs)
        q_params = net.init(k_q, example_obs)
        hid_params = net.init(k_hid, example_obs) if (c.uses_hid and not c.shared_network) else None
        rnd_on = c.uses_hid and c.test == "rnd"
        rnd = (hidlib.rnd_init(embed, rnd_tx, k_rnd, hidlib.rnd_features(example_obs, c.rnd_input), c.k_max)
               if rnd_on else None)
        example_eps = jax.eval_shape(lambda k: collect_episodes(env, behaviour, (q_params, hid_params), k, 1),
                                     k_ep)  # shapes only: nothing traced into the program
        return Runner(
            q_params=q_params if c.uses_rl or c.shared_network else None,
            q_target=q_params if c.uses_rl else None,
            q_opt=q_tx.init(q_params) if c.uses_rl else None,
            hid_params=hid_params,
            hid_opt=hid_tx.init(hid_params) if hid_params is not None else None,
            rnd=rnd,
            replay=replay.episode_replay_init(example_eps, replay_episodes) if c.uses_rl else None,
            hid_buffer=(replay.item_buffer_init(hidlib.hid_item_shapes(env, example_eps), num_slots, c.hid_buffer_size)
                        if c.uses_hid else None),
            schedule=hidlib.k_schedule_init(1 if pchid else c.k_max, c.k_growth_window),
            key=key,
            iteration=jnp.zeros((), jnp.int32),
            gradient_steps=jnp.zeros((), jnp.int32),
        )

    # ---------------------------------------------------------------- relabel + TEST
    def relabel_and_test(runner: Runner, episodes, key):
        novelty = None
        if c.test == "rnd":
            novelty = lambda obs, k: hidlib.rnd_relative_novelty(
                embed.apply, runner.rnd, hidlib.rnd_features(obs, c.rnd_input), k)
        return hidlib.relabel_test_store(env, runner.hid_buffer, episodes, runner.schedule.k, key, test=c.test,
                                         k_max=c.k_max, slot_per_k=pchid, greedy=greedy_test,
                                         params=(runner.q_params, runner.hid_params), test_fraction=c.test_fraction,
                                         novelty=novelty, rnd_threshold=c.rnd_threshold)

    # ---------------------------------------------------------------- one gradient step
    def q_loss_fn(q_params, runner: Runner, batch: replay.Transitions, hid_obs, hid_action, hid_valid):
        # One call of the online net on [obs, next_obs (, HID obs)]: fewer, larger kernels.
        b = c.batch_size
        parts = [batch.obs, batch.next_obs] + ([hid_obs] if c.shared_network else [])
        online = net.apply(q_params, jax.tree.map(lambda *xs: jnp.concatenate(xs), *parts))
        q, next_online = online[:b], online[b:2 * b]
        next_target = net.apply(runner.q_target, batch.next_obs)
        reward = batch.reward
        if c.uses_hid and c.combine in ("binary_ir", "continuous_ir"):
            logits = net.apply(runner.hid_params, batch.obs)
            reward = reward + losses.intrinsic_reward(logits, batch.action, c.combine.split("_")[0], c.ir_scale)
        targets = losses.double_dqn_targets(reward, batch.terminal, c.gamma, next_online, next_target)
        td = losses.td_loss(q, batch.action, targets)
        hid_loss = jnp.zeros(())
        if c.shared_network:
            hid_loss = losses.hid_cross_entropy(online[2 * b:], hid_action, hid_valid)
        return td + c.hid_weight * hid_loss, (td, hid_loss)

    def hid_loss_fn(hid_params, obs, action, valid):
        return losses.hid_cross_entropy(net.apply(hid_params, obs), action, valid)

    def gradient_step(runner: Runner, key):
        k_rl, k_hid = jax.random.split(key)
        metrics = {}
        hid_loss = jnp.zeros(())
        if c.uses_hid:
            active = jnp.arange(num_slots) < (runner.schedule.k if pchid else num_slots)
            items, valid = replay.item_buffer_sample(runner.hid_buffer, k_hid, c.hid_batch_size, active,
                                                     by=c.hid_sampling)
            hid_obs = hidlib.item_obs(env, items)
            hid_action = items["action"]
        if c.uses_rl:
            batch = replay.episode_replay_sample(runner.replay, env, k_rl, c.batch_size, c.her_prob, c.her_strategy)
            if c.shared_network:
                args = (hid_obs, hid_action, valid)
            else:
                args = (batch.obs, batch.action, jnp.zeros((c.batch_size,), bool))
            (_, (td, joint_hid)), grads = jax.value_and_grad(q_loss_fn, has_aux=True)(runner.q_params, runner, batch, *args)
            updates, q_opt = q_tx.update(grads, runner.q_opt, runner.q_params)
            q_params = optax.apply_updates(runner.q_params, updates)
            steps = runner.gradient_steps + 1
            q_target = jax.tree.map(
                lambda t, p: jnp.where(steps % c.target_update_every == 0, p, t), runner.q_target, q_params
            )
            runner = runner.replace(q_params=q_params, q_opt=q_opt, q_target=q_target)
            metrics["td_loss"] = td
            hid_loss = joint_hid
        if c.uses_hid and not c.shared_network:
            hid_loss, grads = jax.value_and_grad(hid_loss_fn)(runner.hid_params, hid_obs, hid_action, valid)
            updates, hid_opt = hid_tx.update(grads, runner.hid_opt, runner.hid_params)
            runner = runner.replace(hid_params=optax.apply_updates(runner.hid_params, updates), hid_opt=hid_opt)
        if c.uses_hid and c.test == "rnd":
            rnd, metrics["rnd_loss"] = hidlib.rnd_train_step(
                embed.apply, rnd_tx, runner.rnd, hidlib.rnd_features(hid_obs, c.rnd_input), items["k"], valid)
            runner = runner.replace(rnd=rnd)
        if c.uses_hid:
            metrics["hid_loss"] = hid_loss
            if pchid:
                runner = runner.replace(schedule=hidlib.k_schedule_update(
                    runner.schedule, hid_loss, c.k_max, c.k_growth_threshold, valid=valid[0]))
        return runner.replace(gradient_steps=runner.gradient_steps + 1), metrics

    # ---------------------------------------------------------------- one iteration
    def iteration(runner: Runner, _):
        key, k_roll, k_test, k_upd = jax.random.split(runner.key, 4)
        runner = runner.replace(key=key)
        episodes = collect_episodes(env, behaviour, (runner.q_params, runner.hid_params), k_roll, c.num_envs)
        metrics = {"episode_return": jnp.mean(episodes.returns()), "episode_success": jnp.mean(episodes.success)}
        if c.uses_rl:
            runner = runner.replace(replay=replay.episode_replay_add(runner.replay, episodes))
        if c.uses_hid:
            buf, test_metrics = relabel_and_test(runner, episodes, k_test)
            runner = runner.replace(hid_buffer=buf)
            metrics.update(test_metrics)
        runner, upd = jax.lax.scan(gradient_step, runner, jax.random.split(k_upd, c.updates_per_iteration))
        metrics.update({name: jnp.mean(v) for name, v in upd.items()})
        metrics["k"] = runner.schedule.k.astype(jnp.float32)
        return runner.replace(iteration=runner.iteration + 1), metrics

    def evaluate(runner: Runner) -> Dict[str, jax.Array]:
        first = first_success_step(env, greedy_act, (runner.q_params, runner.hid_params), jax.random.key(0),
                                   eval_states, eval_steps)
        out = {"eval_success": jnp.mean((first <= eval_budget).astype(jnp.float32))}
        if averaging:
            out.update(averaging_diagnostics(runner))
        return out

    def averaging_diagnostics(runner: Runner) -> Dict[str, jax.Array]:
        # On the evaluation starts: the spread (max - min over actions) of each output, and how
        # often the mixed policy's action is each part's own greedy action.
        q = net.apply(runner.q_params, eval_states.obs)
        logits = net.apply(runner.hid_params, eval_states.obs)
        mixed = jnp.argmax(average_scores(q, logits, c.hid_weight, c.average_outputs), -1)

        def spread(x):
            return jnp.mean(jnp.max(x, -1) - jnp.min(x, -1))

        return {"eval_q_spread": spread(q), "eval_hid_spread": spread(logits),
                "eval_follows_hid": jnp.mean(mixed == jnp.argmax(logits, -1)),
                "eval_follows_q": jnp.mean(mixed == jnp.argmax(q, -1))}

    return chunked_trainer(init, iteration, evaluate, c,
                           policy=lambda runner, obs: greedy_act((runner.q_params, runner.hid_params), obs, None))
