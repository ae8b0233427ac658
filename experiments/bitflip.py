"""Bit-flipping with HER and Hindsight Inverse Dynamics: the paper's Fig. 1a, and beyond it n = 32, 64.

    python -m experiments.bitflip --preset quick        # a few minutes on a 2-core CPU
    python -m experiments.bitflip --preset paper        # n = 11, 200k frames, 10 seeds
    python -m experiments.bitflip --preset paper --n-bits 32 --methods HER+0.10ID,HER

"ID" is 1-step HID; "HER + w ID" acts by argmax(Q + w * HID logits) (output
averaging, as the authors did).  Fig. 1a's metric is the mean training reward of
the last 100 episodes; ``success_mean`` is the greedy success rate on 256 fixed
evaluation episodes.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from typing import Dict

import envs
from experiments import common
from hid_jax import runs, training
from hid_jax.cli import field, parse_config
from hid_jax.discrete import DiscreteConfig

ID = dict(hid="pchid", k_max=1, test="one_step")
METHODS: Dict[str, dict] = {
    "HER": dict(rl="dqn", her_prob=0.8),
    **{f"HER+{w:.2f}ID": dict(rl="dqn", her_prob=0.8, combine="average", hid_weight=w, **ID)
       for w in (0.10, 0.05, 0.03, 0.01)},
    "ID": dict(rl="none", **ID),
    # Beyond the paper: k-step HID (PEHID) with HER, judged by the Interaction TEST or by the RND
    # TEST (the paper tries RND on GridWorld only; here the goal offset is the bits still to flip).
    "HER+0.10PEHID": dict(rl="dqn", her_prob=0.8, combine="average", hid_weight=0.1, hid="pehid", k_max=3,
                          test="interaction"),
    "HER+0.10PEHID RND": dict(rl="dqn", her_prob=0.8, combine="average", hid_weight=0.1, hid="pehid", k_max=3,
                              test="rnd"),
}
FIGURES = {
    "Fig 1a: HER + inverse dynamics": {
        "file": "fig1a_bitflip.png", "metric": "train_return", "smooth": 100,
        "methods": ["HER+0.10ID", "HER+0.05ID", "HER+0.03ID", "HER+0.01ID", "HER", "ID"],
        "reference": {"HER": -7.95, "HER+0.10ID": -6.12, "HER+0.05ID": -6.79, "HER+0.03ID": -6.77,
                      "HER+0.01ID": -7.30, "ID": -14.0},
    },
    "Greedy evaluation success": {
        "file": "bitflip_eval_success.png", "metric": "eval_success", "methods": list(METHODS),
    },
}


@dataclasses.dataclass(frozen=True)
class BitFlipExperiment(common.ExperimentConfig):
    out: str = field("runs/bitflip", "run folder (summary.json, curves.json, PNG plots)")
    methods: str = field("fig1a", "comma-separated method names, 'fig1a' or 'all'; NAME[field=value;...] is "
                                  "method NAME with those config fields set (e.g. 'HER+0.10ID[hid_weight=0.2]')")
    n_bits: int = field(11, "number of bits")
    episode_length: int = field(0, "steps per episode; 0 means n_bits + 3 (the authors' setting)")
    frames: int = field(200_000, "environment steps per method and seed")
    envs_per_iteration: int = field(16, "episodes collected in parallel per iteration")
    update_ratio: float = field(0.25, "gradient steps per environment step (RL and HID each)")
    eval_every: int = field(40, "iterations between evaluations")
    hidden: int = field(256, "hidden units of the one-layer Q and HID networks")
    gamma: float = field(0.99, "discount")
    epsilon: float = field(0.1, "epsilon-greedy exploration")

    @property
    def steps_per_episode(self) -> int:
        return self.episode_length or self.n_bits + 3

    @property
    def iterations(self) -> int:
        per_iteration = self.envs_per_iteration * self.steps_per_episode
        chunk = per_iteration * self.eval_every
        return max(1, round(self.frames / chunk)) * self.eval_every

    def validate(self) -> None:
        super().validate()
        for name in ("frames", "envs_per_iteration", "eval_every", "hidden"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}")
        if self.update_ratio <= 0:
            raise ValueError(f"--update-ratio must be > 0, got {self.update_ratio}")
        if self.episode_length < 0:
            raise ValueError(f"--episode-length must be >= 0, got {self.episode_length}")
        envs.make("BitFlip", n_bits=self.n_bits)
        common.validate_methods(select(self), lambda name: method_config(name, self))


PRESETS = {
    "paper": {},
    "quick": dict(out="runs/bitflip-quick", seeds=2, frames=40_000, eval_every=20,
                  methods="HER,HER+0.10ID,ID"),
}


def select(exp: BitFlipExperiment) -> list:
    """``--methods`` resolved to method names and variants."""
    return common.select_methods(exp.methods, METHODS, {"fig1a": FIGURES["Fig 1a: HER + inverse dynamics"]["methods"]})


def method_config(name: str, exp: BitFlipExperiment) -> DiscreteConfig:
    """The trainer config of method (or ``--methods`` variant) ``name`` under the experiment's options."""
    base, variant_fields = common.parse_variant(name)
    per_iteration = exp.envs_per_iteration * exp.steps_per_episode
    return common.with_variant_fields(DiscreteConfig(
        num_envs=exp.envs_per_iteration, num_iterations=exp.iterations, eval_every=exp.eval_every,
        updates_per_iteration=max(1, round(per_iteration * exp.update_ratio)),
        gamma=exp.gamma, lr=1e-3, batch_size=128, epsilon=exp.epsilon, target_update_every=100,
        replay_transitions=10_000, hid_lr=1e-3, hid_batch_size=500, hid_buffer_size=50_000,
        hidden=(exp.hidden,), **METHODS[base],
    ), variant_fields)


def main(argv=None) -> dict:
    common.join_processes()  # several processes of one run (JAX_COORDINATOR_ADDRESS ...); else nothing
    exp = parse_config(BitFlipExperiment, PRESETS, argv, description=__doc__, prog="python -m experiments.bitflip")
    run_dir = runs.prepare_run_dir(exp.out, exp.overwrite, resume=bool(exp.resume))
    runs.save_config(run_dir, exp, resume=bool(exp.resume))
    names = select(exp)
    env = envs.make("BitFlip", n_bits=exp.n_bits, episode_length=exp.steps_per_episode)
    start = time.time()
    configs = {name: method_config(name, exp) for name in names}
    with runs.exit_codes(run_dir), training.stop_on_signals():
        results = common.run_methods(env, configs, exp.seeds, exp.seed, parallel=exp.parallel_methods,
                                     vmap_methods=exp.vmap_methods, run_dir=run_dir, **exp.run_options())
    summary = common.write_outputs(run_dir, "bitflip", exp, results, time.time() - start,
                                   common.figures_with_variants(FIGURES, names))
    refs = FIGURES["Fig 1a: HER + inverse dynamics"]["reference"]
    runs.say(f"{'method':16s} {'return(last100)':>18s} {'paper':>7s} {'eval success':>16s} {'wall s':>7s}")
    for name, r in summary["methods"].items():
        paper = common.paper_value(refs, name)[1]
        runs.say(f"{name:16s} {r['return_last100_mean']:9.2f} +- {r['return_last100_std']:5.2f} {paper:>7s} "
                 f"{r['success_mean']:8.3f} +- {r['success_std']:.3f} {r['wall_clock_s']:7.1f}")
    runs.say(f"results in {run_dir}")
    return summary


if __name__ == "__main__":
    main(sys.argv[1:])
