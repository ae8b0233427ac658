"""How many Newton iterations MJX's constraint solve needs per env and substep on a Fetch task, and
how many a vmapped batch pays.

``mjx.solve`` takes Newton steps in a ``lax.while_loop`` until the cost stops improving or
``opt.iterations`` (8 here) is reached.  Under ``vmap`` a while loop runs until its last element is
done, so a batch pays its slowest env's count at every substep.  This probe rolls random-action
episodes of a batch of envs and, at every substep of every env, solves again with 1 .. iterations - 1
iterations beside the env's own solve, recording the fewest whose ``qacc`` matches the full solve's
(max abs difference <= ``RTOL`` x max |qacc|): the iterations that env needed there.  From that
histogram F, a batch of B independent envs needs at most j iterations at a substep with probability
F(j)^B, which gives the count the batch pays.  The env's own ``physics_step`` runs unchanged; only
its solve (``FetchEnv._solve``) is wrapped.  One record per env and substep comes back through
``jax.debug.callback``, so this is for CPU-sized batches (tens of envs); the batch figures are derived.

    python -m benchmarks.fetch_solver_probe --task FetchPush --envs 32 --steps 25 \\
        --config "{'substeps': 10, 'ls_iterations': 4, 'finger_condim': 3}" --out solver.json
"""

from __future__ import annotations

import argparse
import ast
import time
from pathlib import Path
from typing import Dict, List, Sequence

import jax
import jax.numpy as jnp
import numpy as np

import envs
from hid_jax import runs

RTOL = 1e-5  # qacc agrees with the full solve's to this share of its largest entry
BATCHES = (256, 1024, 16384, 65536)


def fewest_iterations(partial_qacc: jax.Array, full_qacc: jax.Array) -> jax.Array:
    """The fewest iterations j (1-based) whose ``partial_qacc[j - 1]`` matches ``full_qacc``; the full
    count (len(partial_qacc) + 1) if none does.  ``partial_qacc``: (iterations - 1, nv)."""
    scale = jnp.max(jnp.abs(full_qacc)) + 1e-6
    match = jnp.max(jnp.abs(partial_qacc - full_qacc), axis=-1) <= RTOL * scale
    match = jnp.concatenate([match, jnp.ones(1, bool)])  # the full solve matches itself
    return 1 + jnp.argmax(match)


def recording_solve(records: List[np.ndarray]):
    """A drop-in for ``mjx.solve`` that returns its result and appends the iterations needed."""
    from mujoco import mjx

    def solve(m, d):
        full = mjx.solve(m, d)
        # each from scratch (the fewest iterations that reach the full solve's qacc), not continued from the last
        partial = jnp.stack([mjx.solve(m.replace(opt=m.opt.replace(iterations=j)), d).qacc
                             for j in range(1, int(m.opt.iterations))])
        jax.debug.callback(lambda n: records.append(np.ravel(np.asarray(n))), fewest_iterations(partial, full.qacc))
        return full

    return solve


def batch_pays(histogram: Sequence[int], batches: Sequence[int] = BATCHES) -> Dict[str, Dict[str, float]]:
    """For each batch size B: the expected iterations a batch pays per substep, E[max of B draws]
    from the histogram (``histogram[j - 1]``: substeps that needed j), and the chance it pays the full
    count.  A count never seen has probability 0 here, so rare long solves make these lower bounds."""
    h = np.asarray(histogram, float)
    cdf = np.cumsum(h) / h.sum()
    out = {}
    for b in batches:
        at_most = cdf ** b  # P(max <= j)
        p = np.diff(np.concatenate([[0.0], at_most]))
        out[str(b)] = {"expected_iterations": round(float(np.sum(p * np.arange(1, len(h) + 1))), 3),
                       "p_full_count": round(float(p[-1]), 4)}
    return out


def probe(task: str, config: dict, num_envs: int, steps: int, seed: int) -> dict:
    env = envs.make(task, **config)
    records: List[np.ndarray] = []
    env._solve = recording_solve(records)
    iterations = int(env.mx.opt.iterations)
    step = jax.jit(jax.vmap(env.step))
    state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(seed), num_envs))
    rng = np.random.default_rng(seed)
    start = time.perf_counter()
    for _ in range(steps):
        state = step(state, jnp.asarray(rng.uniform(-1.0, 1.0, (num_envs, 4)), jnp.float32))
    jax.block_until_ready(state)
    jax.effects_barrier()
    if not records:
        raise RuntimeError(f"fetch_solver_probe: {task} with {config} never called FetchEnv._solve "
                           "(its physics_step took mjx.step)")
    needed = np.concatenate(records)
    expected = num_envs * steps * env.config.substeps
    if needed.size != expected:
        raise RuntimeError(f"fetch_solver_probe: {needed.size} records, expected {expected} (envs x steps x substeps)")
    histogram = np.bincount(needed, minlength=iterations + 1)[1:iterations + 1]
    return {"config": config, "iterations": iterations, "envs": num_envs, "steps": steps,
            "substeps": env.config.substeps, "records": int(needed.size),
            "histogram": histogram.tolist(), "mean_needed": round(float(needed.mean()), 3),
            "batch": batch_pays(histogram), "wall_clock_s": round(time.perf_counter() - start, 1)}


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="FetchPush", choices=[n for n in envs.names() if n.startswith("Fetch")])
    p.add_argument("--config", default="{}", help="env config overrides as a Python dict literal")
    p.add_argument("--envs", type=int, default=32)
    p.add_argument("--steps", type=int, default=25, help="env steps of random actions from the reset")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="")
    args = p.parse_args(argv)
    if args.envs < 1 or args.steps < 1:
        p.error(f"--envs and --steps must be >= 1, got {args.envs} and {args.steps}")
    config = ast.literal_eval(args.config)
    if not isinstance(config, dict):
        p.error(f"--config must be a dict literal, got {args.config!r}")
    result = {"task": args.task, "device": runs.device_description(), "jax": jax.__version__,
              "date": time.strftime("%Y-%m-%d"), **probe(args.task, config, args.envs, args.steps, args.seed)}
    print(f"{args.task} {config}: {result['records']} env-substeps, mean {result['mean_needed']} iterations needed, "
          f"histogram (1..{result['iterations']}) {result['histogram']}; a batch pays "
          + ", ".join(f"{b}: {v['expected_iterations']}" for b, v in result["batch"].items()), flush=True)
    if args.out:
        runs.write_json(Path(args.out), result)
    return result


if __name__ == "__main__":
    main()
