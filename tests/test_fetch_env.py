"""MJX Fetch envs on CPU, tiny scale: parity with gymnasium-robotics, the protocol, bad input.

XLA on CPU compiles a *vmapped* MJX step very slowly (minutes), so these tests jit the
unbatched ``step`` once per task (about 50 s each on 2 cores) and loop in Python;
batched runs and full-scale parity are in benchmarks/fetch_parity.py (GPU).
FetchSlide's MJX path (the prism mesh collider) is only exercised there; its edited
model is tested on the C engine in test_fetch_model.py.
"""

from pathlib import Path

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs.core import Box
from envs.fetch import FAST_PHYSICS, scripted
from envs.fetch.host import HostFetch

FIX = Path(__file__).parent / "fixtures" / "fetch"
_CACHE = {}


def setup(task, **config):
    """(env, jitted step, host twin on the same physics options), built once per task and config."""
    key = (task, tuple(sorted(config.items())))
    if key not in _CACHE:
        env = envs.make(task, **config)

        @jax.jit
        @chex.assert_max_traces(n=1)
        def step(state, action):
            return env.step(state, action)

        _CACHE[key] = (env, step, HostFetch(task, env.config.physics))
    return _CACHE[key]


def fixture(task):
    return np.load(FIX / f"{task}.npz")


def start(env, f, kind, e):
    return env.reset_to(jnp.asarray(f[f"{kind}_object_xy"][e], jnp.float32),
                        jnp.asarray(f[f"{kind}_goal"][e], jnp.float32))


def policy(ctrl, state, t):
    """A scripted action computed with NumPy (the same code as with jnp; eager jnp is slow)."""
    obs, goal = np.asarray(state.obs["observation"]), np.asarray(state.obs["desired_goal"])
    return jnp.asarray(ctrl(np, obs, goal, t), jnp.float32)


def finite(state):
    return all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(state))


# ------------------------------------------------------------------ FetchReach
def test_reach_spec_and_reset():
    env, _, _ = setup("FetchReach")
    s = env.spec
    assert s.observation_shape == (10,) and s.goal_shape == (3,) and s.episode_length == 50
    assert s.action_space == Box(-1.0, 1.0, (4,), inert=(3,))  # block_gripper: a[3] moves nothing
    st = env.reset(jax.random.PRNGKey(0))
    g0 = env.initial_gripper_xpos
    assert np.all(np.abs(np.asarray(st.sim.goal) - g0) <= 0.15 + 1e-6)
    assert st.obs["observation"].shape == (10,) and float(st.done) == 0.0
    # a stored state holds only qpos, qvel, warm start and goal
    assert sum(x.size for x in jax.tree.leaves(st.sim)) == 9 + 9 + 9 + 3


def test_reach_random_actions_match_reference():
    env, step, host = setup("FetchReach")
    f = fixture("FetchReach")
    for e in range(2):
        st = start(env, f, "rand", e)
        host.reset_to(f["rand_object_xy"][e], f["rand_goal"][e])
        ref = f["rand_obs"][e]
        np.testing.assert_allclose(np.asarray(st.obs["observation"])[:3], ref[0, :3], atol=1e-3)
        worst, worst_host = 0.0, 0.0
        for t, a in enumerate(f["rand_actions"][e]):
            st = step(st, jnp.asarray(a, jnp.float32))
            o = np.asarray(st.obs["observation"])
            worst = max(worst, np.abs(o[:3] - ref[t + 1, :3]).max())
            worst_host = max(worst_host, np.abs(o - host.step(a)).max())
        assert worst < 3e-3, worst          # gymnasium-robotics: within 3 mm over 50 steps
        assert worst_host < 2e-4, worst_host  # MuJoCo C on the same model: float32 noise
        assert float(st.done) == 1.0 and float(st.info["truncation"]) == 1.0


def test_reach_scripted_success_matches_reference():
    env, step, _ = setup("FetchReach")
    f = fixture("FetchReach")
    for e in range(2):
        st = start(env, f, "scr", e)
        for t in range(50):
            st = step(st, policy(scripted.reach, st, t))
        assert float(st.info["is_success"]) == f["scr_success"][e]


