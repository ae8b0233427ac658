"""Env steps per second of the MJX Fetch tasks (random actions, auto-reset), and the
Interaction TEST cost (restore a batch of stored states, roll k-1 steps).

Each measurement jits ``T`` vmapped ``auto_reset_step`` calls inside one ``lax.scan``,
compiles it, runs it once to warm up, then times ``--reps`` calls.  Variants change
the physics levers (solver iterations, substeps) to show what limits the speed;
``physics_only`` times the substep loop without observations or resets.

    python -m benchmarks.fetch_throughput --out out.json \
        --runs "FetchPush:4096" "FetchPush:16384:iterations=4" --itest "FetchPush:16384:5"

A run spec is ``Task:batch[:key=value,...]``; an itest spec is ``Task:candidates:k``.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

import envs
from envs.core import auto_reset_step
from envs.fetch.host import HostFetch
from benchmarks.timing import compiled, timed_calls


def parse_kv(s):
    out = {}
    for kv in filter(None, s.split(",")):
        k, v = kv.split("=")
        out[k] = eval(v)  # noqa: S307 - CLI literal
    return out


def throughput(task, batch, overrides, T=50, reps=3, physics_only=False, lock=None):
    env = envs.make(task, **overrides)

    def run(state, key):
        def body(c, _):
            s, k = c
            k, ka, kr = jax.random.split(k, 3)
            a = jax.random.uniform(ka, (batch, 4), jnp.float32, -1, 1)
            if physics_only:
                sim = jax.vmap(env._transition)(s.sim, a)
                return (s.replace(sim=sim), k), ()
            _, s = jax.vmap(lambda st, ac, kk: auto_reset_step(env, st, ac, kk))(
                s, a, jax.random.split(kr, batch))
            return (s, k), ()

        (state, key), _ = jax.lax.scan(body, (state, key), None, length=T)
        return state, key

    state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), batch))
    key = jax.random.PRNGKey(1)
    fn, compile_s = compiled(run, state, key)
    dt, (state, key) = timed_calls(fn, (state, key), reps, lock, carry=lambda out: out)
    return {"task": task, "batch": batch, "xla_flags": os.environ.get("XLA_FLAGS", ""), "config": overrides, "physics_only": physics_only,
            "steps_per_call": T, "compile_s": round(compile_s, 1), "s_per_call": round(dt, 4),
            "env_steps_per_s": round(batch * T / dt), "physics_errors_in_last_state":
                int(np.asarray(state.info["physics_error"]).sum())}


def interaction_test_cost(task, candidates, k, overrides, store=4096, reps=3, lock=None):
    """Restore ``candidates`` states gathered from a store of ``store`` states, roll k-1 steps.

    The rollout policy is a fixed random linear map of (obs, goal) (stands in for the
    greedy policy); success before k-1 steps is tracked like the TEST does.
    """
    env = envs.make(task, **overrides)
    stored = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), store))
    obs_dim = env.spec.observation_shape[0]
    w = jax.random.normal(jax.random.PRNGKey(2), (obs_dim + 3, 4)) * 0.1

    def test(stored, idx, goals):
        s = jax.tree.map(lambda x: x[idx], stored)
        s = jax.vmap(env.with_goal)(s, goals)

        def body(c, _):
            s, reached = c
            x = jnp.concatenate([s.obs["observation"], s.obs["desired_goal"]], -1)
            s = jax.vmap(env.step)(s, jnp.tanh(x @ w))
            return (s, jnp.maximum(reached, s.info["is_success"])), ()

        (s, reached), _ = jax.lax.scan(body, (s, jnp.zeros(candidates)), None, length=k - 1)
        return reached

    idx = jax.random.randint(jax.random.PRNGKey(3), (candidates,), 0, store)
    goals = stored.obs["achieved_goal"][idx[::-1]]
    fn, compile_s = compiled(test, stored, idx, goals)
    dt, _ = timed_calls(fn, (stored, idx, goals), reps, lock)
    sim_bytes = sum(x.nbytes for x in jax.tree.leaves(stored.sim)) / store
    return {"task": task, "candidates": candidates, "k": k, "config": overrides, "compile_s": round(compile_s, 1),
            "s_per_batch": round(dt, 4), "us_per_candidate": round(dt / candidates * 1e6, 2),
            "candidates_per_s": round(candidates / dt), "stored_sim_bytes_per_state": sim_bytes}


def stage_costs(task, batch, overrides, reps=20, lock=None):
    """Seconds per call of each stage of one physics substep (``FetchEnv.physics_step``), each
    jitted alone on a mid-episode state; ``batch`` 0 = unbatched (use on a CPU, where XLA
    compiles vmapped MJX pathologically slowly).  Shows where a substep's time goes."""
    from mujoco import mjx

    env = envs.make(task, **overrides)
    m = env.mx
    state, step = env.reset(jax.random.PRNGKey(0)), jax.jit(env.step)
    for _ in range(5):  # a few steps in: fingers near the table, contacts live
        state = step(state, jnp.array([0.3, -0.2, -1.0, 0.0]))
    sim = state.sim
    d0 = env._data(sim.qpos, sim.qvel, sim.qacc_warmstart)
    stages = [("fwd_position", env._fwd_position),  # the env's: Fetch-specialised with fast_kinematics
              ("fwd_velocity", lambda d: mjx.fwd_velocity(m, d)),
              ("weld_bias", env._weld_bias),
              ("fwd_actuation", lambda d: mjx.fwd_actuation(m, d)),
              ("fwd_acceleration", lambda d: mjx.fwd_acceleration(m, d)),
              ("solve", lambda d: mjx.solve(m, d)),
              ("euler", lambda d: mjx.euler(m, d))]
    out, d = {}, d0
    with jax.default_matmul_precision("highest"):
        if batch:
            d = jax.tree.map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape) if isinstance(x, jax.Array) else x, d)
        for name, fn in stages:  # each stage runs on the previous stage's output
            f, _ = compiled(jax.vmap(fn) if batch else fn, d)
            out[name], d = timed_calls(f, (d,), reps, lock)
    total = sum(out.values())
    return {"task": task, "batch": batch, "config": overrides, "s_per_call": {k: round(v, 6) for k, v in out.items()},
            "share": {k: round(v / total, 3) for k, v in out.items()},
            "efc_rows": int(d0._impl.efc_J.shape[-2]) if hasattr(d0._impl, "efc_J") else None,
            "ncon": int(d0._impl.ncon) if hasattr(d0._impl, "ncon") else None, "nv": int(env.mj_model.nv)}


