"""Time a Fetch training chunk and split it into its parts (rollout, relabel, TEST, update).

    python -m benchmarks.fetch_train_speed --task FetchPush --method PEHID --stages \
        --options "num_envs=512;updates_per_iteration=200" --out t.json
    python -m benchmarks.fetch_train_speed --task FetchPush --method PEHID \
        --options "num_envs=512;updates_per_iteration=200" --variants "updates_per_iteration=1" --out t.json

``--stages`` times the trainer's own stages (``Trainer.stages``: collect = behaviour rollout +
normalisers + replay; relabel_test_store = relabelling + Interaction TEST + HID buffer;
update = the iteration's gradient steps; evaluate), each jitted alone, all compiled at once
in threads: one process gives every part's seconds, its share of an iteration, and what
compiling each costs.  Without it, the whole chunk is timed, and each variant re-times it with
config overrides, so differences give the parts: ``updates_per_iteration=1`` leaves rollout +
relabel + TEST + evaluation; ``k_max=1`` on top of it drops the Interaction TEST (1-step HID
needs none); ``her_prob=0`` drops HER relabelling.  ``--compile-apart`` times the chunk as
``training.compiled_apart`` runs it, and its compile (every part at once, in threads).
``--options`` are experiment options (``FetchExperiment`` fields) shared by every variant;
``--variants`` are ``|``-separated groups of ``;``-separated trainer-config overrides.  Seeds are
vmapped as in the experiments.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import time
from pathlib import Path

import jax

from benchmarks.timing import compiled, timed_calls
from experiments import fetch_common as fc
from hid_jax import parallel, runs, training


def parse_groups(text: str):
    groups = []
    for group in filter(None, text.split("|")):
        kv = {}
        for item in filter(None, group.split(";")):
            k, v = item.split("=", 1)
            kv[k.strip()] = eval(v)  # noqa: S307 - CLI literal
        groups.append(kv)
    return groups


def build(task, method_name, exp, overrides):
    method = {**fc.TABLE1_METHODS, **fc.REACH_METHODS}[method_name]
    config = dataclasses.replace(fc.method_config(method, exp), **overrides)
    env = fc.make_env(task, exp.batching, exp.physics)
    return config, fc.family_module(method.family).make_train(env, config)


def time_stages(task, method_name, exp, overrides, seeds, reps, lock):
    """Seconds per call of each of the trainer's stages (seeds vmapped), compiled side by side."""
    from concurrent.futures import ThreadPoolExecutor

    config, trainer = build(task, method_name, exp, overrides)
    needed = ("collect", "relabel_test_store", "update", "evaluate")
    if trainer.stages is None or not set(needed) <= set(trainer.stages):
        raise SystemExit(f"{method_name}'s trainer does not have the stages {needed} to time")
    st = {name: jax.vmap(trainer.stages[name]) for name in needed}
    keys = jax.random.split(jax.random.key(0), seeds)
    runner = jax.jit(jax.vmap(trainer.init))(keys)
    episodes = jax.eval_shape(st["collect"], runner, keys)[1]
    args = {"collect": (runner, keys), "relabel_test_store": (runner, episodes, keys),
            "update": (runner, keys), "evaluate": (runner,)}
    with ThreadPoolExecutor(len(st)) as pool:  # XLA compiles release the GIL: they overlap
        done = dict(zip(st, pool.map(lambda n: compiled(st[n], *args[n]), st)))
    fns = {n: f for n, (f, _) in done.items()}
    runner, episodes, _ = fns["collect"](runner, keys)  # real episodes and buffers for the others
    runner, _ = fns["relabel_test_store"](runner, episodes, keys)
    calls = {"collect": ((runner, keys), None),
             "relabel_test_store": ((runner, episodes, keys), None),
             "update": ((runner, keys), lambda out: (out[0], keys)),
             "evaluate": ((runner,), None)}
    seconds = {n: timed_calls(fns[n], a, reps, lock, carry=carry, best=True)[0] for n, (a, carry) in calls.items()}
    # an evaluation ends every chunk of eval_every iterations
    iteration = seconds["collect"] + seconds["relabel_test_store"] + seconds["update"] + seconds["evaluate"] / config.eval_every
    steps = config.num_envs * fc.EPISODE_LENGTH * seeds
    return {"task": task, "method": method_name, "overrides": overrides, "seeds": seeds,
            "num_envs": config.num_envs, "updates_per_iteration": config.updates_per_iteration,
            "iterations_per_chunk": config.eval_every,
            "compile_s": {n: round(t, 1) for n, (_, t) in done.items()},
            "s_per_call": {n: round(t, 4) for n, t in seconds.items()},
            "share_of_iteration": {n: round((t / config.eval_every if n == "evaluate" else t) / iteration, 3)
                                   for n, t in seconds.items()},
            "s_per_iteration": round(iteration, 4), "env_steps_per_s": round(steps / iteration)}


