"""The GridWorld VIN's capacity: trained by plain supervision on optimal actions, how well does it do?

    python -m benchmarks.vin_supervised --maps 2000 --steps 3000 --max-distance 5 --out v.json

Independent of HID: ``--maps`` training maps (``GridWorld.reset`` with a seed the evaluation
set does not use), every free cell at optimal distance 1..``--max-distance`` from the goal
labelled with an optimal action (the move to the neighbour of least BFS distance), and
``--steps`` Adam steps of batch ``--batch`` on the cross-entropy.  The greedy policy is then
scored as ``experiments.gridworld`` scores it (``--eval-maps`` evaluation maps, 1000, 2n + 1 moves), by
optimal distance.  ``--max-distance 5`` gives the VIN only what PCHID-5's ground-truth buffers
could hold (goals at most 5 moves away) but on every such cell, which bounds what the
architecture can do with that horizon.

``--data random_walk`` trains instead on what HID would get from one random-action episode per
map: its ground-truth k-step pairs (s_t, m(s_{t+k})) -> a_t for k <= ``--max-distance``, the goal
being wherever the walk went.  Set beside the optimal-label run on as many maps, it tells whether
the data a trajectory yields, rather than the learner, limits PCHID with the ground-truth TEST.

``--data buffer --run DIR`` trains instead, offline and from scratch, on the HID buffers that a
GridWorld run (``experiments.gridworld``'s run folder, its last checkpoint) ended with, one seed's
(``--seed-index``) over every slot B_1..B_K: the same pairs the online learner had, in one
offline schedule.  ``--maps`` is then ignored.

``--policy run --run DIR`` trains nothing: the policy is the HID net that a GridWorld run's
Interaction TEST rolled, at its last checkpoint (``--method``, ``--seed-index``), scored the same way.

``--test-maps N`` then measures the Interaction TEST as PCHID-``--test-k`` runs it, with the
policy (trained here or the run's) as the greedy policy: the k-step candidates (k <= ``--test-k``) of one episode on each
of N fresh maps, collected by random actions and by the VIN acting epsilon-greedily (0.1), judged
against BFS ground truth over the k >= 2 pairs.  It tells how good the policy must be for the TEST
to reach a given accuracy, and where its errors fall (k, true distance).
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
from benchmarks.gridworld_by_distance import success_by_distance
from envs.gridworld import UNREACHABLE, bfs_distances, neighbour_values
from hid_jax import hid as hidlib
from hid_jax import replay, runs
from hid_jax.networks import VIN
from hid_jax.rollout import collect_episodes, epsilon_greedy, first_success_step

BUCKETS = ((1, 3), (4, 5), (6, 8), (9, 12), (13, 10_000))


def optimal_labels(dist: jax.Array):
    """Per cell: the action to the neighbour of least distance, and whether it gets closer."""
    nb = neighbour_values(dist)
    return jnp.argmin(nb, -1), nb.min(-1) < dist


def buffer_items(buf: replay.ItemBuffer):
    """Every item held by one (unbatched) HID buffer, slot after slot, and the count per k."""
    size = np.asarray(buf.size)
    slot = np.concatenate([np.full(n, i) for i, n in enumerate(size)])
    index = np.concatenate([np.arange(n) for n in size])
    items = jax.tree.map(lambda d: jnp.asarray(np.asarray(d)[slot, index]), buf.data)
    per_k = np.bincount(np.asarray(items["k"]), minlength=len(size) + 1)[1:]
    return items, [int(c) for c in per_k]


def random_walk_episodes(env, maps: int, key: jax.Array):
    """One random-action episode on each of ``maps`` fresh maps."""
    n_act = env.spec.action_space.n
    walk = lambda params, obs, k: jax.random.randint(k, obs["position"].shape[:1], 0, n_act)
    return jax.jit(lambda k: collect_episodes(env, walk, None, k, maps))(key)


def random_walk_pairs(env, maps: int, max_distance: int, key: jax.Array):
    """The ground-truth k-step HID items (k <= ``max_distance``) of one random-action episode on each
    of ``maps`` fresh maps, kept as PCHID keeps them (``hid.relabel_test_store``, B_1..B_K large
    enough for all); and the count per k."""
    episodes = random_walk_episodes(env, maps, key)
    buf = replay.item_buffer_init(hidlib.hid_item_shapes(env, episodes), max_distance,
                                  maps * env.spec.episode_length)
    # (the ground-truth TEST draws nothing from the key)
    buf, _ = hidlib.relabel_test_store(env, buf, episodes, jnp.int32(max_distance), key, test="ground_truth",
                                       k_max=max_distance, slot_per_k=True)
    return buffer_items(buf)


def run_seed_runner(run_dir: str, method: str, seed_index: int, size: int):
    """One seed's training state (``discrete.Runner``) at the last checkpoint of a GridWorld run
    folder, that method's config and the run's experiment settings."""
    from experiments import gridworld
    from hid_jax import checkpoint
    from hid_jax.discrete import make_train

    saved = runs.load_config(run_dir)
    exp = gridworld.GridWorldExperiment(**{f: saved[f] for f in saved if f in gridworld.GridWorldExperiment.__dataclass_fields__})
    if exp.size != size:
        raise SystemExit(f"--size {size}, but {run_dir} trained on {exp.size}x{exp.size} maps")
    if not 0 <= seed_index < exp.seeds:
        raise SystemExit(f"--seed-index {seed_index}: {run_dir} has seeds 0..{exp.seeds - 1}")
    env = envs.make("GridWorld", size=exp.size)
    config = gridworld.method_config(method, exp)
    trainer = make_train(env, config)
    keys = jax.random.split(jax.random.key(exp.seed), exp.seeds)  # experiments.common.run_methods' seeds
    try:
        runner, _ = checkpoint.load_runner(runs.checkpoint_dir(run_dir, method), trainer, keys, fingerprint={
            "method": method, "env": checkpoint.env_fingerprint(env)})
    except checkpoint.CheckpointError as err:
        raise SystemExit(str(err)) from None
    return jax.tree.map(lambda x: x[seed_index], runner), config, exp


def run_buffer_items(run_dir: str, method: str, seed_index: int, size: int):
    """The HID items of one seed's buffers at the last checkpoint of a GridWorld run folder."""
    runner, _, _ = run_seed_runner(run_dir, method, seed_index, size)
    return buffer_items(runner.hid_buffer)


