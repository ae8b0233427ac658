"""Time the GridWorld training loop: compile time and seconds per iteration, per method and VIN conv.

    python -m benchmarks.gridworld_speed --methods "DQN+HER,PCHID-5+HER" --seeds 10 --iterations 20

Writes JSON with the device, jax version and every timing (``--out``).
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp

import envs
from experiments.gridworld import GridWorldExperiment, method_config
from hid_jax import runs
from hid_jax.discrete import make_train


def time_method(env, name, exp, conv, seeds, eval_states, budget):
    import dataclasses

    config = dataclasses.replace(method_config(name, exp), vin_conv=conv, num_iterations=exp.eval_every,
                                 eval_every=exp.eval_every)
    trainer = make_train(env, config, eval_states, budget, int(jnp.max(budget)))
    keys = jax.random.split(jax.random.key(0), seeds)
    runner = jax.jit(jax.vmap(trainer.init))(keys)
    t0 = time.time()
    chunk = jax.jit(jax.vmap(trainer.chunk)).lower(runner).compile()
    compile_s = time.time() - t0
    runner, m = chunk(runner)
    jax.block_until_ready(m)
    times = []
    for _ in range(2):
        t0 = time.time()
        runner, m = chunk(runner)
        jax.block_until_ready(m)
        times.append(time.time() - t0)
    per_iter = min(times) / config.eval_every
    return {"method": name, "conv": conv, "seeds": seeds, "compile_s": compile_s, "s_per_iteration": per_iter,
            "projected_500_episodes_s": per_iter * 500, "eval_success": float(jnp.mean(m["eval_success"]))}


def main():
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--methods", default="DQN+HER,PCHID-5+HER")
    p.add_argument("--convs", default="lax,shift")
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--iterations", type=int, default=10)
    p.add_argument("--eval-maps", type=int, default=1000)
    p.add_argument("--out", default="")
    a = p.parse_args()
    env = envs.make("GridWorld")
    exp = GridWorldExperiment(eval_every=a.iterations)
    ev = env.evaluation_set(a.eval_maps)
    budget = 2 * jax.vmap(env.optimal_steps)(ev)
    rows = []
    for name in a.methods.split(","):
        for conv in a.convs.split(","):
            r = time_method(env, name, exp, conv, a.seeds, ev, budget)
            rows.append(r)
            print(json.dumps(r), flush=True)
    result = {"device": runs.device_description(), "jax_version": jax.__version__,
              "date": time.strftime("%Y-%m-%d"), "rows": rows}
    if a.out:
        runs.write_json(__import__("pathlib").Path(a.out), result)


if __name__ == "__main__":
    main()
