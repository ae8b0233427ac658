"""What the four Fetch experiments share: the method tables, the options, the run, the table.

Each ``experiments/fetch_<task>.py`` names its task, methods, figures and presets and
calls :func:`main`.  A method is a :class:`Method`: the trainer family that trains it
(``"ddpg"``: :mod:`hid_jax.continuous`, DDPG / DDPG+HER / PCHID / PEHID; ``"ppo"``:
:mod:`hid_jax.ppo`) and the overrides of that family's config.  Every family's
``chunk`` returns the same metrics, so :func:`experiments.common.run_methods` trains
and summarises all of them alike.

Budget.  ``--steps`` is the env steps per seed; an iteration collects ``--num-envs``
whole episodes of 50 steps, so ``num_iterations = steps / (num_envs * 50)`` (which must
be a whole multiple of ``--eval-every``).  Defaults: ``--preset quick`` on a CPU-only
JAX backend (a few envs, a budget of minutes); on a GPU ``--preset gpu`` for the Table-1 tasks
(:data:`GPU_TABLE1`: the measured layout, 1,024 envs per iteration) and ``--preset paper`` for
FetchReach.  The Table-1 tasks' ``paper`` preset keeps baselines' 40 envs per iteration.

CPU.  XLA's CPU compiler takes tens of minutes on a *vmapped* MJX step (envs/fetch/README.md,
"CPU notes") while the unbatched step compiles in under a minute.  ``--batching
sequential`` (the default on a CPU backend) therefore runs a batch of env steps or
observations as a ``lax.map`` over unbatched ones (:func:`sequential_physics`):
the same results, one compiled physics body.  On a GPU the batch is vmapped.
"""

from __future__ import annotations

import copy
import dataclasses
import importlib
import math
import os
import sys
import time
from typing import Any, Callable, Dict, Mapping, Optional, Sequence, Tuple

import jax
import jax.numpy as jnp
import numpy as np

from experiments import common
from hid_jax import losses, replay, runs, training
from hid_jax.cli import field, parse_config

EPISODE_LENGTH = 50  # every Fetch task (gymnasium-robotics' max_episode_steps)
PAPER_STEPS = 1_250_000  # Table 1's budget: 13 epochs of Plappert et al. (2018)
BATCHING_CHOICES = ("auto", "vmap", "sequential")
PHYSICS_FIELDS = ("iterations", "ls_iterations", "substeps", "finger_condim", "solve_head")  # FetchConfig levers (--physics)


# --------------------------------------------------------------------------- methods
@dataclasses.dataclass(frozen=True)
class Method:
    """A trainer family and the overrides of its config (fields of that family's config class)."""

    family: str  # "ddpg" (hid_jax.continuous) or "ppo" (hid_jax.ppo)
    overrides: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    note: str = ""
    # Set last, over the experiment's options too: the fields of a --methods variant (with_variants)
    fixed: Mapping[str, Any] = dataclasses.field(default_factory=dict)


@dataclasses.dataclass(frozen=True)
class Family:
    module: str  # provides make_train(env, config) and the config class
    config_class: str


FAMILIES = {"ddpg": Family("hid_jax.continuous", "ContinuousConfig"), "ppo": Family("hid_jax.ppo", "PPOConfig")}


def family_module(family: str):
    """The family's module, or None where it is not in this checkout (PPO before hid_jax/ppo.py)."""
    try:
        return importlib.import_module(FAMILIES[family].module)
    except ImportError:
        return None


HER = dict(her_prob=0.8)
PEHID = dict(hid="pehid", test="interaction", k_max=3)
PCHID = dict(hid="pchid", test="interaction", k_max=5)

# Paper Table 1 (FetchPush / FetchSlide / FetchPickAndPlace, success after 1.25M env steps).
# "PEHID" is PEHID combined with DDPG+HER by joint training (one actor, DDPG actor loss +
# hid_weight * HID MSE): the paper's Fig. 5 finds joint training best and tuning-free.
TABLE1_METHODS: Dict[str, Method] = {
    "DDPG": Method("ddpg"),
    "DDPG+HER": Method("ddpg", HER),
    "PPO": Method("ppo"),
    "PEHID": Method("ddpg", dict(HER, combine="joint", **PEHID), "PEHID (Interaction TEST) + DDPG+HER, joint"),
    "PEHID alone": Method("ddpg", dict(rl="none", **PEHID), "the HID policy acting alone, DDPG's exploration"),
}
TABLE1 = ["DDPG", "DDPG+HER", "PPO", "PEHID"]
TABLE1_PAPER = {
    "FetchPush": {"PPO": 0.00, "DDPG": 0.08, "DDPG+HER": 1.00, "PEHID": 0.95},
    "FetchSlide": {"PPO": 0.00, "DDPG": 0.03, "DDPG+HER": 0.30, "PEHID": 0.38},
    "FetchPickAndPlace": {"PPO": 0.00, "DDPG": 0.05, "DDPG+HER": 0.60, "PEHID": 0.75},
}

