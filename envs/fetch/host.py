"""A NumPy + MuJoCo-C twin of the MJX Fetch env, on the same edited model.

It runs the env's step semantics (mocap from the gripper pose, finger servos,
substeps, blocked fingers, stale kinematics of PickAndPlace) with ``mujoco.mj_step``,
so the effect of each model edit can be measured against gymnasium-robotics on a
CPU without compiling anything, and MJX can be checked against MuJoCo's C engine
on one and the same model.  Used by tests and by the parity scripts; not fast.
"""

from __future__ import annotations

from typing import Optional

import mujoco
import numpy as np

from envs.fetch import model as fm


class HostFetch:
    """One episode at a time; ``reset_to``, ``step``, ``obs`` like the JAX env."""

    def __init__(self, task_name: str, options: fm.PhysicsOptions = fm.PhysicsOptions(),
                 fetch: Optional[fm.FetchModel] = None):
        self.fetch = fetch or fm.build(task_name, options)
        self.task = self.fetch.task
        self.m = self.fetch.mj_model
        self.d = mujoco.MjData(self.m)
        self.kin = mujoco.MjData(self.m)
        self.goal = np.zeros(3)
        self.substeps = options.substeps if fetch is None else fetch.options.substeps

    def reset_to(self, object_xy, goal) -> np.ndarray:
        m, d, ids = self.m, self.d, self.fetch.ids
        mujoco.mj_resetData(m, d)
        d.qpos[:] = self.fetch.init_qpos
        d.qvel[:] = self.fetch.init_qvel
        if self.task.has_object:
            d.qpos[ids["object_qpos"]:ids["object_qpos"] + 2] = object_xy
        mujoco.mj_forward(m, d)
        self.kin_qpos = d.qpos.copy()
        self.goal = np.asarray(goal, float).copy()
        return self.obs()

    def step(self, action) -> np.ndarray:
        m, d, ids, t = self.m, self.d, self.fetch.ids, self.task
        a = np.clip(np.nan_to_num(np.asarray(action, float)), -1, 1)
        k = self._kinematics(self.kin_qpos)
        g = ids["gripper_body"]
        d.mocap_pos[0] = k.xpos[g] + a[:3] * fm.POS_ACTION_SCALE
        d.mocap_quat[0] = k.xquat[g] + np.array(fm.GRIPPER_QUAT_DELTA)
        if m.nu:
            grip = 0.0 if t.block_gripper else a[3]
            d.ctrl[:] = d.qpos[ids["actuator_qpos"]] + grip
        mujoco.mj_step(m, d, nstep=self.substeps - 1)
        self.kin_qpos = d.qpos.copy()
        mujoco.mj_step(m, d)
        if t.block_gripper:
            d.qpos[ids["finger_qpos"]] = 0.0
            self.kin_qpos = d.qpos.copy()
        return self.obs()

    def snapshot(self) -> tuple:
        """Everything the next ``step`` reads (MuJoCo's integration state, the stale kinematics of
        PickAndPlace, the goal): ``restore`` of it continues the episode exactly."""
        state = np.empty(mujoco.mj_stateSize(self.m, mujoco.mjtState.mjSTATE_INTEGRATION))
        mujoco.mj_getState(self.m, self.d, state, mujoco.mjtState.mjSTATE_INTEGRATION)
        return state, self.kin_qpos.copy(), self.goal.copy()

    def restore(self, snapshot: tuple) -> np.ndarray:
        state, kin_qpos, goal = snapshot
        mujoco.mj_setState(self.m, self.d, state, mujoco.mjtState.mjSTATE_INTEGRATION)
        mujoco.mj_forward(self.m, self.d)
        self.kin_qpos, self.goal = kin_qpos.copy(), goal.copy()
        return self.obs()

    def _kinematics(self, qpos) -> mujoco.MjData:
        k = self.kin
        k.qpos[:] = qpos
        k.qvel[:] = self.d.qvel
        mujoco.mj_kinematics(self.m, k)
        mujoco.mj_comPos(self.m, k)
        return k

    def _site_vel(self, k, site):
        jp = np.zeros((3, self.m.nv))
        jr = np.zeros((3, self.m.nv))
        mujoco.mj_jacSite(self.m, k, jp, jr, site)
        return k.site_xpos[site].copy(), jp @ self.d.qvel, jr @ self.d.qvel

    def obs(self) -> np.ndarray:
        ids, dt = self.fetch.ids, fm.CONTROL_DT
        k = self._kinematics(self.kin_qpos)
        grip, gvp, _ = self._site_vel(k, ids["grip_site"])
        fingers = self.d.qpos[ids["finger_qpos"]]
        fvel = self.d.qvel[ids["finger_dof"]] * dt
        if not self.task.has_object:
            return np.concatenate([grip, fingers, gvp * dt, fvel])
        obj, ovp, ovr = self._site_vel(k, ids["object_site"])
        rot = mat2euler(k.site_xmat[ids["object_site"]].reshape(3, 3))
        return np.concatenate([grip, obj, obj - grip, fingers, rot, ovp * dt - gvp * dt, ovr * dt,
                               gvp * dt, fvel])

    def achieved_goal(self, obs: np.ndarray) -> np.ndarray:
        return obs[3:6] if self.task.has_object else obs[0:3]


def mat2euler(mat: np.ndarray) -> np.ndarray:
    """gymnasium-robotics' rotations.mat2euler for one matrix."""
    cy = np.sqrt(mat[2, 2] ** 2 + mat[1, 2] ** 2)
    if cy > np.finfo(np.float64).eps * 4.0:
        return np.array([-np.arctan2(mat[1, 2], mat[2, 2]), -np.arctan2(-mat[0, 2], cy),
                         -np.arctan2(mat[0, 1], mat[0, 0])])
    return np.array([0.0, -np.arctan2(-mat[0, 2], cy), -np.arctan2(-mat[1, 0], mat[1, 1])])
