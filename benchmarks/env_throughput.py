"""Environment throughput: env steps per second of BitFlip and GridWorld.

    python -m benchmarks.env_throughput [--envs BitFlip,GridWorld] [--batch-sizes 1024,65536]
                                        [--steps N] [--repeats R] [--preset auto|cpu|gpu] [--out FILE]

For every environment and batch size it times a random policy rolling out the
whole batch for ``--steps`` steps inside one jitted ``lax.scan``, in two modes:

  * ``step``       -- ``vmap(env.step)`` only (episodes run past their end), the
                      raw cost of the dynamics + observation;
  * ``auto_reset`` -- ``envs.auto_reset_step``: every step also draws a fresh
                      episode (for GridWorld a new map + BFS) and keeps it where
                      the episode ended, the way a trainer runs the env.

Compilation and a warm-up call are excluded; every call ends with
``block_until_ready``; each figure is the median over ``--repeats`` calls.  The
same envs written in vectorised NumPy (``tests/reference_envs.py``, one process,
batch on the leading axis) give the CPU baseline.  ``--ablations`` times
GridWorld variants (no observation image, no action RNG) to show what limits it.

Results go to a JSON file (device, jax version, batch sizes, date, figures).
The default preset is small on a CPU (about a minute) and sweeps up to millions
of envs on a GPU.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as _dt
import functools
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

try:  # ``tests`` is not an installed package: make the repo root importable
    import tests.reference_envs as reference_envs
except ImportError:  # pragma: no cover - run from outside the repo root
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    import tests.reference_envs as reference_envs

import envs
from envs.core import auto_reset_step

try:
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
    from rich.table import Table
except ImportError:  # pragma: no cover - rich is a dependency, but stay usable without it
    Console = None

PRESETS = {
    # steps: scan length of a timed call (reset_steps in auto_reset mode, which is much slower);
    # repeats: timed calls per figure, fewer when a call is slower than budget_s / repeats.
    "cpu": dict(batch_sizes=[256, 4096], steps=50, reset_steps=5, repeats=3, budget_s=2.0,
                numpy_batch_sizes=[256, 4096], numpy_steps=20, ablations=False),
    "gpu": dict(batch_sizes=[4096, 65536, 1048576, 4194304], steps=100, reset_steps=10, repeats=5, budget_s=4.0,
                numpy_batch_sizes=[1024, 16384, 131072], numpy_steps=20, ablations=True),
}


@dataclasses.dataclass
class Config:
    envs: List[str]
    batch_sizes: List[int]
    steps: int
    reset_steps: int
    repeats: int
    budget_s: float
    numpy_batch_sizes: List[int]
    numpy_steps: int
    ablations: bool
    preset: str
    out: Optional[str]
    seed: int = 0
    reset_batch_sizes: Optional[List[int]] = None  # auto_reset batches (default: batch_sizes)


# ----------------------------------------------------------------------------
# env construction (+ ablation variants for GridWorld)
# ----------------------------------------------------------------------------
def _gridworld_without_image(env):
    """GridWorld whose observation skips the (H, W, 2) uint8 image (ablation only)."""

    class NoImage(type(env)):
        def _observation(self, sim):
            return {"observation": sim.position, "position": sim.position,
                    "achieved_goal": sim.position, "desired_goal": sim.goal}

    return NoImage(env.config)


def build_env(name: str):
    """``(env, numpy_env)`` for an env name; ``name`` may carry an ablation suffix."""
    base = name.split("/")[0]
    env = envs.make(base)
    if name.endswith("/no-image"):
        env = _gridworld_without_image(env)
    if base == "BitFlip":
        ref = reference_envs.NumpyBitFlip(env.config.n_bits, env.config.episode_length)
    else:
        c = env.config
        ref = reference_envs.NumpyGridWorld(c.size, c.max_obstacles, c.max_obstacle_side, c.episode_length,
                                            c.goal_reward, c.step_reward)
    return env, ref


# ----------------------------------------------------------------------------
# JAX measurement
# ----------------------------------------------------------------------------
def make_rollout(env, batch: int, steps: int, mode: str, rng_actions: bool = True) -> Callable:
    """A jitted ``(state, key) -> (state, key, reward_sum)`` running ``steps`` batched steps."""
    n = env.spec.action_space.n
    vstep = jax.vmap(env.step)
    vauto = jax.vmap(functools.partial(auto_reset_step, env))

    def body(carry, t):
        state, key, total = carry
        key, k_act, k_reset = jax.random.split(key, 3)
        if rng_actions:
            actions = jax.random.randint(k_act, (batch,), 0, n, dtype=jnp.int32)
        else:  # ablation: a fixed action pattern, no RNG
            actions = (jnp.arange(batch, dtype=jnp.int32) + t) % n
        if mode == "step":
            state = vstep(state, actions)
            reward = state.reward
        else:
            stepped, state = vauto(state, actions, jax.random.split(k_reset, batch))
            reward = stepped.reward
        return (state, key, total + jnp.sum(reward)), None

    def rollout(state, key):
        (state, key, total), _ = jax.lax.scan(body, (state, key, jnp.zeros((), jnp.float32)),
                                              jnp.arange(steps, dtype=jnp.int32))
        return state, key, total

    return jax.jit(rollout, donate_argnums=(0,))


def _repeats_within(budget_s: float, repeats: int, warmup_s: float) -> int:
    """At most ``repeats`` timed calls, fewer (at least 1) when they would overrun ``budget_s``."""
    return max(1, min(repeats, int(budget_s / max(warmup_s, 1e-9))))


def time_jax(env, batch: int, steps: int, repeats: int, mode: str, seed: int, rng_actions: bool = True,
             budget_s: float = float("inf")) -> Dict:
    """Compile, warm up, then time ``repeats`` calls; returns the record for the JSON."""
    key = jax.random.key(seed)
    state = jax.jit(jax.vmap(env.reset))(jax.random.split(key, batch))
    rollout = make_rollout(env, batch, steps, mode, rng_actions)
    t0 = time.perf_counter()
    compiled = rollout.lower(state, key).compile()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    state, key, total = compiled(state, key)  # warm-up
    jax.block_until_ready((state, total))
    repeats = _repeats_within(budget_s, repeats, time.perf_counter() - t0)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        state, key, total = compiled(state, key)
        jax.block_until_ready((state, total))
        times.append(time.perf_counter() - t0)
    median = statistics.median(times)
    return dict(impl="jax", mode=mode, batch_size=batch, steps_per_call=steps, repeats=repeats,
                compile_s=round(compile_s, 3), times_s=[round(t, 6) for t in times], median_s=median,
                steps_per_s=batch * steps / median)


# ----------------------------------------------------------------------------
# NumPy measurement
# ----------------------------------------------------------------------------
def time_reset(env, batch: int, repeats: int, seed: int, what: str = "reset") -> Dict:
    """Resets/s (``what="reset"``) or BFS distance maps/s (``"bfs"``) over a batch: what auto-reset pays."""
    keys = jax.random.split(jax.random.key(seed), batch)
    state = jax.jit(jax.vmap(env.reset))(keys)
    if what == "reset":
        fn, args = jax.jit(jax.vmap(env.reset)), (keys,)
    else:
        from envs.gridworld import bfs_distances
        fn, args = jax.jit(jax.vmap(bfs_distances)), (state.sim.obstacles, state.sim.goal)
    t0 = time.perf_counter()
    compiled = fn.lower(*args).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(compiled(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - t0)
    median = statistics.median(times)
    return dict(impl="jax", mode=what, batch_size=batch, steps_per_call=1, repeats=repeats,
                compile_s=round(compile_s, 3), times_s=[round(t, 6) for t in times], median_s=median,
                steps_per_s=batch / median)


def time_numpy(ref, batch: int, steps: int, repeats: int, mode: str, seed: int,
               budget_s: float = float("inf")) -> Dict:
    """The same random-policy rollout with the vectorised NumPy env on the CPU."""
    rng = np.random.default_rng(seed)
    n = 8 if isinstance(ref, reference_envs.NumpyGridWorld) else ref.n_bits
    state = ref.reset(rng, batch)
    observe = getattr(ref, "observation", None)

    def run(state):
        for _ in range(steps):
            actions = rng.integers(0, n, batch)
            state, out = ref.step(state, actions)
            if observe is not None:  # GridWorld: build the image observation, as the JAX env does
                observe(state)
            if mode == "auto_reset":
                state = ref.auto_reset(state, out["done"], rng)
        return state

    t0 = time.perf_counter()
    state = run(state)  # warm-up
    repeats = _repeats_within(budget_s, repeats, time.perf_counter() - t0)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        state = run(state)
        times.append(time.perf_counter() - t0)
    median = statistics.median(times)
    return dict(impl="numpy", mode=mode, batch_size=batch, steps_per_call=steps, repeats=repeats,
                times_s=[round(t, 6) for t in times], median_s=median, steps_per_s=batch * steps / median)


# ----------------------------------------------------------------------------
# driver
# ----------------------------------------------------------------------------
def device_info() -> Dict:
    dev = jax.devices()[0]
    return dict(device=getattr(dev, "device_kind", str(dev)), platform=dev.platform,
                device_count=jax.device_count(), jax_version=jax.__version__, numpy_version=np.__version__,
                python=platform.python_version(), host_cpu=platform.processor() or platform.machine(),
                host_cpu_count=os.cpu_count())


def plan(cfg: Config) -> List[Dict]:
    """Every measurement to run, in order (so that progress has a total): the JAX figures
    first, then the ablations, then the NumPy baseline."""
    jobs = []
    for mode in ("step", "auto_reset"):
        sizes = cfg.batch_sizes if mode == "step" or cfg.reset_batch_sizes is None else cfg.reset_batch_sizes
        for name in cfg.envs:
            for b in sizes:
                jobs.append(dict(env=name, impl="jax", mode=mode, batch=b))
    if cfg.ablations and "GridWorld" in cfg.envs:
        b = max(cfg.batch_sizes)
        jobs.append(dict(env="GridWorld/no-image", impl="jax", mode="step", batch=b))
        jobs.append(dict(env="GridWorld", impl="jax", mode="step", batch=b, rng_actions=False,
                         label="GridWorld/no-action-rng"))
        jobs.append(dict(env="GridWorld/no-image", impl="jax", mode="step", batch=b, rng_actions=False,
                         label="GridWorld/no-image+no-action-rng"))
        for rb in sorted({min(cfg.batch_sizes), 65536} & set(cfg.batch_sizes)) or [min(cfg.batch_sizes)]:
            jobs.append(dict(env="GridWorld", impl="jax", mode="reset", batch=rb))
            jobs.append(dict(env="GridWorld", impl="jax", mode="bfs", batch=rb))
    for name in cfg.envs:
        for mode in ("step", "auto_reset"):
            for b in cfg.numpy_batch_sizes:
                jobs.append(dict(env=name, impl="numpy", mode=mode, batch=b))
    return jobs


def run_job(job: Dict, cfg: Config, cache: Dict) -> Dict:
    if job["env"] not in cache:
        cache[job["env"]] = build_env(job["env"])
    env, ref = cache[job["env"]]
    if job["mode"] in ("reset", "bfs"):
        rec = time_reset(env, job["batch"], cfg.repeats, cfg.seed, job["mode"])
    elif job["impl"] == "jax":
        steps = cfg.steps if job["mode"] == "step" else cfg.reset_steps
        rec = time_jax(env, job["batch"], steps, cfg.repeats, job["mode"], cfg.seed,
                       job.get("rng_actions", True), cfg.budget_s)
    else:
        rec = time_numpy(ref, job["batch"], cfg.numpy_steps, cfg.repeats, job["mode"], cfg.seed, cfg.budget_s)
    rec["env"] = job.get("label", job["env"])
    return rec


def summarise(results: List[Dict]) -> Dict:
    """Best steps/s per env, implementation and mode (and the batch size that gave it)."""
    best: Dict = {}
    for r in results:
        if "steps_per_s" not in r:
            continue
        k = best.setdefault(r["env"], {}).setdefault(r["impl"], {})
        if r["mode"] not in k or r["steps_per_s"] > k[r["mode"]]["steps_per_s"]:
            k[r["mode"]] = dict(steps_per_s=r["steps_per_s"], batch_size=r["batch_size"])
    return best


def print_table(console, results: List[Dict]) -> None:
    table = Table(title="env steps / s (median)")
    for col in ("env", "impl", "mode", "batch", "steps/s", "median s", "compile s"):
        table.add_column(col, justify="right" if col not in ("env", "impl", "mode") else "left")
    for r in results:
        sps = f"{r['steps_per_s']:.3e}" if "steps_per_s" in r else f"[red]{r.get('error', '?')[:40]}"
        table.add_row(r["env"], r["impl"], r["mode"], str(r["batch_size"]), sps,
                      f"{r['median_s']:.4f}" if "median_s" in r else "-", str(r.get("compile_s", "-")))
    console.print(table)


def parse_args(argv: Optional[Sequence[str]] = None) -> Config:
    p = argparse.ArgumentParser(prog="python -m benchmarks.env_throughput", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ints = lambda s: [int(float(x)) for x in s.split(",") if x]  # noqa: E731  (accepts 1e6)
    p.add_argument("--envs", default="BitFlip,GridWorld", help="comma-separated env names")
    p.add_argument("--preset", default="auto", choices=["auto", "cpu", "gpu"],
                   help="default sizes; auto = gpu on a GPU/TPU backend, else cpu")
    p.add_argument("--batch-sizes", type=ints, default=None, help="JAX batch sizes (preset if omitted)")
    p.add_argument("--steps", type=int, default=None, help="env steps per timed call (scan length)")
    p.add_argument("--reset-steps", type=int, default=None, help="steps per timed call in auto_reset mode")
    p.add_argument("--repeats", type=int, default=None, help="timed calls per figure (median reported)")
    p.add_argument("--budget-s", type=float, default=None,
                   help="time budget per figure: fewer repeats (>= 1) when calls are slow")
    p.add_argument("--reset-batch-sizes", type=ints, default=None,
                   help="JAX batch sizes of the auto_reset figures (default: --batch-sizes)")
    p.add_argument("--numpy-batch-sizes", type=ints, default=None, help="NumPy batch sizes; empty string = skip")
    p.add_argument("--numpy-steps", type=int, default=None, help="NumPy steps per timed call")
    p.add_argument("--ablations", action=argparse.BooleanOptionalAction, default=None,
                   help="also time GridWorld variants (no image / no action RNG) at the largest batch")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="JSON file (default: runs/env_throughput/<device>.json)")
    a = p.parse_args(argv)
    preset = a.preset if a.preset != "auto" else ("cpu" if jax.default_backend() == "cpu" else "gpu")
    d = PRESETS[preset]
    pick = lambda v, k: d[k] if v is None else v  # noqa: E731
    names = [x for x in a.envs.split(",") if x]
    for n in names:
        if n not in envs.names():
            p.error(f"unknown env {n!r}; valid: {envs.names()}")
    return Config(envs=names, batch_sizes=pick(a.batch_sizes, "batch_sizes"), steps=pick(a.steps, "steps"),
                  reset_steps=pick(a.reset_steps, "reset_steps"), repeats=pick(a.repeats, "repeats"),
                  budget_s=pick(a.budget_s, "budget_s"), numpy_batch_sizes=pick(a.numpy_batch_sizes, "numpy_batch_sizes"),
                  numpy_steps=pick(a.numpy_steps, "numpy_steps"), ablations=pick(a.ablations, "ablations"),
                  preset=preset, out=a.out, seed=a.seed,
                  reset_batch_sizes=a.reset_batch_sizes)


def main(argv: Optional[Sequence[str]] = None) -> Dict:
    cfg = parse_args(argv)
    info = device_info()
    console = Console(stderr=True) if Console else None
    if console:
        console.print(f"[bold]env throughput[/] on {info['device']} ({info['platform']}), jax {info['jax_version']}, "
                      f"preset {cfg.preset}")
    jobs = plan(cfg)
    results: List[Dict] = []
    cache: Dict = {}
    t_start = time.perf_counter()

    out = Path(cfg.out) if cfg.out else Path("runs") / "env_throughput" / (
        "".join(c if c.isalnum() else "_" for c in info["device"]).strip("_").lower() + ".json")
    out.parent.mkdir(parents=True, exist_ok=True)

    def report(done: bool) -> Dict:
        rep = dict(benchmark="env_throughput", complete=done,
                   date=_dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"), **info,
                   config=dataclasses.asdict(cfg), wall_clock_s=round(time.perf_counter() - t_start, 1),
                   results=results, best=summarise(results))
        out.write_text(json.dumps(rep, indent=2))  # rewritten after every figure: a killed run keeps its data
        return rep

    def one(job):
        try:
            rec = run_job(job, cfg, cache)
        except Exception as e:  # e.g. out of memory at the largest batch: record it, keep going
            rec = dict(env=job.get("label", job["env"]), impl=job["impl"], mode=job["mode"],
                       batch_size=job["batch"], error=f"{type(e).__name__}: {str(e)[:300]}")
        results.append(rec)
        report(False)
        return rec

    if console:
        columns = (TextColumn("{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                   TimeElapsedColumn(), TimeRemainingColumn())
        with Progress(*columns, console=console) as progress:
            task = progress.add_task("measuring", total=len(jobs))
            for job in jobs:
                progress.update(task, description=f"{job.get('label', job['env'])} {job['impl']} {job['mode']} "
                                                  f"B={job['batch']}")
                rec = one(job)
                if "steps_per_s" in rec:
                    progress.console.print(f"  {rec['env']:<22} {rec['impl']:<5} {rec['mode']:<10} "
                                           f"B={rec['batch_size']:<7} {rec['steps_per_s']:.3e}/s")
                else:
                    progress.console.print(f"  [red]{rec['env']} {rec['mode']} B={rec['batch_size']}: {rec['error']}")
                progress.advance(task)
    else:
        for job in jobs:
            print(one(job), flush=True)

    final = report(True)
    if console:
        print_table(console, results)
        console.print(f"wrote {out} ({final['wall_clock_s']} s)")
    return final


if __name__ == "__main__":
    main()
