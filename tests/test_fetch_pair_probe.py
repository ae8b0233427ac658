"""benchmarks.fetch_pair_probe and the C twin's snapshot / restore it relies on: exact continuation,
the counterfactual of a puck strike (gliding pairs carry no effect of their action), the summary by
hand, and the CLI's output and errors."""

import json

import numpy as np
import pytest

from benchmarks import fetch_pair_probe as probe
from envs.fetch import scripted
from envs.fetch.host import HostFetch


def test_host_restore_continues_the_episode_exactly():
    # PickAndPlace: free fingers and the stale kinematics that step reads (kin_qpos)
    f = np.load(probe.FIXTURES / "FetchPickAndPlace.npz")
    host = HostFetch("FetchPickAndPlace")
    host.reset_to(f["rand_object_xy"][0], f["rand_goal"][0])
    acts = f["rand_actions"][0]
    for a in acts[:20]:
        at_snapshot = host.step(a)
    snap = host.snapshot()
    first = [host.step(a) for a in acts[20:35]]
    host.reset_to(f["rand_object_xy"][1], f["rand_goal"][1])  # another episode in between
    np.testing.assert_array_equal(host.restore(snap), at_snapshot)
    np.testing.assert_array_equal([host.step(a) for a in acts[20:35]], first)
    np.testing.assert_array_equal(host.goal, f["rand_goal"][0])


def test_a_gliding_puck_carries_no_effect_of_the_action():
    # the parity check's fixed strike: push along +x at t = 5, 6, 7, then zero actions
    f = np.load(probe.FIXTURES / "FetchSlide.npz")
    g0 = f["init_gripper_xpos"]
    xy, goal = g0[:2] + [f["strike_offsets"][0], 0.0], g0 + [0.6, 0.0, 0.0]
    host = HostFetch("FetchSlide")
    act = lambda obs, goal, t: scripted.strike(np, obs, goal, t)
    pairs = probe.probe_episode(host, xy, goal, act, k_max=3)
    # the episode itself is that of a plain replay (the counterfactual restores do not leak into it)
    fresh = HostFetch("FetchSlide")
    o = fresh.reset_to(xy, goal)
    replay = [fresh.achieved_goal(o)] + [fresh.achieved_goal(fresh.step(act(None, goal, t))) for t in range(50)]
    np.testing.assert_array_equal(pairs["achieved"], replay)
    gliding = pairs["t"] >= 8  # a_t is already zero: zeroing it changes nothing, to the bit
    assert gliding.sum() >= 10, pairs["t"]  # the puck moves >= 5 cm within k <= 3 steps after the strike
    np.testing.assert_array_equal(pairs["moved"][gliding], 0.0)
    striking = (pairs["t"] >= 5) & (pairs["t"] <= 7)
    assert striking.any() and pairs["moved"][striking].max() > probe.NO_EFFECT
    assert (pairs["displacement"] >= probe.DISTANCE_THRESHOLD).all()


def test_summarise_by_hand():
    pairs = {"k": np.array([1, 2, 2, 2]), "displacement": np.array([0.1, 0.1, 0.2, 0.05]),
             "moved": np.array([0.0, 0.06, 0.005, 0.02])}
    s = probe.summarise(pairs, episodes=2, k_max=3)
    assert s["candidates"] == [100, 98, 96] and s["non_trivial"] == [1, 3, 0]
    assert s["not_needed"] == [1.0, pytest.approx(2 / 3, abs=1e-4), None]
    assert s["no_effect"] == [1.0, pytest.approx(1 / 3, abs=1e-4), None]
    assert s["effect_share"][:2] == [0.0, pytest.approx((0.6 + 0.025 + 0.4) / 3, abs=1e-4)]


def test_cli_writes_what_it_returns_and_rejects_bad_options(tmp_path):
    out = tmp_path / "probe.json"
    result = probe.main(["--tasks", "FetchSlide", "--episodes", "2", "--k-max", "2", "--out", str(out)])
    assert json.loads(out.read_text()) == result
    r = result["tasks"]["FetchSlide"]
    assert set(r) == set(probe.BEHAVIOURS)
    for b in probe.BEHAVIOURS:
        assert r[b]["candidates"] == [100, 98] and all(n <= c for n, c in zip(r[b]["non_trivial"], r[b]["candidates"]))
    for bad in (["--episodes", "0"], ["--episodes", "201"], ["--k-max", "0"]):
        with pytest.raises(SystemExit):
            probe.main(bad)


def test_the_action_effect_test_on_mjx_slide_rejects_the_gliding_pairs():
    """hid.action_effect_test on the MJX env agrees with the probe's picture on C: after the strike
    (zero actions from t = 8) no pair keeps, pairs of the strike steps do."""
    import jax
    import jax.numpy as jnp

    from experiments import fetch_common
    from hid_jax import hid as hidlib
    from tests.test_hid_core import _roll_actions

    f = np.load(probe.FIXTURES / "FetchSlide.npz")
    g0 = f["init_gripper_xpos"]
    xy, goal = g0[:2] + [f["strike_offsets"][0], 0.0], g0 + [0.6, 0.0, 0.0]
    env = fetch_common.make_env("FetchSlide")  # unbatched physics under lax.map on a CPU
    start = env.reset_to(jnp.asarray(xy, jnp.float32), jnp.asarray(goal, jnp.float32))
    actions = np.stack([scripted.strike(np, None, goal, t) for t in range(14)]).astype(np.float32)
    eps = _roll_actions(env, jax.tree.map(lambda x: x[None], start), actions)
    cands = hidlib.make_candidates(env, eps, 3, 3)
    keep = jax.jit(lambda c, e: hidlib.action_effect_test(env, jax.random.key(0), c, e, 3, probe.NO_EFFECT))(cands, eps)
    keep, usable = np.asarray(keep).reshape(14, 3), np.asarray(cands.valid & ~cands.trivial).reshape(14, 3)
    assert usable[8:].sum() >= 6, usable  # the puck glides >= 5 cm within k steps after the strike
    assert not keep[8:].any() and keep[5:8].any() and not (keep & ~usable).any()