def test_reach_bad_actions_are_clipped_and_flagged():
    env, step, _ = setup("FetchReach")
    st = env.reset_to(jnp.zeros(2), jnp.asarray(env.initial_gripper_xpos, jnp.float32))
    big = step(st, jnp.array([5.0, -7.0, 3.0, 9.0]))
    unit = step(st, jnp.array([1.0, -1.0, 1.0, 1.0]))
    np.testing.assert_array_equal(np.asarray(big.obs["observation"]), np.asarray(unit.obs["observation"]))
    nan = step(st, jnp.array([jnp.nan, 0.5, jnp.nan, 0.0]))
    ref = step(st, jnp.array([0.0, 0.5, 0.0, 0.0]))
    assert float(nan.info["invalid_action"]) == 1.0 and float(ref.info["invalid_action"]) == 0.0
    np.testing.assert_array_equal(np.asarray(nan.sim.qpos), np.asarray(ref.sim.qpos))
    assert finite(nan)
    with pytest.raises(TypeError, match="shape"):
        env.step(st, jnp.zeros(3))


def test_reach_exploded_physics_is_reported_and_reset():
    env, step, _ = setup("FetchReach")
    st = env.reset_to(jnp.zeros(2), jnp.asarray(env.initial_gripper_xpos, jnp.float32))
    for bad in (st.sim.replace(qvel=st.sim.qvel.at[2].set(jnp.nan)),
                st.sim.replace(qvel=st.sim.qvel.at[0].set(1e6))):
        out = step(st.replace(sim=bad), jnp.zeros(4))
        assert float(out.info["physics_error"]) == 1.0
        assert float(out.done) == 1.0 and float(out.info["truncation"]) == 1.0
        assert finite(out)
        np.testing.assert_allclose(np.asarray(out.sim.qpos), np.asarray(st.sim.qpos))
    ok = step(st, jnp.zeros(4))
    assert float(ok.info["physics_error"]) == 0.0 and float(ok.done) == 0.0


def test_reach_with_goal_and_batched_reward():
    env, step, _ = setup("FetchReach")
    st = step(env.reset_to(jnp.zeros(2), jnp.zeros(3)), jnp.zeros(4))
    g = env.achieved_goal(st)
    rel = env.with_goal(st, g)
    assert float(rel.reward) == 0.0 and float(rel.info["is_success"]) == 1.0
    assert float(rel.done) == 0.0  # never terminal on success
    far = env.with_goal(st, g + 1.0)
    assert float(far.reward) == -1.0
    ag = jnp.zeros((5, 6, 3))
    d = np.array([0.0, 0.02, 0.049, 0.051, 0.08, 1.0], np.float32)
    dg = ag.at[..., 0].set(d)
    r = env.compute_reward(ag, dg)
    assert r.shape == (5, 6)
    np.testing.assert_array_equal(np.asarray(r[0]), -(d > 0.05).astype(np.float32))
    np.testing.assert_array_equal(np.asarray(env.is_success(ag, dg)), np.asarray(r + 1))
    # a NaN goal is a failure by both, not the success reward
    nan = env.compute_reward(jnp.zeros(3), jnp.full(3, jnp.nan))
    assert float(nan) == -1.0 and float(env.is_success(jnp.zeros(3), jnp.full(3, jnp.nan))) == 0.0


def test_reach_stored_state_resumes_exactly():
    """The Interaction TEST restores a stored State and continues: same result as not stopping."""
    env, step, _ = setup("FetchReach")
    f = fixture("FetchReach")
    st = start(env, f, "rand", 0)
    acts = jnp.asarray(f["rand_actions"][0][:6], jnp.float32)
    for a in acts[:3]:
        st = step(st, a)
    stored = jax.tree.map(np.asarray, st)            # e.g. in a replay buffer, on the host
    for a in acts[3:]:
        st = step(st, a)
    again = jax.tree.map(jnp.asarray, stored)
    for a in acts[3:]:
        again = step(again, a)
    chex.assert_trees_all_equal(st, again)


