"""Fetch models: the gymnasium-robotics 1.4.2 assets, edited with ``mujoco.MjSpec`` for MJX.

Two models are built from the same XML:

* the *semantic* model: the XML plus what gymnasium-robotics itself does to it at
  construction (``reset_mocap_welds``).  It is used once, with MuJoCo's C engine and
  the XML's own solver options, to compute the settled initial state exactly as
  ``_env_setup`` does (initial joint values, mocap at grip + offset, 10 env steps);
* the *MJX* model: the semantic model with the edits listed in :data:`EDITS`, each
  named once with its reason.  Rendering geometry is left intact (only collision
  flags, hidden collision helpers and frozen joints change).

Nothing here imports gymnasium: the asset folder is found through
``$HID_FETCH_ASSETS``, the installed ``gymnasium_robotics`` package (located with
``importlib.util.find_spec``, not imported) or a ``.assets`` folder at the repo root.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import math
import os
from pathlib import Path
from typing import Callable, Dict, List, Mapping, Optional, Sequence, Tuple

import mujoco
import numpy as np

ASSETS_ENV_VAR = "HID_FETCH_ASSETS"

# Names used by the reference XMLs.
GRIPPER_BODY = "robot0:gripper_link"
GRIP_SITE = "robot0:grip"
OBJECT_SITE = "object0"
OBJECT_GEOM = "object0"
OBJECT_JOINT = "object0:joint"
TABLE_BODY = "table0"
FLOOR_GEOM = "floor0"
TARGET_SITE = "target0"
FINGER_GEOMS = ("robot0:r_gripper_finger_link", "robot0:l_gripper_finger_link")
FINGER_JOINTS = ("robot0:r_gripper_finger_joint", "robot0:l_gripper_finger_joint")
# Joints that never move the gripper: the mobile base slides (damping 1e11), the
# torso lift (damping 1e7) and the head, a branch that touches nothing.
FROZEN_JOINTS = (
    "robot0:slide0", "robot0:slide1", "robot0:slide2", "robot0:torso_lift_joint",
    "robot0:head_pan_joint", "robot0:head_tilt_joint",
)

# gymnasium-robotics constants shared by all tasks.
N_SUBSTEPS = 20
TIMESTEP = 0.002
CONTROL_DT = N_SUBSTEPS * TIMESTEP  # 0.04 s, also the observation velocity scale
POS_ACTION_SCALE = 0.05
GRIPPER_QUAT_DELTA = (1.0, 0.0, 1.0, 0.0)
SETUP_GRIPPER_OFFSET = (-0.498, 0.005, -0.431)
SETUP_ENV_STEPS = 10
DISTANCE_THRESHOLD = 0.05
EPISODE_LENGTH = 50
MIN_OBJECT_GRIPPER_DIST = 0.1


@dataclasses.dataclass(frozen=True)
class TaskConstants:
    """Per-task constants of gymnasium-robotics 1.4.2 (``Fetch*-v4``)."""

    name: str
    xml: str
    has_object: bool
    block_gripper: bool
    gripper_extra_height: float
    target_in_the_air: bool
    target_offset: Tuple[float, float, float]
    obj_range: float
    target_range: float
    initial_qpos: Mapping[str, Tuple[float, ...]]

    @property
    def inert_action_dims(self) -> Tuple[int, ...]:
        """The action dims the dynamics ignore (``Box.inert``): the gripper's a[3] under block_gripper."""
        return (3,) if self.block_gripper else ()


