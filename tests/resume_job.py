"""A tiny checkpointed BitFlip run, for the resume tests (in process and as a real subprocess).

    python -m tests.resume_job DIR [--resume] [--chunks N] [--every N] [--chunk-sleep S]

Trains DQN+HER with PCHID (Interaction TEST, k_max 2; replay, HID buffer, K and PRNG
keys all in the runner) on 4 bits for 2 seeds, checkpointing into DIR/ckpt and logging
DIR/metrics.jsonl.  On exit it writes DIR/result.npz (final parameters and metrics)
and prints ``done``; SIGINT / SIGTERM save and exit with 128 + signal.  ``--chunk-sleep``
slows each chunk on the host so a test can signal it mid-run.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax
import numpy as np

import envs
from hid_jax import checkpoint, runs, training
from hid_jax.discrete import DiscreteConfig, make_train

ENV = dict(n_bits=4, episode_length=6)
CONFIG = dict(rl="dqn", her_prob=0.8, hid="pchid", k_max=2, test="interaction", combine="average",
              hid_weight=0.1, k_growth_window=4, num_envs=2, eval_every=2, updates_per_iteration=2,
              batch_size=16, hid_batch_size=16, replay_transitions=120, hid_buffer_size=64, hidden=(16,),
              target_update_every=3)


def make(chunks: int):
    """(env, trainer, seed keys) of the tiny run with ``chunks`` chunks."""
    env = envs.make("BitFlip", **ENV)
    config = DiscreteConfig(num_iterations=chunks * CONFIG["eval_every"], **CONFIG)
    eval_states = jax.vmap(env.reset)(jax.random.split(jax.random.key(5), 8))
    trainer = make_train(env, config, eval_states=eval_states)
    return env, trainer, jax.random.split(jax.random.key(0), 2)


def flat(tree) -> dict:
    """Leaves of a pytree by path, as numpy (PRNG keys as their raw data)."""
    out = {}
    for path, x in jax.tree_util.tree_flatten_with_path(tree)[0]:
        if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            x = jax.random.key_data(x)
        out[jax.tree_util.keystr(path)] = np.asarray(x)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("dir")
    p.add_argument("--resume", action="store_true")
    p.add_argument("--chunks", type=int, default=6)
    p.add_argument("--every", type=int, default=1)
    p.add_argument("--chunk-sleep", type=float, default=0.0)
    a = p.parse_args(argv)
    out = Path(a.dir)
    out.mkdir(parents=True, exist_ok=True)
    env, trainer, keys = make(a.chunks)
    spec = checkpoint.Checkpointing(out / "ckpt", every=a.every, keep=2, resume=a.resume,
                                    fingerprint={"env": checkpoint.env_fingerprint(env)})
    log = runs.MetricsLog(out, "tiny", episodes_per_chunk=trainer.config.eval_every * trainer.config.num_envs,
                          env_steps_per_chunk=trainer.config.eval_every * trainer.config.num_envs
                          * env.spec.episode_length)
    if a.resume:
        start = checkpoint.latest_step(spec.directory) or 0
        log.truncate(start)
        print(f"resumed from chunk {start}", flush=True)

    def on_chunk(i, metrics):
        log.append(i, metrics)
        print(f"chunk {i + 1}", flush=True)
        time.sleep(a.chunk_sleep)

    try:
        with training.stop_on_signals():
            runner, metrics = training.run(trainer, keys, on_chunk, checkpoint=spec)
    except training.Interrupted as stop:
        print(f"interrupted: {stop}", flush=True)
        return stop.exit_code
    except checkpoint.CheckpointError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    np.savez(out / "result.npz", **{"runner" + k: v for k, v in flat(runner).items()},
             **{"metrics" + k: v for k, v in flat(metrics).items()})
    print("done", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