# ------------------------------------------------------------------ FetchPush
def test_push_observation_is_goal_free():
    """The ``stores_observations`` contract: relabelling a state changes ``desired_goal`` alone, so
    a replay may keep the observation and swap the goal (hid_jax.replay)."""
    env, step, _ = setup("FetchPush")
    assert env.stores_observations
    st = step(env.reset_to(jnp.array([0.05, -0.03]), jnp.array([1.3, 0.7, 0.42])), jnp.array([0.3, -0.2, 0.1, 0.5]))
    goal = jnp.array([1.2, 0.8, 0.5], jnp.float32)
    obs = jax.jit(env.observe)(st.sim, goal)
    assert set(obs) == set(st.obs) == {"observation", "achieved_goal", "desired_goal"}
    np.testing.assert_array_equal(np.asarray(obs["observation"]), np.asarray(st.obs["observation"]))
    np.testing.assert_array_equal(np.asarray(obs["achieved_goal"]), np.asarray(st.obs["achieved_goal"]))
    np.testing.assert_array_equal(np.asarray(obs["desired_goal"]), np.asarray(goal))
    # the spec's inert a[3] (block_gripper) is what the dynamics ignore: any gripper command, the same step
    assert env.spec.action_space.inert == (3,)
    other = step(env.reset_to(jnp.array([0.05, -0.03]), jnp.array([1.3, 0.7, 0.42])), jnp.array([0.3, -0.2, 0.1, -1.0]))
    chex.assert_trees_all_equal(other, st)


def test_push_reset_sampling():
    env, _, _ = setup("FetchPush")
    g0 = env.initial_gripper_xpos
    reset = jax.jit(env.reset)
    for k in range(3):
        st = reset(jax.random.PRNGKey(k))
        xy = np.asarray(st.obs["achieved_goal"])[:2]
        assert 0.1 <= np.linalg.norm(xy - g0[:2]) and np.all(np.abs(xy - g0[:2]) <= 0.15 + 1e-6)
        goal = np.asarray(st.sim.goal)
        assert np.isclose(goal[2], env.height_offset) and np.all(np.abs(goal[:2] - g0[:2]) <= 0.15 + 1e-6)
    assert st.obs["observation"].shape == (25,)


def push_random_episode_errors(**config):
    """Push random episode 1 (it touches the block at step 14) on MJX beside gymnasium-robotics and the
    C twin on the same options: the gripper's worst error to the reference over 50 steps, and before
    the touch the block's worst error to the reference and MJX's worst error to the C twin."""
    env, step, host = setup("FetchPush", **config)
    f = fixture("FetchPush")
    e = 1  # this episode touches the block at step 14
    st = start(env, f, "rand", e)
    host.reset_to(f["rand_object_xy"][e], f["rand_goal"][e])
    ref = f["rand_obs"][e]
    touch = int(np.argmax(f["rand_touch"][e]))
    grip_err, obj_err_pre, host_err = 0.0, 0.0, 0.0
    for t, a in enumerate(f["rand_actions"][e]):
        st = step(st, jnp.asarray(a, jnp.float32))
        o = np.asarray(st.obs["observation"])
        h = host.step(a)
        grip_err = max(grip_err, np.abs(o[:3] - ref[t + 1, :3]).max())
        if t + 1 < touch:  # after contact the trajectories drift apart (chaotic contact)
            obj_err_pre = max(obj_err_pre, np.abs(o[3:6] - ref[t + 1, 3:6]).max())
            host_err = max(host_err, np.abs(o[:6] - h[:6]).max())
    return grip_err, obj_err_pre, host_err


def test_push_random_actions_match_reference():
    grip_err, obj_err_pre, host_err = push_random_episode_errors()
    # Before the block is touched MJX follows MuJoCo C to ~5e-7 m (the fingers rest on the table:
    # with MJX's own box-box contacts it was 0.8 mm; envs/fetch/contacts.py)
    assert grip_err < 3e-3 and obj_err_pre < 1e-3 and host_err < 1e-5, (grip_err, obj_err_pre, host_err)


def test_fast_physics_follows_the_c_engine_on_the_same_options():
    """``FAST_PHYSICS`` (10 substeps of 4 ms, a 4-step line search): MJX still follows MuJoCo C on the
    same options before contact; the longer substep costs the gripper a few mm against
    gymnasium-robotics' 20 substeps (3.65 mm here, 4.22 mm worst of the 8 random episodes; 0.85 mm here
    at the default; envs/fetch/README.md)."""
    assert dict(FAST_PHYSICS) == {"substeps": 10, "ls_iterations": 4}
    grip_err, obj_err_pre, host_err = push_random_episode_errors(**FAST_PHYSICS)
    assert 2e-3 < grip_err < 6e-3 and obj_err_pre < 1e-3 and host_err < 1e-5, (grip_err, obj_err_pre, host_err)


