"""How much of a k-step HID pair's goal its action made, on Fetch: for each candidate (t, k) whose
goal g' = m(s_{t+k}) s_t does not already achieve (the pairs the HID buffer may hold), the episode is
replayed from a restored s_t with a_t replaced by the zero action and a_{t+1..t+k-1} as taken, and
the object's end point m'(s_{t+k}) is compared with g'.

    python -m benchmarks.fetch_pair_probe --out benchmarks/results/fetch_pair_probe_cpu.json

Reported per task, behaviour and k: the non-trivial pairs, the share of them whose g' is still
achieved without a_t (within the tasks' 0.05: a_t was not needed), the share where a_t moved the end
point by less than 1 cm (a_t had no effect: on Slide the puck glides on after a strike, a block
moved by earlier contact), and the mean of |m'(s_{t+k}) - g'| / |g' - m(s_t)| (the part of the
object's displacement that a_t made; 0 = none).  A pair whose action had no effect teaches the
HID loss to regress the actor onto that exploration action for nothing; the trainers can drop such
pairs with ``hid.action_effect_test`` (``--effect-tolerance``).  Runs on MuJoCo's C engine
(``envs.fetch.host``, the MJX env's twin on the same edited model; no compile, seconds on a CPU)
from the reference recordings' starts
(``tests/fixtures/fetch``), with two behaviours: the task's scripted controller
(``envs/fetch/scripted.py``) under DDPG's exploration (a uniform random action with probability
0.3, else N(0, 0.2) added; a stand-in for a policy that has learnt the task), and uniform random
actions (an untrained one).  The Interaction TEST itself is not replayed: it can only remove
pairs, and it keeps any k-step pair whose goal the current policy does not reach sooner.
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Dict

import numpy as np

from envs.fetch import scripted
from envs.fetch.host import HostFetch
from envs.fetch.model import DISTANCE_THRESHOLD  # gymnasium-robotics' success distance (every Fetch task)
from benchmarks.fetch_parity import FIXTURES, STEPS

BEHAVIOURS = ("scripted+noise", "random")
NO_EFFECT = 0.01  # metres: a_t moved the object's end point by less than this


def behaviour(name: str, task: str, rng, random_prob: float, noise: float):
    """``act(obs, goal, t)`` of a behaviour: uniform random, or the scripted controller with DDPG's exploration."""
    def act(obs, goal, t):
        if name == "random" or rng.uniform() < random_prob:
            return rng.uniform(-1.0, 1.0, 4)
        a = np.asarray(scripted.CONTROLLERS[task](np, obs, goal, t), float)
        return np.clip(a + rng.normal(0.0, noise, 4), -1.0, 1.0)
    return act


def probe_episode(host: HostFetch, xy, goal, act, k_max: int) -> Dict[str, np.ndarray]:
    """One episode of ``act`` and its non-trivial pairs: ``t``, ``k``, ``displacement`` |g' - m(s_t)|
    and ``moved`` |m'(s_{t+k}) - g'| with a_t zeroed; ``achieved`` m(s_0..s_50) of the episode itself."""
    obs = [host.reset_to(xy, goal)]
    snaps, acts = [], []
    for t in range(STEPS):
        snaps.append(host.snapshot())
        acts.append(np.asarray(act(obs[-1], host.goal, t), float))
        obs.append(host.step(acts[-1]))
    achieved = np.array([host.achieved_goal(o) for o in obs])  # (STEPS + 1, 3)
    rows = []
    for k in range(1, k_max + 1):
        for t in range(STEPS - k + 1):
            g = achieved[t + k]
            displacement = np.linalg.norm(g - achieved[t])
            if displacement < DISTANCE_THRESHOLD:
                continue  # trivial: s_t already achieves g', every TEST rejects it
            host.restore(snaps[t])
            zero = acts[t].copy()
            zero[:3] = 0.0  # the gripper command stays (blocked on Push and Slide)
            o = host.step(zero)
            for j in range(1, k):
                o = host.step(acts[t + j])
            rows.append((t, k, displacement, np.linalg.norm(host.achieved_goal(o) - g)))
    t, k, displacement, moved = (np.array(c).reshape(-1) for c in zip(*rows)) if rows else [np.zeros(0)] * 4
    return {"t": t.astype(int), "k": k.astype(int), "displacement": displacement, "moved": moved,
            "achieved": achieved}


def summarise(pairs: Dict[str, np.ndarray], episodes: int, k_max: int) -> Dict[str, list]:
    """Per k: candidates, non-trivial pairs and the shares of them (None where there are none)."""
    out = {"candidates": [episodes * (STEPS - k + 1) for k in range(1, k_max + 1)],
           "non_trivial": [], "not_needed": [], "no_effect": [], "effect_share": []}
    for k in range(1, k_max + 1):
        sel = pairs["k"] == k
        moved, displacement = pairs["moved"][sel], pairs["displacement"][sel]
        out["non_trivial"].append(int(sel.sum()))
        share = lambda x: round(float(np.mean(x)), 4) if sel.any() else None
        out["not_needed"].append(share(moved < DISTANCE_THRESHOLD))
        out["no_effect"].append(share(moved < NO_EFFECT))
        out["effect_share"].append(share(moved / displacement))
    return out


def probe(task: str, episodes: int, k_max: int, seed: int, random_prob: float, noise: float) -> Dict[str, dict]:
    f = np.load(FIXTURES / f"{task}.npz")
    xy, goals = f["scr_object_xy"][:episodes], f["scr_goal"][:episodes]
    host = HostFetch(task)
    out = {}
    for b, name in enumerate(BEHAVIOURS):
        act = behaviour(name, task, np.random.default_rng([seed, b]), random_prob, noise)
        runs = [probe_episode(host, xy[i], goals[i], act, k_max) for i in range(len(goals))]
        pairs = {key: np.concatenate([r[key] for r in runs]) for key in ("k", "displacement", "moved")}
        out[name] = summarise(pairs, len(goals), k_max)
    return out


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", nargs="+", default=["FetchPush", "FetchSlide", "FetchPickAndPlace"])
    p.add_argument("--episodes", type=int, default=50, help="episodes per task and behaviour (<= 200)")
    p.add_argument("--k-max", type=int, default=3, help="largest k (PEHID's Table 1 setting: 3)")
    p.add_argument("--random-prob", type=float, default=0.3, help="DDPG's random-action probability")
    p.add_argument("--noise", type=float, default=0.2, help="DDPG's Gaussian action noise")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="")
    args = p.parse_args(argv)
    if not 1 <= args.episodes <= 200:
        p.error(f"--episodes must be in [1, 200] (the recorded starts), got {args.episodes}")
    if args.k_max < 1:
        p.error(f"--k-max must be >= 1, got {args.k_max}")
    start = time.perf_counter()
    result = {"episodes": args.episodes, "k_max": args.k_max, "random_prob": args.random_prob, "noise": args.noise,
              "seed": args.seed, "tasks": {}}
    for task in args.tasks:
        result["tasks"][task] = probe(task, args.episodes, args.k_max, args.seed, args.random_prob, args.noise)
        for behaviour, r in result["tasks"][task].items():
            print(f"{task:18s} {behaviour:15s} k = 1..{args.k_max}: non-trivial {r['non_trivial']}  a_t not needed "
                  f"{r['not_needed']}  no effect {r['no_effect']}  effect share {r['effect_share']}", flush=True)
    result["wall_clock_s"] = round(time.perf_counter() - start, 1)
    if args.out:
        with open(args.out, "w") as fh:
            json.dump(result, fh, indent=1)
    return result


if __name__ == "__main__":
    main()