_BASE = {"robot0:slide1": (0.48,), "robot0:slide2": (0.0,)}
TASKS: Dict[str, TaskConstants] = {
    "FetchReach": TaskConstants(
        "FetchReach", "reach.xml", False, True, 0.2, True, (0.0, 0.0, 0.0), 0.15, 0.15,
        {"robot0:slide0": (0.4049,), **_BASE}),
    "FetchPush": TaskConstants(
        "FetchPush", "push.xml", True, True, 0.0, False, (0.0, 0.0, 0.0), 0.15, 0.15,
        {"robot0:slide0": (0.405,), **_BASE, OBJECT_JOINT: (1.25, 0.53, 0.4, 1.0, 0.0, 0.0, 0.0)}),
    "FetchSlide": TaskConstants(
        "FetchSlide", "slide.xml", True, True, -0.02, False, (0.4, 0.0, 0.0), 0.1, 0.3,
        {"robot0:slide0": (0.05,), **_BASE, OBJECT_JOINT: (1.7, 1.1, 0.41, 1.0, 0.0, 0.0, 0.0)}),
    "FetchPickAndPlace": TaskConstants(
        "FetchPickAndPlace", "pick_and_place.xml", True, False, 0.2, True, (0.0, 0.0, 0.0), 0.15, 0.15,
        {"robot0:slide0": (0.405,), **_BASE, OBJECT_JOINT: (1.25, 0.53, 0.4, 1.0, 0.0, 0.0, 0.0)}),
}


# --------------------------------------------------------------------------- assets
def asset_dir() -> Path:
    """The gymnasium-robotics ``envs/assets`` folder (holding ``fetch/``, ``stls/``, ``textures/``)."""
    tried: List[str] = []
    env = os.environ.get(ASSETS_ENV_VAR)
    if env:
        tried.append(f"${ASSETS_ENV_VAR}={env}")
        if (Path(env) / "fetch" / "push.xml").is_file():
            return Path(env)
    spec = importlib.util.find_spec("gymnasium_robotics")
    if spec is not None and spec.submodule_search_locations:
        for loc in spec.submodule_search_locations:
            cand = Path(loc) / "envs" / "assets"
            tried.append(str(cand))
            if (cand / "fetch" / "push.xml").is_file():
                return cand
    repo = Path(__file__).resolve().parents[2] / ".assets"
    tried.append(str(repo))
    if (repo / "fetch" / "push.xml").is_file():
        return repo
    raise FileNotFoundError(
        "Fetch assets not found; install gymnasium-robotics==1.4.2 or set "
        f"${ASSETS_ENV_VAR} to its envs/assets folder. Tried: {tried}")


# --------------------------------------------------------------------------- options
@dataclasses.dataclass(frozen=True)
class PhysicsOptions:
    """Speed/accuracy levers of the MJX model (defaults: the parity-checked setting)."""

    iterations: int = 8          # Newton iterations (XML: 100, tolerance 1e-8); 4 breaks Slide
    ls_iterations: int = 8       # line-search iterations (XML default: 50)
    substeps: int = N_SUBSTEPS   # physics steps per env step; timestep = 0.04 / substeps
    puck_sides: int = 16         # sides of the convex prism standing in for the Slide puck
    palm_contact: bool = False   # add a gripper-palm box vs the object (see EDITS)
    finger_condim: int = 0       # condim of the finger-table / finger-object pairs; 0: MuJoCo's mix (4)


# --------------------------------------------------------------------------- edits
@dataclasses.dataclass(frozen=True)
class Edit:
    name: str
    reason: str
    apply: Callable[[mujoco.MjSpec, "BuildContext"], None]


@dataclasses.dataclass
class BuildContext:
    task: TaskConstants
    options: PhysicsOptions
    semantic: mujoco.MjModel          # compiled semantic model
    settled: mujoco.MjData            # semantic model after _env_setup


def _set_weld_identity(spec: mujoco.MjSpec) -> None:
    # gymnasium-robotics' reset_mocap_welds writes eq_data[:7] = [0,0,0, 0,0,0, 1]:
    # anchor 0, relative position 0, relative quaternion (1, 0, 0, 0).
    for eq in spec.equalities:
        if eq.type == mujoco.mjtEq.mjEQ_WELD:
            data = np.array(eq.data, dtype=float)
            data[:10] = [0, 0, 0, 0, 0, 0, 1, 0, 0, 0]
            eq.data = data


