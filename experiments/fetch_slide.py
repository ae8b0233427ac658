"""FetchSlide, the project's main job: the paper's Table 1 column (success after 1.25M env steps).

    python -m experiments.fetch_slide                    # CPU: --preset quick (minutes); GPU: --preset gpu
    python -m experiments.fetch_slide --preset gpu       # 1.28M env steps x 3 seeds: DDPG, DDPG+HER, PPO, PEHID
    python -m experiments.fetch_slide --preset paper     # the same at baselines' 40 envs per iteration (1.25M)

Methods (experiments/fetch_common.py: TABLE1_METHODS): DDPG, DDPG+HER, PPO, PEHID (PEHID with
the Interaction TEST, k = 1..3, joint-trained with DDPG+HER), PEHID alone.  Success is
``is_success`` at the last step of the deterministic policy on fixed evaluation episodes.
The quick preset only shows the pipeline end to end (Slide is hard: 0.30 for DDPG+HER
after 1.25M steps in the paper); FetchReach's quick preset is the one that learns on a CPU.
"""

from __future__ import annotations

import sys

from experiments import fetch_common


def main(argv=None) -> dict:
    return fetch_common.table1_main("FetchSlide", "fetch_slide", argv, __doc__, fetch_common.QUICK_TABLE1)


if __name__ == "__main__":
    main(sys.argv[1:])
