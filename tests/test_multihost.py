"""Several processes (jax.distributed): 2 CPU processes x 2 devices = one 4-device mesh, the same
learning result as 1 device in 1 process, bit-identical checkpoint / resume across processes.

The test starts this file three times as a script: two workers that join one run through
:func:`hid_jax.parallel.initialize_distributed` (``JAX_COORDINATOR_ADDRESS`` on a free local
port, ``JAX_NUM_PROCESSES=2``, ``JAX_PROCESS_ID``; cross-process CPU collectives are gloo, the
default of this JAX) and train through the unchanged ``training.run(trainer, keys,
mesh=parallel.make_mesh())``, and one plain single-process, single-device reference.  Each
writes the whole runner and metrics (``parallel.fetch``) to an ``.npz`` and its checks to
``.json``, which the test compares.

    python tests/test_multihost.py reference OUT
    XLA_FLAGS=--xla_force_host_platform_device_count=2 JAX_COORDINATOR_ADDRESS=127.0.0.1:PORT \\
        JAX_NUM_PROCESSES=2 JAX_PROCESS_ID=0 python tests/test_multihost.py worker OUT   # and ID 1
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import pytest

from tests import multiprocess as mp

PROCESSES, LOCAL_DEVICES = 2, 2
TIMEOUT_S = 300  # all three subprocesses; about 50 s on a busy 2-core box


# ------------------------------------------------------------------ the pytest side

def _launch(tmp_path: Path, kind: str):
    script = str(Path(__file__).resolve())
    jobs = {"reference": ([sys.executable, script, "reference", str(tmp_path), kind], mp.single_env()),
            **mp.group("worker", [sys.executable, script, "worker", str(tmp_path), kind], PROCESSES, LOCAL_DEVICES)}
    mp.launch(tmp_path, jobs, TIMEOUT_S)


@pytest.mark.parametrize("kind", ["discrete", "continuous"])
def test_two_processes_match_one(tmp_path, kind):
    """Both trainer families; checkpoints, stops and seed checks (trainer-independent) with the discrete one."""
    import numpy as np

    start = time.monotonic()
    _launch(tmp_path, kind)
    print(f"subprocesses: {time.monotonic() - start:.1f} s")
    ref, w0, w1 = (dict(np.load(tmp_path / f"{n}.npz")) for n in ("reference", "worker0", "worker1"))
    r0, r1 = (json.loads((tmp_path / f"worker{i}.json").read_text()) for i in range(PROCESSES))
    print({k: v for k, v in r0.items() if not k.endswith("_leaves") and k != "checkpoint_files"})

    for r, i in ((r0, 0), (r1, 1)):
        assert r["process"] == [i, PROCESSES] and r["devices"] == [PROCESSES * LOCAL_DEVICES, LOCAL_DEVICES]
        assert r["mesh_processes"] == list(range(PROCESSES))  # one mesh over both processes
        # buffer data in 4 shards over the mesh, 2 of them in this process; the rest replicated
        assert r["buffer_leaves"] and all(v == [4, False, LOCAL_DEVICES] for v in r["buffer_leaves"].values())
        assert r["replicated_leaves"] and all(v == [1, True] for v in r["replicated_leaves"].values())
        if kind != "discrete":
            continue
        assert r["resume_bit_identical"], r["resume_mismatch"]  # 1 chunk, save, resume to 2 == 2 chunks
        assert r["resume_restored_buffer_leaves"] == r["buffer_leaves"]
        assert r["different_seeds_error"] and "differs between processes" in r["different_seeds_error"]
        assert r["stopped"] == [1, True, 15]  # process 1's stop request stopped both after chunk 1, saved
    assert r0.get("checkpoint_files") == r1.get("checkpoint_files")  # both see one shared checkpoint folder

    # every process holds the same global result
    assert w0.keys() == w1.keys() == ref.keys()
    assert all(np.array_equal(w0[k], w1[k]) for k in w0), [k for k in w0 if not np.array_equal(w0[k], w1[k])]
    # 2 processes x 2 devices == 1 process x 1 device with the same total batch, up to the order of
    # float sums (as tests/test_multidevice.py for 4 devices in one process)
    floats = [k for k in ref if np.issubdtype(ref[k].dtype, np.floating)]
    ints = [k for k in ref if k not in floats]
    diff = lambda k, scale=False: float(np.max(np.abs(w0[k] - ref[k]) / ((1 + np.abs(ref[k])) if scale else 1),
                                        initial=0.0))
    worst = max(floats, key=diff)
    print(f"largest difference to the reference: {diff(worst):.3g} in {worst}")
    assert diff(worst) < 1e-3 and max(diff(k, True) for k in floats) < 1e-5, (worst, diff(worst))
    # metrics relative to their size: a summed one (hid_fresh_error, ~1e2) differs by its float32 ulp
    worst_metric = max((k for k in floats if k.startswith("metrics")), key=lambda k: diff(k, True))
    assert diff(worst_metric, True) < 1e-6, (worst_metric, diff(worst_metric))
    assert [k for k in ints if not np.array_equal(w0[k], ref[k])] == []  # buffers, actions, counters, K, keys
    assert any("hid_buffer.data" in k for k in ref) and any("replay.data" in k for k in ref)
    trained = {"discrete": ("td_loss", "hid_loss"), "continuous": ("critic_loss", "hid_loss")}[kind]
    assert all(np.all(ref[f"metrics['train']['{m}']"] > 0) for m in trained), sorted(ref)  # it trained


# ------------------------------------------------------------------ the subprocess side

def _setup(kind: str):
    import jax

    import envs

    if kind == "continuous":  # DDPG+HER with PEHID (Interaction TEST) on the point-reaching task
        from hid_jax.continuous import ContinuousConfig, make_train

        env = envs.make("PointReach")
        config = ContinuousConfig(rl="ddpg", her_prob=0.8, hid="pehid", k_max=2, test="interaction",
                                  combine="joint", hid_weight=0.1, num_envs=4, eval_every=2, num_iterations=4,
                                  updates_per_iteration=3, eval_episodes=100, batch_size=16, hid_batch_size=16,
                                  replay_transitions=env.spec.episode_length * 64, hid_buffer_size=256,
                                  hidden=(16, 16))
        return env, make_train(env, config), jax.random.split(jax.random.key(0), 2)
    from hid_jax.discrete import DiscreteConfig, make_train

    # The tiny discrete run of tests/test_multidevice.py: DQN+HER with PCHID (Interaction TEST),
    # so the replay, the HID buffer, K and the PRNG keys are all in the runner; 2 chunks.
    env = envs.make("BitFlip", n_bits=4, episode_length=6)
    config = DiscreteConfig(rl="dqn", her_prob=0.8, hid="pchid", k_max=2, test="interaction", combine="average",
                            hid_weight=0.1, k_growth_window=4, num_envs=4, eval_every=2, num_iterations=4,
                            updates_per_iteration=3, batch_size=16, hid_batch_size=16, replay_transitions=6 * 64,
                            hid_buffer_size=128, hidden=(16,), target_update_every=3)
    eval_states = jax.vmap(env.reset)(jax.random.split(jax.random.key(5), 8))
    return env, make_train(env, config, eval_states=eval_states), jax.random.split(jax.random.key(0), 2)


def _flat(runner, metrics) -> dict:
    """``{"runner...": array, "metrics...": array}``, whole arrays in every process (a collective)."""
    import jax

    from hid_jax import parallel

    out = {}
    for name, tree in (("runner", runner), ("metrics", metrics)):
        for path, x in jax.tree_util.tree_flatten_with_path(parallel.fetch(tree))[0]:
            out[name + jax.tree_util.keystr(path)] = x
    return out


def _reference(out: Path, kind: str) -> None:
    import jax
    import numpy as np

    from hid_jax import training

    start = time.monotonic()
    _, trainer, keys = _setup(kind)
    runner, metrics = training.run(trainer, keys, devices=jax.devices()[:1])
    np.savez(out / "reference.npz", **_flat(runner, metrics))
    print(f"reference: {time.monotonic() - start:.1f} s")


def _worker(out: Path, kind: str) -> None:
    import dataclasses

    import jax
    import numpy as np

    from hid_jax import checkpoint, parallel, training

    start = time.monotonic()
    assert parallel.initialize_distributed()  # from JAX_COORDINATOR_ADDRESS / _NUM_PROCESSES / _PROCESS_ID
    env, trainer, keys = _setup(kind)
    me = jax.process_index()
    mesh = parallel.make_mesh()  # every device of every process
    result = {"process": [me, jax.process_count()], "devices": [jax.device_count(), jax.local_device_count()],
              "mesh_processes": sorted({d.process_index for d in mesh.devices.flat})}

    runner, metrics = training.run(trainer, keys, mesh=mesh)
    flat = _flat(runner, metrics)
    result["seconds_to_trained"] = round(time.monotonic() - start, 1)
    np.savez(out / f"worker{me}.npz", **flat)

    def placement(tree):  # {path: [distinct shards, replicated, (shards held by this process)]}
        described = parallel.describe(tree)
        local = {jax.tree_util.keystr(p): len(x.addressable_shards)
                 for p, x in jax.tree_util.tree_leaves_with_path(tree)}
        return {k: [n, rep] + ([] if rep else [local[k]]) for k, (n, rep) in described.items()}

    placed = placement(runner)
    result["buffer_leaves"] = {k: v for k, v in placed.items() if "replay.data" in k or "hid_buffer.data" in k}
    result["replicated_leaves"] = {k: v for k, v in placed.items() if k not in result["buffer_leaves"]}

    if kind != "discrete":  # the rest is trainer-independent: checked once, with the discrete trainer
        (out / f"worker{me}.json").write_text(json.dumps(result, indent=1))
        return

    # checkpointing across processes: 1 chunk, save, resume to 2 == the uninterrupted run above
    spec = lambda **kw: checkpoint.Checkpointing(out / "ckpt", fingerprint={"env": checkpoint.env_fingerprint(env)},
                                                 **kw)
    half = trainer._replace(num_chunks=1, config=dataclasses.replace(trainer.config,
                                                                     num_iterations=trainer.config.eval_every))
    training.run(half, keys, checkpoint=spec(), mesh=mesh)
    resumed, resumed_metrics = training.run(trainer, keys, checkpoint=spec(resume=True), mesh=mesh)
    again = _flat(resumed, resumed_metrics)
    bad = [k for k in flat if not np.array_equal(flat[k], again[k])]
    result["resume_bit_identical"], result["resume_mismatch"] = not bad, bad
    result["resume_restored_buffer_leaves"] = {k: v for k, v in placement(resumed).items()
                                               if k in result["buffer_leaves"]}
    result["checkpoint_files"] = sorted(str(p.relative_to(out)) for p in (out / "ckpt").rglob("*")
                                        if p.parent.name in ("ckpt", "1", "2"))

    # a stop requested in process 1 alone (as its own SIGTERM would) stops both after the same chunk
    def stop_in_one(i, metrics):
        if me == 1:
            training.request_stop()

    try:
        training.run(trainer, keys, stop_in_one, mesh=mesh, checkpoint=checkpoint.Checkpointing(
            out / "stop", fingerprint={"env": checkpoint.env_fingerprint(env)}))
        result["stopped"] = None
    except training.Interrupted as stop:
        result["stopped"] = [stop.chunk, stop.saved, stop.signum]
    finally:
        training.clear_stop()

    # seed keys that differ between processes: a clear error, not two diverging copies
    try:
        parallel.put(jax.random.split(jax.random.key(me), 2), parallel.replicated(mesh))
        result["different_seeds_error"] = None
    except ValueError as err:
        result["different_seeds_error"] = str(err)
    result["seconds"] = round(time.monotonic() - start, 1)
    (out / f"worker{me}.json").write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    mode, where, kind = sys.argv[1], Path(sys.argv[2]), sys.argv[3]
    where.mkdir(parents=True, exist_ok=True)
    {"reference": _reference, "worker": _worker}[mode](where, kind)
