"""Contacts of the Fetch models' box pairs computed as MuJoCo C finds them, after MJX's collision stage.

Finger-table: the table's top face against the finger's corners.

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

:func:`make_box_pair_contacts` does the same for the block's box pairs of Push and
PickAndPlace (finger-block, table-block) with a box-box collider written here (:func:`box_box`) that follows MuJoCo C's
rules: separating axes over the 6 face and 9 edge-cross directions (an edge axis wins only
when clearly deeper than every face axis, and not when nearly parallel to the best one), one
contact at the midpoint of the closest edge points for an edge axis, else the incident face
clipped by the reference face with every vertex within the margin a contact (up to the 4
slots MJX allots; C keeps all). Why: MJX keeps only penetrating clipped points (C also
the ones within the pair's 1 mm margin, so C's fingers push before they touch) and repeats a
point to fill its four slots (each copy a constraint row: a stiffer contact), and it puts the
points on the reference face where C puts them midway between the surfaces. At 446 states
of 40 scripted FetchPush episodes with finger-block contacts, this collider gives C's contact
count for all 892 finger-block pairs, and C's points to float32 rounding but in the 4 states
where C has 5 (one point then differs). C's collider also returns some points a little beyond
the margin (a review's 400 random box pairs: 153 had one); MJX's solver turns a contact row on
only below its margin, so such points would change nothing here and are not made. The finger-table
rewrite above predates it; box_box could replace it (not tried).
"""

from __future__ import annotations

from typing import Callable, Sequence, Tuple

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


def _first_of_four_slots(m: mujoco.MjModel, g1: int, g2: int, caller: str, names) -> int:
    """The first of the pair's four consecutive MJX contact slots (what MJX's box-box allots)."""
    slots = contact_slots(m, g1, g2)
    if len(slots) != 4 or list(slots) != list(range(slots[0], slots[0] + 4)):
        raise ValueError(f"{caller}: expected 4 consecutive MJX contact slots for {tuple(names)}, "
                         f"found {list(slots)} (is the pair in the model?)")
    return int(slots[0])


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
        first = _first_of_four_slots(m, f, t, "make_finger_table_contacts", (name, table))
        corners = jnp.asarray(_SIGNS * m.geom_size[f], jnp.float32)  # (8, 3) in the finger's frame
        per_finger.append((f, first, corners))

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


_CORNERS2 = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], np.float32)  # a face's corners, in winding order


