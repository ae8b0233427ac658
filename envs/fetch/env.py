"""FetchReach / FetchPush / FetchSlide / FetchPickAndPlace on MJX, as goal environments.

Semantics follow gymnasium-robotics 1.4.2 (``Fetch*-v4``): an env step sets the mocap
to the gripper-link pose plus ``a[:3] * 0.05`` (quaternion: gripper quat + [1, 0, 1, 0],
normalised by MuJoCo), sets the finger servos of PickAndPlace to ``qpos + a[3]``, runs
20 physics steps of 2 ms, then forces the fingers shut where the gripper is blocked.
Observations are computed as gymnasium-robotics does, including its one quirk: without
the ``mj_forward`` of the blocked-gripper callback (PickAndPlace), positions and
Jacobians come from the kinematics of the last substep's *start* (``kin_qpos``).

``State.sim`` (:class:`FetchSim`) is the minimal physics state that resumes an episode
exactly: ``qpos``, ``qvel``, the solver warm start, ``kin_qpos`` (PickAndPlace) and the
goal; the MJX ``Data`` is rebuilt from it on every step (no contact arrays are stored).
"""

from __future__ import annotations

import dataclasses
import types
from typing import Dict, Mapping, Optional

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx
from mujoco.mjx._src import math as mjx_math
from mujoco.mjx._src import support as mjx_support

from envs.core import Box, EnvConfig, EnvSpec, GoalEnv, State
from envs.fetch import contacts as fc
from envs.fetch import kinematics as fk
from envs.fetch import model as fm
from envs.fetch import solver as fsolver


FINGER_CONDIMS = (0, 3, 4)  # FetchConfig.finger_condim: 0 = MuJoCo's mix (4)