def test_finger_condim_3_keeps_the_exact_contacts_in_their_slots():
    """``finger_condim=3`` moves the finger pairs into MJX's condim-3 contact group, so their slots
    move; the exact finger-table contacts must follow them.  With FAST_PHYSICS, the fingers resting
    on the table, MJX follows MuJoCo C on the same model to 4e-7 m before the touch, and the model has
    Push's 108 constraint rows instead of 140 (envs/fetch/README.md, "Levers with no env field")."""
    from mujoco import mjx

    env, _, _ = setup("FetchPush", finger_condim=3, **FAST_PHYSICS)
    assert mjx.make_data(env.mj_model)._impl.efc_J.shape[0] == 108
    assert mjx.make_data(setup("FetchPush")[0].mj_model)._impl.efc_J.shape[0] == 140
    grip_err, obj_err_pre, host_err = push_random_episode_errors(finger_condim=3, **FAST_PHYSICS)
    assert 2e-3 < grip_err < 6e-3 and obj_err_pre < 1e-3 and host_err < 1e-5, (grip_err, obj_err_pre, host_err)
    for bad in (2, 3.0, True):
        with pytest.raises(ValueError, match="finger_condim must be one of"):
            envs.make("FetchPush", finger_condim=bad)


def test_push_scripted_success_matches_reference():
    env, step, _ = setup("FetchPush")
    f = fixture("FetchPush")
    same = 0
    for e in range(3):
        st = start(env, f, "scr", e)
        for t in range(50):
            st = step(st, policy(scripted.push, st, t))
        same += float(st.info["is_success"]) == f["scr_success"][e]
    assert same >= 2


def constrained_forward(m, d, after_collision):
    """MJX's forward dynamics through the constraint solve at the C state ``d`` (float32 matmuls at
    full precision), with ``after_collision`` (a contact rewrite, or None) after its collision stage."""
    from mujoco import mjx

    from envs.fetch import kinematics
    mx = mjx.put_model(m)
    fwd = kinematics.make_fwd_position(mx, lambda x: mjx.kinematics(mx, x), after_collision)

    def run(x):
        x = mjx.fwd_acceleration(mx, mjx.fwd_actuation(mx, mjx.fwd_velocity(mx, fwd(x))))
        return mjx.solve(mx, x)
    with jax.default_matmul_precision("highest"):
        return jax.jit(run)(mjx.put_data(m, d))


def test_exact_finger_table_contacts_match_mujoco_c():
    """``envs.fetch.contacts``: at a state of Push random episode 6 where both fingers lie on the
    table (step 32), the rewritten finger-table contacts are MuJoCo C's (same points, distances,
    normals), and the constrained accelerations follow C's, where MJX's own box-box contacts
    miss one finger and give accelerations up to 3x off."""
    import mujoco

    from envs.fetch import contacts, model as fm

    f = fixture("FetchPush")
    host = HostFetch("FetchPush")
    m, d = host.m, host.d
    host.reset_to(f["rand_object_xy"][6], f["rand_goal"][6])
    for a in f["rand_actions"][6][:32]:
        host.step(a)
    mujoco.mj_forward(m, d)
    margin = 1e-3  # the finger-table pairs' margin
    name = lambda g: mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, int(g))
    c_contacts = sorted((name(c.geom1), float(c.pos[0]), float(c.pos[1]), float(c.pos[2]), float(c.dist))
                        for c in d.contact[:d.ncon] if "finger" in name(c.geom1) and name(c.geom2) == "table0")
    assert len(c_contacts) == 7  # 3 + 4 corners within the margin

    fix = contacts.make_finger_table_contacts(m, fm.FINGER_GEOMS, fm.TABLE_BODY)
    fixed, plain = constrained_forward(m, d, fix), constrained_forward(m, d, None)
    con = fixed._impl.contact
    geoms, dist, pos, frame = (np.asarray(x) for x in (con.geom, con.dist, con.pos, con.frame))
    table = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "table0")
    for finger in fm.FINGER_GEOMS:  # the host-side slot layout is MJX's
        g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, finger)
        slots = contacts.contact_slots(m, g, table)
        assert len(slots) == 4 and (geoms[slots] == [g, table]).all()
    ours = sorted((name(g1), float(p[0]), float(p[1]), float(p[2]), float(dd))
                  for (g1, g2), dd, p in zip(geoms, dist, pos)
                  if "finger" in name(g1) and name(g2) == "table0" and dd <= margin)
    assert [o[0] for o in ours] == [c[0] for c in c_contacts]
    np.testing.assert_allclose([o[1:] for o in ours], [c[1:] for c in c_contacts], atol=2e-5)
    finger_rows = [i for i, (g1, g2) in enumerate(geoms) if "finger" in name(g1) and name(g2) == "table0"]
    np.testing.assert_allclose(frame[finger_rows, 0], np.tile([0.0, 0.0, -1.0], (8, 1)), atol=1e-6)
    qacc_c = d.qacc[:9]
    err = lambda x: np.abs(np.asarray(x.qacc[:9]) - qacc_c).max() / np.abs(qacc_c).max()
    assert err(fixed) < 0.05 < 0.5 < err(plain), (err(fixed), err(plain))


