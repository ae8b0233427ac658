"""Finger-table contacts computed as MuJoCo C finds them (the table's top face against the finger's corners).

Why: MJX 3.17's box-box collider misplaces the contacts of a thin finger box lying on the
table box (2026-12-21, FetchPush random episode 6, one state: C finds 3 + 4 corner
contacts, MJX none for one finger and one point repeated 3 times for the other). The
gripper then takes a different torque and ends 4-5 mm from the C engine after one
contact, which MJX keeps (the mocap target is set from the gripper's own position), and
FetchPush's scripted pushes succeed 0.755 on MJX against 0.865 on the C engine with the
same model. MJX's plane collider is no way out: it keeps only points within 1 mm of the
deepest one, so a tilted finger gets contacts at one end only.

What: :func:`make_finger_table_contacts` returns ``fix(d) -> d``, run right after MJX's
collision stage. For each finger it rewrites that finger-table pair's contact slots
(four, as MJX allots them): the finger box's four lowest corners (along the table's
normal), their distance to the table's top face when they lie over it (else inactive),
the contact point halfway between corner and face, and the normal from finger to table,
as MuJoCo C's box-box collider gives them for a box resting on a face. It models the top
face only: a corner past the table's edges stays inactive, so a finger beside the table
(below its top) or across an edge touches nothing here, where C would find side or edge
contacts.
"""

from __future__ import annotations

from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx
from mujoco.mjx._src import collision_driver
from mujoco.mjx._src import math as mjx_math

INACTIVE = 1.0  # MJX's distance for an empty contact slot
_SIGNS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], np.float32)


def contact_slots(m: mujoco.MjModel, geom1: int, geom2: int) -> np.ndarray:
    """Indices of MJX's contact slots for the geom pair (geom1, geom2), in slot order.

    The layout of ``mujoco.mjx._src.collision_driver.collision`` (MJX 3.17), worked out on the
    host without running it (eager MJX collision takes ~25 s on a CPU): groups in
    ``_geom_groups`` order, each pair repeated by its collision function's ``ncon``, then
    concatenated by increasing condim. Checked against a real collision in tests/test_fetch_env.py.
    """
    for name in ("max_geom_pairs", "max_contact_points"):
        if collision_driver._numeric(m, name) > -1:
            raise ValueError(f"contact_slots: models with the numeric {name!r} are not supported")
    by_condim = {}
    for key, pairs in collision_driver._geom_groups(m).items():
        ncon = collision_driver._COLLISION_FUNC[key.types].ncon
        by_condim.setdefault(int(key.condim), []).extend((g1, g2) for g1, g2, _ in pairs for _ in range(ncon))
    order = np.array(sum((by_condim[c] for c in sorted(by_condim)), []), dtype=np.int64).reshape(-1, 2)
    return np.flatnonzero((order[:, 0] == geom1) & (order[:, 1] == geom2))


def make_finger_table_contacts(m: mujoco.MjModel, fingers: Sequence[str],
                               table: str) -> Callable[[mjx.Data], mjx.Data]:
    """``fix(d) -> d`` rewriting each (finger, table) box pair's MJX contacts (see the module doc)."""
    gid = lambda name: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name)
    t = gid(table)
    box = mujoco.mjtGeom.mjGEOM_BOX
    if t < 0 or m.geom_type[t] != box:
        raise ValueError(f"make_finger_table_contacts: {table!r} is not a box geom of the model")
    table_half = jnp.asarray(m.geom_size[t], jnp.float32)
    per_finger = []
    for name in fingers:
        f = gid(name)
        if f < 0 or m.geom_type[f] != box:
            raise ValueError(f"make_finger_table_contacts: {name!r} is not a box geom of the model")
        slots = contact_slots(m, f, t)
        if len(slots) != 4 or list(slots) != list(range(slots[0], slots[0] + 4)):
            raise ValueError(f"make_finger_table_contacts: expected 4 consecutive MJX contact slots for "
                             f"({name}, {table}), found {list(slots)} (is the pair in the model?)")
        corners = jnp.asarray(_SIGNS * m.geom_size[f], jnp.float32)  # (8, 3) in the finger's frame
        per_finger.append((f, int(slots[0]), corners))

    def fix(d: mjx.Data) -> mjx.Data:
        c = d._impl.contact
        dist, pos, frame = c.dist, c.pos, c.frame
        t_pos, t_mat = d.geom_xpos[t], d.geom_xmat[t]
        up = t_mat[:, 2]
        normal_frame = mjx_math.make_frame(-up)  # normal from finger to table, as C's box-box
        # The slots are written as static slices: scattering at index arrays made a CPU env step
        # 1.8x slower (69 against 38 ms with MJX's own contacts; slices: 27 ms, 2026-12-21).
        for f, first, corners in per_finger:
            world = d.geom_xpos[f] + corners @ d.geom_xmat[f].T           # (8, 3)
            _, low = jax.lax.top_k(-(world @ up), 4)                      # the four lowest corners
            world = world[low]
            local = (world - t_pos) @ t_mat                              # in the table's frame
            over_top = jnp.all(jnp.abs(local[:, :2]) <= table_half[:2], axis=-1)
            depth = local[:, 2] - table_half[2]                          # < 0: below the top face
            dd = jnp.where(over_top, depth, INACTIVE)
            dist = jax.lax.dynamic_update_slice(dist, dd, (first,))
            pos = jax.lax.dynamic_update_slice(pos, world - 0.5 * depth[:, None] * up, (first, 0))
            frame = jax.lax.dynamic_update_slice(frame, jnp.broadcast_to(normal_frame, (4, 3, 3)), (first, 0, 0))
        return d.tree_replace({"_impl.contact.dist": dist, "_impl.contact.pos": pos,
                               "_impl.contact.frame": frame})

    return fix
