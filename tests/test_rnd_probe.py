"""benchmarks.rnd_probe: the RND TEST's separation of true k-step pairs, at a tiny CPU scale."""

import json

import numpy as np

from benchmarks import rnd_probe


def test_roc_auc_counts_ties_half():
    assert rnd_probe.roc_auc(np.array([1.0, 2, 3, 4]), np.array([False, False, True, True])) == 1.0
    assert rnd_probe.roc_auc(np.array([3.0, 1]), np.array([False, True])) == 0.0
    assert rnd_probe.roc_auc(np.array([1.0, 1, 2]), np.array([True, False, False])) == 0.25


def test_goal_offset_predictors_separate_true_two_step_pairs(tmp_path):
    out = tmp_path / "probe.json"
    rnd_probe.main(["--size", "8", "--maps", "100", "--test-maps", "100", "--steps", "400", "--k-max", "3",
                    "--out", str(out)])
    result = json.loads(out.read_text())
    k2 = result["by_horizon"]["k2"]
    assert k2["true_k_step"] > 0 and k2["pairs"] > k2["true_k_step"]
    assert k2["auc"] > 0.9  # measured 1.000; the whole observation as input gives ~0.5 on 16x16 maps
    assert k2["best_accuracy"] > k2["reject_all_accuracy"]