def box_box(pa, ra, ha, pb, rb, hb, margin: float, ncon: int = 4):
    """Contacts of box A (centre ``pa``, rotation ``ra``, half sizes ``ha``) against box B within
    ``margin``, by MuJoCo C's rules (module doc): ``dist`` (ncon,) (1.0 where a slot is empty),
    ``pos`` (ncon, 3) midway between the surfaces, and the normal (3,) from A to B."""
    d = pb - pa

    def separation(u):
        return jnp.abs(d @ u) - jnp.abs(ra.T @ u) @ ha - jnp.abs(rb.T @ u) @ hb

    face_axes = jnp.concatenate([ra.T, rb.T])                                   # (6, 3)
    face_sep = jax.vmap(separation)(face_axes)
    best = jnp.argmax(face_sep)                                                 # ties: A's first
    cross = jnp.cross(ra.T[:, None, :], rb.T[None, :, :]).reshape(9, 3)
    norm = jnp.linalg.norm(cross, axis=-1)
    edge_axes = cross / jnp.where(norm > 1e-6, norm, 1.0)[:, None]
    edge_sep = jnp.where(norm > 1e-6, jax.vmap(separation)(edge_axes), -jnp.inf)
    be = jnp.argmax(edge_sep)
    se, sf = edge_sep[be], face_sep[best]
    aliased = (jnp.abs(edge_axes[be] @ face_axes[best]) > 0.99) & (se < sf + 0.05 * jnp.abs(sf) + 1e-15)
    use_edge = (se - 1e-6 * jnp.abs(se) > sf) & ~aliased

    # edge-edge: one contact at the midpoint of the two edges' closest points
    axis = edge_axes[be] * jnp.where(d @ edge_axes[be] < 0, -1.0, 1.0)         # A -> B
    ia, jb = be // 3, be % 3
    on_a = pa + ra @ jnp.where(jnp.arange(3) != ia, ha * jnp.where(ra.T @ axis < 0, -1.0, 1.0), 0.0)
    on_b = pb - rb @ jnp.where(jnp.arange(3) != jb, hb * jnp.where(rb.T @ axis < 0, -1.0, 1.0), 0.0)
    da, db = ra[:, ia], rb[:, jb]
    cos = da @ db
    gap = on_b - on_a
    den = 1.0 - cos * cos
    s = jnp.clip(jnp.where(den > 1e-12, (da @ gap - cos * (db @ gap)) / jnp.where(den > 1e-12, den, 1.0), 0.0),
                 -ha[ia], ha[ia])
    t = jnp.clip(cos * s - db @ gap, -hb[jb], hb[jb])
    s = jnp.clip(da @ gap + cos * t, -ha[ia], ha[ia])
    wa, wb = on_a + s * da, on_b + t * db
    edge_dist, edge_pos = (wb - wa) @ axis, 0.5 * (wa + wb)

    # face: the incident face clipped by the reference face; its vertices are the incident
    # corners over the reference face, the reference corners under the incident face, and
    # the crossings of the two faces' edges
    from_a = best < 3
    k = best % 3
    r_ref, h_ref, c_ref = (jnp.where(from_a, x, y) for x, y in ((ra, rb), (ha, hb), (pa, pb)))
    r_inc, h_inc, c_inc = (jnp.where(from_a, y, x) for x, y in ((ra, rb), (ha, hb), (pa, pb)))
    n = r_ref[:, k] * jnp.where((c_inc - c_ref) @ r_ref[:, k] < 0, -1.0, 1.0)    # reference -> incident
    f_ref = c_ref + h_ref[k] * n
    u = jnp.stack([r_ref[:, (k + 1) % 3], r_ref[:, (k + 2) % 3]])
    e = jnp.stack([h_ref[(k + 1) % 3], h_ref[(k + 2) % 3]])
    j = jnp.argmax(jnp.abs(r_inc.T @ n))
    n_inc = -r_inc[:, j] * jnp.where(r_inc[:, j] @ n < 0, -1.0, 1.0)
    f_inc = c_inc + h_inc[j] * n_inc
    w = jnp.stack([r_inc[:, (j + 1) % 3], r_inc[:, (j + 2) % 3]])
    g = jnp.stack([h_inc[(j + 1) % 3], h_inc[(j + 2) % 3]])
    tol = 1 + 1e-5
    p_inc = f_inc + (_CORNERS2 * g) @ w                                         # (4, 3)
    q_ref = f_ref + (_CORNERS2 * e) @ u
    cand, valid = [p_inc], [jnp.all(jnp.abs((p_inc - f_ref) @ u.T) <= e * tol, axis=-1)]
    q_on_inc = q_ref + (((f_inc - q_ref) @ n_inc) / (n @ n_inc))[:, None] * n
    cand.append(q_on_inc)
    valid.append(jnp.all(jnp.abs((q_on_inc - f_inc) @ w.T) <= g * tol, axis=-1))
    start, end = p_inc, jnp.roll(p_inc, -1, axis=0)
    a2, b2 = (start - f_ref) @ u.T, (end - f_ref) @ u.T                         # in the reference plane
    for dim in (0, 1):
        step = b2[:, dim] - a2[:, dim]
        ok_step = jnp.abs(step) > 1e-12
        for side in (-1.0, 1.0):
            lam = (side * e[dim] - a2[:, dim]) / jnp.where(ok_step, step, 1.0)
            other = a2[:, 1 - dim] + lam * (b2[:, 1 - dim] - a2[:, 1 - dim])
            cand.append(start + lam[:, None] * (end - start))
            valid.append(ok_step & (lam >= 0) & (lam <= 1) & (jnp.abs(other) <= e[1 - dim] * tol))
    cand, valid = jnp.concatenate(cand), jnp.concatenate(valid)                 # (24, ...)
    depth = (cand - f_ref) @ n
    keep = valid & (depth <= margin)
    same = jnp.triu(jnp.linalg.norm(cand[:, None] - cand[None], axis=-1) < 1e-6, 1)
    keep = keep & ~jnp.any(same & keep[:, None], axis=0)                       # coincident vertices once
    # up to ncon of them: the deepest, then each the farthest from those already taken
    picks, score, nearest = [], jnp.where(keep, -depth, -jnp.inf), None
    for _ in range(ncon):
        i = jnp.argmax(score)
        picks.append((i, score[i] > -jnp.inf))
        to_i = jnp.linalg.norm(cand - cand[i], axis=-1)
        nearest = to_i if nearest is None else jnp.minimum(nearest, to_i)
        score = jnp.where(keep & (nearest > 1e-6), nearest, -jnp.inf)
    idx, taken = jnp.stack([p[0] for p in picks]), jnp.stack([p[1] for p in picks])
    face_dist = jnp.where(taken, depth[idx], INACTIVE)
    face_pos = cand[idx] - 0.5 * depth[idx][:, None] * n

    first = jnp.arange(ncon) == 0
    dist = jnp.where(use_edge, jnp.where(first & (edge_dist <= margin), edge_dist, INACTIVE), face_dist)
    pos = jnp.where(use_edge, jnp.broadcast_to(edge_pos, face_pos.shape), face_pos)
    normal = jnp.where(use_edge, axis, jnp.where(from_a, n, -n))
    return dist, pos, normal


