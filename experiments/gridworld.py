"""GridWorld 16x16 (VIN maps): the paper's Fig. 3a-d and Fig. 5a.

    python -m experiments.gridworld --preset quick          # a few minutes on a 2-core CPU
    python -m experiments.gridworld --preset paper          # 500 episodes, 10 seeds, 1000 test maps

Each method trains for ``episodes`` episodes (one new map each) and is evaluated
every ``eval_every`` episodes on a fixed set of unseen maps: success = the greedy
policy reaches the goal within VIN's budget, 2n + 1 moves for an optimal path of n
(``GridWorld.evaluation_budget``: VIN's test rollout holds twice the optimal path's states).
"""

from __future__ import annotations

import dataclasses
import sys
import time
from typing import Dict

import jax
import jax.numpy as jnp

import envs
from experiments import common
from hid_jax import discrete, replay, runs, training
from hid_jax import hid as hidlib
from hid_jax.cli import field, parse_config
from hid_jax.discrete import DiscreteConfig

PCHID5 = dict(hid="pchid", k_max=5)
METHODS: Dict[str, dict] = {
    # Fig. 3a: combined with DQN / DQN+HER by averaged outputs (weight 1)
    "DQN": dict(rl="dqn"),
    "DQN+HER": dict(rl="dqn", her_prob=0.8),
    "PCHID-1+DQN": dict(rl="dqn", hid="pchid", k_max=1, combine="average"),
    "PCHID-1+HER": dict(rl="dqn", her_prob=0.8, hid="pchid", k_max=1, combine="average"),
    "PCHID-5+HER": dict(rl="dqn", her_prob=0.8, combine="average", **PCHID5),
    # Fig. 3b-d: PCHID alone with each TEST
    "PCHID ground truth": dict(rl="none", test="ground_truth", **PCHID5),
    "PCHID interaction": dict(rl="none", test="interaction", **PCHID5),
    # RND thresholds are multiples of each predictor's running training loss (hid.rnd_test): the
    # paper's 0.25 / 0.275 / 0.30 are on a scale it does not give, so Fig. 3c-d sweep ours
    "PCHID RND 5": dict(rl="none", test="rnd", rnd_threshold=5.0, **PCHID5),
    "PCHID RND 10": dict(rl="none", test="rnd", rnd_threshold=10.0, **PCHID5),
    "PCHID RND 20": dict(rl="none", test="rnd", rnd_threshold=20.0, **PCHID5),
    "PCHID 1-step": dict(rl="none", hid="pchid", k_max=1, test="one_step"),
    # Fig. 5a: combination strategies with DQN+HER (averaging is PCHID-5+HER above)
    "PCHID-5+HER joint": dict(rl="dqn", her_prob=0.8, combine="joint", **PCHID5),
    "PCHID-5+HER binary IR": dict(rl="dqn", her_prob=0.8, combine="binary_ir", **PCHID5),
    "PCHID-5+HER continuous IR": dict(rl="dqn", her_prob=0.8, combine="continuous_ir", **PCHID5),
}

# Paper values at episode 480-500, read off the figures (shared/notes/reference-facts.md).
FIGURES = {
    "Fig 3a: comparison": {
        "file": "fig3a_comparison.png", "metric": "eval_success",
        "methods": ["DQN", "DQN+HER", "PCHID-1+DQN", "PCHID-1+HER", "PCHID-5+HER"],
        "reference": {"DQN": 0.32, "DQN+HER": 0.38, "PCHID-1+DQN": 0.52, "PCHID-1+HER": 0.53, "PCHID-5+HER": 0.62},
    },
    "Fig 3b: TEST functions": {
        "file": "fig3b_tests.png", "metric": "eval_success",
        "methods": ["PCHID ground truth", "PCHID interaction", "PCHID RND 10", "PCHID 1-step"],
        "reference": {"PCHID ground truth": 0.55, "PCHID interaction": 0.49, "PCHID RND 10": 0.37,
                      "PCHID 1-step": 0.31},
    },
    "Fig 3c: TEST accuracy": {
        "file": "fig3c_test_accuracy.png", "metric": "test_accuracy", "smooth": 20,
        "methods": ["PCHID RND 5", "PCHID RND 10", "PCHID RND 20", "PCHID interaction"],
        "reference": {"PCHID interaction": 0.99},
    },
    "Fig 3d: TEST recall": {
        "file": "fig3d_test_recall.png", "metric": "test_recall", "smooth": 20,
        "methods": ["PCHID RND 5", "PCHID RND 10", "PCHID RND 20", "PCHID interaction"],
    },
    "Fig 5a: combination strategies": {
        "file": "fig5a_combination.png", "metric": "eval_success",
        "methods": ["PCHID-5+HER joint", "PCHID-5+HER", "PCHID-5+HER binary IR", "PCHID-5+HER continuous IR"],
        "reference": {"PCHID-5+HER joint": 0.60, "PCHID-5+HER": 0.62, "PCHID-5+HER binary IR": 0.44,
                      "PCHID-5+HER continuous IR": 0.34},
    },
}
FIGURE_KEYS = {"fig3a": "Fig 3a: comparison", "fig3b": "Fig 3b: TEST functions", "fig3c": "Fig 3c: TEST accuracy",
               "fig5a": "Fig 5a: combination strategies"}