# Paper Fig. 4 and Fig. 5c (FetchReach, PPO-based; training success / reward per episode).
REACH_METHODS: Dict[str, Method] = {
    "PPO": Method("ppo"),
    "PPO r10": Method("ppo", dict(success_reward=10.0), "PPO sees 10 instead of 0 at success"),
    "PPO+HER": Method("ppo", HER, "the paper's 'HER': PPO with whole episodes relabelled"),
    "PCHID": Method("ppo", dict(rl="none", **PCHID), "PCHID alone (Fig. 5c 'Only PCHID'), PPO's budget"),
    "PCHID+PPO": Method("ppo", dict(combine="joint", **PCHID), "joint training (Fig. 5c 'Joint Train')"),
    "PCHID+HER": Method("ppo", dict(HER, combine="joint", **PCHID), "PCHID + PPO-based HER, joint"),
    "PCHID+PPO average": Method("ppo", dict(combine="average", hid_weight=0.5, **PCHID),
                                "Fig. 5c 'Average Output', w = 0.5"),
    # Beyond the paper: the off-policy family on Reach.
    "DDPG+HER": Method("ddpg", HER),
    "PCHID (DDPG noise)": Method("ddpg", dict(rl="none", **PCHID), "PCHID alone with DDPG's exploration"),
    # Training success is that of the acting policy (std 1 in the unit action box for PCHID): this one
    # acts with less noise. On Reach its steps then stay below the 5 cm threshold, every one-step pair
    # is trivial and nothing is learned (experiments/README.md, session 19).
    "PCHID std 0.2": Method("ppo", dict(rl="none", init_log_std=math.log(0.2), **PCHID),
                            "PCHID alone exploring with Gaussian std 0.2 instead of PPO's initial 1"),
}
# Beyond the paper: the std schedule.  PCHID's acting noise is std 1 in the unit action box (PPO's initial
# log-std, which PPO's own learning barely moves in 200 episodes: -0.01 at episode 200), and the std-1 noise
# keeps a trained mean from finishing on the goal (benchmarks.reach_noise_probe: its final-step success is
# 1.00 at std 0.25 and 0.77 at std 1).  Each "<method> std 1 to 0.2" is that method with the log-std
# scheduled instead: it starts at std 1, which collects the large steps that make non-trivial pairs, and
# narrows log-linearly to DDPG's 0.2 by the last iteration (PPO no longer learns it).  "PPO+HER" is the
# control: the same schedule without PCHID.
STD_SCHEDULE = dict(final_log_std=math.log(0.2))
REACH_METHODS.update({
    f"{name} std 1 to 0.2": Method(REACH_METHODS[name].family, {**REACH_METHODS[name].overrides, **STD_SCHEDULE}, note)
    for name, note in (
        ("PCHID", "PCHID alone, exploration std narrowing log-linearly from 1 to 0.2 over the run"),
        ("PCHID+HER", "PCHID+HER, PPO's std scheduled from 1 to 0.2 instead of learned"),
        ("PCHID+PPO", "joint training, PPO's std scheduled from 1 to 0.2"),
        ("PCHID+PPO average", "averaged outputs (w = 0.5), PPO's std scheduled from 1 to 0.2"),
        ("PPO+HER", "PPO+HER, its std scheduled from 1 to 0.2 instead of learned"),
    )
})
REACH_FIG4 = ["PPO", "PPO r10", "PPO+HER", "PCHID", "PCHID+PPO", "PCHID+HER"]
REACH_FIG5C = ["PCHID+PPO", "PCHID+PPO average", "PCHID"]
REACH_PAPER = {"PCHID": ">= 0.97 training success by episode 200 (0.83 at 100)",
               "PCHID+HER": "1.00 training success by episode ~216", "PPO": "stays ~0.14", "PPO+HER": "stays ~0.14"}
