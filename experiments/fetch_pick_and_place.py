"""FetchPickAndPlace: the paper's Table 1 column (success after 1.25M env steps; DDPG, DDPG+HER, PPO, PEHID).

    python -m experiments.fetch_pick_and_place                  # CPU: --preset quick; GPU: --preset gpu
    python -m experiments.fetch_pick_and_place --preset gpu     # 1.28M env steps x 3 seeds, 1,024 envs
    python -m experiments.fetch_pick_and_place --preset paper   # 1.25M x 3 seeds, baselines' 40 envs

Methods (experiments/fetch_common.py: TABLE1_METHODS): DDPG, DDPG+HER, PPO, PEHID (PEHID with
the Interaction TEST, k = 1..3, joint-trained with DDPG+HER), PEHID alone.  Success is
``is_success`` at the last step of the deterministic policy on fixed evaluation episodes.
"""

from __future__ import annotations

import sys

from experiments import fetch_common


def main(argv=None) -> dict:
    return fetch_common.table1_main("FetchPickAndPlace", "fetch_pick_and_place", argv, __doc__,
                                    fetch_common.QUICK_TABLE1)


if __name__ == "__main__":
    main(sys.argv[1:])
