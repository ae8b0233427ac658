"""The Fetch-specialised kinematics (envs/fetch/kinematics.py) against ``mjx.kinematics``.

CPU cost: one jitted comparison per task (``mjx.kinematics`` and ours in one function,
unbatched, ~5-20 s to compile), called on random states and on states of C-engine
episodes (``HostFetch``, no compile); the env trajectory test (two unbatched
``env.step`` compiles, ~25-45 s each) runs FetchPickAndPlace only: free joint, finger
servos, stale kinematics, finger-table and object-table contacts (from step 3) in one task.
"""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

import envs
from envs.fetch import model as fm
from envs.fetch import scripted
from envs.fetch.host import HostFetch
from envs.fetch.kinematics import make_kinematics

TASKS = ("FetchReach", "FetchPush", "FetchSlide", "FetchPickAndPlace")
# every field mjx.kinematics (MJX 3.17 smooth.kinematics) writes
KIN_FIELDS = ("qpos", "xanchor", "xaxis", "xpos", "xquat", "xmat", "xipos", "ximat",
              "geom_xpos", "geom_xmat", "site_xpos", "site_xmat")
ATOL = 1e-5


def _states(fetch, rng, n_random=6, n_steps=6):
    """(qpos, mocap_pos, mocap_quat) in float64: random ones and C-engine episode states."""
    m = fetch.mj_model
    out = []
    for _ in range(n_random):  # wide joint angles, unnormalised free-joint / mocap quaternions
        q = fetch.init_qpos + rng.uniform(-2.0, 2.0, m.nq)
        out.append((q, rng.normal(1.0, 0.3, (1, 3)), rng.normal(0.0, 1.0, (1, 4))))
    host = HostFetch(fetch.task.name, fetch=fetch)
    g0 = fetch.initial_gripper_xpos
    obs = host.reset_to(g0[:2] + [0.06, 0.04], g0 + [0.05, 0.0, 0.0])
    ctrl = {"FetchReach": scripted.reach, "FetchPush": scripted.push,
            "FetchSlide": scripted.slide, "FetchPickAndPlace": scripted.pick_and_place}[fetch.task.name]
    for t in range(n_steps):
        a = ctrl(np, obs, host.goal, t) + rng.uniform(-0.3, 0.3, 4)
        obs = host.step(a)
        out.append((host.d.qpos.copy(), host.d.mocap_pos.copy(), host.d.mocap_quat.copy()))
    return out


@pytest.mark.parametrize("task", TASKS)
def test_kinematics_matches_mjx(task):
    fetch = fm.build(task)
    m = fetch.mj_model
    mx, d0 = mjx.put_model(m), mjx.make_data(m)
    fast = make_kinematics(m)

    @jax.jit
    def both(qpos, mocap_pos, mocap_quat):
        d = d0.replace(qpos=qpos, mocap_pos=mocap_pos, mocap_quat=mocap_quat)
        return fast(d), mjx.kinematics(mx, d)

    rng = np.random.default_rng(0)
    for qpos, mp, mq in _states(fetch, rng):
        args = [jnp.asarray(x, jnp.float32) for x in (qpos, mp, mq)]
        ours, ref = both(*args)
        for name in KIN_FIELDS:
            a, b = np.asarray(getattr(ours, name)), np.asarray(getattr(ref, name))
            assert a.shape == b.shape, name
            np.testing.assert_allclose(a, b, rtol=0, atol=ATOL, err_msg=name)
        # nothing else in Data differs (every field mjx.kinematics writes is in KIN_FIELDS)
        for (path, a), b in zip(jax.tree_util.tree_leaves_with_path(ours), jax.tree.leaves(ref)):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=ATOL,
                                       err_msg=jax.tree_util.keystr(path))
    # the comparison is not vacuous: the fields really were written
    assert not np.allclose(np.asarray(ref.xpos), np.asarray(d0.xpos))
    if task != "FetchReach":
        assert np.isclose(np.linalg.norm(np.asarray(ref.qpos)[-4:]), 1.0, atol=1e-6)  # normalised


# float32 rounding noise through 20 substeps of contact dynamics per env step: measured over
# these 6 steps, fast vs MJX kinematics differ by <= 2.3e-6 (qpos), 3e-5 (qvel), 1.5e-3
# (qacc_warmstart, |values| up to 130); the MJX path against itself from a start perturbed
# by 1e-7 in qpos differs as much (<= 3.3e-6, 4.4e-5, 3.5e-3).
TRAJ_ATOL = {"qpos": 2e-5, "qvel": 3e-4, "qacc_warmstart": 2e-2, "kin_qpos": 2e-5, "goal": 0.0}


@pytest.mark.slow
def test_env_fast_kinematics_same_trajectory():
    task = "FetchPickAndPlace"
    fast, slow = envs.make(task), envs.make(task, fast_kinematics=False)
    assert fast.config.fast_kinematics and not slow.config.fast_kinematics
    step_fast, step_slow = jax.jit(fast.step), jax.jit(slow.step)
    g0 = fast.initial_gripper_xpos
    s_fast = s_slow = fast.reset_to(jnp.asarray(g0[:2] + [0.06, 0.0], jnp.float32),
                                    jnp.asarray(g0 + [0.1, 0.0, 0.1], jnp.float32))
    rng = np.random.default_rng(1)
    for t in range(6):  # down onto the table (fingers touch it from step 3), fingers open / close
        a = jnp.asarray([0.3, 0.0, -1.0, 1.0 if t < 3 else -1.0] + rng.uniform(-0.2, 0.2, 4),
                        jnp.float32)
        s_fast, s_slow = step_fast(s_fast, a), step_slow(s_slow, a)
        for name, tol in TRAJ_ATOL.items():
            x, y = (np.asarray(getattr(s.sim, name)) for s in (s_fast, s_slow))
            np.testing.assert_allclose(x, y, rtol=0, atol=tol, err_msg=f"step {t}: {name}")
        for k in s_fast.obs:
            np.testing.assert_allclose(np.asarray(s_fast.obs[k]), np.asarray(s_slow.obs[k]),
                                       rtol=0, atol=1e-5, err_msg=f"step {t}: obs {k}")
        assert float(s_fast.info["physics_error"]) == 0.0
    moved = np.abs(np.asarray(s_fast.sim.qpos) - np.asarray(fast.reset_to(
        jnp.asarray(g0[:2] + [0.06, 0.0], jnp.float32), jnp.asarray(g0, jnp.float32)).sim.qpos))
    assert moved.max() > 0.01  # the arm really moved


def test_fast_kinematics_config_is_validated():
    with pytest.raises(ValueError, match="fast_kinematics"):
        envs.make("FetchReach", fast_kinematics=1)


@pytest.mark.parametrize("xml, word", [
    ('<mujoco><worldbody><body><joint type="ball"/><geom size=".1"/></body></worldbody></mujoco>', "ball joint"),
    ('<mujoco><worldbody><body mocap="true"><body><joint type="hinge"/><geom size=".1"/></body></body>'
     '</worldbody></mujoco>', "attached to a mocap body"),
])
def test_unsupported_model_structure_is_a_clear_error(xml, word):
    with pytest.raises(ValueError, match=word):
        make_kinematics(mujoco.MjModel.from_xml_string(xml))