# a std-schedule variant is compared with the paper's claim for its base method
REACH_PAPER.update({f"{name} std 1 to 0.2": f"{name}: {REACH_PAPER[name]}" for name in ("PCHID", "PCHID+HER", "PPO+HER")})


def available(methods: Mapping[str, Method]) -> Dict[str, Method]:
    return {n: m for n, m in methods.items() if family_module(m.family) is not None}


def with_variants(requested: str, methods: Mapping[str, Method]) -> Dict[str, Method]:
    """``methods`` plus the variants that ``--methods`` names: ``NAME[field=value;...]``
    (:func:`experiments.common.parse_variant`) is method NAME with those fields of its family's
    config set last (over the experiment's options too), e.g. ``PEHID[hid_weight=0.1]``.  With
    ``--vmap-methods true``, a variant that differs from its base only in the config's
    ``VMAPPABLE`` fields trains with it as one program: a hyperparameter sweep from the command line."""
    out = dict(methods)
    for part in (p.strip() for p in requested.split(",")):
        base, fixed = common.parse_variant(part, methods)
        if fixed:
            out[part] = dataclasses.replace(methods[base], fixed={**methods[base].fixed, **fixed})
    return out


# --------------------------------------------------------------------------- options
@dataclasses.dataclass(frozen=True)
class FetchExperiment(common.PCHIDExperimentConfig):
    """Options of every Fetch experiment (defaults: the paper preset)."""

    out: str = field("runs/fetch", "run folder (summary.json, curves.json, results.md, PNG plots)")
    seeds: int = field(3, "seeds, trained in parallel under vmap")
    methods: str = field("all", "comma-separated method names or figure keys; NAME[field=value;...] is method "
                                "NAME with those config fields set (e.g. PEHID[hid_weight=0.1])")
    parallel_methods: int = field(4, "methods trained at once (host threads); >1 helps on a GPU")
    # Off here: a Fetch method fills a GPU by itself, and experiments.render restores one
    # method's checkpoint, not a group's.
    vmap_methods: bool = field(False, "train methods that differ only in numeric hyperparameters as one vmapped "
                                      "program (experiments.render cannot render such a group's methods)")
    steps: int = field(PAPER_STEPS, "env steps per seed and method (a multiple of --num-envs x 50)")
    num_envs: int = field(40, "episodes collected in parallel per iteration and seed")
    eval_every: int = field(25, "iterations between evaluations (one progress update each)")
    eval_episodes: int = field(200, "fixed evaluation episodes (deterministic policy; >= 100)")
    updates_per_iteration: int = field(40, "DDPG gradient steps per iteration (baselines: 40 per cycle)")
    batch_size: int = field(4864, "DDPG batch (baselines: 256 per worker x 19 workers, gradients averaged)")
    target_update_every: int = field(40, "DDPG gradient steps between polyak updates of the targets "
                                         "(baselines: 40, once per cycle)")
    hidden: Tuple[int, ...] = field((256, 256, 256), "DDPG actor / critic / HID hidden layers")
    replay_transitions: int = field(0, "DDPG replay capacity in transitions; 0 = every step of the run")
    hid_batch_size: int = field(256, "HID batch per gradient step")
    hid_buffer_size: int = field(200_000, "HID buffer (PEHID: merged; PCHID: per k)")
    k_max: int = field(3, "largest k of the k-step HID pairs (PEHID: fixed; PCHID: the cap of K)")
    test_fraction: float = field(1.0, "share of each k's pairs the Interaction TEST rolls, those that can pass "
                                      "first (1 = all; on Fetch most pairs are trivial, so 0.25 is usually exact)")
    effect_tolerance: float = field(0.0, "beyond the paper: keep a HID pair only if zeroing its action a_t moves "
                                         "the object's end >= this many metres (hid.action_effect_test; 0 = off)")
    hid_sampling: str = field("items", "PCHID's buffers B_1..B_K: 'items' samples their union uniformly, "
                                       "'slots' each B_k equally often (PEHID has one buffer)")
    hid_inert_actions: str = field("fit", "beyond the paper: 'skip' leaves the gripper's a[3] out of the HID loss "
                                          "where block_gripper makes the dynamics ignore it (Reach, Push, Slide; "
                                          "an error on PickAndPlace), 'fit' keeps every dim as the paper does")
    hid_weight: float = field(1.0, "weight of the HID loss in the joint methods")
    physics: str = field("", "Fetch physics overrides, comma-separated k=v of FetchConfig's "
                             f"{', '.join(PHYSICS_FIELDS)}, or 'fast' (envs.fetch.FAST_PHYSICS: 10 substeps, "
                             "a 4-step line search, 2.6x the env steps/s at 16k envs; default: "
                             "gymnasium-robotics' 20 substeps; envs/fetch/README.md gives each lever's parity)")
    batching: str = field("auto", "how a batch of envs is stepped: vmap, sequential (lax.map; fast to compile "
                                  "on a CPU) or auto (sequential on a CPU backend, vmap elsewhere)")
    compile_cache: str = field("~/.cache/hid-jax/xla", "persistent XLA compilation cache ('' = off): a rerun "
                                                         "skips the minutes of compiling")

    @property
    def iterations(self) -> int:
        return self.steps // (self.num_envs * EPISODE_LENGTH)

    def validate(self) -> None:
        super().validate()
        for name in ("steps", "num_envs", "eval_every", "updates_per_iteration", "target_update_every", "batch_size",
                     "hid_batch_size", "hid_buffer_size", "k_max"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}")
        if self.eval_episodes < 100:
            raise ValueError(f"--eval-episodes must be >= 100 (Plappert et al.), got {self.eval_episodes}")
        if not 0.0 < self.test_fraction <= 1.0:
            raise ValueError(f"--test-fraction must be in (0, 1], got {self.test_fraction}")
        if not self.effect_tolerance >= 0:
            raise ValueError(f"--effect-tolerance must be >= 0 (0 = off), got {self.effect_tolerance}")
        if self.hid_sampling not in replay.SLOT_SAMPLING:
            raise ValueError(f"--hid-sampling must be one of {replay.SLOT_SAMPLING}, got {self.hid_sampling!r}")
        if self.hid_inert_actions not in losses.HID_INERT_ACTIONS:
            raise ValueError(f"--hid-inert-actions must be one of {losses.HID_INERT_ACTIONS}, "
                             f"got {self.hid_inert_actions!r}")
        if self.hid_weight < 0:
            raise ValueError(f"--hid-weight must be >= 0, got {self.hid_weight}")
        if self.replay_transitions < 0:
            raise ValueError(f"--replay-transitions must be >= 0, got {self.replay_transitions}")
        if not self.hidden or any(w < 1 for w in self.hidden):
            raise ValueError(f"--hidden must be positive widths, got {self.hidden}")
        parse_physics(self.physics)
        if self.batching not in BATCHING_CHOICES:
            raise ValueError(f"--batching must be one of {list(BATCHING_CHOICES)}, got {self.batching!r}")
        per_iteration = self.num_envs * EPISODE_LENGTH
        if self.steps % per_iteration:
            raise ValueError(f"--steps ({self.steps}) must be a multiple of --num-envs x {EPISODE_LENGTH} "
                             f"= {per_iteration} (an iteration collects --num-envs whole episodes)")
        if self.iterations < self.eval_every:
            raise ValueError(f"--steps ({self.steps}) is too small: {self.iterations} iterations of {per_iteration} "
                             f"steps, fewer than --eval-every ({self.eval_every})")
        if self.iterations % self.eval_every:
            raise ValueError(f"--eval-every ({self.eval_every}) must divide the {self.iterations} iterations "
                             f"(--steps / (--num-envs x {EPISODE_LENGTH}))")


