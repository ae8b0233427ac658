"""benchmarks.reach_noise_probe: the HID-label statistics on a hand-built buffer, and the whole probe
at a tiny CPU scale (PointReach) with its invariants and option errors."""

import json
import types

import numpy as np
import pytest

from benchmarks import reach_noise_probe


def test_label_stats_by_hand():
    # slot 0 (k = 1): two pairs offset by (0.1, 0) and (0, -0.2); slot 1 (k = 2) empty; slot 2 (k = 3) one pair
    cap = 3
    data = {"observation": np.zeros((3, cap, 4), np.float32), "achieved": np.zeros((3, cap, 2), np.float32),
            "goal": np.zeros((3, cap, 2), np.float32), "action": np.zeros((3, cap, 2), np.float32),
            "k": np.zeros((3, cap), np.int32)}
    data["goal"][0, :2] = [[0.1, 0.0], [0.0, -0.2]]
    data["action"][0, :2] = [[2.0, 0.5], [0.0, -1.0]]  # clipped to (1, 0.5) and (0, -1)
    data["achieved"][2, 0], data["goal"][2, 0], data["action"][2, 0] = [1.0, 1.0], [1.0, 1.3], [0.6, -0.8]
    buffer = types.SimpleNamespace(size=np.array([2, 0, 1]), data=data)
    stats = reach_noise_probe.label_stats(None, buffer)
    assert set(stats) == {"k1", "k3"}
    assert stats["k1"]["pairs"] == 2 and stats["k1"]["offset_m"] == pytest.approx(0.15)
    assert stats["k1"]["label_norm"] == pytest.approx((np.sqrt(1.25) + 1.0) / 2)
    assert stats["k1"]["label_along_offset"] == pytest.approx(1.0)  # 1 along +x, 1 along -y
    assert stats["k3"]["offset_m"] == pytest.approx(0.3) and stats["k3"]["label_norm"] == pytest.approx(1.0)
    assert stats["k3"]["label_along_offset"] == pytest.approx(-0.8)


def test_probe_runs_and_its_measurements_are_consistent(tmp_path):
    out = tmp_path / "probe.json"
    result = reach_noise_probe.main(["--task", "PointReach", "--steps", "2500", "--probe-episodes", "50",
                                     "--probe-states", "32", "--radii", "0.05,0.2", "--sigmas", "0,1",
                                     "--schedule", "fast", "--out", str(out)])
    assert json.loads(out.read_text()) == result
    (row,) = result["chunks"]
    assert row["episode"] == 50 and row["K"] >= 1
    probe = row["probe"]
    for r in ("0.05", "0.2"):
        assert -1.0 <= probe[f"cos_r{r}"] <= 1.0 and probe[f"step_m_r{r}"] >= 0
        # the gain is the step along the offset over r: at most the step length over r
        assert probe[f"gain_r{r}"] <= probe[f"step_m_r{r}"] / float(r) + 1e-6
    for s in ("0.0", "1.0"):
        assert 0.0 <= probe[f"success_sigma{s}"] <= 1.0 and probe[f"final_distance_m_sigma{s}"] >= 0
    labels = row["labels"]
    assert labels and all(v["pairs"] > 0 for v in labels.values())
    for v in labels.values():  # the clipped 2-D label's component along the offset is bounded by its norm
        assert abs(v["label_along_offset"]) <= v["label_norm"] + 1e-6 <= np.sqrt(2) + 1e-6


@pytest.mark.parametrize("argv, message", [
    (["--seed-index", "3"], "seed-index"), (["--probe-episodes", "75"], "probe-episodes"),
    (["--probe-episodes", "250"], "probe-episodes")])
def test_bad_options_exit_with_the_option_named(argv, message, capsys):
    with pytest.raises(SystemExit) as e:
        reach_noise_probe.main(["--task", "PointReach", *argv])
    assert e.value.code == 2 and message in capsys.readouterr().err