def test_exact_finger_table_contacts_reject_bad_geoms():
    from envs.fetch import contacts

    m = HostFetch("FetchReach").m
    with pytest.raises(ValueError, match="not a box geom"):
        contacts.make_finger_table_contacts(m, ["no_such_finger"], "table0")
    with pytest.raises(ValueError, match="not a box geom"):
        contacts.make_finger_table_contacts(m, ["robot0:r_gripper_finger_link"], "floor0")


def _finger_block_states(episodes):
    """Geom poses and MuJoCo C's finger-block contacts at every env step of FetchPush scripted
    episodes where a finger touches the block (within the pairs' margin)."""
    import mujoco

    from envs.fetch import model as fm
    f = fixture("FetchPush")
    host = HostFetch("FetchPush")
    m, d = host.m, host.d
    gid = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n)
    obj, fingers = gid(fm.OBJECT_GEOM), [gid(n) for n in fm.FINGER_GEOMS]
    out = []
    for e in episodes:
        o = host.reset_to(f["scr_object_xy"][e], f["scr_goal"][e])
        for t in range(50):
            o = host.step(scripted.push(np, o, f["scr_goal"][e], t))
            mujoco.mj_forward(m, d)
            per_finger = [[(c.pos.copy(), float(c.dist), c.frame[:3].copy()) for c in d.contact[:d.ncon]
                           if (int(c.geom1), int(c.geom2)) == (g, obj)] for g in fingers]
            if any(per_finger):
                out.append((d.geom_xpos[fingers].copy(), d.geom_xmat[fingers].reshape(2, 3, 3).copy(),
                            d.geom_xpos[obj].copy(), d.geom_xmat[obj].reshape(3, 3).copy(), per_finger))
    return m, fingers, obj, out


def test_box_box_gives_mujoco_c_finger_block_contacts():
    """``contacts.box_box`` on the geom poses of every finger-block contact state of 10 scripted
    FetchPush episodes: MuJoCo C's contact count (where C has <= 4), points to 20 um, distances
    to 2 um and its normal, where MJX's own collider drops contacts inside the 1 mm margin and
    repeats points."""
    from envs.fetch import contacts

    m, fingers, obj, states = _finger_block_states(range(10))
    assert len(states) > 50
    (pair,) = [i for i in range(m.npair) if (m.pair_geom1[i], m.pair_geom2[i]) == (fingers[0], obj)]
    margin = float(m.pair_margin[pair])
    assert margin == pytest.approx(1e-3)
    run = jax.jit(jax.vmap(lambda pa, ra, pb, rb: contacts.box_box(
        pa, ra, jnp.asarray(m.geom_size[fingers[0]], jnp.float32), pb, rb,
        jnp.asarray(m.geom_size[obj], jnp.float32), margin)))
    stack = lambda i: jnp.asarray(np.stack([s[i] for s in states]), jnp.float32)
    checked = in_margin = 0
    for k in (0, 1):
        dist, pos, normal = (np.asarray(x) for x in run(stack(0)[:, k], stack(1)[:, k], stack(2), stack(3)))
        for i, s in enumerate(states):
            c = s[4][k]
            ours = dist[i] <= margin
            assert ours.sum() == min(len(c), 4), (i, k, len(c), ours.sum())
            if not c or len(c) > 4:
                continue
            for p, dd, n in c:
                j = np.argmin(np.linalg.norm(pos[i][ours] - p, axis=-1))
                np.testing.assert_allclose(pos[i][ours][j], p, atol=2e-5)
                assert abs(dist[i][ours][j] - dd) < 2e-6
                np.testing.assert_allclose(normal[i], n, atol=1e-4)
                in_margin += dd > 0
            checked += 1
    assert checked > 60 and in_margin > 5  # contacts C keeps within the margin are among them


