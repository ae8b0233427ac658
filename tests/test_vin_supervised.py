"""The VIN learns shortest-path actions by plain supervision (benchmarks/vin_supervised.py at a
CPU scale): a check of hid_jax.networks.VIN's capacity that does not go through HID."""

import json

from benchmarks import vin_supervised


def test_vin_learns_optimal_actions_on_8x8_maps(tmp_path):
    out = tmp_path / "v.json"
    vin_supervised.main(["--size", "8", "--maps", "300", "--steps", "400", "--out", str(out)])
    r = json.loads(out.read_text())
    # seen on the 2-core CPU: 0.973 (833 labelled cells); an untrained VIN acts at random
    assert r["eval_success"] >= 0.9, r
    assert r["pairs"] > 500 and r["losses"][-1][1] < r["losses"][0][1] / 2
    assert sum(b["maps"] for b in r["by_distance"].values()) == 1000


def test_random_walk_pairs_are_true_k_step_with_a_first_move_one_closer():
    import jax
    import numpy as np

    import envs

    env = envs.make("GridWorld", size=8)
    items, per_k = vin_supervised.random_walk_pairs(env, maps=40, max_distance=3, key=jax.random.key(0))
    k = np.asarray(items["k"])
    assert per_k == [int((k == j).sum()) for j in (1, 2, 3)] and min(per_k) > 0
    assert per_k[0] > per_k[1] > per_k[2]  # a random walk seldom goes straight
    # independently of the TEST: the true distance to g' is k, and the action taken leaves k - 1
    before = jax.vmap(env.steps_to)(items["sim"], items["goal"])
    after = jax.vmap(lambda sim, goal, a: env.steps_to(env.step(env.restore(sim, goal), a).sim, goal))(
        items["sim"], items["goal"], items["action"])
    np.testing.assert_array_equal(np.asarray(before), k)
    np.testing.assert_array_equal(np.asarray(after), k - 1)
