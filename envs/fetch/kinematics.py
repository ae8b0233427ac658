"""Forward kinematics specialised to one (Fetch) model: ``mjx.kinematics`` unrolled.

Why: MJX's generic ``mjx.kinematics`` scans the body tree level by level, with a branch
per joint type and gathers/scatters of every per-body array at every level; on the CPU it
is 8.5 of the 12.5 ms of an unbatched Fetch substep (HLO of ~21,900 instructions).  The
Fetch models have a fixed, small tree (32-33 bodies, 7 arm hinges, 2 finger slides, the
object's free joint, one mocap body) and most bodies never move relative to their parent
(the frozen base / torso / head, cameras, the gripper link), so almost all of it is
constant.

What: :func:`make_kinematics` reads the static structure of a host ``mujoco.MjModel``
(body tree, joint types / axes / anchors, ``body_pos`` / ``body_quat``, inertial, geom and
site local frames) and returns ``kinematics(d) -> d``, a pure JAX function that writes
the same fields as ``mjx.kinematics(m, d)``: ``qpos`` (free-joint quaternions
normalised), ``xanchor``, ``xaxis``, ``xpos``, ``xquat``, ``xmat``, ``xipos``, ``ximat``,
``geom_xpos``, ``geom_xmat``, ``site_xpos``, ``site_xmat`` (mocap bodies take
``mocap_pos`` / normalised ``mocap_quat``).  On the host (float64 NumPy):

* bodies whose pose does not depend on ``qpos`` (jointless chains from the world) are
  constants;
* every other body is a *moving frame* (it has joints, or is a mocap body) or is fixed
  to its nearest moving ancestor by one folded constant transform (chains of jointless
  bodies are composed once, also in front of a jointed body).

At trace time a Python loop over the moving frames, in tree order, composes the chain
(no ``lax.scan``, no per-type branches at run time, zero offsets / identity rotations
skipped); inertial, geom and site frames are then one batched gather + matmul each, as
in MJX.  Results equal MJX's to float32 rounding (~1e-7; constants are folded in
float64, and rotations of offsets use matrices rather than quaternions).
:func:`make_fwd_position` is ``mjx.fwd_position`` with this kinematics in place of
``smooth.kinematics``.
Models with ball joints or bodies attached to a mocap body raise ValueError (Fetch has neither;
``FetchConfig(fast_kinematics=False)`` runs MJX's generic path).
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Dict, List, Optional, Tuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx
from mujoco.mjx._src import collision_driver, constraint, smooth
from mujoco.mjx._src import math as mjx_math

_IDENTITY_QUAT = np.array([1.0, 0.0, 0.0, 0.0])


# --------------------------------------------------------------------------- host (NumPy)
def _np_quat_mul(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    out = np.zeros(4)
    mujoco.mju_mulQuat(out, np.asarray(u, float), np.asarray(v, float))
    return out


def _np_quat_to_mat(q: np.ndarray) -> np.ndarray:
    out = np.zeros(9)
    mujoco.mju_quat2Mat(out, np.asarray(q, float))
    return out.reshape(3, 3)


def _np_compose(pos_a, quat_a, pos_b, quat_b) -> Tuple[np.ndarray, np.ndarray]:
    """Frame b (given in frame a) in a's parent frame."""
    return pos_a + _np_quat_to_mat(quat_a) @ pos_b, _np_quat_mul(quat_a, quat_b)


def _is_identity(q: np.ndarray) -> bool:
    return bool(np.array_equal(np.asarray(q, float), _IDENTITY_QUAT))


# --------------------------------------------------------------------------- JAX helpers
def _quat_mul(u: jax.Array, v) -> jax.Array:
    """``u * v``; ``v`` may be a NumPy constant (identity skipped)."""
    if isinstance(v, np.ndarray) and _is_identity(v):
        return u
    return mjx_math.quat_mul(u, jnp.asarray(v, u.dtype))


def _transform(pos: Optional[jax.Array], mat: jax.Array, local: np.ndarray) -> jax.Array:
    """``pos + mat @ local`` for a constant ``local`` (zero terms skipped; pos None: 0)."""
    for k in range(3):
        if local[k] != 0.0:
            term = mat[:, k] * float(local[k])
            pos = term if pos is None else pos + term
    return jnp.zeros(3, mat.dtype) if pos is None else pos


# --------------------------------------------------------------------------- builder
@dataclasses.dataclass(frozen=True)
class _Moving:
    """One moving frame: a body with joints, or a mocap body."""

    body: int                  # body id
    base: Optional[int]        # moving frame the pre-joint frame hangs on (None: the world)
    pos: np.ndarray            # pre-joint frame in `base` (folded constant transforms)
    quat: np.ndarray
    joints: List[Tuple[int, int, int, np.ndarray, np.ndarray, float]]  # id, type, qpos adr, pos, axis, qpos0
    mocap: int                 # mocap id, or -1


