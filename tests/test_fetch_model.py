"""Fetch model building and parity of the edited model (MuJoCo C engine; no MJX compile).

The reference numbers come from gymnasium-robotics 1.4.2 / mujoco 3.8 via
scripts/record_fetch_reference.py (tests/fixtures/fetch).
"""

import json
from pathlib import Path

import mujoco
import numpy as np
import pytest

import envs
from envs.fetch import model as fm
from envs.fetch import scripted
from envs.fetch.host import HostFetch

FIX = Path(__file__).parent / "fixtures" / "fetch"
TASKS = list(fm.TASKS)


def fixture(task):
    return np.load(FIX / f"{task}.npz")


@pytest.fixture(scope="module")
def hosts():
    return {t: HostFetch(t) for t in TASKS}


def test_assets_found():
    assert (fm.asset_dir() / "fetch" / "shared.xml").is_file()


def test_edits_are_named_once_with_reasons():
    names = [e.name for e in fm.EDITS]
    assert len(names) == len(set(names))
    assert all(len(e.reason) > 20 for e in fm.EDITS)


@pytest.mark.parametrize("task", TASKS)
def test_settled_start_matches_reference(task, hosts):
    f = fixture(task)
    h = hosts[task]
    np.testing.assert_allclose(h.fetch.initial_gripper_xpos, f["init_gripper_xpos"], atol=1e-3)
    if fm.TASKS[task].has_object:
        assert abs(h.fetch.height_offset - float(f["height_offset"])) < 1e-3
    # frozen joints removed: only the 7 arm joints, 2 fingers (+ the object's free joint)
    m = h.m
    assert m.nv == (9 + 6 if fm.TASKS[task].has_object else 9)
    for name in fm.FROZEN_JOINTS:
        assert mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name) == -1


@pytest.mark.parametrize("task", TASKS)
def test_only_explicit_contact_pairs(task, hosts):
    m = hosts[task].m
    assert not m.geom_contype.any() and not m.geom_conaffinity.any()
    ours = {frozenset((mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, m.pair_geom1[i]),
                       mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, m.pair_geom2[i])))
            for i in range(m.npair)}
    # every pair that touched in more than 1% of the reference's recorded steps is modelled,
    # except the gripper link vs the table: in the survey it only happens once the block has
    # fallen off the table (282 of 282 steps, scripted Push chasing it; the episode is lost)
    # and the upper arm vs the head (self-contact with the gripper raised high for goals in
    # the air: 128 of 10,400 PickAndPlace steps; the head is frozen and collides with nothing)
    left_out = {"<table0>|robot0:gripper_link", "robot0:head_pan_link|robot0:upperarm_roll_link"}
    ref = json.loads((FIX / "reference.json").read_text())
    steps = ref["contact_survey_steps"][task]
    for pair, n in ref["contact_pairs_steps"][task].items():
        if "base_link" in pair or n < 0.01 * steps or pair in left_out:
            continue
        names = frozenset(p.strip("<>") for p in pair.split("|"))
        assert names in ours, pair


def test_mixed_contact_params_match_mujoco():
    """Our explicit pairs carry what MuJoCo's own geom mixing gives (finger vs block)."""
    task = fm.TASKS["FetchPush"]
    m = fm.load_semantic_spec(task).compile()
    a = fm._geom_params(m, fm.FINGER_GEOMS[0])
    b = fm._geom_params(m, fm.OBJECT_GEOM)
    mixed = fm.mixed_contact_params(a, b)
    d = fm.env_setup(task, m)
    grip = d.site_xpos[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, fm.GRIP_SITE)]
    adr = m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, fm.OBJECT_JOINT)]
    d.qpos[adr:adr + 3] = grip + [0, 0.02, 0.0]  # block pressed against the right finger
    mujoco.mj_forward(m, d)
    f0 = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, fm.FINGER_GEOMS[0])
    o = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, fm.OBJECT_GEOM)
    hits = [c for c in d.contact[: d.ncon] if {c.geom1, c.geom2} == {f0, o}]
    assert hits, "expected a finger-block contact"
    c = hits[0]
    assert c.dim == mixed["condim"]
    np.testing.assert_allclose(c.friction, mixed["friction"])
    np.testing.assert_allclose(c.solref, mixed["solref"])
    np.testing.assert_allclose(c.solimp, mixed["solimp"])
    assert np.isclose(c.includemargin, mixed["margin"] - mixed["gap"])


