"""Time the GridWorld training loop: compile time and seconds per iteration, per method and VIN conv.

    python -m benchmarks.gridworld_speed --methods "DQN+HER,PCHID-5+HER" --seeds 10 --iterations 20
    python -m benchmarks.gridworld_speed --methods DQN --variants "updates_per_iteration=1" --convs shift
    python -m benchmarks.gridworld_speed --vin-only --convs lax,shift,im2col

``--variants`` times each method again with config overrides (``;``-separated
``field=value`` groups, ``|`` between variants), which splits an iteration's time
into its parts (e.g. ``updates_per_iteration=1`` leaves rollout + TEST + eval).
``--vin-only`` times one VIN gradient step (batch 32 per seed, seeds vmapped), the
unit the training loop repeats 50 times per iteration.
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
from benchmarks.timing import compiled, timed_calls


def time_vin(env, conv, seeds, batch=32, repeats=50, lock=None):
    """Seconds per VIN gradient step (forward + backward), seeds vmapped: one call of a jitted scan
    of ``repeats`` steps, timed after a warm-up call, divided by ``repeats``."""
    from hid_jax.networks import VIN

    net = VIN(conv=conv)
    obs = jax.vmap(jax.vmap(env.reset))(jax.random.split(jax.random.key(0), (seeds, batch))).obs
    params = jax.vmap(lambda k, o: net.init(k, o))(jax.random.split(jax.random.key(1), seeds), obs)

    def steps(params):
        def one(p, _):
            g = jax.vmap(jax.grad(lambda p, o: jnp.sum(net.apply(p, o) ** 2)))(p, obs)
            return jax.tree.map(lambda a, b: a - 1e-6 * b, p, g), None
        return jax.lax.scan(one, params, None, length=repeats)[0]

    f, _ = compiled(steps, params)
    dt, _ = timed_calls(f, (params,), 1, lock)
    return {"vin_grad_step_s": dt / repeats, "conv": conv, "seeds": seeds, "batch": batch}


def time_method(env, name, exp, conv, seeds, eval_states, budget, overrides=None, lock=None):
    """Seconds per training iteration: the best of 2 timed chunks of ``exp.eval_every`` iterations
    (after a warm-up chunk; the runner state carries on), divided by ``eval_every``."""
    import dataclasses

    config = dataclasses.replace(method_config(name, exp), vin_conv=conv, num_iterations=exp.eval_every,
                                 eval_every=exp.eval_every, **(overrides or {}))
    trainer = make_train(env, config, eval_states, budget, int(jnp.max(budget)))
    keys = jax.random.split(jax.random.key(0), seeds)
    runner = jax.jit(jax.vmap(trainer.init))(keys)
    chunk, compile_s = compiled(jax.vmap(trainer.chunk), runner)
    best, (_, m) = timed_calls(chunk, (runner,), 2, lock, carry=lambda out: out[:1], best=True)
    per_iter = best / config.eval_every
    return {"method": name, "conv": conv, "seeds": seeds, "overrides": overrides or {}, "compile_s": compile_s, "s_per_iteration": per_iter,
            "projected_500_episodes_s": per_iter * 500, "eval_success": float(jnp.mean(m["eval_success"]))}


def main():
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--methods", default="DQN+HER,PCHID-5+HER")
    p.add_argument("--convs", default="lax,shift")
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--iterations", type=int, default=10)
    p.add_argument("--eval-maps", type=int, default=1000)
    p.add_argument("--variants", default="", help="'|'-separated override groups 'field=value;field=value'")
    p.add_argument("--vin-only", action="store_true", help="only the VIN gradient-step micro-benchmark")
    p.add_argument("--out", default="")
    p.add_argument("--gpu-lock", default="", help="flock file serialising GPU timings of parallel processes")
    a = p.parse_args()
    env = envs.make("GridWorld")
    rows = []

    def save():
        if a.out:
            runs.write_json(__import__("pathlib").Path(a.out), {
                "device": runs.device_description(), "jax_version": jax.__version__,
                "date": time.strftime("%Y-%m-%d"), "rows": rows})

    for conv in a.convs.split(","):
        rows.append(time_vin(env, conv, a.seeds, lock=a.gpu_lock))
        print(json.dumps(rows[-1]), flush=True)
        save()
    if a.vin_only:
        return
    variants = [None] + [dict((kv.split("=")[0], eval(kv.split("=")[1])) for kv in group.split(";"))
                         for group in a.variants.split("|") if group]
    exp = GridWorldExperiment(eval_every=a.iterations)
    ev = env.evaluation_set(a.eval_maps)
    budget = jax.vmap(env.evaluation_budget)(ev)
    for name in a.methods.replace("_", " ").split(","):
        for conv in a.convs.split(","):
            for overrides in variants:
                rows.append(time_method(env, name, exp, conv, a.seeds, ev, budget, overrides, a.gpu_lock))
                print(json.dumps(rows[-1]), flush=True)
                save()


if __name__ == "__main__":
    main()
