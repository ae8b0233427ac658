"""Parity of the MJX Fetch envs with gymnasium-robotics 1.4.2, at full scale (run on the GPU).

Replays the committed reference recordings (``tests/fixtures/fetch``, written by
``scripts/record_fetch_reference.py``) from the same starts (``reset_to``):

* random-action episodes: max gripper-position error over 50 steps; object error
  before the first finger-object contact and at the end (drift after contact);
* scripted-controller episodes (``envs/fetch/scripted.py``): success rates on both,
  and the fraction of episodes with the same outcome;
* Slide: travel of the puck after the fixed strike (ratio to the reference).

All episodes of a task run as one vmapped batch (one compile per task).  The C-engine
twin (``envs.fetch.host``, same edited model) is run too, to separate the effect of
the model edits from the effect of the MJX engine.  ``--host-only`` runs the twin alone:
a few seconds per task on a CPU, to check a physics lever's parity (substeps, solver
iterations) before timing it on the GPU; MJX matches the twin on the same options (see
envs/fetch/README.md).  ``--host-patch`` also changes options the env has no field for (cone,
solver, the condim of the finger pairs) on the twin's compiled model: a screen of levers that
would need a model edit, run on the twin alone.

    python -m benchmarks.fetch_parity --out results.json [--tasks FetchPush ...]
    python -m benchmarks.fetch_parity --host-only --config "{'substeps': 10}" --out host10.json
    python -m benchmarks.fetch_parity --host-only --host-patch "{'solver': 'cg', 'iterations': 32}" --out cg32.json
    python -m benchmarks.fetch_parity --host --sequential --tasks FetchSlide --out slide.json  # on a CPU
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

import envs
from envs.fetch import model as fm
from envs.fetch import scripted
from envs.fetch.env import FetchConfig
from envs.fetch.host import HostFetch
from benchmarks.timing import compiled, timed_calls

FIXTURES = Path(__file__).resolve().parents[1] / "tests" / "fixtures" / "fetch"
STEPS = 50
HOST_PATCHES = {  # --host-patch key -> the values it takes
    "cone": ("pyramidal", "elliptic"),
    "solver": ("newton", "cg"),
    "iterations": "a positive int (after --config's)",
    "tolerance": "a positive float",
    "finger_table_condim": (1, 3, 4, 6),
    "finger_object_condim": (1, 3, 4, 6),
}


def check_host_patch(patch, tasks=()) -> None:
    """ValueError unless ``patch`` is a valid ``--host-patch`` for every one of ``tasks``."""
    if not isinstance(patch, dict):
        raise ValueError(f"--host-patch: expected a dict literal, got {patch!r}")
    for key, value in patch.items():
        allowed = HOST_PATCHES.get(key)
        if allowed is None:
            raise ValueError(f"--host-patch: unknown key {key!r}; keys: {list(HOST_PATCHES)}")
        if isinstance(allowed, tuple):
            ok = value in allowed and type(value) is type(allowed[0])  # no True for 1, no 3.0 for 3
        elif key == "iterations":
            ok = type(value) is int and value >= 1
        else:  # tolerance
            ok = type(value) in (int, float) and value > 0
        if not ok:
            raise ValueError(f"--host-patch: {key} must be {'one of ' if isinstance(allowed, tuple) else ''}"
                             f"{allowed}, got {value!r}")
    if "finger_object_condim" in patch:
        for task in tasks:
            if task in fm.TASKS and not fm.TASKS[task].has_object:
                raise ValueError(f"--host-patch: finger_object_condim: {task} has no object")


def patch_host_model(m: mujoco.MjModel, patch: dict) -> None:
    """Apply a ``--host-patch`` to the C twin's compiled model in place; ValueError on a bad key
    or value.  ``finger_table_condim`` / ``finger_object_condim`` set the contact dimension of the
    explicit finger-table / finger-object pairs (MuJoCo's mix gives 4)."""
    check_host_patch(patch)
    for key, value in patch.items():
        if key == "cone":
            m.opt.cone = {"pyramidal": mujoco.mjtCone.mjCONE_PYRAMIDAL, "elliptic": mujoco.mjtCone.mjCONE_ELLIPTIC}[value]
        elif key == "solver":
            m.opt.solver = {"newton": mujoco.mjtSolver.mjSOL_NEWTON, "cg": mujoco.mjtSolver.mjSOL_CG}[value]
        elif key == "iterations":
            m.opt.iterations = value
        elif key == "tolerance":
            m.opt.tolerance = value
        else:
            other = fm.TABLE_BODY if key == "finger_table_condim" else fm.OBJECT_GEOM
            pairs = [i for i in range(m.npair) if _pair_names(m, i) in {(f, other) for f in fm.FINGER_GEOMS}]
            if not pairs:
                raise ValueError(f"--host-patch: {key}: this model has no finger-{other} pair")
            m.pair_dim[pairs] = value


def _pair_names(m: mujoco.MjModel, i: int) -> tuple:
    return tuple(mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) for g in (m.pair_geom1[i], m.pair_geom2[i]))