def test_puck_prism_keeps_cylinder_inertia(hosts):
    m = hosts["FetchSlide"].m
    b = m.geom_bodyid[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, fm.OBJECT_GEOM)]
    r, h = 0.025, 0.02
    np.testing.assert_allclose(m.body_mass[b], 2.0)
    np.testing.assert_allclose(sorted(m.body_inertia[b]), sorted([2 * r * r / 2, 2 * (3 * r * r + 4 * h * h) / 12,
                                                                   2 * (3 * r * r + 4 * h * h) / 12]), rtol=1e-6)
    v = fm.prism_vertices(r, h, 16)
    assert v.shape == (32, 3) and np.isclose(np.abs(v[:, 2]).max(), h)


@pytest.mark.parametrize("task", TASKS)
def test_edited_model_follows_reference_random_actions(task, hosts):
    """Same start, same random actions, 50 steps: gripper within 3 mm, object exact before contact."""
    f, h = fixture(task), hosts[task]
    for e in range(4):
        obs = [h.reset_to(f["rand_object_xy"][e], f["rand_goal"][e])]
        obs += [h.step(a) for a in f["rand_actions"][e]]
        obs = np.array(obs)
        ref = f["rand_obs"][e]
        assert np.abs(obs[:, :3] - ref[:, :3]).max() < 3e-3
        if fm.TASKS[task].has_object:
            touch = f["rand_touch"][e]
            k = int(np.argmax(touch)) if touch.any() else len(touch)
            if k > 0:
                assert np.abs(obs[:k, 3:6] - ref[:k, 3:6]).max() < 2e-3


@pytest.mark.parametrize("task", TASKS)
def test_edited_model_scripted_success_matches_reference(task, hosts):
    f, h = fixture(task), hosts[task]
    ctrl = scripted.CONTROLLERS[task]
    n = 40
    ours = []
    for e in range(n):
        o = h.reset_to(f["scr_object_xy"][e], f["scr_goal"][e])
        for t in range(50):
            o = h.step(ctrl(np, o, h.goal, t))
        ours.append(float(np.linalg.norm(h.achieved_goal(o) - h.goal) < 0.05))
    ref = f["scr_success"][:n]
    assert abs(np.mean(ours) - ref.mean()) <= 0.1
    # contact-rich outcomes are chaotic: per-episode agreement is lower than rate agreement
    assert np.mean(np.array(ours) == ref) >= 0.7


def test_edited_model_puck_strike_distance(hosts):
    f, h = fixture("FetchSlide"), hosts["FetchSlide"]
    g0 = h.fetch.initial_gripper_xpos
    for off, ref in zip(f["strike_offsets"], f["strike_travel"]):
        goal = g0 + [0.6, 0, 0]
        o = h.reset_to(g0[:2] + [off, 0], goal)
        start = o[3:5].copy()
        for t in range(50):
            o = h.step(scripted.strike(np, o, goal, t))
        travel = np.linalg.norm(o[3:5] - start)
        assert abs(travel - ref) <= 0.15 * ref, (off, travel, ref)


def test_config_validation_names_the_field():
    with pytest.raises(ValueError, match="iterations"):
        envs.make("FetchPush", iterations=0)
    with pytest.raises(ValueError, match="substeps"):
        envs.make("FetchReach", substeps=-3)
    with pytest.raises(ValueError, match="physics_limit"):
        envs.make("FetchSlide", physics_limit=float("nan"))
    with pytest.raises(ValueError, match="weld_bias"):
        envs.make("FetchReach", weld_bias=1)
    with pytest.raises(ValueError, match="bogus"):
        envs.make("FetchPickAndPlace", bogus=1)


def test_scripted_controllers_agree_between_numpy_and_jax():
    import jax.numpy as jnp

    rng = np.random.default_rng(0)
    for task, ctrl in scripted.CONTROLLERS.items():
        dim = 10 if task == "FetchReach" else 25
        for t in (0, 21, 40):
            obs = rng.normal(0.5, 0.2, dim).astype(np.float32)
            goal = rng.normal(0.5, 0.2, 3).astype(np.float32)
            a_np = ctrl(np, obs, goal, t)
            a_jx = np.asarray(ctrl(jnp, jnp.asarray(obs), jnp.asarray(goal), t))
            assert a_np.shape == (4,) and np.all(np.abs(a_np) <= 1.0)
            np.testing.assert_allclose(a_np, a_jx, atol=1e-5)