def test_box_box_hand_built_cases():
    """Known answers: two face-to-face boxes 0.5 mm apart (within a 1 mm margin) touch at the four
    corners of their overlap; 2 mm apart nothing; two crossed edges touch once, midway."""
    from envs.fetch import contacts

    eye, h = jnp.eye(3), jnp.full(3, 0.5)
    bb = jax.jit(contacts.box_box, static_argnames="ncon")
    dist, pos, n = bb(jnp.zeros(3), eye, h, jnp.array([1.0005, 0.5, 0.0]), eye, h, 1e-3)
    np.testing.assert_allclose(dist, np.full(4, 5e-4), atol=1e-6)
    np.testing.assert_allclose(n, [1, 0, 0], atol=1e-6)
    np.testing.assert_allclose(sorted(map(tuple, np.round(np.asarray(pos), 5))),
                               [(0.50025, 0.0, -0.5), (0.50025, 0.0, 0.5), (0.50025, 0.5, -0.5), (0.50025, 0.5, 0.5)],
                               atol=1e-5)
    dist, _, _ = bb(jnp.zeros(3), eye, h, jnp.array([1.002, 0.5, 0.0]), eye, h, 1e-3)
    assert (np.asarray(dist) == contacts.INACTIVE).all()
    c, s = np.cos(np.pi / 4), np.sin(np.pi / 4)
    ry = jnp.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])  # A: its top edge runs along y at z = sqrt(0.5)
    rx = jnp.array([[1, 0, 0], [0, c, -s], [0, s, c]])  # B: its bottom edge runs along x
    top = np.sqrt(0.5)
    dist, pos, n = bb(jnp.zeros(3), ry, h, jnp.array([0.0, 0.0, 2 * top - 2e-4]), rx, h, 1e-3)
    np.testing.assert_allclose(dist, [-2e-4, 1, 1, 1], atol=2e-6)
    np.testing.assert_allclose(pos[0], [0, 0, top - 1e-4], atol=2e-6)
    np.testing.assert_allclose(n, [0, 0, 1], atol=1e-5)


def test_exact_object_contacts_follow_mujoco_c():
    """The env's contact rewrite at a state of Push scripted episode 0 (step 10: a finger pressing
    the block, which tilts into the table): every contact of the block is MuJoCo C's, and the
    constrained accelerations follow C's, where MJX's own box-box contacts (one table-block
    point repeated, points on the reference face) give accelerations ~1.1x off."""
    import mujoco

    from envs.fetch import contacts, model as fm

    f = fixture("FetchPush")
    host = HostFetch("FetchPush")
    m, d = host.m, host.d
    o = host.reset_to(f["scr_object_xy"][0], f["scr_goal"][0])
    for t in range(11):
        o = host.step(scripted.push(np, o, f["scr_goal"][0], t))
    mujoco.mj_forward(m, d)
    name = lambda g: mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, int(g))
    block = lambda g1, g2: "object0" in (name(g1), name(g2))
    c_contacts = sorted((name(c.geom1), name(c.geom2), *np.round(c.pos, 4), round(float(c.dist), 4))
                        for c in d.contact[:d.ncon] if block(c.geom1, c.geom2))
    assert {c[0] for c in c_contacts} == {"robot0:l_gripper_finger_link", "table0"}
    table_only = contacts.make_finger_table_contacts(m, fm.FINGER_GEOMS, fm.TABLE_BODY)
    fixed, plain = constrained_forward(m, d, envs.make("FetchPush")._contact_fix), constrained_forward(m, d, table_only)
    con = fixed._impl.contact
    geoms, dist, pos = (np.asarray(x) for x in (con.geom, con.dist, con.pos))
    ours = sorted((name(g1), name(g2), *np.round(p, 4), round(float(dd), 4))
                  for (g1, g2), dd, p in zip(geoms, dist, pos) if block(g1, g2) and dd <= 1e-3)
    assert [o[:2] for o in ours] == [c[:2] for c in c_contacts]
    np.testing.assert_allclose([o[2:] for o in ours], [c[2:] for c in c_contacts], atol=2e-4)
    err = lambda x: np.abs(np.asarray(x.qacc) - d.qacc).max() / np.abs(d.qacc).max()
    assert err(fixed) < 0.02 < 0.5 < err(plain), (err(fixed), err(plain))