@dataclasses.dataclass(frozen=True)
class GridWorldExperiment(common.PCHIDExperimentConfig):
    out: str = field("runs/gridworld", "run folder (summary.json, curves.json, PNG plots)")
    methods: str = field("all", "comma-separated method names or figure keys (" + ", ".join(FIGURE_KEYS) + "); "
                                "NAME[field=value;...] is method NAME with those config fields set "
                                "(e.g. 'PCHID-5+HER[hid_lr=1e-3]')")
    size: int = field(16, "map size")
    episodes: int = field(500, "training episodes per method (one new map each)")
    envs_per_iteration: int = field(1, "episodes collected in parallel per iteration")
    eval_every: int = field(20, "episodes between evaluations")
    eval_maps: int = field(1000, "fixed unseen evaluation maps")
    updates_per_episode: int = field(50, "gradient steps per collected episode (RL and HID each)")
    hid_epsilon: float = field(0.1, "epsilon of the behaviour policy when PCHID acts alone")
    hid_batch_size: int = field(32, "HID batch per gradient step (the authors give none for GridWorld; DQN's 32)")
    hid_lr: float = field(3e-4, "HID learning rate (Adam, separate from DQN's; the authors: 3e-4)")
    hid_sampling: str = field("items", "PCHID's buffers B_1..B_K: 'items' samples their union uniformly, "
                                       "'slots' each B_k equally often")
    average_outputs: str = field("raw", "averaged combinations (+DQN, +HER): 'raw' acts on Q + w * HID logits as "
                                        "the authors, 'standardised' standardises each over the actions first")
    test_policy: str = field("hid", "the policy the Interaction TEST rolls: 'hid' the HID net (the paper's), "
                                    "'acting' the policy that acts (with averaged outputs, the mix)")
    rnd_input: str = field("goal_offset", "what the RND TEST's nets see of a pair (s_t, g'): 'goal_offset' "
                                          "g' - m(s_t), 'observation' the policy's whole input")

    def validate(self) -> None:
        super().validate()
        for name in ("episodes", "eval_every", "eval_maps", "updates_per_episode", "envs_per_iteration", "hid_batch_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}")
        if not self.hid_lr > 0:
            raise ValueError(f"--hid-lr must be > 0, got {self.hid_lr}")
        if self.hid_sampling not in replay.SLOT_SAMPLING:
            raise ValueError(f"--hid-sampling must be one of {replay.SLOT_SAMPLING}, got {self.hid_sampling!r}")
        if self.average_outputs not in discrete.AVERAGE_OUTPUTS:
            raise ValueError(f"--average-outputs must be one of {discrete.AVERAGE_OUTPUTS}, got {self.average_outputs!r}")
        if self.test_policy not in discrete.TEST_POLICIES:
            raise ValueError(f"--test-policy must be one of {discrete.TEST_POLICIES}, got {self.test_policy!r}")
        if self.rnd_input not in hidlib.RND_INPUTS:
            raise ValueError(f"--rnd-input must be one of {hidlib.RND_INPUTS}, got {self.rnd_input!r}")
        if self.episodes % (self.eval_every) or self.eval_every % self.envs_per_iteration:
            raise ValueError(f"--episodes ({self.episodes}) must be a multiple of --eval-every ({self.eval_every}), "
                             f"itself a multiple of --envs-per-iteration ({self.envs_per_iteration})")
        envs.make("GridWorld", size=self.size)  # validates the size
        common.validate_methods(select(self), lambda name: method_config(name, self))