@dataclasses.dataclass(frozen=True)
class FetchConfig(EnvConfig):
    """Options of every Fetch task (the defaults are the parity-checked setting).

    iterations / ls_iterations / substeps: MJX solver levers (see README for parity).
    finger_condim: contact dimension of the finger-table and finger-object pairs; 0 keeps
        MuJoCo's mix of the assets' values (4: with torsional friction), 3 drops the torsional
        friction for fewer constraint rows (a speed lever; parity in README).
    weld_bias: add MuJoCo C's ``Jdot @ qvel`` term to the mocap weld (see ``physics_step``);
        False runs plain ``mjx.step`` physics (its stages, with ``fast_kinematics``; the
        gripper then drifts 10-18 mm from gymnasium-robotics over 50 random steps;
        measured in envs/fetch/README.md).
    fast_kinematics: use the Fetch-specialised forward kinematics (``envs/fetch/kinematics.py``,
        the same outputs as ``mjx.kinematics`` to float32 rounding, faster) in the physics
        step, the action's mocap target and the observation; False runs MJX's generic
        ``mjx.kinematics`` (for checking), and ``mjx.fwd_position`` itself when
        ``exact_finger_table`` and ``exact_object_contacts`` are off too.
    exact_finger_table: rewrite the finger-table contacts after MJX's collision stage as
        MuJoCo C finds them (``envs/fetch/contacts.py``): MJX's box-box collider misplaces
        them, and the gripper then ends 4-5 mm from the C engine after one touch of the
        table; False keeps MJX's own (measured in envs/fetch/README.md).
    exact_object_contacts: rewrite the block's box-box contacts (fingers-block, table-block) of
        Push and PickAndPlace (Slide's puck is a mesh) the same way, with a box-box collider
        following MuJoCo C's rules (``envs/fetch/contacts.py``): MJX's drops the contacts
        within a pair's margin and repeats points to fill its slots; False keeps MJX's own.
    physics_limit: |qvel| above this (or any non-finite value) counts as exploded physics.
    solve_head: 0 runs MJX's constraint solve; k >= 1 runs it compacted under ``vmap``
        (``envs/fetch/solver.py``): up to k Newton iterations for the whole batch, then the envs
        MJX's stopping rule has not stopped continue (to ``iterations``) on a gathered sub-batch,
        ``solve_tail`` of the batch at a time.  Same results as MJX's solve (same iterations per
        env); a speed lever, since a vmapped batch otherwise pays its slowest env's iterations.
        Unbatched (and under the CPU's sequential batching) it is MJX's solve.
    solve_tail: the sub-batch of the compacted solve, as a share of the batch, in (0, 1].
    """

    iterations: int = fm.PhysicsOptions.iterations
    ls_iterations: int = fm.PhysicsOptions.ls_iterations
    substeps: int = fm.PhysicsOptions.substeps
    palm_contact: bool = fm.PhysicsOptions.palm_contact
    finger_condim: int = fm.PhysicsOptions.finger_condim
    weld_bias: bool = True
    fast_kinematics: bool = True
    exact_finger_table: bool = True
    exact_object_contacts: bool = True
    physics_limit: float = 1e3
    solve_head: int = 0
    solve_tail: float = 0.0625

    def validate(self) -> None:
        for name in ("iterations", "ls_iterations", "substeps"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"Fetch: {name} must be a positive int, got {v!r}")
        if self.substeps > 200:
            raise ValueError(f"Fetch: substeps must be <= 200, got {self.substeps!r}")
        if type(self.finger_condim) is not int or self.finger_condim not in FINGER_CONDIMS:
            raise ValueError(f"Fetch: finger_condim must be one of {FINGER_CONDIMS} (0 keeps MuJoCo's mix, "
                             f"which is 4), got {self.finger_condim!r}")
        for name in ("palm_contact", "weld_bias", "fast_kinematics", "exact_finger_table",
                     "exact_object_contacts"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"Fetch: {name} must be a bool, got {getattr(self, name)!r}")
        if type(self.solve_head) is not int or not (self.solve_head == 0 or 1 <= self.solve_head < self.iterations):
            raise ValueError(f"Fetch: solve_head must be 0 (MJX's solve) or an int in [1, iterations - 1 = "
                             f"{self.iterations - 1}], got {self.solve_head!r}")
        if not isinstance(self.solve_tail, (int, float)) or isinstance(self.solve_tail, bool) \
                or not 0.0 < self.solve_tail <= 1.0:
            raise ValueError(f"Fetch: solve_tail must be a number in (0, 1], got {self.solve_tail!r}")
        if not isinstance(self.physics_limit, (int, float)) or not self.physics_limit > 0:
            raise ValueError(f"Fetch: physics_limit must be a positive number, got {self.physics_limit!r}")

    @property
    def physics(self) -> fm.PhysicsOptions:
        return fm.PhysicsOptions(iterations=self.iterations, ls_iterations=self.ls_iterations,
                                 substeps=self.substeps, palm_contact=self.palm_contact,
                                 finger_condim=self.finger_condim)


# The fastest solver setting measured so far that keeps scripted parity on all four tasks (2-core
# CPU, full scale, 2026-12-24, envs/fetch/README.md "The fast physics"): 10 substeps of 4 ms and a
# 4-step line search.  2.6x the default's FetchPush env steps/s at 16,384 envs on one H100
# (benchmarks/README.md), for a gripper that tracks gymnasium-robotics to 4-5 mm instead of
# 1.3-1.5 mm.  Not the default: the default keeps gymnasium-robotics' 20 substeps of 2 ms.
# ``envs.make(task, **FAST_PHYSICS)``.
FAST_PHYSICS: Mapping[str, int] = types.MappingProxyType({"substeps": 10, "ls_iterations": 4})


@struct.dataclass
class FetchSim:
    """What resumes a Fetch episode exactly (float32)."""

    qpos: jax.Array                  # (nq,)
    qvel: jax.Array                  # (nv,)
    qacc_warmstart: jax.Array        # (nv,) solver warm start (reset to 0, as mj_resetData does)
    kin_qpos: Optional[jax.Array]    # (nq,) qpos the kinematics are from (PickAndPlace), else None
    goal: jax.Array                  # (3,)


