"""Data parallelism over 4 CPU devices (hid_jax.parallel): the same learning result as 1 device,
really sharded buffers, no all-gather of a buffer, clear divisibility errors, bit-identical resume.

The device count is fixed when JAX starts, so each test runs this file as a script in a
subprocess with ``XLA_FLAGS=--xla_force_host_platform_device_count=4``; the script trains,
checks and writes ``result.json``, which the test reads.  Each test is its own subprocess,
so ``pytest -n 2`` spreads them over workers.

    XLA_FLAGS=--xla_force_host_platform_device_count=4 python tests/test_multidevice.py discrete OUT
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEVICES = 4
# Buffer sizes unlike any other size in the tiny runs, so the compiled HLO can be searched for them.
REPLAY_EPISODES = {"discrete": 512, "continuous": 128, "ppo": 0}
HID_ITEMS = {"discrete": 1024, "continuous": 768, "ppo": 896}


# ------------------------------------------------------------------ the pytest side

def run_job(kind: str, tmp_path) -> dict:
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(ROOT),
           "XLA_FLAGS": (os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={DEVICES}").strip()}
    proc = subprocess.run([sys.executable, str(Path(__file__).resolve()), kind, str(tmp_path)], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, f"stdout:\n{proc.stdout[-3000:]}\nstderr:\n{proc.stderr[-5000:]}"
    result = json.loads((tmp_path / "result.json").read_text())
    print(json.dumps(result, indent=1))
    return result


def check_common(r: dict, kind: str):
    assert r["devices"] == DEVICES
    # 4 devices == 1 device with the same total batch, up to the order of float sums
    # (largest seen: 1.2e-7 discrete; 3.1e-5 continuous, in the normaliser's sum of squares ~ 1e2)
    assert r["max_scaled_diff"] < 1e-5 and r["max_abs_diff"] < 1e-3, (r["worst_leaf"], r["max_abs_diff"])
    # metrics relative to their size: a summed one (hid_fresh_error, ~1e2) differs by its float32 ulp
    assert r["max_scaled_diff_metrics"] < 1e-6, r["worst_metric"]
    assert r["int_leaves_equal"], r["int_mismatch"]  # buffers, actions, counters, K: exactly equal
    # placement after a chunk: buffer data in 4 shards, params / optimiser / scalars replicated
    assert r["buffer_leaves"] and all(v == [DEVICES, False] for v in r["buffer_leaves"].values()), r["buffer_leaves"]
    assert r["param_leaves"] and all(v == [1, True] for v in r["param_leaves"].values()), r["param_leaves"]
    assert all(v == [1, True] for v in r["other_leaves"].values())
    # the compiled chunk: no collective moves anything of a buffer's size (sampling = masked local
    # gather + a reduction of the batch) but the episode lengths (4 bytes per stored episode) for
    # the uniform transition draw; the gradient all-reduce is there
    assert r["buffer_sized_collectives"] == [], r["buffer_sized_collectives"]
    assert r["all_reduces"] >= 1
    assert r["indivisible_error"] and "does not divide over 4 devices" in r["indivisible_error"]


def test_discrete_four_devices_match_one(tmp_path):
    r = run_job("discrete", tmp_path)
    check_common(r, "discrete")
    assert "num_envs=6 does not divide over 4 devices" in r["indivisible_error"]
    assert "batch_size=6" in r["indivisible_batch_error"] and "over 4 devices" in r["indivisible_batch_error"]
    assert "capacity" in r["indivisible_capacity_error"] and "=510 does not divide over 4 devices" in \
        r["indivisible_capacity_error"]
    assert r["resume_bit_identical"], r["resume_mismatch"]
    assert r["resume_new_cache_entries"] == 0  # the restored (sharded) runner reuses the compiled chunk
    assert r["restored_buffer_leaves"] == r["buffer_leaves"]
    assert r["distributed_noop"] is False
    assert "compile_apart needs a one-device mesh, got 4 devices" in r["compile_apart_error"]
    assert r["sweep_buffer_shards"] == [DEVICES]
    assert r["sweep_max_scaled_diff_metrics"] < 1e-6 and r["sweep_first_vs_alone"] < 1e-4


def test_continuous_four_devices_match_one(tmp_path):
    r = run_job("continuous", tmp_path)
    check_common(r, "continuous")
    assert "num_envs=6 does not divide over 4 devices" in r["indivisible_error"]
    assert any("obs_norm" in k for k in r["other_leaves"])  # normalisers replicated


def test_ppo_four_devices_match_one(tmp_path):
    r = run_job("ppo", tmp_path)
    check_common(r, "ppo")
    assert "num_envs=6 does not divide over 4 devices" in r["indivisible_error"]


# ------------------------------------------------------------------ the subprocess side

def _job(kind: str, out: Path) -> dict:
    import dataclasses

    import jax
    import numpy as np

    import envs
    from hid_jax import checkpoint, parallel, training

    assert jax.device_count() == DEVICES, jax.devices()
    keys = jax.random.split(jax.random.key(0), 2)
    if kind == "discrete":
        from hid_jax.discrete import DiscreteConfig, make_train

        env = envs.make("BitFlip", n_bits=4, episode_length=6)
        config = DiscreteConfig(rl="dqn", her_prob=0.8, hid="pchid", k_max=2, test="interaction", combine="average",
                                hid_weight=0.1, k_growth_window=4, num_envs=4, eval_every=2, num_iterations=8,
                                updates_per_iteration=3, batch_size=16, hid_batch_size=16,
                                replay_transitions=6 * REPLAY_EPISODES[kind], hid_buffer_size=HID_ITEMS[kind],
                                hidden=(16,), target_update_every=3)
        eval_states = jax.vmap(env.reset)(jax.random.split(jax.random.key(5), 8))
        make = lambda cfg: make_train(env, cfg, eval_states=eval_states)
    elif kind == "ppo":
        from hid_jax.ppo import PPOConfig, make_train

        env = envs.make("PointReach")
        config = PPOConfig(her_prob=0.8, hid="pehid", k_max=2, test="interaction", combine="joint", num_envs=4,
                           eval_every=2, num_iterations=4, eval_episodes=100, epochs=2, minibatch_size=40,
                           hid_batch_size=16, hid_buffer_size=HID_ITEMS[kind], hidden=(16, 16))
        make = lambda cfg: make_train(env, cfg)
    else:
        from hid_jax.continuous import ContinuousConfig, make_train

        env = envs.make("PointReach")
        config = ContinuousConfig(rl="ddpg", her_prob=0.8, hid="pehid", k_max=2, test="interaction",
                                  combine="joint", hid_weight=0.1, num_envs=4, eval_every=2, num_iterations=4,
                                  updates_per_iteration=3, eval_episodes=100, batch_size=16, hid_batch_size=16,
                                  replay_transitions=env.spec.episode_length * REPLAY_EPISODES[kind],
                                  hid_buffer_size=HID_ITEMS[kind], hidden=(16, 16))
        make = lambda cfg: make_train(env, cfg)
    trainer = make(config)
    mesh4, mesh1 = parallel.make_mesh(), parallel.make_mesh(jax.devices()[:1])
    result = {"devices": parallel.num_shards(mesh4)}

    runner4, metrics4 = training.run(trainer, keys, mesh=mesh4)
    runner1, metrics1 = training.run(trainer, keys, devices=jax.devices()[:1])
    flat = lambda tree: {k: v for k, v in _flat(tree).items()}
    f4, f1 = flat(runner4), flat(runner1)
    m4, m1 = flat(metrics4), flat(metrics1)
    diffs = {k: _maxdiff(f4[k], f1[k]) for k in f4}
    result["worst_leaf"] = max(diffs, key=diffs.get)
    result["max_abs_diff"] = diffs[result["worst_leaf"]]
    result["max_scaled_diff"] = max(_maxdiff(f4[k], f1[k], scaled=True) for k in f4)  # |a - b| / (1 + |b|)
    result["worst_metric"] = max(m4, key=lambda k: _maxdiff(m4[k], m1[k], scaled=True))
    result["max_scaled_diff_metrics"] = _maxdiff(m4[result["worst_metric"]], m1[result["worst_metric"]], scaled=True)
    ints = [k for k in f4 if not np.issubdtype(f4[k].dtype, np.floating)]
    mismatch = [k for k in ints if not np.array_equal(f4[k], f1[k])]
    result["int_leaves_equal"], result["int_mismatch"] = not mismatch, mismatch
    result["eval_success_4"] = np.asarray(metrics4["eval_success"]).tolist()

    placed = {k: list(v) for k, v in parallel.describe(runner4).items()}
    buffers = {k: v for k, v in placed.items() if ("replay.data" in k or "hid_buffer.data" in k)}
    params = {k: v for k, v in placed.items() if any(p in k for p in ("params", "actor", "critic", "_opt"))}
    result["buffer_leaves"], result["param_leaves"] = buffers, params
    result["other_leaves"] = {k: v for k, v in placed.items() if k not in buffers and k not in params}

    _, chunk = training.jitted(trainer, mesh4)
    with jax.set_mesh(mesh4):
        hlo = chunk.lower(runner4).compile().as_text()
    result.update(_collectives(hlo, {REPLAY_EPISODES[kind], HID_ITEMS[kind]}, REPLAY_EPISODES[kind]))

    def error_of(cfg, mesh=mesh4):
        try:
            training.run(make(cfg), keys, mesh=mesh)
        except ValueError as err:
            return str(err)
        return None

    result["indivisible_error"] = error_of(dataclasses.replace(config, num_envs=6))
    if kind == "discrete":
        result["indivisible_batch_error"] = error_of(dataclasses.replace(config, batch_size=6))
        result["indivisible_capacity_error"] = error_of(dataclasses.replace(config, hid_buffer_size=510))
        result["distributed_noop"] = parallel.initialize_distributed()  # no coordinator set: single process
        try:
            training.run(trainer, keys, mesh=mesh4, compile_apart=True)
            result["compile_apart_error"] = None
        except ValueError as err:
            result["compile_apart_error"] = str(err)

        # configs vmapped as one program (hid_jax.sweep): the runner gains a configs axis in front
        # of the buffers' sharded axis; still 4 shards, the result of 1 device and of the lone config
        from hid_jax import sweep

        pair = sweep.vmap_configs(make, [config, dataclasses.replace(config, hid_weight=0.03)])
        runner_s4, metrics_s4 = training.run(pair, keys, mesh=mesh4)
        _, metrics_s1 = training.run(pair, keys, devices=jax.devices()[:1])
        s4, s1 = flat(metrics_s4), flat(metrics_s1)
        result["sweep_max_scaled_diff_metrics"] = max(_maxdiff(s4[k], s1[k], scaled=True) for k in s4)
        first = flat(sweep.split(metrics_s4, 2)[0])
        result["sweep_first_vs_alone"] = max(_maxdiff(first[k], m4[k]) for k in m4)
        result["sweep_buffer_shards"] = sorted({v[0] for k, v in parallel.describe(runner_s4).items()
                                                if "replay.data" in k or "hid_buffer.data" in k})

        # resume under 4 devices: 2 chunks, stop, resume to 4 == 4 uninterrupted (bit for bit)
        half = trainer._replace(num_chunks=2, config=dataclasses.replace(config, num_iterations=2 * config.eval_every))
        spec = lambda **kw: checkpoint.Checkpointing(out / "ckpt", fingerprint={"env": checkpoint.env_fingerprint(env)},
                                                     **kw)
        before = chunk._cache_size()
        training.run(half, keys, checkpoint=spec(), mesh=mesh4)
        resumed, resumed_metrics = training.run(trainer, keys, checkpoint=spec(resume=True), mesh=mesh4)
        fr, mr = flat(resumed), flat(resumed_metrics)
        bad = [k for k in f4 if not np.array_equal(fr[k], f4[k])] + [k for k in m4 if not np.array_equal(mr[k], m4[k])]
        result["resume_bit_identical"], result["resume_mismatch"] = not bad, bad
        result["resume_new_cache_entries"] = chunk._cache_size() - before
        result["restored_buffer_leaves"] = {k: list(v) for k, v in parallel.describe(resumed).items() if k in buffers}
    return result


def _flat(tree) -> dict:
    import jax
    import numpy as np

    out = {}
    for path, x in jax.tree_util.tree_flatten_with_path(tree)[0]:
        if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            x = jax.random.key_data(x)
        out[jax.tree_util.keystr(path)] = np.asarray(x)
    return out


def _maxdiff(a, b, scaled: bool = False) -> float:
    import numpy as np

    if a.size == 0:
        return 0.0
    a, b = a.astype(np.float64), b.astype(np.float64)
    return float(np.max(np.abs(a - b) / ((1.0 + np.abs(b)) if scaled else 1.0)))


def _collectives(hlo: str, buffer_sizes, replay_episodes: int) -> dict:
    """Collectives of a compiled module; any whose shapes carry a buffer capacity is reported,
    apart from gathers of the episode lengths alone (int32, capacity last: one number per stored
    episode, which the uniform transition draw needs whole), which are listed apart."""
    found, sized, lengths = {}, [], []
    for line in hlo.splitlines():
        m = re.search(r"= (.+?) (all-gather|all-reduce|reduce-scatter|all-to-all|collective-permute)(-start)?\(", line)
        if not m:
            continue
        found[m.group(2)] = found.get(m.group(2), 0) + 1
        shapes = re.findall(r"(\w+)\[([\d,]*)\]", m.group(1))
        dims = {int(d) for _, shape in shapes for d in shape.split(",") if d}
        if not dims & set(buffer_sizes):
            continue
        only_lengths = m.group(2) == "all-gather" and all(
            dtype == "s32" and shape.split(",")[-1] == str(replay_episodes) for dtype, shape in shapes)
        (lengths if only_lengths else sized).append(f"{m.group(2)} {m.group(1)}")
    return {"buffer_sized_collectives": sized, "length_gathers": lengths, "all_reduces": found.get("all-reduce", 0),
            "collectives": found}


if __name__ == "__main__":
    kind, out = sys.argv[1], Path(sys.argv[2])
    out.mkdir(parents=True, exist_ok=True)
    (out / "result.json").write_text(json.dumps(_job(kind, out), indent=1))