def time_chunk(task, method_name, exp, overrides, seeds, reps, lock, apart=False):
    """Best of ``reps`` timed chunks (after a warm-up chunk; the runner state carries on).

    ``apart``: the chunk as training.compiled_apart runs it (its parts compiled at once in
    threads); ``compile_s`` is then the time until all of them are compiled."""
    config, trainer = build(task, method_name, exp, overrides)
    keys = jax.random.split(jax.random.key(0), seeds)
    runner = jax.jit(jax.vmap(trainer.init))(keys)
    if apart:
        mesh = parallel.make_mesh(jax.devices()[:1])
        runner = parallel.put(runner, parallel.replicated(mesh))
        t0 = time.perf_counter()
        chunk = training.compiled_apart(trainer, mesh, jax.eval_shape(lambda r: r, runner))
        compile_s = time.perf_counter() - t0
    else:
        chunk, compile_s = compiled(jax.vmap(trainer.chunk), runner)
    per_chunk, (_, m) = timed_calls(chunk, (runner,), reps, lock, carry=lambda out: out[:1], best=True)
    steps = config.eval_every * config.num_envs * fc.EPISODE_LENGTH * seeds
    return {"task": task, "method": method_name, "overrides": overrides, "seeds": seeds, "compile_apart": apart,
            "num_envs": config.num_envs, "updates_per_iteration": getattr(config, "updates_per_iteration", None),
            "iterations_per_chunk": config.eval_every, "compile_s": round(compile_s, 1),
            "s_per_chunk": round(per_chunk, 4), "s_per_iteration": round(per_chunk / config.eval_every, 5),
            "env_steps_per_s": round(steps / per_chunk), "eval_success": float(jax.numpy.mean(m["eval_success"]))}


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="FetchPush")
    p.add_argument("--method", default="PEHID")
    p.add_argument("--options", default="", help="';'-separated FetchExperiment field=value")
    p.add_argument("--variants", default="", help="'|'-separated override groups; the plain config is timed first")
    p.add_argument("--no-base", action="store_true", help="time only the variants")
    p.add_argument("--stages", action="store_true", help="time each stage of an iteration, not whole chunks")
    p.add_argument("--compile-apart", action="store_true",
                   help="whole chunks as training.compiled_apart runs them (parts compiled at once in threads)")
    p.add_argument("--seeds", type=int, default=1)
    p.add_argument("--reps", type=int, default=2)
    p.add_argument("--gpu-lock", default="")
    p.add_argument("--out", default="fetch_train_speed.json")
    a = p.parse_args()
    options = (parse_groups(a.options) or [{}])[0]
    exp = fc.FetchExperiment(**options)
    exp.validate()
    rows = []
    variants = ([] if a.no_base else [{}]) + parse_groups(a.variants)
    if a.stages and a.compile_apart:
        raise SystemExit("--stages and --compile-apart exclude each other (--stages compiles the stages apart anyway)")
    timer = time_stages if a.stages else functools.partial(time_chunk, apart=a.compile_apart)
    for overrides in variants:
        rows.append(timer(a.task, a.method, exp, overrides, a.seeds, a.reps, a.gpu_lock))
        print(json.dumps(rows[-1]), flush=True)
        Path(a.out).write_text(json.dumps({"device": runs.device_description(), "jax": jax.__version__,
                                           "date": time.strftime("%Y-%m-%d"), "options": options, "rows": rows},
                                          indent=1))


if __name__ == "__main__":
    main()
