"""FetchPush: the paper's Table 1 column (success after 1.25M env steps; DDPG, DDPG+HER, PPO, PEHID).

    python -m experiments.fetch_push                     # CPU: --preset quick (minutes); GPU: --preset gpu
    python -m experiments.fetch_push --preset gpu        # 1.28M env steps x 3 seeds, the paper's four methods
    python -m experiments.fetch_push --preset paper      # the same at baselines' 40 envs per iteration
    python -m experiments.fetch_push --methods PEHID --seeds 1 --steps 2048000 --eval-every 2   # wall-clock to 0.9

Methods (experiments/fetch_common.py: TABLE1_METHODS): DDPG, DDPG+HER, PPO, PEHID (PEHID with
the Interaction TEST, k = 1..3, joint-trained with DDPG+HER), PEHID alone.  Success is
``is_success`` at the last step of the deterministic policy on fixed evaluation episodes.
"""

from __future__ import annotations

import sys

from experiments import fetch_common


def main(argv=None) -> dict:
    return fetch_common.table1_main("FetchPush", "fetch_push", argv, __doc__, fetch_common.QUICK_TABLE1)


if __name__ == "__main__":
    main(sys.argv[1:])