PRESETS = {
    "paper": {},
    "quick": dict(out="runs/gridworld-quick", seeds=2, size=8, episodes=60, eval_every=20, eval_maps=200,
                  updates_per_episode=10, methods="DQN+HER,PCHID-5+HER,PCHID interaction"),
}


def select(exp: GridWorldExperiment) -> list:
    """``--methods`` resolved to method names and variants."""
    return common.select_methods(exp.methods, METHODS, {k: FIGURES[v]["methods"] for k, v in FIGURE_KEYS.items()})


def method_config(name: str, exp: GridWorldExperiment) -> DiscreteConfig:
    """The trainer config of method (or ``--methods`` variant) ``name`` under the experiment's options."""
    base, variant_fields = common.parse_variant(name)
    overrides = dict(METHODS[base])
    if overrides.get("rl") == "none":
        overrides["epsilon"] = exp.hid_epsilon
    iterations = exp.episodes // exp.envs_per_iteration
    return common.with_variant_fields(DiscreteConfig(
        num_envs=exp.envs_per_iteration, num_iterations=iterations,
        eval_every=exp.eval_every // exp.envs_per_iteration,
        updates_per_iteration=exp.updates_per_episode * exp.envs_per_iteration,
        gamma=0.9, lr=1e-3, batch_size=32, target_update_every=100, replay_transitions=30_000,
        hid_lr=exp.hid_lr, hid_batch_size=exp.hid_batch_size, hid_buffer_size=50_000, hid_sampling=exp.hid_sampling,
        average_outputs=exp.average_outputs, test_policy=exp.test_policy, rnd_input=exp.rnd_input,
        **exp.curriculum(), **overrides,
    ), variant_fields)


def main(argv=None) -> dict:
    common.join_processes()  # several processes of one run (JAX_COORDINATOR_ADDRESS ...); else nothing
    exp = parse_config(GridWorldExperiment, PRESETS, argv, description=__doc__, prog="python -m experiments.gridworld")
    run_dir = runs.prepare_run_dir(exp.out, exp.overwrite, resume=bool(exp.resume))
    runs.save_config(run_dir, exp, resume=bool(exp.resume))
    names = select(exp)
    env = envs.make("GridWorld", size=exp.size)
    eval_states = env.evaluation_set(exp.eval_maps)
    budget = jax.vmap(env.evaluation_budget)(eval_states)
    start = time.time()
    configs = {name: method_config(name, exp) for name in names}
    with runs.exit_codes(run_dir), training.stop_on_signals():
        results = common.run_methods(env, configs, exp.seeds, exp.seed, eval_states, budget, int(jnp.max(budget)),
                                     parallel=exp.parallel_methods, vmap_methods=exp.vmap_methods, run_dir=run_dir, **exp.run_options())
    # The paper's values are for 16x16 maps; don't draw them beside other sizes.
    figures = common.figures_with_variants(FIGURES, names)
    if exp.size != 16:
        figures = {t: {k: v for k, v in f.items() if k != "reference"} for t, f in figures.items()}
    summary = common.write_outputs(run_dir, "gridworld", exp, results, time.time() - start, figures)
    if runs.is_primary():
        print_table(summary, with_paper=exp.size == 16)
    runs.say(f"results in {run_dir}")
    return summary


def print_table(summary: dict, with_paper: bool = True) -> None:
    """The results table; ``with_paper`` adds the paper's 16x16 values ("-" for other sizes)."""
    refs = {m: v for fig in FIGURES.values() if fig["metric"] == "eval_success"  # not Fig 3c's accuracy
            for m, v in fig.get("reference", {}).items()} if with_paper else {}
    print(f"{'method':28s} {'success':>16s} {'paper':>6s} {'TEST acc':>8s} {'K':>4s} {'wall s':>7s}")
    for name, r in summary["methods"].items():
        acc = f"{r['test_accuracy']:.3f}" if "test_accuracy" in r else "-"
        paper = common.paper_value(refs, name)[1]
        print(f"{name:28s} {r['success_mean']:8.3f} +- {r['success_std']:.3f} {paper:>6s} {acc:>8s} "
              f"{r['final_k_mean']:4.1f} {r['wall_clock_s']:7.1f}")


if __name__ == "__main__":
    main(sys.argv[1:])