def episodes(task, f, n_scripted=None):
    """Starts, goals and controller id (0 random, 1 scripted, 2 strike) of every episode."""
    xy = [f["rand_object_xy"], f["scr_object_xy"][:n_scripted]]
    goal = [f["rand_goal"], f["scr_goal"][:n_scripted]]
    kind = [np.zeros(len(f["rand_goal"])), np.ones(len(f["scr_goal"][:n_scripted]))]
    if "strike_offsets" in f:
        g0 = f["init_gripper_xpos"]
        for off in f["strike_offsets"]:
            xy.append((g0[:2] + [off, 0.0])[None])
            goal.append((g0 + [0.6, 0.0, 0.0])[None])
            kind.append(np.full(1, 2))
    return np.concatenate(xy), np.concatenate(goal), np.concatenate(kind).astype(np.int32)


def run_mjx(env, task, xy, goal, kind, rand_actions, lock=None, sequential=False):
    """All episodes as one vmapped batch (``sequential``: one after another, ``lax.map``);
    ``run_s`` is its first call after the compile (no warm-up)."""
    ctrl = scripted.CONTROLLERS[task]
    n_rand = len(rand_actions)
    acts = np.zeros((len(kind), STEPS, 4), np.float32)
    acts[:n_rand] = rand_actions

    def episode(xy, goal, kind, acts):
        s0 = env.reset_to(xy, goal)

        def body(s, t):
            o = s.obs["observation"]
            a_scr = ctrl(jnp, o, goal, t)
            a_str = scripted.strike(jnp, o, goal, t)
            a = jnp.where(kind == 0, acts[t], jnp.where(kind == 1, a_scr, a_str))
            s = env.step(s, a.astype(jnp.float32))
            return s, s.obs["observation"]

        s, obs = jax.lax.scan(body, s0, jnp.arange(STEPS))
        obs = jnp.concatenate([s0.obs["observation"][None], obs])
        return obs, s.info["is_success"], s.info["physics_error"]

    args = [jnp.asarray(a) for a in (xy.astype(np.float32), goal.astype(np.float32), kind, acts)]
    # jaxlib's batched CPU Cholesky deadlocked on the Slide batch (envs/fetch/README.md); unbatched
    # episodes one after another avoid it.  Whole episodes are mapped, not each physics call as
    # fetch_common.sequential_physics does, so that each one (its controller too) computes exactly
    # what a lone unbatched episode does: Slide is chaotic enough that a vmapped controller's
    # rounding moves its scripted success by a point.
    batch = (lambda *a: jax.lax.map(lambda x: episode(*x), a)) if sequential else jax.vmap(episode)
    fn, compile_s = compiled(batch, *args)
    run_s, (obs, succ, err) = timed_calls(fn, args, 1, lock, warmup=0)
    return np.asarray(obs), np.asarray(succ), np.asarray(err), compile_s, run_s


def run_host(task, xy, goal, kind, rand_actions, config, patch=None):
    h = HostFetch(task, config.physics)
    patch_host_model(h.m, patch or {})
    ctrl = scripted.CONTROLLERS[task]
    out, succ = [], []
    for i in range(len(kind)):
        o = h.reset_to(xy[i], goal[i])
        obs = [o]
        for t in range(STEPS):
            if kind[i] == 0:
                a = rand_actions[i][t]
            elif kind[i] == 1:
                a = ctrl(np, o, h.goal, t)
            else:
                a = scripted.strike(np, o, h.goal, t)
            o = h.step(a)
            obs.append(o)
        out.append(np.array(obs))
        succ.append(float(np.linalg.norm(h.achieved_goal(o) - h.goal) < 0.05))
    return np.array(out), np.array(succ)