def make_box_pair_contacts(m: mujoco.MjModel, pairs: Sequence[Tuple[str, str]]) -> Callable[[mjx.Data], mjx.Data]:
    """``fix(d) -> d`` rewriting the MJX contacts of each (geom1, geom2) box pair of the model's
    explicit pairs with :func:`box_box` (see the module doc); the normal points from geom1 to geom2."""
    gid = lambda name: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name)
    box = mujoco.mjtGeom.mjGEOM_BOX
    rewrites = []
    for names in pairs:
        g1, g2 = (gid(n) for n in names)
        for name, g in zip(names, (g1, g2)):
            if g < 0 or m.geom_type[g] != box:
                raise ValueError(f"make_box_pair_contacts: {name!r} is not a box geom of the model")
        first = _first_of_four_slots(m, g1, g2, "make_box_pair_contacts", names)
        (pair,) = [i for i in range(m.npair) if (m.pair_geom1[i], m.pair_geom2[i]) == (g1, g2)]
        half1, half2 = (jnp.asarray(m.geom_size[g], jnp.float32) for g in (g1, g2))
        rewrites.append((g1, g2, half1, half2, first, float(m.pair_margin[pair])))

    def fix(d: mjx.Data) -> mjx.Data:
        c = d._impl.contact
        dist, pos, frame = c.dist, c.pos, c.frame
        for g1, g2, half1, half2, first, margin in rewrites:
            dd, pp, normal = box_box(d.geom_xpos[g1], d.geom_xmat[g1], half1,
                                     d.geom_xpos[g2], d.geom_xmat[g2], half2, margin)
            dist = jax.lax.dynamic_update_slice(dist, dd, (first,))
            pos = jax.lax.dynamic_update_slice(pos, pp, (first, 0))
            frame = jax.lax.dynamic_update_slice(frame, jnp.broadcast_to(mjx_math.make_frame(normal), (4, 3, 3)),
                                                 (first, 0, 0))
        return d.tree_replace({"_impl.contact.dist": dist, "_impl.contact.pos": pos,
                               "_impl.contact.frame": frame})

    return fix
