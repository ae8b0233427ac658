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
