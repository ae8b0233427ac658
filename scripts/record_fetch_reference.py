"""Record gymnasium-robotics 1.4.2 reference data for the MJX Fetch parity tests.

Runs in its OWN virtual environment (gymnasium-robotics 1.4.2 needs mujoco <= 3.8):

    python3 -m venv /tmp/venv_ref
    /tmp/venv_ref/bin/pip install gymnasium-robotics==1.4.2 mujoco==3.8.0
    /tmp/venv_ref/bin/python scripts/record_fetch_reference.py --out tests/fixtures/fetch

It imports nothing from this repository except ``envs/fetch/scripted.py``, loaded by
file path (it needs only numpy).  Per task it writes ``<Task>.npz`` with

* ``init_gripper_xpos``, ``height_offset``, ``init_qpos``, ``init_qvel``: the settled start;
* ``rand_*``: episodes of uniform random actions from reference resets (start object xy,
  goal, actions, observations, and per step whether a finger touches the object);
* ``scr_*``: scripted-controller episodes (start, goal, final success, final achieved goal);
* Slide only, ``strike_*``: the fixed strike of ``scripted.strike`` and the puck travel;

and ``reference.json`` with versions, speeds (one core) and a contact survey: every geom
pair that ever touched during all recorded episodes (the basis of the MJX contact pairs).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import platform
import time
from pathlib import Path

import gymnasium as gym
import gymnasium_robotics
import mujoco
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("fetch_scripted", ROOT / "envs" / "fetch" / "scripted.py")
scripted = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(scripted)

TASKS = ["FetchReach", "FetchPush", "FetchSlide", "FetchPickAndPlace"]
STEPS = 50
STRIKE_OFFSETS = (0.06, 0.08, 0.1)  # puck this far in +x of the grip site


def make(task):
    gym.register_envs(gymnasium_robotics)
    return gym.make(f"{task}-v4").unwrapped


def reset_to(env, seed, object_xy=None, goal=None):
    """Reference reset, then the object xy and goal overridden (what our ``reset_to`` does)."""
    obs, _ = env.reset(seed=int(seed))
    if object_xy is not None and env.has_object:
        q = env._utils.get_joint_qpos(env.model, env.data, "object0:joint")
        q[:2] = object_xy
        env._utils.set_joint_qpos(env.model, env.data, "object0:joint", q)
        mujoco.mj_forward(env.model, env.data)
    if goal is not None:
        env.goal = np.array(goal, dtype=np.float64)
    return env._get_obs()


def object_xy(env):
    if not env.has_object:
        return np.zeros(2)
    return env._utils.get_joint_qpos(env.model, env.data, "object0:joint")[:2].copy()


class ContactSurvey:
    """Per task, the number of env steps at whose end each geom pair was in contact."""

    def __init__(self):
        self.pairs = {}
        self.steps = {}

    def add(self, task, m, d):
        s = self.pairs.setdefault(task, {})
        self.steps[task] = self.steps.get(task, 0) + 1
        seen = set()
        for c in d.contact[: d.ncon]:
            names = []
            for g in (c.geom1, c.geom2):
                n = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g)
                names.append(n or f"<{mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, m.geom_bodyid[g])}>")
            seen.add("|".join(sorted(names)))
        for k in seen:
            s[k] = s.get(k, 0) + 1


def finger_object_contact(env):
    m, d = env.model, env.data
    if not env.has_object:
        return False
    obj = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "object0")
    for c in d.contact[: d.ncon]:
        if obj in (c.geom1, c.geom2) and c.dist < 0.002:
            other = c.geom2 if c.geom1 == obj else c.geom1
            name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, other) or ""
            if name.startswith("robot0:"):
                return True
    return False


def rollout(env, policy, survey, task):
    """One 50-step episode from the env's current state; returns obs (51, D), contact flags."""
    obs = env._get_obs()
    out, touch = [obs["observation"].copy()], [finger_object_contact(env)]
    info = {"is_success": 0.0}
    for t in range(STEPS):
        a = policy(obs, t)
        obs, _, _, _, info = env.step(a)
        out.append(obs["observation"].copy())
        touch.append(finger_object_contact(env))
        survey.add(task, env.model, env.data)
    return np.array(out), np.array(touch), float(info["is_success"]), obs["achieved_goal"].copy()