def _freeze_joints(spec: mujoco.MjSpec, ctx: BuildContext) -> None:
    m, d = ctx.semantic, ctx.settled
    for name in FROZEN_JOINTS:
        jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)
        bid = int(m.jnt_bodyid[jid])
        pid = int(m.body_parentid[bid])
        # the body's settled pose relative to its parent becomes its fixed pose
        rp = d.xmat[pid].reshape(3, 3)
        pos = rp.T @ (d.xpos[bid] - d.xpos[pid])
        qinv = np.zeros(4)
        mujoco.mju_negQuat(qinv, d.xquat[pid])
        quat = np.zeros(4)
        mujoco.mju_mulQuat(quat, qinv, d.xquat[bid])
        body = spec.body(mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, bid))
        body.pos = pos
        body.quat = quat
        spec.delete(spec.joint(name))


def _geom_params(m: mujoco.MjModel, name: str) -> dict:
    g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name)
    assert g >= 0, name
    return dict(condim=int(m.geom_condim[g]), friction=m.geom_friction[g].copy(),
                solref=m.geom_solref[g].copy(), solimp=m.geom_solimp[g].copy(),
                solmix=float(m.geom_solmix[g]), margin=float(m.geom_margin[g]),
                gap=float(m.geom_gap[g]), priority=int(m.geom_priority[g]),
                mesh=m.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH)


def mixed_contact_params(a: dict, b: dict) -> dict:
    """MuJoCo's geom mixing rules (``mj_contactParam``) for two equal-priority geoms."""
    assert a["priority"] == b["priority"]
    eps = mujoco.mjMINVAL
    if a["solmix"] < eps and b["solmix"] < eps:
        mix = 0.5
    elif a["solmix"] < eps:
        mix = 0.0
    elif b["solmix"] < eps:
        mix = 1.0
    else:
        mix = a["solmix"] / (a["solmix"] + b["solmix"])
    if a["solref"][0] > 0 and b["solref"][0] > 0:
        solref = mix * a["solref"] + (1 - mix) * b["solref"]
    else:
        solref = np.minimum(a["solref"], b["solref"])
    f = np.maximum(a["friction"], b["friction"])
    return dict(condim=max(a["condim"], b["condim"]),
                friction=np.array([f[0], f[0], f[1], f[2], f[2]]),
                solref=solref, solimp=mix * a["solimp"] + (1 - mix) * b["solimp"],
                margin=max(a["margin"], b["margin"]), gap=max(a["gap"], b["gap"]))


def contact_pair_names(task: TaskConstants, options: PhysicsOptions) -> List[Tuple[str, str]]:
    """The only geom pairs that can touch in the MJX model."""
    pairs = [(f, TABLE_BODY) for f in FINGER_GEOMS]
    if task.has_object:
        pairs += [(f, OBJECT_GEOM) for f in FINGER_GEOMS]
        pairs += [(OBJECT_GEOM, TABLE_BODY), (FLOOR_GEOM, OBJECT_GEOM)]
        if options.palm_contact:
            pairs += [("hid:palm", OBJECT_GEOM)]
    return pairs