# --------------------------------------------------------------------------- configs
def method_config(method: Method, exp: FetchExperiment) -> Any:
    """The family config of ``method`` under the experiment's budget and options."""
    module = family_module(method.family)
    if module is None:
        raise ValueError(f"--methods: {method.family!r} methods need {FAMILIES[method.family].module} "
                         f"(not in this checkout)")
    cls = getattr(module, FAMILIES[method.family].config_class)
    values: Dict[str, Any] = dict(num_envs=exp.num_envs, num_iterations=exp.iterations, eval_every=exp.eval_every,
                                  eval_episodes=exp.eval_episodes, hid_batch_size=exp.hid_batch_size,
                                  hid_buffer_size=exp.hid_buffer_size)
    if method.family == "ddpg":
        values.update(updates_per_iteration=exp.updates_per_iteration, batch_size=exp.batch_size, hidden=exp.hidden,
                      target_update_every=exp.target_update_every, replay_transitions=exp.replay_transitions or exp.steps)
    values.update(method.overrides)
    if values.get("hid", "none") != "none":
        values.update(k_max=exp.k_max, test_fraction=exp.test_fraction, hid_sampling=exp.hid_sampling,
                      effect_tolerance=exp.effect_tolerance, hid_inert_actions=exp.hid_inert_actions,
                      **exp.curriculum())
        if values.get("rl") != "none" and values.get("combine", "joint") == "joint":
            values["hid_weight"] = exp.hid_weight
    unknown = sorted(set(values) - {f.name for f in dataclasses.fields(cls)})
    if unknown:
        raise ValueError(f"{cls.__name__} has no field(s) {unknown} (method table of experiments/fetch_common.py)")
    config = common.with_variant_fields(cls(**values), method.fixed)  # set last, over the options too
    config.validate()
    return config