def record_task(task, n_rand, n_scripted, seed, survey):
    env = make(task)
    rng = np.random.default_rng(seed)
    data = {
        "init_gripper_xpos": env.initial_gripper_xpos.copy(),
        "height_offset": np.float64(getattr(env, "height_offset", 0.0)),
        "init_qpos": env.initial_qpos.copy(),
        "init_qvel": env.initial_qvel.copy(),
    }
    # random-action episodes
    xs, gs, acts, obss, touches = [], [], [], [], []
    for e in range(n_rand):
        reset_to(env, seed * 1000 + e)
        xs.append(object_xy(env))
        gs.append(env.goal.copy())
        a = rng.uniform(-1, 1, (STEPS, 4))
        obs, touch, _, _ = rollout(env, lambda o, t, a=a: a[t], survey, task)
        acts.append(a)
        obss.append(obs)
        touches.append(touch)
    data.update(rand_object_xy=np.array(xs), rand_goal=np.array(gs), rand_actions=np.array(acts),
                rand_obs=np.array(obss, dtype=np.float32), rand_touch=np.array(touches))
    # scripted episodes
    ctrl = scripted.CONTROLLERS[task]
    xs, gs, succ, ach = [], [], [], []
    t0 = time.time()
    for e in range(n_scripted):
        reset_to(env, seed * 1000 + 500 + e)
        xs.append(object_xy(env))
        gs.append(env.goal.copy())
        pol = lambda o, t: ctrl(np, o["observation"], o["desired_goal"], t)
        _, _, s, ag = rollout(env, pol, survey, task)
        succ.append(s)
        ach.append(ag)
    dt = time.time() - t0
    data.update(scr_object_xy=np.array(xs), scr_goal=np.array(gs), scr_success=np.array(succ),
                scr_achieved=np.array(ach))
    speed = n_scripted * STEPS / dt if n_scripted else 0.0
    if task == "FetchSlide":
        # fixed strike: puck 0.1 m in front (+x) of the gripper, strike along +x
        travel = []
        grip0 = env.initial_gripper_xpos
        for off in STRIKE_OFFSETS:
            xy = grip0[:2] + np.array([off, 0.0])
            goal = grip0 + np.array([0.6, 0.0, 0.0])
            reset_to(env, 7, xy, goal)
            start = env._get_obs()["achieved_goal"].copy()
            pol = lambda o, t: scripted.strike(np, o["observation"], o["desired_goal"], t)
            _, _, _, end = rollout(env, pol, survey, task)
            travel.append(np.linalg.norm(end[:2] - start[:2]))
        data.update(strike_offsets=np.array(STRIKE_OFFSETS), strike_travel=np.array(travel))
    return data, speed


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default=str(ROOT / "tests" / "fixtures" / "fetch"))
    p.add_argument("--rand", type=int, default=8, help="random-action episodes per task")
    p.add_argument("--scripted", type=int, default=200, help="scripted episodes per task")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--tasks", nargs="*", default=TASKS)
    args = p.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    survey = ContactSurvey()
    meta = {"gymnasium_robotics": gymnasium_robotics.__version__, "mujoco": mujoco.__version__,
            "gymnasium": gym.__version__, "python": platform.python_version(),
            "machine": platform.processor() or platform.machine(), "date": time.strftime("%Y-%m-%d"),
            "seed": args.seed, "steps_per_s_one_core_scripted": {}, "scripted_success": {}}
    for task in args.tasks:
        data, speed = record_task(task, args.rand, args.scripted, args.seed, survey)
        np.savez_compressed(out / f"{task}.npz", **data)
        meta["steps_per_s_one_core_scripted"][task] = round(speed, 1)
        meta["scripted_success"][task] = float(np.mean(data["scr_success"]))
        print(task, "scripted success", meta["scripted_success"][task], "speed", round(speed), flush=True)
    meta["contact_pairs_steps"] = {t: dict(sorted(v.items())) for t, v in survey.pairs.items()}
    meta["contact_survey_steps"] = survey.steps
    (out / "reference.json").write_text(json.dumps(meta, indent=1, sort_keys=True))


if __name__ == "__main__":
    main()
