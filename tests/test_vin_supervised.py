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


def test_buffer_data_is_the_runs_final_hid_buffer(tmp_path):
    """--data buffer trains on exactly the pairs a GridWorld run's checkpoint holds."""
    import jax
    import numpy as np
    import pytest

    import envs
    from experiments import gridworld

    run = tmp_path / "run"
    summary = gridworld.main(["--size", "8", "--episodes", "4", "--eval-every", "2", "--eval-maps", "10",
                              "--seeds", "2", "--updates-per-episode", "2", "--methods", "PCHID ground truth",
                              "--checkpoint-every", "1", "--out", str(run)])
    accepted = summary["methods"]["PCHID ground truth"]["accepted_per_k"]  # mean over the 2 seeds
    both = [vin_supervised.run_buffer_items(str(run), "PCHID ground truth", s, size=8) for s in (0, 1)]
    np.testing.assert_allclose(np.mean([per_k for _, per_k in both], axis=0), accepted)
    items, per_k = both[0]
    env = envs.make("GridWorld", size=8)
    np.testing.assert_array_equal(np.asarray(jax.vmap(env.steps_to)(items["sim"], items["goal"])),
                                  np.asarray(items["k"]))  # the ground-truth TEST kept only true k-step pairs
    out = tmp_path / "v.json"
    vin_supervised.main(["--size", "8", "--maps", "4", "--steps", "2", "--data", "buffer", "--run", str(run),
                         "--out", str(out)])
    assert json.loads(out.read_text())["pairs_per_k"] == per_k
    with pytest.raises(SystemExit, match="trained on 8x8"):
        vin_supervised.run_buffer_items(str(run), "PCHID ground truth", 0, size=16)