def select(exp: FetchExperiment, methods: Mapping[str, Method], figures: Mapping[str, Sequence[str]]) -> list:
    """``--methods`` resolved; 'all' and figure keys skip families missing here, named methods fail."""
    names = common.select_methods(exp.methods, methods, figures)
    explicit = {p.strip() for p in exp.methods.split(",")} & set(methods)
    missing = [n for n in names if family_module(methods[n].family) is None]
    for n in missing:
        if n in explicit:
            raise ValueError(f"--methods: {n!r} needs {FAMILIES[methods[n].family].module}, not in this checkout")
    names = [n for n in names if n not in missing]
    if not names:
        raise ValueError("--methods selects no method that this checkout can train")
    return names


# --------------------------------------------------------------------------- the env
def sequential_batching(fn: Callable) -> Callable:
    """``fn`` whose ``vmap`` is a ``lax.map`` of the unbatched ``fn`` (nested vmaps nest maps).

    Same values as vmapping ``fn``; only one unbatched body is compiled, which is what
    keeps MJX compilation on the CPU at seconds instead of tens of minutes.
    """

    @jax.custom_batching.custom_vmap
    def mapped(*args):
        return fn(*args)

    @mapped.def_vmap
    def rule(axis_size, in_batched, *args):
        full = jax.tree.map(lambda b, x: x if b else jnp.broadcast_to(x, (axis_size,) + jnp.shape(x)),
                            list(in_batched), list(args))
        out = jax.lax.map(lambda a: mapped(*a), tuple(full))
        return out, jax.tree.map(lambda _: True, out)

    return mapped


def sequential_physics(env):
    """A copy of a Fetch env whose physics (``_transition``, ``_observation``: everything
    ``step``, ``reset``, ``observe``, ``restore`` and ``with_goal`` compute with MJX) runs
    batches sequentially (:func:`sequential_batching`)."""
    out = copy.copy(env)
    for name in ("_transition", "_observation"):
        setattr(out, name, sequential_batching(getattr(type(env), name).__get__(env)))
    return out


def parse_physics(text: str) -> Dict[str, int]:
    """``"ls_iterations=4,substeps=10"`` -> ``{"ls_iterations": 4, "substeps": 10}``; '' -> {};
    the item ``fast`` stands for ``envs.fetch.FAST_PHYSICS`` (10 substeps, a 4-step line search).
    ValueError on a bad item or on values FetchConfig rejects (its own checks, before any compile)."""
    from envs.fetch.env import FAST_PHYSICS, FetchConfig

    overrides: Dict[str, int] = {}
    for item in filter(None, (part.strip() for part in text.split(","))):
        for name, value in (FAST_PHYSICS.items() if item == "fast" else [_physics_lever(item)]):
            if name in overrides:
                raise ValueError(f"--physics: {name} is given twice")
            overrides[name] = value
    try:
        FetchConfig(**overrides).validate()
    except ValueError as err:
        raise ValueError(f"--physics: {err}") from None
    return overrides