def compare(task, f, obs, succ, kind):
    has_object = obs.shape[-1] == 25
    ref = f["rand_obs"]
    n = len(ref)
    grip_err = np.abs(obs[:n, :, :3] - ref[:, :, :3]).max(axis=(1, 2))
    res = {"rand_grip_max_err_mm": np.round(grip_err * 1e3, 3).tolist(),
           "rand_grip_max_err_mm_worst": float(grip_err.max() * 1e3)}
    if has_object:
        pre, post, first = [], [], []
        for e in range(n):
            touch = f["rand_touch"][e]
            k = int(np.argmax(touch)) if touch.any() else STEPS + 1
            first.append(k)
            d = np.linalg.norm(obs[e, :, 3:6] - ref[e, :, 3:6], axis=-1)
            pre.append(float(d[:k].max() * 1e3) if k > 0 else 0.0)
            post.append(float(d[-1] * 1e3))
        res.update(rand_first_touch_step=first, rand_object_err_before_touch_mm=np.round(pre, 3).tolist(),
                   rand_object_err_final_mm=np.round(post, 2).tolist())
    scr = kind == 1
    ref_succ = f["scr_success"][: scr.sum()]
    res.update(scripted_episodes=int(scr.sum()), scripted_success=float(succ[scr].mean()),
               scripted_success_ref=float(ref_succ.mean()),
               scripted_same_outcome=float((succ[scr] == ref_succ).mean()))
    if (kind == 2).any():
        start = obs[kind == 2, 0, 3:5]
        end = obs[kind == 2, -1, 3:5]
        travel = np.linalg.norm(end - start, axis=-1)
        res.update(strike_travel=np.round(travel, 4).tolist(),
                   strike_travel_ref=np.round(f["strike_travel"], 4).tolist(),
                   strike_ratio=np.round(travel / np.maximum(f["strike_travel"], 1e-9), 3).tolist())
    return res


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tasks", nargs="*", default=["FetchReach", "FetchPush", "FetchSlide", "FetchPickAndPlace"])
    p.add_argument("--scripted", type=int, default=None, help="scripted episodes (default: all recorded)")
    p.add_argument("--host", action="store_true", help="also run the C-engine twin")
    p.add_argument("--host-only", action="store_true", help="run the C-engine twin alone (no MJX, no compile)")
    p.add_argument("--config", default="{}", help="env config overrides as a Python dict literal")
    p.add_argument("--host-patch", default="{}",
                   help=f"with --host-only: C-twin model changes as a dict literal, keys {list(HOST_PATCHES)}")
    p.add_argument("--out", default="fetch_parity.json")
    p.add_argument("--gpu-lock", default="", help="flock file serialising GPU runs of parallel processes")
    p.add_argument("--sequential", action="store_true",
                   help="MJX episodes one after another (lax.map), not vmapped: for a CPU, whose batched "
                        "Cholesky deadlocked on the Slide batch")
    args = p.parse_args()
    overrides = eval(args.config)  # noqa: S307 - a CLI literal
    host_patch = eval(args.host_patch)  # noqa: S307 - a CLI literal
    if host_patch and not args.host_only:
        p.error("--host-patch changes the C twin alone: use it with --host-only")
    try:
        check_host_patch(host_patch, args.tasks)
    except ValueError as err:
        p.error(str(err))
    results = {"device": str(jax.devices()[0].device_kind), "backend": jax.default_backend(),
               "jax": jax.__version__, "date": time.strftime("%Y-%m-%d"), "config": overrides,
               "host_patch": host_patch,
               "sequential": args.sequential,
               "reference": json.loads((FIXTURES / "reference.json").read_text()).get("mujoco"),
               "tasks": {}}
    for task in args.tasks:
        f = np.load(FIXTURES / f"{task}.npz")
        xy, goal, kind = episodes(task, f, args.scripted)
        if args.host_only:
            config = FetchConfig(**overrides)
            config.validate()
            start = time.perf_counter()
            hobs, hsucc = run_host(task, xy, goal, kind, f["rand_actions"], config, host_patch)
            r = {"host_c_engine": compare(task, f, hobs, hsucc, kind), "batch": int(len(kind)),
                 "host_s": round(time.perf_counter() - start, 2)}
            results["tasks"][task] = r
            print(task, json.dumps(r), flush=True)
            Path(args.out).write_text(json.dumps(results, indent=1))
            continue
        env = envs.make(task, **overrides)
        obs, succ, err, cs, rs = run_mjx(env, task, xy, goal, kind, f["rand_actions"], args.gpu_lock, args.sequential)
        r = {"mjx": compare(task, f, obs, succ, kind), "compile_s": round(cs, 1), "run_s": round(rs, 2),
             "batch": int(len(kind)), "physics_errors": int(err.sum())}
        if args.host:
            hobs, hsucc = run_host(task, xy, goal, kind, f["rand_actions"], env.config)
            r["host_c_engine"] = compare(task, f, hobs, hsucc, kind)
            r["mjx_vs_host_rand_grip_max_err_mm"] = float(
                np.abs(obs[: len(f["rand_obs"]), :, :3] - hobs[: len(f["rand_obs"]), :, :3]).max() * 1e3)
        results["tasks"][task] = r
        print(task, json.dumps(r), flush=True)
        Path(args.out).write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