def test_box_pair_contacts_reject_bad_pairs():
    from envs.fetch import contacts

    m = HostFetch("FetchPush").m
    with pytest.raises(ValueError, match="not a box geom"):
        contacts.make_box_pair_contacts(m, [("floor0", "object0")])
    with pytest.raises(ValueError, match="expected 4 consecutive"):  # no such pair in the model
        contacts.make_box_pair_contacts(m, [("robot0:r_gripper_finger_link", "robot0:l_gripper_finger_link")])
    m = HostFetch("FetchSlide").m
    with pytest.raises(ValueError, match="not a box geom"):  # the puck: a cylinder (a prism collides)
        contacts.make_box_pair_contacts(m, [("robot0:r_gripper_finger_link", "object0")])


# ------------------------------------------------------------------ FetchPickAndPlace
def test_pick_and_place_scripted_grasp_matches_reference():
    env, step, host = setup("FetchPickAndPlace")
    assert env.spec.action_space == Box(-1.0, 1.0, (4,))  # the gripper is free: no inert dim
    f = fixture("FetchPickAndPlace")
    e = 0
    st = start(env, f, "scr", e)
    o = host.reset_to(f["scr_object_xy"][e], f["scr_goal"][e])
    worst = 0.0
    for t in range(50):
        a = policy(scripted.pick_and_place, st, t)
        st = step(st, a)
        o = host.step(np.asarray(a))
        worst = max(worst, np.abs(np.asarray(st.obs["observation"])[:11] - o[:11]).max())
    assert st.sim.kin_qpos is not None                 # stale kinematics as gymnasium-robotics
    assert float(st.info["is_success"]) == f["scr_success"][e] == 1.0
    np.testing.assert_allclose(np.asarray(st.obs["achieved_goal"]), f["scr_achieved"][e], atol=0.02)
    assert worst < 5e-3, worst


def test_parity_benchmark_host_only_replays_the_reference(tmp_path):
    """``benchmarks.fetch_parity --host-only``: the C twin alone on recorded Reach episodes,
    within the documented parity (gripper <= 3 mm over 50 random steps, scripted successes
    as the reference); a physics option reaches the twin (10 substeps: a larger error)."""
    import json
    import sys

    from benchmarks import fetch_parity

    def run(config, name):
        out = tmp_path / name
        argv = ["fetch_parity", "--host-only", "--tasks", "FetchReach", "--scripted", "3",
                "--config", config, "--out", str(out)]
        old, sys.argv = sys.argv, argv
        try:
            fetch_parity.main()
        finally:
            sys.argv = old
        return json.loads(out.read_text())["tasks"]["FetchReach"]["host_c_engine"]

    base, coarse = run("{}", "base.json"), run("{'substeps': 10}", "sub10.json")
    assert base["rand_grip_max_err_mm_worst"] < 3.0
    assert base["scripted_success"] == base["scripted_success_ref"] == 1.0
    assert base["scripted_episodes"] == 3
    assert base["rand_grip_max_err_mm_worst"] < coarse["rand_grip_max_err_mm_worst"] < 8.0