def _physics_lever(item: str) -> Tuple[str, int]:
    """One ``k=v`` item of ``--physics``: (name, integer value)."""
    name, sep, value = item.partition("=")
    name = name.strip()
    if not sep or name not in PHYSICS_FIELDS:
        raise ValueError(f"--physics: {item!r} is neither 'fast' nor k=v with k one of {list(PHYSICS_FIELDS)}")
    try:
        return name, int(value)
    except ValueError:
        raise ValueError(f"--physics: {name} must be an integer, got {value.strip()!r}") from None


def make_env(task: str, batching: str = "auto", physics: str = ""):
    """The Fetch env of ``task`` with ``--physics`` overrides, stepped as ``batching`` says."""
    import envs

    env = envs.make(task, **parse_physics(physics))
    assert env.spec.episode_length == EPISODE_LENGTH, env.spec
    if batching == "sequential" or (batching == "auto" and jax.default_backend() == "cpu"):
        env = sequential_physics(env)
    return env


# --------------------------------------------------------------------------- running
def status(name: str, config: Any, i: int, metrics: Dict[str, Any]) -> str:
    """Progress line after a chunk: env steps so far, training and evaluation success (K for PCHID)."""
    steps = (i + 1) * config.eval_every * config.num_envs * EPISODE_LENGTH
    total = config.num_iterations * config.num_envs * EPISODE_LENGTH
    train = float(jnp.mean(metrics["train"]["episode_success"]))
    line = (f"{_k(steps)}/{_k(total)} steps  train success {train:.2f}  "
            f"eval success {float(jnp.mean(metrics['eval_success'])):.2f}")
    if getattr(config, "hid", "none") == "pchid" and "k" in metrics["train"]:
        line += f"  K {float(jnp.mean(metrics['train']['k'][..., -1])):.0f}"
    return line


def _k(n: int) -> str:
    return f"{n / 1e6:.2f}M" if n >= 1e6 else f"{n / 1e3:.1f}k"


def default_preset(presets: Mapping[str, Mapping[str, Any]], backend: str) -> str:
    """'quick' on a CPU; elsewhere 'gpu' where the experiment has one, else 'paper'."""
    return "quick" if backend == "cpu" else ("gpu" if "gpu" in presets else "paper")


def presets_for_backend(presets: Mapping[str, Mapping[str, Any]], backend: str) -> Dict[str, Mapping[str, Any]]:
    """The presets with the backend's default (:func:`default_preset`) first."""
    first = default_preset(presets, backend)
    return {first: presets[first], **{k: v for k, v in presets.items() if k != first}}


def success_at_episode(result: Dict[str, Any], episode: int, window: int = 50) -> Optional[float]:
    """Mean training success over the ``window`` episodes up to ``episode`` (seed mean), if trained that far."""
    per_seed = np.asarray(result["curves"]["train_success_per_seed"], np.float64)  # (seeds, iterations)
    per_iteration = result["episodes"] / per_seed.shape[1]
    end = int(round(episode / per_iteration))
    if end < 1 or end > per_seed.shape[1]:
        return None
    start = max(0, end - max(1, int(round(window / per_iteration))))
    return float(per_seed[:, start:end].mean())


SUCCESS_TARGET = 0.9


def first_reaching(result: Dict[str, Any], target: float) -> Optional[Dict[str, float]]:
    """The first evaluation whose seed-mean success is >= ``target``: its env steps per seed and the
    method's wall-clock then (compilation included), or None if none is.

    Success rates are stored as float32 fractions of whole episodes (180 / 200 is 0.89999998), so
    the comparison allows 1e-6: a rate equal to ``target`` reaches it."""
    mean = np.asarray(result["curves"]["eval_success_per_seed"], np.float64).mean(axis=0)
    hits = np.flatnonzero(mean >= target - 1e-6)
    if not hits.size:
        return None
    i = int(hits[0])
    times = result["curves"].get("wall_clock_s") or [float("nan")] * mean.size
    return {"env_steps": int(result["curves"]["env_steps"][i]), "wall_clock_s": float(times[i])}


def enable_compile_cache(path: str) -> None:
    if path and not os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        jax.config.update("jax_compilation_cache_dir", os.path.expanduser(path))


