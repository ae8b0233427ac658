"""GridWorld success by optimal distance: where a trained policy fails on the unseen maps.

    python -m benchmarks.gridworld_by_distance --methods "PCHID ground truth" --seeds 10 --out d.json
    python -m benchmarks.gridworld_by_distance --methods "PCHID ground truth,DQN+HER" --hid-batch-size 128

Trains each method as ``experiments.gridworld`` does (same configs and options, no run
folder), then rolls the final greedy policy of every seed on the evaluation maps and
reports the success rate (reached within the 2n + 1 moves of ``GridWorld.evaluation_budget``)
for each optimal distance n, beside how many maps have that n.  PCHID learns only goals
at most K = 5 steps away; the split shows how far the value iteration carries beyond that.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

import envs
from experiments.gridworld import GridWorldExperiment, method_config
from hid_jax import runs
from hid_jax.discrete import make_train
from hid_jax.rollout import first_success_step
from hid_jax.training import run


def success_by_distance(distance: np.ndarray, success: np.ndarray, buckets=None) -> dict:
    """{n: {maps, success}} for each optimal distance n (``success`` (seeds, maps): the rate over
    seeds and maps), or, with ``buckets`` ((lo, hi) pairs, inclusive), for each non-empty
    bucket, keyed "lo-hi" ("lo-max" for hi >= 10,000)."""
    if buckets is None:
        groups = {int(n): distance == n for n in np.unique(distance)}
    else:
        groups = {f"{lo}-{hi if hi < 10_000 else 'max'}": (distance >= lo) & (distance <= hi) for lo, hi in buckets}
    return {name: {"maps": int(rows.sum()), "success": float(success[:, rows].mean())}
            for name, rows in groups.items() if rows.any()}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--methods", default="PCHID ground truth")
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--size", type=int, default=16)
    p.add_argument("--episodes", type=int, default=500)
    p.add_argument("--eval-maps", type=int, default=1000)
    p.add_argument("--updates-per-episode", type=int, default=50)
    p.add_argument("--hid-batch-size", type=int, default=GridWorldExperiment.hid_batch_size)
    p.add_argument("--hid-lr", type=float, default=GridWorldExperiment.hid_lr)
    p.add_argument("--out", default="gridworld_by_distance.json")
    a = p.parse_args(argv)
    exp = GridWorldExperiment(size=a.size, episodes=a.episodes, eval_every=a.episodes, eval_maps=a.eval_maps,
                              updates_per_episode=a.updates_per_episode, hid_batch_size=a.hid_batch_size,
                              hid_lr=a.hid_lr, methods=a.methods)
    exp.validate()
    env = envs.make("GridWorld", size=a.size)
    eval_states = env.evaluation_set(a.eval_maps)
    budget = jax.vmap(env.evaluation_budget)(eval_states)
    distance = np.asarray(jax.vmap(env.optimal_steps)(eval_states))
    steps = int(jnp.max(budget))
    rows = []
    for name in [m.strip() for m in a.methods.split(",") if m.strip()]:
        config = method_config(name, exp)
        trainer = make_train(env, config, eval_states, budget, steps)
        start = time.time()
        runner, metrics = run(trainer, jax.random.split(jax.random.key(0), a.seeds))

        def first_steps(one_runner):
            greedy = lambda params, obs, key: trainer.policy(params, obs)
            return first_success_step(env, greedy, one_runner, jax.random.key(0), eval_states, steps)

        first = np.asarray(jax.jit(jax.vmap(first_steps))(runner))  # (seeds, maps)
        success = (first <= np.asarray(budget)[None]).astype(np.float64)
        reported = np.asarray(metrics["eval_success"])[:, -1]
        assert np.allclose(success.mean(axis=1), reported, atol=1e-6), (success.mean(axis=1), reported)
        row = {"method": name, "seeds": a.seeds, "success": float(success.mean()),
               "by_distance": success_by_distance(distance, success), "wall_s": round(time.time() - start, 1),
               "config": runs.to_jsonable(dataclasses.asdict(config))}
        rows.append(row)
        print(f"{name}: success {row['success']:.3f}")
        for n, v in row["by_distance"].items():
            print(f"  n={n:2d}  maps {v['maps']:4d}  success {v['success']:.3f}")
    with open(a.out, "w") as f:
        json.dump({"device": runs.device_description(), "jax": jax.__version__, "date": time.strftime("%Y-%m-%d"),
                   "size": a.size, "episodes": a.episodes, "eval_maps": a.eval_maps, "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()