def _explicit_pairs(spec: mujoco.MjSpec, ctx: BuildContext) -> None:
    m = ctx.semantic
    pairs = contact_pair_names(ctx.task, ctx.options)
    params = {}
    for g1, g2 in pairs:
        p1, p2 = (_geom_params(m, g) if g in _names(m, mujoco.mjtObj.mjOBJ_GEOM) else None
                  for g in (g1, g2))
        params[(g1, g2)] = (p1, p2)
    for geom in spec.geoms:
        geom.contype = 0
        geom.conaffinity = 0
    for (g1, g2), (p1, p2) in params.items():
        if p1 is None:  # the palm helper inherits the gripper mesh's parameters
            p1 = _geom_params(m, GRIPPER_BODY)
            p1["mesh"] = False
        if p2 is None:
            p2 = _geom_params(m, GRIPPER_BODY)
        mixed = mixed_contact_params(p1, p2)
        pair = spec.add_pair()
        pair.geomname1, pair.geomname2 = g1, g2
        pair.name = f"hid:{g1}|{g2}"
        # finger_condim 3 drops the fingers' torsional friction: 2 of 6 constraint rows per contact
        # slot (a speed lever; its parity in envs/fetch/README.md, "Levers with no env field").
        finger_pair = g1 in FINGER_GEOMS or g2 in FINGER_GEOMS
        overridden = ctx.options.finger_condim != 0 and finger_pair  # 0 = MuJoCo's mix
        pair.condim = ctx.options.finger_condim if overridden else mixed["condim"]
        pair.friction = mixed["friction"]
        pair.solref = mixed["solref"]
        pair.solimp = mixed["solimp"]
        # MJX has no margin for mesh contacts (the puck prism): 0 there, as the puck's own.
        mesh_pair = p1["mesh"] or p2["mesh"] or (ctx.task.name == "FetchSlide" and OBJECT_GEOM in (g1, g2))
        pair.margin = 0.0 if mesh_pair else mixed["margin"]
        pair.gap = 0.0 if mesh_pair else mixed["gap"]
    for ex in list(spec.excludes):
        spec.delete(ex)


def _names(m: mujoco.MjModel, objtype) -> set:
    n = {mujoco.mjtObj.mjOBJ_GEOM: m.ngeom, mujoco.mjtObj.mjOBJ_BODY: m.nbody}[objtype]
    return {mujoco.mj_id2name(m, objtype, i) for i in range(n)}


def prism_vertices(radius: float, half_height: float, sides: int) -> np.ndarray:
    """A regular prism whose mean half-width equals ``radius`` (vertex radius r*pi/(n sin(pi/n)))."""
    rv = radius * math.pi / (sides * math.sin(math.pi / sides))
    ang = 2 * math.pi * np.arange(sides) / sides
    ring = np.stack([rv * np.cos(ang), rv * np.sin(ang)], -1)
    top = np.concatenate([ring, np.full((sides, 1), half_height)], -1)
    bot = np.concatenate([ring, np.full((sides, 1), -half_height)], -1)
    return np.concatenate([top, bot], 0)


def _puck_prism(spec: mujoco.MjSpec, ctx: BuildContext) -> None:
    if ctx.task.name != "FetchSlide":
        return
    m = ctx.semantic
    g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, OBJECT_GEOM)
    b = int(m.geom_bodyid[g])
    radius, half_h = float(m.geom_size[g][0]), float(m.geom_size[g][1])
    body = spec.body(mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b))
    # keep the body's inertia exactly the cylinder's
    body.explicitinertial = True
    body.mass = float(m.body_mass[b])
    body.ipos = m.body_ipos[b].copy()
    body.iquat = m.body_iquat[b].copy()
    body.inertia = m.body_inertia[b].copy()
    cyl = spec.geom(OBJECT_GEOM)
    cyl.name = "hid:puck_visual"          # the cylinder stays, for rendering only
    mesh = spec.add_mesh()
    mesh.name = "hid:puck_prism"
    mesh.uservert = prism_vertices(radius, half_h, ctx.options.puck_sides).ravel()
    prism = body.add_geom()
    prism.name = OBJECT_GEOM
    prism.type = mujoco.mjtGeom.mjGEOM_MESH
    prism.meshname = "hid:puck_prism"
    prism.pos = m.geom_pos[g].copy()
    prism.quat = m.geom_quat[g].copy()
    prism.friction = m.geom_friction[g].copy()
    prism.condim = int(m.geom_condim[g])
    prism.solref = m.geom_solref[g].copy()
    prism.solimp = m.geom_solimp[g].copy()
    prism.group = 3                         # hidden in default renders
    prism.rgba = [0.2, 0.2, 0.2, 1.0]
    prism.mass = 0.0