def run_hid_params(run_dir: str, method: str, seed_index: int, size: int):
    """The parameters of the net a GridWorld run's Interaction TEST rolls (``discrete``'s greedy
    HID policy: the HID net's, or the shared net's under joint training), at its last checkpoint;
    that method's config and the run's experiment settings."""
    runner, config, exp = run_seed_runner(run_dir, method, seed_index, size)
    if not config.uses_hid:
        raise SystemExit(f"--policy run: {method!r} has no HID net")
    return (runner.q_params if config.shared_network else runner.hid_params), config, exp


def interaction_test_quality(env, greedy, params, maps: int, k_max: int, key: jax.Array, epsilon: float):
    """Accuracy / recall of the Interaction TEST with ``greedy`` on the k <= ``k_max`` candidates
    of one episode per fresh map (behaviour: ``greedy`` with probability 1 - ``epsilon``, else a
    random action), over the k >= 2 pairs as ``hid.store_accepted`` reports them; plus the
    candidates per (k, true distance) and how many of them the TEST accepted."""
    behaviour = epsilon_greedy(greedy, epsilon, env.spec.action_space.n)
    k_eps, k_test = jax.random.split(key)
    episodes = jax.jit(lambda k: collect_episodes(env, behaviour, params, k, maps))(k_eps)
    cands = hidlib.make_candidates(env, episodes, k_max, jnp.int32(k_max))
    passed = jax.jit(lambda c: hidlib.interaction_test(env, greedy, params, k_test, c, k_max))(cands)
    usable = np.asarray(cands.valid & ~cands.trivial & (cands.k >= 2))
    distance = np.asarray(jax.jit(jax.vmap(env.steps_to))(cands.sim, cands.goal))
    k, passed = np.asarray(cands.k), np.asarray(passed)
    quality = hidlib.pooled_test_quality(hidlib.test_quality(passed, distance == k, usable))
    table = {}
    for kk in range(2, k_max + 1):
        for d in range(1, kk + 1):
            rows = usable & (k == kk) & (distance == d)
            if rows.any():
                table[f"k{kk}_d{d}"] = {"pairs": int(rows.sum()), "accepted": int(passed[rows].sum())}
    return {"epsilon": epsilon, "pairs": int(usable.sum()), **quality, "by_k_and_distance": table}