def make_kinematics(m: mujoco.MjModel) -> Callable[[mjx.Data], mjx.Data]:
    """``kinematics(d) -> d`` equal to ``mjx.kinematics(mjx.put_model(m), d)`` (see module doc).

    Raises ValueError for a model structure it does not handle (ball joints, bodies below a
    mocap body), at build time, never a silent wrong result.
    """
    nbody = m.nbody
    # each body: ("const", pos, quat) in the world, or ("rel", moving body id, pos, quat)
    # relative to its nearest moving ancestor-or-self (a moving body: itself, identity)
    frames: List[tuple] = [("const", np.zeros(3), _IDENTITY_QUAT.copy())]
    moving: List[_Moving] = []
    for b in range(1, nbody):
        p = int(m.body_parentid[b])
        local_pos, local_quat = m.body_pos[b].astype(float), m.body_quat[b].astype(float)
        if frames[p][0] == "const":
            base, pos, quat = None, *_np_compose(frames[p][1], frames[p][2], local_pos, local_quat)
        else:
            base, pos, quat = frames[p][1], *_np_compose(frames[p][2], frames[p][3], local_pos, local_quat)
        mocap = int(m.body_mocapid[b])
        jnt = range(m.body_jntadr[b], m.body_jntadr[b] + m.body_jntnum[b])
        if mocap < 0 and not len(jnt):
            frames.append(("const", pos, quat) if base is None else ("rel", base, pos, quat))
            continue
        joints = []
        for j in jnt:
            t = int(m.jnt_type[j])
            if t == mujoco.mjtJoint.mjJNT_BALL:
                raise ValueError(f"make_kinematics: joint {j} is a ball joint; this kinematics handles hinge, "
                                 "slide and free joints only (use mjx.kinematics)")
            adr = int(m.jnt_qposadr[j])
            joints.append((j, t, adr, m.jnt_pos[j].astype(float), m.jnt_axis[j].astype(float),
                           float(m.qpos0[adr])))
        moving.append(_Moving(b, base, pos, quat, joints, mocap))
        frames.append(("rel", b, np.zeros(3), _IDENTITY_QUAT.copy()))
    if np.any(m.body_mocapid[m.body_parentid[1:]] >= 0):
        raise ValueError("make_kinematics: a body is attached to a mocap body; this kinematics needs mocap "
                         "bodies to be leaves (use mjx.kinematics)")

    const_xpos = [f[1] if f[0] == "const" else None for f in frames]
    const_xquat = [f[2] if f[0] == "const" else None for f in frames]
    rel = [(b, f[1], f[2], f[3]) for b, f in enumerate(frames) if f[0] == "rel" and f[1] != b]
    # local frames (inertial, geoms, sites): body id, offset, rotation matrix
    tables = {name: (np.asarray(bid, int), pos.astype(np.float32),
                     np.stack([_np_quat_to_mat(q) for q in quat]).astype(np.float32)
                     if len(bid) else np.zeros((0, 3, 3), np.float32))
              for name, bid, pos, quat in (("body", np.arange(nbody), m.body_ipos, m.body_iquat),
                                           ("geom", m.geom_bodyid, m.geom_pos, m.geom_quat),
                                           ("site", m.site_bodyid, m.site_pos, m.site_quat))}
    njnt, ngeom, nsite = m.njnt, m.ngeom, m.nsite

    def local_to_global(name, xpos, xmat):
        body, pos, mat = tables[name]
        bmat = xmat[body]
        return xpos[body] + jnp.einsum("nij,nj->ni", bmat, pos), jnp.einsum("nij,njk->nik", bmat, mat)

    def kinematics(d: mjx.Data) -> mjx.Data:
        dt = d.qpos.dtype
        qpos = d.qpos
        pose: Dict[int, Tuple[jax.Array, jax.Array, jax.Array]] = {}   # body -> pos, quat, mat
        anchors: Dict[int, jax.Array] = {}
        axes: Dict[int, jax.Array] = {}
        for mv in moving:
            if mv.mocap >= 0:
                pos = d.mocap_pos[mv.mocap]
                quat = mjx_math.normalize(d.mocap_quat[mv.mocap])
                pose[mv.body] = (pos, quat, mjx_math.quat_to_mat(quat))
                continue
            if mv.base is None:
                pos, quat = jnp.asarray(mv.pos, dt), jnp.asarray(mv.quat, dt)
            else:
                bpos, bquat, bmat = pose[mv.base]
                pos, quat = _transform(bpos, bmat, mv.pos), _quat_mul(bquat, mv.quat)
            mat = None                           # quat_to_mat(quat), computed when needed
            for j, t, adr, jpos, jaxis, q0 in mv.joints:
                if t == mujoco.mjtJoint.mjJNT_FREE:
                    quat = mjx_math.normalize(qpos[adr + 3:adr + 7])
                    anchors[j], axes[j] = qpos[adr:adr + 3], jnp.array([0.0, 0.0, 1.0], dt)
                    pos, mat = qpos[adr:adr + 3], None
                    qpos = qpos.at[adr + 3:adr + 7].set(quat)
                elif t == mujoco.mjtJoint.mjJNT_HINGE:
                    new_quat = mjx_math.quat_mul(
                        quat, mjx_math.axis_angle_to_quat(jnp.asarray(jaxis, dt), qpos[adr] - q0))
                    mat = mjx_math.quat_to_mat(new_quat)
                    if np.any(jpos):             # off-centre rotation about the anchor
                        anchor = pos + mjx_math.rotate(jnp.asarray(jpos, dt), quat)
                        pos = anchor - mjx_math.rotate(jnp.asarray(jpos, dt), new_quat)
                    else:
                        anchor = pos
                    # the axis is fixed by its own rotation: before == after the joint
                    anchors[j], axes[j], quat = anchor, _transform(None, mat, jaxis), new_quat
                else:                            # slide: no rotation
                    mat = mjx_math.quat_to_mat(quat) if mat is None else mat
                    anchors[j], axes[j] = _transform(pos, mat, jpos), _transform(None, mat, jaxis)
                    pos = pos + axes[j] * (qpos[adr] - q0)
            pose[mv.body] = (pos, quat, mjx_math.quat_to_mat(quat) if mat is None else mat)
        for b, base, p, q in rel:               # bodies fixed to a moving frame
            bpos, bquat, bmat = pose[base]
            quat = _quat_mul(bquat, q)
            pose[b] = (_transform(bpos, bmat, p), quat,
                       bmat if _is_identity(q) else mjx_math.quat_to_mat(quat))

        def rows(i, const):                      # (nbody, ...) from constants and traced rows
            return jnp.stack([pose[b][i] if b in pose else jnp.asarray(const[b], dt)
                              for b in range(nbody)])

        xpos, xquat = rows(0, const_xpos), rows(1, const_xquat)
        xmat = rows(2, [None if q is None else _np_quat_to_mat(q) for q in const_xquat])
        xanchor = jnp.stack([anchors[j] for j in range(njnt)]) if njnt else jnp.zeros((0, 3), dt)
        xaxis = jnp.stack([axes[j] for j in range(njnt)]) if njnt else jnp.zeros((0, 3), dt)
        xipos, ximat = local_to_global("body", xpos, xmat)
        d = d.replace(qpos=qpos, xanchor=xanchor, xaxis=xaxis, xpos=xpos, xquat=xquat,
                      xmat=xmat, xipos=xipos, ximat=ximat)
        if ngeom:
            geom_xpos, geom_xmat = local_to_global("geom", xpos, xmat)
            d = d.replace(geom_xpos=geom_xpos, geom_xmat=geom_xmat)
        if nsite:
            site_xpos, site_xmat = local_to_global("site", xpos, xmat)
            d = d.replace(site_xpos=site_xpos, site_xmat=site_xmat)
        return d

    return kinematics


def make_fwd_position(mx: mjx.Model, kinematics: Callable[[mjx.Data], mjx.Data],
                      after_collision: Optional[Callable[[mjx.Data], mjx.Data]] = None
                      ) -> Callable[[mjx.Data], mjx.Data]:
    """``mjx.fwd_position(mx, d)`` with ``kinematics`` (from :func:`make_kinematics`) in place of
    ``smooth.kinematics``, and ``after_collision`` (e.g. ``envs.fetch.contacts``) run on the
    contacts before the constraints are made from them.

    Same stages, same order as ``mujoco.mjx._src.forward.fwd_position`` (MJX 3.17).
    """

    def fwd_position(d: mjx.Data) -> mjx.Data:
        with jax.named_scope("fwd_position"):
            d = kinematics(d)
            d = smooth.com_pos(mx, d)
            d = smooth.camlight(mx, d)
            d = smooth.tendon(mx, d)
            d = smooth.crb(mx, d)
            d = smooth.tendon_armature(mx, d)
            d = smooth.factor_m(mx, d)
            d = collision_driver.collision(mx, d)
            if after_collision is not None:
                d = after_collision(d)
            d = constraint.make_constraint(mx, d)
            d = smooth.transmission(mx, d)
        return d

    return fwd_position