def _palm_box(spec: mujoco.MjSpec, ctx: BuildContext) -> None:
    if not (ctx.options.palm_contact and ctx.task.has_object):
        return
    m = ctx.semantic
    g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, GRIPPER_BODY)
    mid = int(m.geom_dataid[g])
    v = m.mesh_vert[m.mesh_vertadr[mid]:m.mesh_vertadr[mid] + m.mesh_vertnum[mid]]
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, m.geom_quat[g])
    v = v @ rot.reshape(3, 3).T + m.geom_pos[g]
    lo, hi = v.min(0), v.max(0)
    body = spec.body(GRIPPER_BODY)
    box = body.add_geom()
    box.name = "hid:palm"
    box.type = mujoco.mjtGeom.mjGEOM_BOX
    box.size = (hi - lo) / 2
    box.pos = (hi + lo) / 2
    box.group = 3
    box.mass = 0.0
    box.contype = box.conaffinity = 0


def _solver(spec: mujoco.MjSpec, ctx: BuildContext) -> None:
    o = ctx.options
    spec.option.iterations = o.iterations
    spec.option.ls_iterations = o.ls_iterations
    spec.option.timestep = CONTROL_DT / o.substeps


EDITS: Tuple[Edit, ...] = (
    Edit("freeze_base_torso_head",
         "The base slides (damping 1e11), torso lift (damping 1e7) and head joints never move "
         "the gripper; they are fixed at their settled pose (nv 21 -> 15).", _freeze_joints),
    Edit("puck_prism",
         "MJX has no cylinder-box/cylinder-plane-free collider for the Slide puck: collide a convex "
         "prism of the same size (mean width), friction and (explicit, cylinder) inertia; the "
         "cylinder stays for rendering.", _puck_prism),
    Edit("palm_box",
         "Optional (PhysicsOptions.palm_contact): a box bounding the gripper-link hull that can "
         "touch the object (the 755-vertex hull is too slow for MJX).", _palm_box),
    Edit("explicit_contact_pairs",
         "Only fingers-table, fingers-object, object-table and object-floor contacts occur in "
         "gymnasium-robotics episodes (see scripts/record_fetch_reference.py contact survey); "
         "explicit pairs with MuJoCo's mixed parameters replace all-pairs collision, so arm "
         "meshes (60-3857 vertices, margin 0.001, unsupported by MJX) never collide.",
         _explicit_pairs),
    Edit("solver_options",
         "Fewer Newton / line-search iterations (XML: 100 / 50) and optionally fewer substeps; "
         "parity is measured in the README.", _solver),
)


# --------------------------------------------------------------------------- building
def load_semantic_spec(task: TaskConstants) -> mujoco.MjSpec:
    """The reference XML plus gymnasium-robotics' own construction-time weld reset."""
    spec = mujoco.MjSpec.from_file(str(asset_dir() / "fetch" / task.xml))
    _set_weld_identity(spec)
    table = spec.body(TABLE_BODY).first_geom()
    if not table.name:  # unnamed in push/reach/pick_and_place.xml; a name changes nothing else
        table.name = TABLE_BODY
    return spec


def _set_joint_qpos(m: mujoco.MjModel, d: mujoco.MjData, name: str, value: Sequence[float]) -> None:
    j = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)
    adr = int(m.jnt_qposadr[j])
    value = np.atleast_1d(np.asarray(value, float))
    d.qpos[adr:adr + value.size] = value


def env_setup(task: TaskConstants, m: mujoco.MjModel) -> mujoco.MjData:
    """``_env_setup`` of gymnasium-robotics with MuJoCo's C engine: the settled start."""
    d = mujoco.MjData(m)
    for name, value in task.initial_qpos.items():
        _set_joint_qpos(m, d, name, value)
    mujoco.mj_forward(m, d)
    site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, GRIP_SITE)
    target = np.array(SETUP_GRIPPER_OFFSET) + [0, 0, task.gripper_extra_height] + d.site_xpos[site]
    d.mocap_pos[0] = target
    d.mocap_quat[0] = GRIPPER_QUAT_DELTA
    n = int(round(CONTROL_DT / m.opt.timestep))
    for _ in range(SETUP_ENV_STEPS):
        mujoco.mj_step(m, d, nstep=n)
    return d