def _host_steps(task, steps=500, start_at=0.0):
    """(begin, end) wall times of ``steps`` random-action C-engine steps (episodes of 50)."""
    h = HostFetch(task)
    rng = np.random.default_rng(0)
    start = h.fetch.initial_gripper_xpos[:2] + [0.1, 0.1]
    h.reset_to(start, h.fetch.initial_gripper_xpos)
    time.sleep(max(0.0, start_at - time.time()))
    t0 = time.time()
    for i in range(steps):
        h.step(rng.uniform(-1, 1, 4))
        if (i + 1) % 50 == 0:
            h.reset_to(start, h.fetch.initial_gripper_xpos)
    return t0, time.time()


def host_speed(task, steps=500):
    """MuJoCo C engine on the edited model, this machine's CPU: one core, and one process per core
    (all starting together once built)."""
    import multiprocessing as mp

    t0, t1 = _host_steps(task, steps)
    procs = os.cpu_count() or 1
    with mp.get_context("spawn").Pool(procs) as pool:
        spans = pool.starmap(_host_steps, [(task, steps * 4, time.time() + 15.0)] * procs)
    begin, end = min(b for b, _ in spans), max(e for _, e in spans)
    return {"task": task, "host_c_engine_steps_per_s_one_core": round(steps / (t1 - t0)),
            "host_c_engine_steps_per_s_all_cores": round(procs * steps * 4 / (end - begin)), "cpu_cores": procs}


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", nargs="*", default=["FetchPush:4096"])
    p.add_argument("--physics-only", nargs="*", default=[])
    p.add_argument("--itest", nargs="*", default=[])
    p.add_argument("--host", nargs="*", default=[])
    p.add_argument("--stages", nargs="*", default=[], help="Task:batch[:k=v,...] (batch 0: unbatched)")
    p.add_argument("--T", type=int, default=50)
    p.add_argument("--out", default="fetch_throughput.json")
    p.add_argument("--gpu-lock", default="", help="flock file serialising GPU timings of parallel processes")
    args = p.parse_args()
    res = {"device": str(jax.devices()[0].device_kind), "backend": jax.default_backend(), "jax": jax.__version__,
           "mujoco": mujoco.__version__, "date": time.strftime("%Y-%m-%d"), "runs": [], "itest": [], "host": []}

    def save():
        Path(args.out).write_text(json.dumps(res, indent=1))

    for spec in args.host:
        res["host"].append(host_speed(spec))
        print(res["host"][-1], flush=True)
        save()
    for spec, phys in [(s, False) for s in args.runs] + [(s, True) for s in args.physics_only]:
        parts = spec.split(":")
        r = throughput(parts[0], int(parts[1]), parse_kv(parts[2] if len(parts) > 2 else ""), T=args.T,
                       physics_only=phys, lock=args.gpu_lock)
        res["runs"].append(r)
        print(r, flush=True)
        save()
    for spec in args.stages:
        parts = spec.split(":")
        r = stage_costs(parts[0], int(parts[1]), parse_kv(parts[2] if len(parts) > 2 else ""), lock=args.gpu_lock)
        res.setdefault("stages", []).append(r)
        print(r, flush=True)
        save()
    for spec in args.itest:
        parts = spec.split(":")
        r = interaction_test_cost(parts[0], int(parts[1]), int(parts[2]),
                                  parse_kv(parts[3] if len(parts) > 3 else ""), lock=args.gpu_lock)
        res["itest"].append(r)
        print(r, flush=True)
        save()


if __name__ == "__main__":
    main()