def main(task: str, experiment: str, methods: Mapping[str, Method], figure_keys: Mapping[str, Sequence[str]],
         figures: Mapping[str, Dict[str, Any]], presets: Mapping[str, Mapping[str, Any]],
         paper: Mapping[str, Any], argv: Optional[Sequence[str]], doc: str,
         config_class: type = FetchExperiment, paper_steps: Optional[int] = PAPER_STEPS) -> dict:
    """Parse the options (exit 2 on bad ones, before compiling), train, write the run folder, print the table.

    ``paper_steps``: the env-step budget the ``paper`` values were measured at (Table 1's 1.25M), or
    None where they are per training episode (FetchReach: the 'train success ep' columns).
    """
    common.join_processes()  # several processes of one run (JAX_COORDINATOR_ADDRESS ...); else nothing
    backend = jax.default_backend()
    description = (doc + f"\nDefault preset: 'quick' on a CPU-only JAX backend, '{default_preset(presets, 'gpu')}' "
                         f"on a GPU (chosen by jax.default_backend(); here: {backend}).\n")

    @dataclasses.dataclass(frozen=True)
    class Options(config_class):
        def validate(self) -> None:
            super().validate()
            from envs.fetch.model import TASKS

            if self.hid_inert_actions == "skip" and not TASKS[task].inert_action_dims:
                raise ValueError(f"--hid-inert-actions skip: {task} moves its gripper (no block_gripper), so no "
                                 f"action dim is inert; use 'fit'")
            variants = with_variants(self.methods, methods)
            common.validate_methods(select(self, variants, figure_keys), lambda name: method_config(variants[name], self))

    Options.__name__ = config_class.__name__
    exp = parse_config(Options, presets_for_backend(presets, backend), argv, description=description,
                       prog=f"python -m experiments.{experiment}")
    enable_compile_cache(exp.compile_cache)
    run_dir = runs.prepare_run_dir(exp.out, exp.overwrite, resume=bool(exp.resume))
    runs.save_config(run_dir, exp, resume=bool(exp.resume))
    methods = with_variants(exp.methods, methods)
    names = select(exp, methods, figure_keys)
    figures = common.figures_with_variants(figures, names)
    env = make_env(task, exp.batching, exp.physics)
    configs = {n: method_config(methods[n], exp) for n in names}
    runs.say(f"{experiment}: {', '.join(names)}; {exp.seeds} seeds x {_k(exp.steps)} env steps "
             f"({exp.iterations} iterations of {exp.num_envs} episodes) on {runs.device_description()}", flush=True)
    if jax.default_backend() == "cpu":
        runs.say("compiling each method's training chunk first: minutes on a CPU, no progress meanwhile"
                 + (f"; reruns load it from {exp.compile_cache}" if exp.compile_cache else ""), flush=True)
    start = time.time()
    make_trainer = lambda name, config: family_module(methods[name].family).make_train(env, config)
    # The trainers draw their evaluation episodes from a fixed key: the set is fixed by the
    # env (in the fingerprint) and eval_episodes (in the trainer config).
    with runs.exit_codes(run_dir), training.stop_on_signals():
        results = common.run_methods(env, configs, exp.seeds, exp.seed, parallel=exp.parallel_methods,
                                     vmap_methods=exp.vmap_methods, run_dir=run_dir, make_trainer=make_trainer, status=status,
                                     eval_fingerprint="trainer default eval key", **exp.run_options())
    at_paper_budget = paper_steps is not None and exp.steps == paper_steps
    rows = []
    for name, r in results.items():
        ref, shown = common.paper_value(paper, name)  # a variant NAME[...]: NAME's, so labelled
        r["family"] = methods[name].family
        if ref is not None:
            r["paper"] = ref
        row = {"method": name, "family": methods[name].family,
               "success (ours)": f"{r['success_mean']:.2f} ± {r['success_std']:.2f}",
               "per seed": " / ".join(f"{x:.3f}" for x in r["success_per_seed"]), "paper": shown,
               "seeds": r["seeds"], "env steps": r["env_steps"], "wall-clock s": f"{r['wall_clock_s']:.0f}"}
        first = first_reaching(r, SUCCESS_TARGET)
        r[f"first_success_{SUCCESS_TARGET}"] = first
        row[f"first eval >= {SUCCESS_TARGET}"] = "-" if first is None else \
            f"{_k(first['env_steps'])} steps, {first['wall_clock_s']:.0f} s"
        for episode in (100, 200):
            value = success_at_episode(r, episode)
            if value is not None:
                r[f"train_success_ep{episode}"] = value
                row[f"train success ep {episode}"] = f"{value:.2f}"
        rows.append(row)
    columns = [c for c in ("method", "family", "success (ours)", "per seed", "paper", "train success ep 100",
                           "train success ep 200", f"first eval >= {SUCCESS_TARGET}", "seeds", "env steps",
                           "wall-clock s") if any(c in r for r in rows)]
    table = common.markdown_table(rows, columns)
    heading = (f"# {task}: success of the deterministic policy on {exp.eval_episodes} fixed episodes after "
               f"{_k(exp.steps)} env steps per seed (mean ± std over {exp.seeds} seeds)\n\n")
    if paper_steps is None:
        heading += "The paper's values are training success by episode: compare the 'train success ep' columns.\n\n"
    elif not at_paper_budget:
        heading += f"The paper's values are at {_k(paper_steps)} env steps; this run used {_k(exp.steps)}.\n\n"
    figs = {t: (f if at_paper_budget else {k: v for k, v in f.items() if k != "reference"}) for t, f in figures.items()}
    if runs.is_primary():  # the table before the plots, which are the slow part
        (run_dir / "results.md").write_text(heading + table)
    summary = common.write_outputs(run_dir, experiment, exp, results, time.time() - start, figs,
                                   extra={"task": task, "table": rows, "paper_env_steps": paper_steps})
    runs.say(table, end="")
    runs.say(f"results in {run_dir}")
    return summary