@dataclasses.dataclass
class FetchModel:
    """Everything the JAX env needs, computed once on the host."""

    task: TaskConstants
    options: PhysicsOptions
    spec: mujoco.MjSpec
    mj_model: mujoco.MjModel
    init_qpos: np.ndarray             # settled qpos of the MJX model
    init_qvel: np.ndarray
    initial_gripper_xpos: np.ndarray  # site robot0:grip after setup
    height_offset: float              # object z after setup (object tasks)
    semantic_init_qpos: np.ndarray    # settled qpos of the full (semantic) model
    ids: Dict[str, int]
    edits: Tuple[Edit, ...]


def build(task_name: str, options: PhysicsOptions = PhysicsOptions()) -> FetchModel:
    """Build the MJX-ready model of ``task_name`` and its settled initial state."""
    task = TASKS[task_name]
    sem_spec = load_semantic_spec(task)
    sem = sem_spec.compile()
    settled = env_setup(task, sem)
    grip_site = mujoco.mj_name2id(sem, mujoco.mjtObj.mjOBJ_SITE, GRIP_SITE)
    initial_gripper_xpos = settled.site_xpos[grip_site].copy()
    height_offset = 0.0
    if task.has_object:
        height_offset = float(settled.site_xpos[mujoco.mj_name2id(sem, mujoco.mjtObj.mjOBJ_SITE, OBJECT_SITE)][2])

    spec = load_semantic_spec(task)
    ctx = BuildContext(task, options, sem, settled)
    for edit in EDITS:
        edit.apply(spec, ctx)
    m = spec.compile()

    # map the settled state onto the edited model's coordinates, joint by joint
    qpos = np.zeros(m.nq)
    qvel = np.zeros(m.nv)
    for j in range(m.njnt):
        name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j)
        js = mujoco.mj_name2id(sem, mujoco.mjtObj.mjOBJ_JOINT, name)
        nq = {0: 7, 1: 4}.get(int(m.jnt_type[j]), 1)
        nvj = {0: 6, 1: 3}.get(int(m.jnt_type[j]), 1)
        a, b = m.jnt_qposadr[j], sem.jnt_qposadr[js]
        qpos[a:a + nq] = settled.qpos[b:b + nq]
        a, b = m.jnt_dofadr[j], sem.jnt_dofadr[js]
        qvel[a:a + nvj] = settled.qvel[b:b + nvj]

    def oid(t, n):
        i = mujoco.mj_name2id(m, t, n)
        return int(i)

    ids = {
        "gripper_body": oid(mujoco.mjtObj.mjOBJ_BODY, GRIPPER_BODY),
        "grip_site": oid(mujoco.mjtObj.mjOBJ_SITE, GRIP_SITE),
        "target_site": oid(mujoco.mjtObj.mjOBJ_SITE, TARGET_SITE),
        "finger_qpos": [int(m.jnt_qposadr[oid(mujoco.mjtObj.mjOBJ_JOINT, n)]) for n in FINGER_JOINTS],
        "finger_dof": [int(m.jnt_dofadr[oid(mujoco.mjtObj.mjOBJ_JOINT, n)]) for n in FINGER_JOINTS],
    }
    if task.has_object:
        ids["object_site"] = oid(mujoco.mjtObj.mjOBJ_SITE, OBJECT_SITE)
        ids["object_body"] = int(m.site_bodyid[ids["object_site"]])
        ids["object_qpos"] = int(m.jnt_qposadr[oid(mujoco.mjtObj.mjOBJ_JOINT, OBJECT_JOINT)])
    # actuator -> qpos address of its joint (PickAndPlace finger position servos)
    ids["actuator_qpos"] = [int(m.jnt_qposadr[m.actuator_trnid[i, 0]]) for i in range(m.nu)]
    return FetchModel(task, options, spec, m, qpos, qvel, initial_gripper_xpos, height_offset,
                      settled.qpos.copy(), ids, EDITS)