def train_on_data(env, net: VIN, a: argparse.Namespace):
    """A VIN trained from scratch on ``--data`` (the script's first use): its parameters, the
    training pairs, their count per k (None for optimal labels) and the loss curve."""
    if a.data == "optimal":
        states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(1), a.maps))
        goal, image = states.sim.goal, states.obs["observation"]
        dist = jax.jit(jax.vmap(bfs_distances))(states.sim.obstacles, goal)
        labels, closer = jax.jit(jax.vmap(optimal_labels))(dist)
        cells = np.argwhere(np.asarray(closer & (dist > 0) & (dist <= a.max_distance)))  # (N, 3): map, row, col
        per_k = None
    elif a.data == "random_walk":
        if a.max_distance >= UNREACHABLE - 1:
            raise SystemExit("--data random_walk needs --max-distance (the largest k of the pairs)")
        items, per_k = random_walk_pairs(env, a.maps, a.max_distance, jax.random.key(2))
        print(f"random-walk pairs per k: {per_k}", flush=True)
    else:
        if not a.run:
            raise SystemExit("--data buffer needs --run (a GridWorld run folder)")
        items, per_k = run_buffer_items(a.run, a.method, a.seed_index, a.size)
        print(f"buffer pairs per k: {per_k}", flush=True)
    params = net.init(jax.random.key(0), jax.tree.map(lambda x: x[None], env.reset(jax.random.key(1)).obs))
    tx = optax.adam(a.lr)
    opt = tx.init(params)

    def batch_of(idx):
        if a.data != "optimal":
            rows = jax.tree.map(lambda x: x[idx], items)
            return hidlib.item_obs(env, rows), rows["action"]
        m, rc = idx[:, 0], idx[:, 1:].astype(jnp.int32)
        obs = {"observation": image[m], "position": rc, "desired_goal": goal[m], "achieved_goal": rc}
        return obs, labels[m, rc[:, 0], rc[:, 1]]

    @jax.jit
    def step(params, opt, idx):
        obs, y = batch_of(idx)
        loss_fn = lambda p: optax.softmax_cross_entropy_with_integer_labels(net.apply(p, obs), y).mean()
        loss, grads = jax.value_and_grad(loss_fn)(params)
        updates, opt = tx.update(grads, opt, params)
        return optax.apply_updates(params, updates), opt, loss

    rng = np.random.default_rng(0)
    start, losses = time.time(), []
    n_rows = len(cells) if per_k is None else sum(per_k)
    draw = (lambda: cells[rng.integers(0, n_rows, a.batch)]) if per_k is None else (lambda: rng.integers(0, n_rows, a.batch))
    for i in range(a.steps):
        params, opt, loss = step(params, opt, jnp.asarray(draw()))
        if i % 500 == 0 or i == a.steps - 1:
            losses.append((i, float(loss)))
            print(f"step {i}  loss {float(loss):.3f}  {time.time() - start:.0f} s", flush=True)
    return params, int(n_rows), per_k, losses


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--size", type=int, default=16)
    p.add_argument("--maps", type=int, default=2000)
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--batch", type=int, default=128)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--max-distance", type=int, default=UNREACHABLE - 1)
    p.add_argument("--data", choices=("optimal", "random_walk", "buffer"), default="optimal",
                   help="optimal: every cell within --max-distance, BFS labels; random_walk: HID's ground-truth "
                        "pairs of one random episode per map; buffer: a GridWorld run's final HID buffers")
    p.add_argument("--policy", choices=("trained", "run"), default="trained",
                   help="trained: the VIN this script trains on --data; run: no training, the HID net at the "
                        "last checkpoint of --run (its method's, its seed's), to score and to probe the TEST with "
                        "(the run's own evaluation for PCHID alone; with a Q-net, the HID net alone, as its TEST rolls)")
    p.add_argument("--run", default="", help="--data buffer / --policy run: the GridWorld run folder")
    p.add_argument("--method", default="PCHID ground truth", help="--data buffer / --policy run: the method in that run")
    p.add_argument("--seed-index", type=int, default=0, help="--data buffer / --policy run: whose buffers or net")
    p.add_argument("--eval-maps", type=int, default=None,
                   help="evaluation maps (GridWorld.evaluation_set); default 1000, or the run's with --policy run")
    p.add_argument("--test-maps", type=int, default=0,
                   help="then measure the Interaction TEST with the policy on one episode per map of this many")
    p.add_argument("--test-k", type=int, default=None,
                   help="--test-maps: the largest k of the candidates (PCHID-K, >= 2); default 5, or the run's k_max")
    p.add_argument("--out", default="vin_supervised.json")
    a = p.parse_args(argv)
    if a.test_maps < 0:
        p.error(f"--test-maps must be >= 0, got {a.test_maps}")
    if a.test_k is not None and a.test_k < 2:
        p.error(f"--test-k must be >= 2 (the TEST judges k >= 2 pairs), got {a.test_k}")
    if a.eval_maps is not None and a.eval_maps < 1:
        p.error(f"--eval-maps must be >= 1, got {a.eval_maps}")
    training = ("maps", "steps", "batch", "lr", "max_distance", "data")
    if a.policy == "run":
        if not a.run:
            p.error("--policy run needs --run (a GridWorld run folder)")
        ignored = [f"--{f.replace('_', '-')}" for f in training if getattr(a, f) != p.get_default(f)]
        if ignored:
            p.error(f"--policy run trains nothing: {', '.join(ignored)} would be ignored")
    env = envs.make("GridWorld", size=a.size)
    net = VIN(num_outputs=8)
    start = time.time()
    if a.policy == "run":
        params, config, exp = run_hid_params(a.run, a.method, a.seed_index, a.size)
        n_rows, per_k, losses = 0, None, []
        a.eval_maps = exp.eval_maps if a.eval_maps is None else a.eval_maps
        a.test_k = max(config.k_max, 2) if a.test_k is None else a.test_k  # PCHID-1 has no k >= 2 pairs: probe k = 2
        for f in training:  # not used: left out of the recorded arguments
            delattr(a, f)
        if config.uses_rl:
            print(f"note: {a.method} acts with its Q-net; this scores its HID net alone (what its TEST rolls)")
    else:
        params, n_rows, per_k, losses = train_on_data(env, net, a)
    # seconds to train the VIN on --data (data preparation included), or to load --run's checkpoint
    prepare_s = round(time.time() - start, 1)
    a.eval_maps = 1000 if a.eval_maps is None else a.eval_maps
    a.test_k = 5 if a.test_k is None else a.test_k
    ev = env.evaluation_set(a.eval_maps)
    budget = jax.vmap(env.evaluation_budget)(ev)
    greedy = lambda prm, obs, key: jnp.argmax(net.apply(prm, obs), -1)
    first = first_success_step(env, greedy, params, jax.random.key(0), ev, int(budget.max()))
    success = np.asarray(first <= budget)
    n = np.asarray(jax.vmap(env.optimal_steps)(ev))
    by = success_by_distance(n, success[None].astype(np.float64), BUCKETS)
    result = {"device": runs.device_description(), "jax": jax.__version__, "date": time.strftime("%Y-%m-%d"),
              "args": vars(a), "pairs": int(n_rows), "pairs_per_k": per_k, "losses": losses, "eval_success": float(success.mean()),
              "by_distance": by,
              ("load_s" if a.policy == "run" else "train_s"): prepare_s, "eval_s": round(time.time() - start - prepare_s, 1)}
    print(f"pairs {n_rows}  eval success {success.mean():.3f}")
    for k, v in by.items():
        print(f"  n {k}: maps {v['maps']}  success {v['success']:.3f}")
    if a.test_maps:
        result["interaction_test"] = [
            interaction_test_quality(env, greedy, params, a.test_maps, a.test_k, jax.random.key(3 + i), eps)
            for i, eps in enumerate((1.0, 0.1))]
        for q in result["interaction_test"]:
            show = lambda v: "-" if v is None else f"{v:.3f}"  # None: no pair judged / truly k-step
            print(f"Interaction TEST (behaviour epsilon {q['epsilon']}): {q['pairs']} pairs with k >= 2, "
                  f"accuracy {show(q.get('test_accuracy'))}, recall {show(q.get('test_recall'))}")
            for cell, v in q["by_k_and_distance"].items():
                print(f"  {cell}: {v['pairs']} pairs, {v['accepted']} accepted")
    with open(a.out, "w") as f:
        json.dump(result, f, indent=1)


if __name__ == "__main__":
    main()
