"""Can the RND TEST tell a true k-step GridWorld pair from a shorter one?  Offline, against BFS.

    python -m benchmarks.rnd_probe --input goal_offset --out rnd_probe.json

The RND nets of ``hid`` (``rnd_init`` / ``rnd_train_step`` / ``rnd_relative_novelty``, the TEST's own
functions) are trained for ``--steps`` Adam steps of batch ``--batch`` on the ground-truth k-step
pairs (k <= ``--k-max``) of one random-action episode on each of ``--maps`` maps: what PCHID's
buffers would hold with a perfect TEST.  Predictor j - 2 learns from the pairs with k < j, as the
TEST trains it; ``--train-on all`` instead trains every predictor on every pair (one shared
predictor: the training rule before 2026-12-17, when the nets also saw the whole observation and
the threshold was absolute).  The candidates (k >= 2, not already achieved) of one
random-action episode on each of ``--test-maps`` fresh maps are then scored per horizon k: the ROC
AUC of the relative novelty for "true distance == k" (0.5: no information), accuracy and recall at
each of ``--thresholds`` (a pair is kept when its novelty exceeds the threshold times its
predictor's running training loss), the best accuracy of any threshold, and that of rejecting every
pair (the accuracy a TEST gets for nothing when true k-step pairs are rare).
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

import envs
from benchmarks.vin_supervised import random_walk_episodes
from hid_jax import hid as hidlib
from hid_jax import runs
from hid_jax.networks import Embedding


def random_walk_candidates(env, maps: int, k_max: int, key: jax.Array, rnd_input: str):
    """RND features, horizon k and true distance of every usable candidate (valid, not already
    achieved) of one random-action episode on each of ``maps`` fresh maps."""
    episodes = random_walk_episodes(env, maps, key)
    cands = hidlib.make_candidates(env, episodes, k_max, jnp.int32(k_max))
    usable = np.asarray(cands.valid & ~cands.trivial)
    distance = np.asarray(jax.jit(jax.vmap(env.steps_to))(cands.sim, cands.goal))
    x = np.asarray(jax.jit(lambda c: hidlib.rnd_features(hidlib.candidate_obs(env, c), rnd_input))(cands))
    return x[usable], np.asarray(cands.k)[usable], distance[usable]


def roc_auc(score: np.ndarray, label: np.ndarray) -> float:
    """Probability that a positive scores above a negative, ties counting half (Mann-Whitney U)."""
    pos, neg = score[label], np.sort(score[~label])
    if not len(pos) or not len(neg):
        return float("nan")
    below, not_above = np.searchsorted(neg, pos, "left"), np.searchsorted(neg, pos, "right")
    return float(np.sum(below + 0.5 * (not_above - below)) / (len(pos) * len(neg)))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--size", type=int, default=16)
    p.add_argument("--maps", type=int, default=500)
    p.add_argument("--test-maps", type=int, default=500)
    p.add_argument("--k-max", type=int, default=5)
    p.add_argument("--input", choices=hidlib.RND_INPUTS, default="goal_offset")
    p.add_argument("--train-on", choices=("shorter", "all"), default="shorter",
                   help="shorter: predictor j learns from pairs with k < j (the TEST's rule); all: every pair")
    p.add_argument("--steps", type=int, default=5000)
    p.add_argument("--batch", type=int, default=128)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--thresholds", default="2,5,10,20")
    p.add_argument("--out", default="rnd_probe.json")
    a = p.parse_args(argv)
    if a.k_max < 2 or min(a.maps, a.test_maps, a.steps, a.batch) < 1:
        p.error("--k-max must be >= 2 and --maps, --test-maps, --steps, --batch >= 1")
    thresholds = [float(t) for t in a.thresholds.split(",")]
    start = time.time()
    env = envs.make("GridWorld", size=a.size)
    x, k, d = random_walk_candidates(env, a.maps, a.k_max, jax.random.key(1), a.input)
    keep = d == k  # the ground-truth TEST's buffers
    x, k = x[keep], k[keep]
    k_train = np.ones_like(k) if a.train_on == "all" else k  # k = 1 rows train every predictor
    test_x, test_k, test_d = random_walk_candidates(env, a.test_maps, a.k_max, jax.random.key(2), a.input)

    embed, tx = Embedding(), optax.adam(a.lr)
    nets = hidlib.rnd_init(embed, tx, jax.random.key(10), jnp.asarray(x[:1]), a.k_max)
    step = jax.jit(lambda n, xb, kb: hidlib.rnd_train_step(embed.apply, tx, n, xb, kb, jnp.ones(kb.shape, bool)))
    rng = np.random.default_rng(0)
    for _ in range(a.steps):
        idx = rng.integers(0, len(k), a.batch)
        nets, loss = step(nets, jnp.asarray(x[idx]), jnp.asarray(k_train[idx]))
    relative = jax.jit(lambda xb, kb: hidlib.rnd_relative_novelty(embed.apply, nets, xb, kb))
    rows = {}
    for j in range(2, a.k_max + 1):
        sel = (test_k == j) & (test_d >= 1)
        rel = np.asarray(relative(jnp.asarray(test_x[sel]), jnp.asarray(test_k[sel])))
        label = test_d[sel] == j
        grid = np.quantile(rel, np.linspace(0, 1, 201))
        rows[f"k{j}"] = {
            "pairs": int(sel.sum()), "true_k_step": int(label.sum()), "auc": round(roc_auc(rel, label), 4),
            "accuracy": {t: round(float(((rel > t) == label).mean()), 4) for t in thresholds},
            "recall": {t: round(float((rel[label] > t).mean()), 4) if label.any() else None for t in thresholds},
            "best_accuracy": round(float(max(((rel > t) == label).mean() for t in grid)), 4),
            "reject_all_accuracy": round(float((~label).mean()), 4),
            "relative_novelty_quantiles": {
                "shorter_50_90_99": [round(float(q), 3) for q in np.quantile(rel[~label], [0.5, 0.9, 0.99])],
                "true_1_10_50": [round(float(q), 3) for q in np.quantile(rel[label], [0.01, 0.1, 0.5])]
                if label.any() else None},
        }
        r = rows[f"k{j}"]
        print(f"k {j}: {r['pairs']} pairs, {r['true_k_step']} truly k-step, AUC {r['auc']:.3f}, best accuracy "
              f"{r['best_accuracy']:.3f} (reject all {r['reject_all_accuracy']:.3f}); at thresholds "
              + ", ".join(f"{t:g}: {r['accuracy'][t]:.3f}/{r['recall'][t]}" for t in thresholds), flush=True)
    result = {"device": runs.device_description(), "jax": jax.__version__, "date": time.strftime("%Y-%m-%d"),
              "args": vars(a), "train_pairs": int(len(k)), "final_loss": float(loss),
              "by_horizon": rows, "seconds": round(time.time() - start, 1)}
    with open(a.out, "w") as f:
        json.dump(result, f, indent=1)


if __name__ == "__main__":
    main()