def _mat2euler(mat: jax.Array) -> jax.Array:
    """gymnasium-robotics' ``rotations.mat2euler`` (same formula, written for JAX)."""
    eps4 = np.finfo(np.float64).eps * 4.0
    cy = jnp.sqrt(mat[2, 2] ** 2 + mat[1, 2] ** 2)
    ok = cy > eps4
    z = jnp.where(ok, -jnp.arctan2(mat[0, 1], mat[0, 0]), -jnp.arctan2(-mat[1, 0], mat[1, 1]))
    y = -jnp.arctan2(-mat[0, 2], cy)
    x = jnp.where(ok, -jnp.arctan2(mat[1, 2], mat[2, 2]), 0.0)
    return jnp.stack([x, y, z])


class FetchEnv(GoalEnv):
    """One Fetch task on MJX (subclasses fix the task name)."""

    Config = FetchConfig
    terminate_on_success = False
    stores_observations = True  # the observation is goal-free and costs forward kinematics
    task_name: str = ""

    def __init__(self, config: FetchConfig = FetchConfig()):
        config.validate()
        self.config = config
        self.fetch = fm.build(self.task_name, config.physics)
        task = self.fetch.task
        self.task = task
        m = self.fetch.mj_model
        self.mj_model = m
        self.mx = mjx.put_model(m)
        self._data0 = mjx.make_data(m)
        assert m.nsensor == 0  # physics_step skips mjx.forward's (empty) sensor stages
        fixes = []
        if config.exact_finger_table:
            fixes.append(fc.make_finger_table_contacts(m, fm.FINGER_GEOMS, fm.TABLE_BODY))
        obj = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, fm.OBJECT_GEOM)
        if config.exact_object_contacts and obj >= 0 and m.geom_type[obj] == mujoco.mjtGeom.mjGEOM_BOX:
            pairs = [(finger, fm.OBJECT_GEOM) for finger in fm.FINGER_GEOMS] + [(fm.TABLE_BODY, fm.OBJECT_GEOM)]
            fixes.append(fc.make_box_pair_contacts(m, pairs))

        def rewrite_contacts(d):  # after MJX's collision stage, each rewrite in turn
            for rewrite in fixes:
                d = rewrite(d)
            return d
        fix = self._contact_fix = rewrite_contacts if fixes else None
        if config.fast_kinematics:
            self._kinematics = fk.make_kinematics(m)
        else:
            self._kinematics = lambda d: mjx.kinematics(self.mx, d)
        if config.fast_kinematics or fix is not None:
            self._fwd_position = fk.make_fwd_position(self.mx, self._kinematics, fix)
        else:
            self._fwd_position = lambda d: mjx.fwd_position(self.mx, d)
        self._stale_kin = not task.block_gripper
        # the constraint solve of physics_step, (mjx.Model, mjx.Data) -> mjx.Data: MJX's, or compacted
        # under vmap (config.solve_head); benchmarks/fetch_solver_probe.py wraps it to record iterations.
        # Not reached by the all-off config, whose physics_step is plain mjx.step
        self._solve = (fsolver.make_compacted_solve(self.mx, config.solve_head, float(config.solve_tail))
                       if config.solve_head else mjx.solve)
        assert m.neq == 1 and m.eq_type[0] == mujoco.mjtEq.mjEQ_WELD
        assert int(m.eq_obj2id[0]) == self.fetch.ids["gripper_body"] and m.body_mocapid[m.eq_obj1id[0]] == 0
        self._weld_body1 = int(m.eq_obj1id[0])
        ids = self.fetch.ids
        self._finger_qpos = jnp.array(ids["finger_qpos"])
        self._finger_dof = jnp.array(ids["finger_dof"])
        self._act_qpos = jnp.array(ids["actuator_qpos"], dtype=jnp.int32)
        self._init_qpos = jnp.asarray(self.fetch.init_qpos, jnp.float32)
        self._init_qvel = jnp.asarray(self.fetch.init_qvel, jnp.float32)
        self._grip0 = jnp.asarray(self.fetch.initial_gripper_xpos, jnp.float32)
        self._spec = EnvSpec(
            name=task.name,
            observation_shape=(25 if task.has_object else 10,),
            goal_shape=(3,),
            action_space=Box(-1.0, 1.0, (4,), inert=task.inert_action_dims),
            episode_length=fm.EPISODE_LENGTH,
        )

    # ------------------------------------------------------------------ protocol
    @property
    def spec(self) -> EnvSpec:
        return self._spec

    @property
    def initial_gripper_xpos(self) -> np.ndarray:
        return np.asarray(self.fetch.initial_gripper_xpos)

    @property
    def height_offset(self) -> float:
        return self.fetch.height_offset

    def reset(self, key: jax.Array) -> State:
        k_obj, k_goal = jax.random.split(key)
        return self.reset_to(self._sample_object_xy(k_obj), self._sample_goal(k_goal))

    def reset_to(self, object_xy: jax.Array, goal: jax.Array) -> State:
        """The settled start with the object at ``object_xy`` (ignored for Reach) and ``goal``."""
        qpos = self._init_qpos
        if self.task.has_object:
            adr = self.fetch.ids["object_qpos"]
            qpos = qpos.at[adr:adr + 2].set(jnp.asarray(object_xy, jnp.float32))
        sim = self._initial_sim(qpos, jnp.asarray(goal, jnp.float32))
        zero = jnp.zeros((), jnp.float32)
        return self._finish(sim, zero, zero)

    def _initial_sim(self, qpos: jax.Array, goal: jax.Array) -> FetchSim:
        return FetchSim(qpos=qpos, qvel=self._init_qvel,
                        qacc_warmstart=jnp.zeros_like(self._init_qvel),
                        kin_qpos=qpos if self._stale_kin else None, goal=goal)

    def achieved_goal(self, state: State) -> jax.Array:
        return state.obs["achieved_goal"]

    def desired_goal(self, state: State) -> jax.Array:
        return state.sim.goal

    def compute_reward(self, achieved_goal: jax.Array, desired_goal: jax.Array) -> jax.Array:
        # gymnasium-robotics' -(d > threshold) for every finite d; a NaN distance (a NaN goal)
        # is a failure, -1, as is_success says, not the success reward 0
        d = jnp.linalg.norm(achieved_goal - desired_goal, axis=-1)
        return -jnp.logical_not(d <= fm.DISTANCE_THRESHOLD).astype(jnp.float32)

    def is_success(self, achieved_goal: jax.Array, desired_goal: jax.Array) -> jax.Array:
        d = jnp.linalg.norm(achieved_goal - desired_goal, axis=-1)
        return (d < fm.DISTANCE_THRESHOLD).astype(jnp.float32)

    def step(self, state: State, action: jax.Array) -> State:
        """GoalEnv.step plus an exploded-physics guard.

        If the new physics state is non-finite or ``|qvel| > physics_limit``, the sim is
        replaced by the settled start (object at its setup position, same goal),
        ``info["physics_error"] = 1`` and the episode ends as a truncation, so
        ``auto_reset_step`` starts a fresh one; no NaN ever leaves ``step``.
        """
        action, invalid = self._checked_action(action)
        new = self._transition(state.sim, action)
        bad = self.physics_error(new) | self.physics_error(state.sim)
        goal = jnp.where(jnp.isfinite(state.sim.goal), state.sim.goal, 0.0)
        clean = self._initial_sim(self._init_qpos, goal)
        sim = jax.tree.map(lambda n, o: jnp.where(bad, o, n), new, clean)
        out = self._finish(sim, state.info["steps"] + 1.0, invalid)
        return self._flag_error(out, bad.astype(jnp.float32))

    def with_goal(self, state: State, goal: jax.Array) -> State:
        out = super().with_goal(state, goal)
        return self._flag_error(out, state.info["physics_error"])

    def _finish(self, sim, steps, invalid, extra_info=None) -> State:
        extra = {"physics_error": jnp.zeros((), jnp.float32)}
        extra.update(extra_info or {})
        return super()._finish(sim, steps, invalid, extra)

    def _flag_error(self, state: State, err: jax.Array) -> State:
        info = dict(state.info)
        info["physics_error"] = err
        info["truncation"] = jnp.maximum(info["truncation"], err)
        return state.replace(done=jnp.maximum(state.done, err), info=info)

    def physics_error(self, sim: FetchSim) -> jax.Array:
        """True where ``sim`` holds a non-finite value or a velocity above ``physics_limit``."""
        finite = jnp.all(jnp.isfinite(sim.qpos)) & jnp.all(jnp.isfinite(sim.qvel))
        finite &= jnp.all(jnp.isfinite(sim.qacc_warmstart))
        fast = jnp.any(jnp.abs(sim.qvel) > self.config.physics_limit)
        return ~finite | fast

    # ------------------------------------------------------------------ dynamics
    def _data(self, qpos, qvel, warm=None) -> mjx.Data:
        d = self._data0.replace(qpos=qpos, qvel=qvel)
        if warm is not None:
            d = d.replace(qacc_warmstart=warm)
        return d

    def _transition(self, sim: FetchSim, action: jax.Array) -> FetchSim:
        # full-precision matmuls: TF32 on GPUs would perturb the constraint solver
        with jax.default_matmul_precision("highest"):
            return self._transition_impl(sim, action)

    def _transition_impl(self, sim: FetchSim, action: jax.Array) -> FetchSim:
        kin = sim.kin_qpos if self._stale_kin else sim.qpos
        dk = self._kinematics(self._data(kin, sim.qvel))
        g = self.fetch.ids["gripper_body"]
        mocap_pos = dk.xpos[g] + action[:3] * fm.POS_ACTION_SCALE
        mocap_quat = dk.xquat[g] + jnp.array(fm.GRIPPER_QUAT_DELTA, jnp.float32)
        d = self._data(sim.qpos, sim.qvel, sim.qacc_warmstart).replace(
            mocap_pos=mocap_pos[None], mocap_quat=mocap_quat[None])
        if self.mj_model.nu:
            gripper = jnp.zeros(()) if self.task.block_gripper else action[3]
            d = d.replace(ctrl=sim.qpos[self._act_qpos] + gripper)
        n = self.config.substeps
        step = lambda _, dd: self.physics_step(dd)
        if self._stale_kin:
            d = jax.lax.fori_loop(0, n - 1, step, d)
            kin_qpos = d.qpos
            d = self.physics_step(d)
        else:
            d = jax.lax.fori_loop(0, n, step, d)
            kin_qpos = None
        qpos = d.qpos
        if self.task.block_gripper:
            qpos = qpos.at[self._finger_qpos].set(0.0)
        return FetchSim(qpos=qpos, qvel=d.qvel, qacc_warmstart=d.qacc_warmstart,
                        kin_qpos=kin_qpos, goal=sim.goal)

    def physics_step(self, d: mjx.Data) -> mjx.Data:
        """``mjx.step`` (Euler) with MuJoCo C's weld reference acceleration.

        MuJoCo's C engine adds the Jacobian-derivative bias ``Jdot @ qvel`` to the
        reference acceleration of the mocap weld; MJX 3.17 does not.  Without it the
        gripper lags the C engine by ~0.2 mm per env step (10 mm after 50 random steps
        of FetchReach).  The same stages as ``mjx.forward`` run here, in order, with
        the weld rows' ``efc_aref`` corrected between velocity and acceleration stages
        (the model has no sensors), and ``fwd_position`` is the Fetch-specialised one
        when ``config.fast_kinematics`` (see ``envs/fetch/kinematics.py``).
        """
        m = self.mx
        if not (self.config.weld_bias or self.config.fast_kinematics or self._contact_fix is not None
                or self.config.solve_head):
            return mjx.step(m, d)
        d = self._fwd_position(d)
        d = mjx.fwd_velocity(m, d)
        if self.config.weld_bias:
            d = self._weld_bias(d)
        d = mjx.fwd_actuation(m, d)
        d = mjx.fwd_acceleration(m, d)
        d = self._solve(m, d)
        return mjx.euler(m, d)

    def _weld_bias(self, d: mjx.Data) -> mjx.Data:
        g, b1 = self.fetch.ids["gripper_body"], self._weld_body1
        jdp, jdr = mjx_support.jac_dot(self.mx, d, d.xpos[g], g)
        acc_p = jdp.T @ d.qvel
        acc_r = jdr.T @ d.qvel
        q1 = mjx_math.quat_inv(d.xquat[g])
        rot = 0.5 * mjx_math.quat_mul(mjx_math.quat_mul_axis(q1, acc_r), d.xquat[b1])[1:]
        aref = d._impl.efc_aref.at[0:6].add(jnp.concatenate([acc_p, rot]))  # weld rows come first
        return d.tree_replace({"_impl.efc_aref": aref})

    def _set_goal(self, sim: FetchSim, goal: jax.Array) -> FetchSim:
        return sim.replace(goal=goal)

    def _observation(self, sim: FetchSim) -> Dict[str, jax.Array]:
        with jax.default_matmul_precision("highest"):
            return self._observation_impl(sim)

    def _observation_impl(self, sim: FetchSim) -> Dict[str, jax.Array]:
        m, ids = self.mx, self.fetch.ids
        kin = sim.kin_qpos if self._stale_kin else sim.qpos
        d = mjx.com_pos(m, self._kinematics(self._data(kin, sim.qvel)))
        dt = fm.CONTROL_DT

        def site_vel(site):
            pos = d.site_xpos[site]
            jacp, jacr = mjx.jac(m, d, pos, m.site_bodyid[site])
            return pos, jacp.T @ sim.qvel, jacr.T @ sim.qvel

        grip_pos, grip_velp, _ = site_vel(ids["grip_site"])
        grip_velp = grip_velp * dt
        gripper_state = sim.qpos[self._finger_qpos]
        gripper_vel = sim.qvel[self._finger_dof] * dt
        if self.task.has_object:
            obj_pos, obj_velp, obj_velr = site_vel(ids["object_site"])
            obj_rot = _mat2euler(d.site_xmat[ids["object_site"]])
            parts = [grip_pos, obj_pos, obj_pos - grip_pos, gripper_state, obj_rot,
                     obj_velp * dt - grip_velp, obj_velr * dt, grip_velp, gripper_vel]
            achieved = obj_pos
        else:
            parts = [grip_pos, gripper_state, grip_velp, gripper_vel]
            achieved = grip_pos
        obs = jnp.concatenate(parts).astype(jnp.float32)
        return {"observation": obs, "achieved_goal": achieved.astype(jnp.float32),
                "desired_goal": sim.goal.astype(jnp.float32)}

    # ------------------------------------------------------------------ sampling
    def _sample_object_xy(self, key: jax.Array) -> jax.Array:
        """Rejection sampling as gymnasium-robotics: resample while closer than 0.1 to the gripper."""
        if not self.task.has_object:
            return jnp.zeros(2, jnp.float32)
        g = self._grip0[:2]
        r = self.task.obj_range

        def cond(c):
            return jnp.linalg.norm(c[1] - g) < fm.MIN_OBJECT_GRIPPER_DIST

        def body(c):
            k, _ = c
            k, sub = jax.random.split(k)
            return k, g + jax.random.uniform(sub, (2,), jnp.float32, -r, r)

        _, xy = jax.lax.while_loop(cond, body, (key, g))
        return xy

    def _sample_goal(self, key: jax.Array) -> jax.Array:
        t = self.task
        k1, k2, k3 = jax.random.split(key, 3)
        goal = self._grip0 + jax.random.uniform(k1, (3,), jnp.float32, -t.target_range, t.target_range)
        if t.has_object:
            goal = goal + jnp.asarray(t.target_offset, jnp.float32)
            goal = goal.at[2].set(self.fetch.height_offset)
            if t.target_in_the_air:
                lift = jax.random.uniform(k3, (), jnp.float32, 0.0, 0.45)
                goal = goal.at[2].add(jnp.where(jax.random.uniform(k2) < 0.5, lift, 0.0))
        return goal

    # ------------------------------------------------------------------ helpers
    def render(self, states: State, **kwargs) -> np.ndarray:
        """Frames (B, H, W, 3) uint8 of a batch of states; see :func:`envs.fetch.render.render_states`."""
        from envs.fetch.render import render_states

        return render_states(self, states, **kwargs)


class FetchReach(FetchEnv):
    task_name = "FetchReach"


class FetchPush(FetchEnv):
    task_name = "FetchPush"


class FetchSlide(FetchEnv):
    task_name = "FetchSlide"


class FetchPickAndPlace(FetchEnv):
    task_name = "FetchPickAndPlace"
