"""FetchReach with PPO and PCHID: the paper's Fig. 4 (reward and training success per episode) and Fig. 5c.

    python -m experiments.fetch_reach                    # CPU: --preset quick (minutes); GPU: --preset paper
    python -m experiments.fetch_reach --preset paper     # 1,000 episodes x 5 seeds, every Fig. 4 / 5c method

Methods (experiments/fetch_common.py: REACH_METHODS): PPO, PPO r10 (success reward 10), PPO+HER
(the paper's "HER"), PCHID (alone), PCHID+PPO (joint), PCHID+HER (joint, with PPO-based HER),
PCHID+PPO average (Fig. 5c), and beyond the paper DDPG+HER, PCHID with DDPG's exploration, PCHID
exploring with std 0.2 (PPO's initial std is 1) and PCHID whose std narrows from 1 to 0.2 over the run.
Paper: PCHID reaches >= 0.97 training success by episode 200, PCHID+HER 1.0; PPO stays low.
"""

from __future__ import annotations

import dataclasses
import sys

from experiments import fetch_common as fc
from hid_jax.cli import field

FIGURE_KEYS = {"fig4": fc.REACH_FIG4, "fig5c": fc.REACH_FIG5C}
FIGURES = {
    "Fig 4b: FetchReach reward": {"file": "fig4b_reward.png", "metric": "train_return", "smooth": 4,
                                  "methods": fc.REACH_FIG4},
    "Fig 4c: FetchReach training success": {
        "file": "fig4c_success.png", "metric": "train_success", "smooth": 4,
        "methods": fc.REACH_FIG4 + ["DDPG+HER", "PCHID (DDPG noise)", "PCHID std 0.2", "PCHID std 1 to 0.2",
                                          "PCHID+HER std 1 to 0.2", "PPO+HER std 1 to 0.2"]},
    "Fig 5c: combination strategies": {"file": "fig5c_combination.png", "metric": "train_return", "smooth": 4,
                                       "methods": fc.REACH_FIG5C + ["PCHID+PPO std 1 to 0.2",
                                                                    "PCHID+PPO average std 1 to 0.2",
                                                                    "PCHID std 1 to 0.2"]},
    "FetchReach: success vs env steps": {"file": "success_vs_steps.png", "metric": "eval_success", "x": "env_steps",
                                         "methods": list(fc.REACH_METHODS)},
}


@dataclasses.dataclass(frozen=True)
class ReachExperiment(fc.FetchExperiment):
    """FetchReach defaults: the authors' PPO layout (5 episodes = 250 steps per update), 1,000 episodes."""

    out: str = field("runs/fetch_reach", "run folder (summary.json, curves.json, results.md, PNG plots)")
    seeds: int = field(5, "seeds, trained in parallel under vmap")
    steps: int = field(50_000, "env steps per seed and method (a multiple of --num-envs x 50)")
    num_envs: int = field(5, "episodes collected in parallel per iteration and seed (PPO: one update each)")
    eval_every: int = field(10, "iterations between evaluations (one progress update each)")
    batch_size: int = field(256, "DDPG batch")
    k_max: int = field(5, "largest k of the k-step HID pairs (PEHID: fixed; PCHID: the cap of K)")


PRESETS = {
    "paper": dict(out="runs/fetch_reach", methods="fig4,fig5c"),
    "quick": dict(out="runs/fetch_reach-quick", seeds=1, methods="DDPG+HER,PCHID", parallel_methods=2, steps=4_000,
                  num_envs=2, eval_every=20, eval_episodes=100, hidden=(64, 64), hid_buffer_size=20_000),
}


def main(argv=None) -> dict:
    return fc.main("FetchReach", "fetch_reach", fc.REACH_METHODS, FIGURE_KEYS, FIGURES, PRESETS, fc.REACH_PAPER,
                   argv, __doc__, config_class=ReachExperiment,
                   paper_steps=None)  # the paper's Reach claims are per episode


if __name__ == "__main__":
    main(sys.argv[1:])
