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
    # --policy run scores the run's own HID net: the run's last evaluation, on the same 10 maps
    from hid_jax import runs

    final = runs.read_metrics(run)[-1]["eval_success_per_seed"]
    for seed in (0, 1):
        vin_supervised.main(["--size", "8", "--policy", "run", "--run", str(run), "--seed-index", str(seed),
                             "--eval-maps", "10", "--test-maps", "3", "--out", str(out)])
        r = json.loads(out.read_text())
        assert r["eval_success"] == pytest.approx(final[seed]) and r["losses"] == []
        assert [q["epsilon"] for q in r["interaction_test"]] == [1.0, 0.1] and r["interaction_test"][0]["pairs"] > 0
        assert "data" not in r["args"] and r["args"]["test_k"] == 5  # the run's k_max (PCHID-5)
    a, b = (vin_supervised.run_hid_params(str(run), "PCHID ground truth", s, size=8)[0] for s in (0, 1))
    assert not all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))  # seeds differ
    with pytest.raises(SystemExit):  # nothing is trained: training options are refused, not ignored
        vin_supervised.main(["--size", "8", "--policy", "run", "--run", str(run), "--steps", "5", "--out", str(out)])
    with pytest.raises(SystemExit, match="trained on 8x8"):
        vin_supervised.run_buffer_items(str(run), "PCHID ground truth", 0, size=16)


def test_interaction_test_probe_against_known_policies():
    """The TEST probe: an optimal (BFS) policy makes the Interaction TEST exact; any policy keeps
    every true k-step pair, and a blind one (always north) also keeps some shorter ones it fails."""
    import jax
    import envs
    from tests.test_hid_core import oracle_policy, stay_policy

    env = envs.make("GridWorld", size=8)
    q = vin_supervised.interaction_test_quality(env, oracle_policy(env), None, maps=30, k_max=3,
                                                key=jax.random.key(0), epsilon=1.0)
    assert q["pairs"] > 100 and q["test_accuracy"] == 1.0 and q["test_recall"] == 1.0
    for cell, v in q["by_k_and_distance"].items():  # accepted exactly where the true distance is k
        k, d = (int(x) for x in cell[1:].split("_d"))
        assert v["accepted"] == (v["pairs"] if d == k else 0), (cell, v)
    assert sum(v["pairs"] for v in q["by_k_and_distance"].values()) == q["pairs"]

    # any policy: no true k-step pair is reached sooner (recall 1); a blind one errs on the shorter ones
    q = vin_supervised.interaction_test_quality(env, stay_policy, None, maps=30, k_max=3, key=jax.random.key(0),
                                                epsilon=1.0)
    cells = q["by_k_and_distance"]
    k_and_d = {c: tuple(int(x) for x in c[1:].split("_d")) for c in cells}
    assert q["test_recall"] == 1.0 and all(v["accepted"] == v["pairs"] for c, v in cells.items() if len(set(k_and_d[c])) == 1)
    wrong = sum(v["accepted"] for c, v in cells.items() if len(set(k_and_d[c])) == 2)
    assert wrong > 0 and abs(q["test_accuracy"] - (1 - wrong / q["pairs"])) < 1e-9


def test_policy_run_under_joint_training_scores_the_shared_net(tmp_path):
    """With joint training the HID loss trains the Q-net (one shared network): --policy run must
    score that net, and reproduce the run's own last evaluation."""
    import jax
    import numpy as np
    import pytest

    from experiments import gridworld
    from hid_jax import runs

    run, out, method = tmp_path / "run", tmp_path / "v.json", "PCHID-5+HER joint"
    gridworld.main(["--size", "8", "--episodes", "2", "--eval-every", "2", "--eval-maps", "10", "--seeds", "1",
                    "--updates-per-episode", "2", "--methods", method, "--checkpoint-every", "1", "--out", str(run)])
    params, config, _ = vin_supervised.run_hid_params(str(run), method, 0, size=8)
    runner, _, _ = vin_supervised.run_seed_runner(str(run), method, 0, size=8)
    assert config.shared_network and jax.tree.leaves(params)
    for got, want in zip(jax.tree.leaves(params), jax.tree.leaves(runner.q_params)):
        np.testing.assert_array_equal(got, want)
    vin_supervised.main(["--size", "8", "--policy", "run", "--run", str(run), "--method", method,
                         "--eval-maps", "10", "--test-maps", "2", "--out", str(out)])
    assert json.loads(out.read_text())["eval_success"] == pytest.approx(runs.read_metrics(run)[-1]["eval_success_per_seed"][0])
