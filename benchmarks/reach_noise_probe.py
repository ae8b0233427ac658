"""Why PCHID's training success on FetchReach depends on its K schedule: the trained mean's pull
toward the goal, the final-step success under acting noise, and the HID labels per k.

    python -m benchmarks.reach_noise_probe --schedule paper --out probe_paper_s0.json
    python -m benchmarks.reach_noise_probe --schedule fast --out probe_fast_s0.json

Trains the ``PCHID`` method of ``experiments.fetch_reach`` (its paper preset, one seed: seed
``--seed-index`` of the experiment's ``--seeds 3`` split, so the curves match that run's seed)
with K grown by Algorithm 1's rule (``paper``: window 100, threshold 0.03) or at once (``fast``:
window 10, threshold 10, i.e. K + 1 every 20 HID steps).  At each of ``--probe-episodes`` it
measures, on ``--probe-states`` fresh resets:

* per offset radius r (``--radii``, metres, random directions): one deterministic step toward
  ``m(s) + r u``: the gain (distance moved along u over r: 1 = lands on the goal; the paper's
  Sec. 3 Ornstein-Uhlenbeck 'epsilon'), the step length, its cosine to u and the mean's norm;
* per acting std sigma (``--sigmas``, unit action box): success at the last step and the final
  distance of whole episodes acting with the evaluation policy (the mean clipped to the box) plus
  N(0, sigma^2), which the env clips again (sigma 1 is PCHID's noise; its training behaviour adds the
  noise to the unclipped mean);
* per k, over the HID buffer: the pairs kept, the mean offset |g' - m(s_t)|, and the clipped label
  action's norm and component along the offset (what the MSE fits the mean to).
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

from hid_jax import hid as hidlib
from hid_jax import ppo, runs, training
from hid_jax.rollout import rollout_from

SCHEDULES = {"paper": dict(k_growth_window=hidlib.K_GROWTH_WINDOW, k_growth_threshold=hidlib.K_GROWTH_THRESHOLD),
             "fast": dict(k_growth_window=10, k_growth_threshold=10.0)}


def floats(text: str):
    return tuple(float(x) for x in text.split(","))


def ints(text: str):
    return tuple(int(x) for x in text.split(","))


def make_probe(env, trainer, states, radii, sigmas, key):
    """``probe(one_seed_runner) -> {name: scalar}``: the step and noise measurements (module doc)."""
    n, t_len = states.reward.shape[0], env.spec.episode_length
    x0 = states.obs["achieved_goal"]
    direction = jax.random.normal(key, x0.shape)
    direction = direction / jnp.linalg.norm(direction, axis=-1, keepdims=True)
    action_dim = int(np.prod(env.spec.action_space.shape))

    def probe(runner):
        out = {}
        for r in radii:
            relabelled = jax.vmap(env.with_goal)(states, x0 + r * direction)
            action = trainer.policy(runner, relabelled.obs)
            moved = jax.vmap(env.step)(relabelled, action).obs["achieved_goal"] - x0
            along = jnp.sum(moved * direction, axis=-1)
            length = jnp.linalg.norm(moved, axis=-1)
            out[f"gain_r{r}"] = jnp.mean(along / r)
            out[f"step_m_r{r}"] = jnp.mean(length)
            out[f"cos_r{r}"] = jnp.mean(along / jnp.maximum(length, 1e-9))
            out[f"mean_norm_r{r}"] = jnp.mean(jnp.linalg.norm(action[..., :3], axis=-1))
        for s in sigmas:
            noisy = lambda p, obs, k, s=s: trainer.policy(p, obs) + s * jax.random.normal(k, (n, action_dim))
            episodes = rollout_from(env, noisy, runner, jax.random.fold_in(key, 1), states, t_len)
            final = episodes.achieved[jnp.arange(n), episodes.length]
            out[f"success_sigma{s}"] = jnp.mean(episodes.success)
            out[f"final_distance_m_sigma{s}"] = jnp.mean(jnp.linalg.norm(final - episodes.goal, axis=-1))
        return out

    return jax.jit(probe)


def label_stats(env, buffer) -> dict:
    """Per k (slot k - 1 of PCHID's buffers, one seed): pairs kept, mean |g' - m(s_t)|, and the
    clipped label action's xyz norm and component along the offset."""
    out = {}
    sizes = np.asarray(buffer.size)
    for slot, size in enumerate(sizes):
        if not size:
            continue
        items = jax.tree.map(lambda x: x[slot, :size], buffer.data)
        achieved = np.asarray(hidlib.item_obs(env, items)["achieved_goal"])
        offset = np.asarray(items["goal"]) - achieved
        distance = np.linalg.norm(offset, axis=-1)
        label = np.clip(np.asarray(items["action"]).reshape(size, -1)[:, :offset.shape[-1]], -1.0, 1.0)
        along = np.sum(label * offset, axis=-1) / np.maximum(distance, 1e-9)
        out[f"k{slot + 1}"] = {"pairs": int(size), "offset_m": float(distance.mean()),
                               "label_norm": float(np.linalg.norm(label, axis=-1).mean()),
                               "label_along_offset": float(along.mean())}
    return out


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--schedule", choices=sorted(SCHEDULES), default="paper", help="K growth: Algorithm 1's or at once")
    p.add_argument("--seed-index", type=int, default=0, help="seed i of the experiment's --seeds 3 split")
    p.add_argument("--steps", type=int, default=10_000, help="env steps (5 episodes of 50 per iteration)")
    p.add_argument("--probe-episodes", type=ints, default=(100, 200), help="training episodes to probe at")
    p.add_argument("--probe-states", type=int, default=200)
    p.add_argument("--radii", type=floats, default=(0.02, 0.05, 0.1, 0.2))
    p.add_argument("--sigmas", type=floats, default=(0.0, 0.25, 0.5, 1.0))
    p.add_argument("--task", default="FetchReach", help="FetchReach (the study) or PointReach (the tests)")
    p.add_argument("--out", default="reach_noise_probe.json")
    a = p.parse_args(argv)
    if not 0 <= a.seed_index < 3:
        p.error(f"--seed-index must be 0, 1 or 2, got {a.seed_index}")
    from experiments import common, fetch_common as fc
    from experiments.fetch_reach import ReachExperiment

    exp = ReachExperiment(seeds=1, methods="PCHID", steps=a.steps, eval_every=10, eval_episodes=100,
                          **SCHEDULES[a.schedule])
    try:
        exp.validate()
    except ValueError as e:
        p.error(str(e))
    episodes_per_chunk = exp.eval_every * exp.num_envs
    bad = [e for e in a.probe_episodes if e % episodes_per_chunk or not 0 < e <= exp.iterations * exp.num_envs]
    if bad:
        p.error(f"--probe-episodes {bad}: each must be a multiple of {episodes_per_chunk} "
                f"up to {exp.iterations * exp.num_envs}")
    if a.task == "FetchReach":
        fc.enable_compile_cache(exp.compile_cache)
        env = fc.make_env("FetchReach", exp.batching)
    else:
        import envs

        env = envs.make(a.task)
    trainer = ppo.make_train(env, fc.method_config(fc.REACH_METHODS["PCHID"], exp))
    init, chunk = training.jitted(trainer)
    runner = init(common.seed_keys(exp.seed, 3)[a.seed_index:a.seed_index + 1])
    states = jax.vmap(env.reset)(jax.random.split(jax.random.key(123), a.probe_states))
    probe = make_probe(env, trainer, states, a.radii, a.sigmas, jax.random.key(5))
    result = {"task": a.task, "schedule": a.schedule, **SCHEDULES[a.schedule], "seed_index": a.seed_index,
              "backend": jax.default_backend(), "device": str(jax.devices()[0]), "jax": jax.__version__,
              "chunks": []}
    start = time.time()
    for i in range(trainer.num_chunks):
        runner, metrics = chunk(runner)
        episode = (i + 1) * episodes_per_chunk
        row = {"episode": episode, "train_success": float(np.mean(metrics["train"]["episode_success"])),
               "eval_success": float(np.mean(metrics["eval_success"])), "K": int(np.asarray(runner.schedule.k)[0]),
               "wall_s": round(time.time() - start, 1)}
        if episode in a.probe_episodes:
            one = jax.tree.map(lambda x: x[0], runner)
            row["probe"] = {k: round(float(v), 4) for k, v in probe(one).items()}
            row["labels"] = label_stats(env, one.hid_buffer)
        result["chunks"].append(row)
        runs.say(json.dumps({k: v for k, v in row.items() if k not in ("probe", "labels")}))
        with open(a.out, "w") as f:
            json.dump(result, f, indent=1)
    return result


if __name__ == "__main__":
    main()