def test_parity_benchmark_host_patch_changes_only_what_it_names(tmp_path):
    """``--host-patch`` edits the C twin's compiled model: each finger pair's condim (and no other
    pair's), the cone, the solver, iterations and tolerance; bad keys and values are errors, and the
    CLI refuses them (and the patch without ``--host-only``) before any replay.  Through the CLI it
    reaches the replay: in Reach's random episodes 2, 4 and 5 (from 0) the fingers touch the table,
    whose torsional friction condim 3 drops (episode 5: 0.39 -> 2.49 mm); the other five never do."""
    import json
    import sys

    import mujoco

    from benchmarks import fetch_parity
    from envs.fetch import model as fm
    from envs.fetch.host import HostFetch

    m = HostFetch("FetchPush").m
    before = m.pair_dim.copy()
    names = [fetch_parity._pair_names(m, i) for i in range(m.npair)]
    for key, other, condim in (("finger_table_condim", fm.TABLE_BODY, 3), ("finger_object_condim", fm.OBJECT_GEOM, 6)):
        fetch_parity.patch_host_model(m, {key: condim})
        touched = [i for i, (g1, g2) in enumerate(names) if g1 in fm.FINGER_GEOMS and g2 == other]
        assert len(touched) == 2 and all(m.pair_dim[i] == condim for i in touched), key
        assert all(m.pair_dim[i] == before[i] for i in range(m.npair) if i not in touched), key
        m.pair_dim[:] = before
    fetch_parity.patch_host_model(m, {"cone": "elliptic", "solver": "cg", "iterations": 32, "tolerance": 1e-6})
    assert (m.opt.cone, m.opt.solver, m.opt.iterations) == (mujoco.mjtCone.mjCONE_ELLIPTIC, mujoco.mjtSolver.mjSOL_CG, 32)
    assert m.opt.tolerance == pytest.approx(1e-6)
    for bad in ({"condim": 3}, {"cone": "round"}, {"iterations": 0}, {"iterations": True}, {"tolerance": -1.0},
                {"finger_table_condim": True}, {"finger_table_condim": 3.0}, ["cone"]):
        with pytest.raises(ValueError, match="--host-patch"):
            fetch_parity.patch_host_model(m, bad)
    with pytest.raises(ValueError, match="FetchReach has no object"):
        fetch_parity.check_host_patch({"finger_object_condim": 3}, ["FetchPush", "FetchReach"])

    def run(*flags):
        out = tmp_path / f"patch{len(flags)}.json"
        old, sys.argv = sys.argv, ["fetch_parity", "--tasks", "FetchReach", "--scripted", "1", *flags, "--out", str(out)]
        try:
            fetch_parity.main()
        finally:
            sys.argv = old
        return json.loads(out.read_text())

    for flags in (["--host-patch", "{'cone': 'elliptic'}"],  # no --host-only
                  ["--host-only", "--host-patch", "{'cone': 'round'}"],
                  ["--host-only", "--host-patch", "{'finger_object_condim': 3}"]):  # Reach has no object
        with pytest.raises(SystemExit):
            run(*flags)
    assert not list(tmp_path.iterdir())  # refused before any replay
    base, patched = run("--host-only"), run("--host-only", "--host-patch", "{'finger_table_condim': 3}")
    assert patched["host_patch"] == {"finger_table_condim": 3}
    a, b = (r["tasks"]["FetchReach"]["host_c_engine"]["rand_grip_max_err_mm"] for r in (base, patched))
    assert [a[i] for i in (0, 1, 3, 6, 7)] == [b[i] for i in (0, 1, 3, 6, 7)]  # they never touch the table
    assert b[5] > a[5] + 1.0


def test_parity_benchmark_sequential_equals_vmapped(tmp_path):
    """``benchmarks.fetch_parity --sequential`` (episodes one after another, the CPU route
    around jaxlib's batched-Cholesky deadlock on Slide) scores MJX as the vmapped batch does."""
    import json
    import sys

    from benchmarks import fetch_parity

    def run(*flags):
        out = tmp_path / f"parity{len(flags)}.json"
        old, sys.argv = sys.argv, ["fetch_parity", "--tasks", "FetchReach", "--scripted", "2", *flags,
                                   "--out", str(out)]
        try:
            fetch_parity.main()
        finally:
            sys.argv = old
        return json.loads(out.read_text())

    batched, sequential = run(), run("--sequential")
    assert (batched["sequential"], sequential["sequential"]) == (False, True)
    a, b = batched["tasks"]["FetchReach"]["mjx"], sequential["tasks"]["FetchReach"]["mjx"]
    assert a["scripted_episodes"] == b["scripted_episodes"] == 2
    assert a["scripted_success"] == b["scripted_success"] == 1.0
    np.testing.assert_allclose(b["rand_grip_max_err_mm"], a["rand_grip_max_err_mm"], atol=2e-3)  # mm, rounded to 1e-3
    assert a["rand_grip_max_err_mm_worst"] < 3.0
