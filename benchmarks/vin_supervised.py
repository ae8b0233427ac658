"""The GridWorld VIN's capacity: trained by plain supervision on optimal actions, how well does it do?

    python -m benchmarks.vin_supervised --maps 2000 --steps 3000 --max-distance 5 --out v.json

Independent of HID: ``--maps`` training maps (``GridWorld.reset`` with a seed the evaluation
set does not use), every free cell at optimal distance 1..``--max-distance`` from the goal
labelled with an optimal action (the move to the neighbour of least BFS distance), and
``--steps`` Adam steps of batch ``--batch`` on the cross-entropy.  The greedy policy is then
scored as ``experiments.gridworld`` scores it (the 1000 evaluation maps, 2n + 1 moves), by
optimal distance.  ``--max-distance 5`` gives the VIN only what PCHID-5's ground-truth buffers
could hold (goals at most 5 moves away) but on every such cell, which bounds what the
architecture can do with that horizon.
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
from hid_jax import runs
from hid_jax.networks import VIN
from hid_jax.rollout import first_success_step

BUCKETS = ((1, 3), (4, 5), (6, 8), (9, 12), (13, 10_000))


def optimal_labels(dist: jax.Array):
    """Per cell: the action to the neighbour of least distance, and whether it gets closer."""
    nb = neighbour_values(dist)
    return jnp.argmin(nb, -1), nb.min(-1) < dist


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--size", type=int, default=16)
    p.add_argument("--maps", type=int, default=2000)
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--batch", type=int, default=128)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--max-distance", type=int, default=UNREACHABLE - 1)
    p.add_argument("--out", default="vin_supervised.json")
    a = p.parse_args(argv)
    env = envs.make("GridWorld", size=a.size)
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(1), a.maps))
    goal, image = states.sim.goal, states.obs["observation"]
    dist = jax.jit(jax.vmap(bfs_distances))(states.sim.obstacles, goal)
    labels, closer = jax.jit(jax.vmap(optimal_labels))(dist)
    cells = np.argwhere(np.asarray(closer & (dist > 0) & (dist <= a.max_distance)))  # (N, 3): map, row, col
    net = VIN(num_outputs=8)
    params = net.init(jax.random.key(0), jax.tree.map(lambda x: x[:1], states.obs))
    tx = optax.adam(a.lr)
    opt = tx.init(params)

    @jax.jit
    def step(params, opt, idx):
        m, rc = idx[:, 0], idx[:, 1:].astype(jnp.int32)
        obs = {"observation": image[m], "position": rc, "desired_goal": goal[m], "achieved_goal": rc}
        y = labels[m, rc[:, 0], rc[:, 1]]
        loss_fn = lambda p: optax.softmax_cross_entropy_with_integer_labels(net.apply(p, obs), y).mean()
        loss, grads = jax.value_and_grad(loss_fn)(params)
        updates, opt = tx.update(grads, opt, params)
        return optax.apply_updates(params, updates), opt, loss

    rng = np.random.default_rng(0)
    start, losses = time.time(), []
    for i in range(a.steps):
        params, opt, loss = step(params, opt, jnp.asarray(cells[rng.integers(0, len(cells), a.batch)]))
        if i % 500 == 0 or i == a.steps - 1:
            losses.append((i, float(loss)))
            print(f"step {i}  loss {float(loss):.3f}  {time.time() - start:.0f} s", flush=True)
    ev = env.evaluation_set(1000)
    budget = jax.vmap(env.evaluation_budget)(ev)
    greedy = lambda prm, obs, key: jnp.argmax(net.apply(prm, obs), -1)
    first = first_success_step(env, greedy, params, jax.random.key(0), ev, int(budget.max()))
    success = np.asarray(first <= budget)
    n = np.asarray(jax.vmap(env.optimal_steps)(ev))
    by = success_by_distance(n, success[None].astype(np.float64), BUCKETS)
    result = {"device": runs.device_description(), "jax": jax.__version__, "date": time.strftime("%Y-%m-%d"),
              "args": vars(a), "pairs": int(len(cells)), "losses": losses, "eval_success": float(success.mean()),
              "by_distance": by, "train_s": round(time.time() - start, 1)}
    print(f"pairs {len(cells)}  eval success {success.mean():.3f}")
    for k, v in by.items():
        print(f"  n {k}: maps {v['maps']}  success {v['success']:.3f}")
    with open(a.out, "w") as f:
        json.dump(result, f, indent=1)


if __name__ == "__main__":
    main()