def figures_for(task: str, methods: Sequence[str], reference: Mapping[str, float]) -> Dict[str, Dict[str, Any]]:
    """The Table-1 tasks' plots: evaluation success vs env steps, training success vs env steps."""
    return {
        f"{task}: success vs env steps": {"file": "success_vs_steps.png", "metric": "eval_success", "x": "env_steps",
                                          "methods": list(methods), "reference": dict(reference)},
        f"{task}: training success": {"file": "train_success_vs_steps.png", "metric": "train_success",
                                      "x": "env_steps", "methods": list(methods), "smooth": 5},
    }


def table1_main(task: str, experiment: str, argv: Optional[Sequence[str]], doc: str,
                quick: Mapping[str, Any]) -> dict:
    """A Table-1 task (Push, Slide, PickAndPlace): the methods, plots and presets they share."""
    presets = {"paper": dict(out=f"runs/{experiment}", methods="table1"),
               "gpu": dict(out=f"runs/{experiment}-gpu", methods="table1", **GPU_TABLE1),
               "quick": dict(out=f"runs/{experiment}-quick", **quick)}
    return main(task, experiment, TABLE1_METHODS, {"table1": TABLE1}, figures_for(task, list(TABLE1_METHODS),
                TABLE1_PAPER[task]), presets, TABLE1_PAPER[task], argv, doc)


# The GPU preset of the Table-1 tasks (the default on a GPU): the paper's methods, seeds and replay ratio
# in the layout of the measured Table 1 figures (experiments/README.md): 1,024 episodes per iteration and
# seed, 1,024 gradient steps of batch 4,864 (97 sampled per collected transition, as baselines' HER; 800
# of 4,096 halved DDPG+HER's FetchSlide success), 1.28M env steps (25 iterations, the first multiple of
# 51.2k above 1.25M), an evaluation every 5 iterations, the Interaction TEST on a quarter of each k's
# pairs (those that can pass first), the parts compiled apart.  The `paper` preset keeps baselines'
# own layout (40 episodes per iteration, 625 iterations): the same ratio, ~25x more iterations.
GPU_TABLE1 = dict(num_envs=1024, steps=1_280_000, eval_every=5, updates_per_iteration=1024, batch_size=4864,
                  test_fraction=0.25, compile_apart=True)

# The CPU-sized preset of the Table-1 tasks: PEHID (it runs every part of DDPG+HER too), 1 seed, 2 envs,
# 1,000 env steps in 2 chunks.  Compiling dominates (minutes on 2 cores); each 100-episode evaluation
# is 5,000 env steps, more than the training itself; a second method would double the compile.
QUICK_TABLE1 = dict(seeds=1, methods="PEHID", parallel_methods=1, steps=1_000, num_envs=2, eval_every=5,
                    eval_episodes=100, batch_size=256, hidden=(64, 64), hid_buffer_size=20_000)


if __name__ == "__main__":  # pragma: no cover
    sys.exit("run one of: python -m experiments.fetch_reach | fetch_push | fetch_slide | fetch_pick_and_place")
