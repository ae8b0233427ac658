"""Plain NumPy / Python reference implementations of BitFlip and GridWorld.

Written independently of ``envs/`` (no JAX) from the environment rules in the
issue, so that the tests can check the JAX environments step by step against
them and the benchmark has a fair CPU baseline.  Everything is vectorised over
a leading batch axis; ``bfs_reference`` is the deliberately simple one-map
``collections.deque`` BFS the tests compare ``envs.gridworld.bfs_distances``
against.

Shared semantics (as documented in ``envs/core.py``):
  * an integer action outside ``[0, n)`` is a no-op that still counts a step and
    sets ``invalid``;
  * ``done = success | (steps >= episode_length)``, ``truncation`` is 1 only
    when the time limit ended an episode that did not succeed;
  * stepping a finished episode keeps counting steps (no implicit reset);
    ``auto_reset`` replaces finished episodes with fresh ones.
"""

from __future__ import annotations

import collections
from typing import Dict, Optional, Tuple

import numpy as np

# 8-neighbour moves, in the order N, S, E, W, NE, NW, SE, SW.
MOVES = np.array([[-1, 0], [1, 0], [0, 1], [0, -1], [-1, 1], [-1, -1], [1, 1], [1, -1]], np.int64)

Batch = Dict[str, np.ndarray]


def _time_limit(success: np.ndarray, steps: np.ndarray, episode_length: int) -> Tuple[np.ndarray, np.ndarray]:
    """(done, truncation) as float32 from success and the step count."""
    time_up = steps >= episode_length
    done = success | time_up
    truncation = time_up & ~success
    return done.astype(np.float32), truncation.astype(np.float32)


# ----------------------------------------------------------------------------
# BitFlip
# ----------------------------------------------------------------------------
class NumpyBitFlip:
    """Batched BitFlip: ``bits``/``goal`` (B, n) bool, ``steps`` (B,) int64."""

    def __init__(self, n_bits: int = 11, episode_length: Optional[int] = None):
        self.n_bits = n_bits
        self.episode_length = episode_length or n_bits

    def reset(self, rng: np.random.Generator, batch: int) -> Batch:
        n = self.n_bits
        bits = rng.random((batch, n)) < 0.5
        goal = rng.random((batch, n)) < 0.5
        same = np.all(bits == goal, axis=1)
        flip = rng.integers(0, n, batch)
        goal[same, flip[same]] ^= True
        return {"bits": bits, "goal": goal, "steps": np.zeros(batch, np.int64)}

    def from_arrays(self, bits, goal, steps=None) -> Batch:
        """A reference state copied from given arrays (e.g. a JAX reset)."""
        bits = np.asarray(bits) > 0.5
        goal = np.asarray(goal) > 0.5
        steps = np.zeros(bits.shape[0], np.int64) if steps is None else np.asarray(steps).astype(np.int64)
        return {"bits": bits.copy(), "goal": goal.copy(), "steps": steps.copy()}

    def step(self, state: Batch, action: np.ndarray) -> Tuple[Batch, Batch]:
        """One step for the whole batch; returns ``(next_state, out)`` where ``out``
        holds reward, done, success, truncation and invalid (float32, (B,))."""
        action = np.asarray(action).astype(np.int64)
        invalid = (action < 0) | (action >= self.n_bits)
        bits = state["bits"].copy()
        rows = np.nonzero(~invalid)[0]
        bits[rows, action[rows]] ^= True
        steps = state["steps"] + 1
        success = np.all(bits == state["goal"], axis=1)
        done, truncation = _time_limit(success, steps, self.episode_length)
        out = {
            "reward": success.astype(np.float32) - 1.0,
            "done": done,
            "success": success.astype(np.float32),
            "truncation": truncation,
            "invalid": invalid.astype(np.float32),
        }
        return {"bits": bits, "goal": state["goal"], "steps": steps}, out

    def auto_reset(self, state: Batch, done: np.ndarray, rng: np.random.Generator) -> Batch:
        """Replace the finished episodes (``done > 0``) by fresh ones."""
        idx = np.nonzero(done > 0)[0]
        if idx.size:
            fresh = self.reset(rng, idx.size)
            state = {k: v.copy() for k, v in state.items()}
            for k in state:
                state[k][idx] = fresh[k]
        return state


# ----------------------------------------------------------------------------
# GridWorld
# ----------------------------------------------------------------------------
def vin_map_reference(rng: np.random.Generator, size: int, max_obstacles: int = 50, max_side: int = 2):
    """One map by the VIN generator's rule, in plain NumPy: a goal uniform over the grid,
    redrawn while on the border; ``max_obstacles`` rectangles, each with a top-left cell
    uniform over 1..size-1 and sides uniform over 1..max_side, kept unless it covers the
    goal; then the border.  Returns ``(obstacles, goal)``; walled-in goals are not redrawn."""
    while True:
        goal = tuple(int(v) for v in rng.integers(0, size, 2))
        if 0 < goal[0] < size - 1 and 0 < goal[1] < size - 1:
            break
    obstacles = np.zeros((size, size), bool)
    for _ in range(max_obstacles):
        r, c = rng.integers(1, size, 2)
        h, w = rng.integers(1, max_side + 1, 2)
        trial = obstacles.copy()
        trial[r:r + h, c:c + w] = True
        if not trial[goal]:
            obstacles = trial
    obstacles[0, :] = obstacles[-1, :] = obstacles[:, 0] = obstacles[:, -1] = True
    return obstacles, goal


def bfs_reference(obstacles: np.ndarray, target) -> np.ndarray:
    """Shortest 8-neighbour path lengths from every cell to ``target`` on one map.

    Plain breadth-first search with ``collections.deque``; a move is blocked only
    when its destination is an obstacle or off the map.  Unreachable cells (and
    obstacles, and everything when the target is an obstacle) get -1.
    """
    obstacles = np.asarray(obstacles, bool)
    h, w = obstacles.shape
    dist = np.full((h, w), -1, np.int64)
    tr, tc = int(target[0]), int(target[1])
    if obstacles[tr, tc]:
        return dist
    dist[tr, tc] = 0
    queue = collections.deque([(tr, tc)])
    while queue:
        r, c = queue.popleft()
        for dr, dc in MOVES:
            nr, nc = r + dr, c + dc
            if 0 <= nr < h and 0 <= nc < w and not obstacles[nr, nc] and dist[nr, nc] < 0:
                dist[nr, nc] = dist[r, c] + 1
                queue.append((nr, nc))
    return dist


def bfs_batch(obstacles: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """Vectorised frontier BFS over a batch of maps ``(B, H, W)``; -1 = unreachable.

    Used by the NumPy GridWorld's reset (the per-map deque BFS is far too slow for
    large batches); the tests check it against :func:`bfs_reference`.
    """
    obstacles = np.asarray(obstacles, bool)
    b, h, w = obstacles.shape
    dist = np.full((b, h, w), -1, np.int64)
    ar = np.arange(b)
    frontier = np.zeros((b, h, w), bool)
    ok = ~obstacles[ar, targets[:, 0], targets[:, 1]]
    frontier[ar[ok], targets[ok, 0], targets[ok, 1]] = True
    dist[frontier] = 0
    free = ~obstacles
    d = 0
    while frontier.any():
        d += 1
        padded = np.pad(frontier, ((0, 0), (1, 1), (1, 1)))
        reach = np.zeros_like(frontier)
        for dr, dc in MOVES:
            reach |= padded[:, 1 + dr : 1 + dr + h, 1 + dc : 1 + dc + w]
        frontier = reach & free & (dist < 0)
        dist[frontier] = d
    return dist


class NumpyGridWorld:
    """Batched VIN-style GridWorld: ``obstacles`` (B, H, W) bool, ``position`` and
    ``goal`` (B, 2) int64, ``steps`` (B,) int64.  Same rules as ``envs.gridworld``."""

    def __init__(self, size: int = 16, max_obstacles: int = 50, max_obstacle_side: int = 2,
                 episode_length: int = 50, goal_reward: float = 10.0, step_reward: float = -0.02):
        self.size = size
        self.max_obstacles = max_obstacles
        self.max_obstacle_side = max_obstacle_side
        self.episode_length = episode_length
        self.goal_reward = goal_reward
        self.step_reward = step_reward

    def sample_maps(self, rng: np.random.Generator, batch: int) -> Tuple[np.ndarray, np.ndarray]:
        """(obstacles, goal): border wall + up to ``max_obstacles`` rectangles, none covering the goal."""
        s, m = self.size, self.max_obstacles
        goal = rng.integers(1, s - 1, (batch, 2))
        top = rng.integers(1, s - 1, (batch, m, 2))
        side = rng.integers(1, self.max_obstacle_side + 1, (batch, m, 2))
        idx = np.arange(s)
        in_r = (idx >= top[..., :1]) & (idx < top[..., :1] + side[..., :1])  # (B, m, s)
        in_c = (idx >= top[..., 1:]) & (idx < top[..., 1:] + side[..., 1:])
        covers_goal = (in_r[np.arange(batch), :, goal[:, 0]]) & (in_c[np.arange(batch), :, goal[:, 1]])
        in_r = in_r & ~covers_goal[..., None]
        obstacles = np.einsum("bmr,bmc->brc", in_r.astype(np.int32), in_c.astype(np.int32)) > 0
        obstacles[:, 0, :] = obstacles[:, -1, :] = True
        obstacles[:, :, 0] = obstacles[:, :, -1] = True
        return obstacles, goal

    def reset(self, rng: np.random.Generator, batch: int) -> Batch:
        s = self.size
        obstacles = np.zeros((batch, s, s), bool)
        goal = np.zeros((batch, 2), np.int64)
        position = np.zeros((batch, 2), np.int64)
        todo = np.arange(batch)
        while todo.size:  # redraw maps whose goal is walled in
            obs, g = self.sample_maps(rng, todo.size)
            dist = bfs_batch(obs, g)
            can_start = (dist > 0).reshape(todo.size, -1)
            ok = can_start.any(axis=1)
            # uniform choice among allowed cells: argmax of random scores on allowed cells
            scores = np.where(can_start, rng.random(can_start.shape), -1.0)
            flat = scores.argmax(axis=1)
            sel = todo[ok]
            obstacles[sel], goal[sel] = obs[ok], g[ok]
            position[sel] = np.stack([flat[ok] // s, flat[ok] % s], axis=1)
            todo = todo[~ok]
        return {"obstacles": obstacles, "position": position, "goal": goal,
                "steps": np.zeros(batch, np.int64)}

    def from_arrays(self, obstacles, position, goal, steps=None) -> Batch:
        """A reference state copied from given arrays (e.g. a JAX reset)."""
        position = np.asarray(position).astype(np.int64)
        steps = np.zeros(position.shape[0], np.int64) if steps is None else np.asarray(steps).astype(np.int64)
        return {"obstacles": np.asarray(obstacles, bool).copy(), "position": position.copy(),
                "goal": np.asarray(goal).astype(np.int64).copy(), "steps": steps.copy()}

    def observation(self, state: Batch) -> np.ndarray:
        """(B, H, W, 2) uint8 image: obstacle channel, goal channel."""
        b = state["position"].shape[0]
        image = np.zeros(state["obstacles"].shape + (2,), np.uint8)
        image[..., 0] = state["obstacles"]
        image[np.arange(b), state["goal"][:, 0], state["goal"][:, 1], 1] = 1
        return image

    def step(self, state: Batch, action: np.ndarray) -> Tuple[Batch, Batch]:
        """One step for the whole batch; returns ``(next_state, out)`` (see NumpyBitFlip.step)."""
        action = np.asarray(action).astype(np.int64)
        b = action.shape[0]
        invalid = (action < 0) | (action >= len(MOVES))
        delta = MOVES[np.where(invalid, 0, action)]
        target = np.clip(state["position"] + delta, 0, self.size - 1)
        blocked = state["obstacles"][np.arange(b), target[:, 0], target[:, 1]] | invalid
        position = np.where(blocked[:, None], state["position"], target)
        steps = state["steps"] + 1
        success = np.all(position == state["goal"], axis=1)
        done, truncation = _time_limit(success, steps, self.episode_length)
        out = {
            "reward": np.where(success, self.goal_reward, self.step_reward).astype(np.float32),
            "done": done,
            "success": success.astype(np.float32),
            "truncation": truncation,
            "invalid": invalid.astype(np.float32),
        }
        return {"obstacles": state["obstacles"], "position": position, "goal": state["goal"],
                "steps": steps}, out

    def auto_reset(self, state: Batch, done: np.ndarray, rng: np.random.Generator) -> Batch:
        """Replace the finished episodes (``done > 0``) by fresh maps."""
        idx = np.nonzero(done > 0)[0]
        if idx.size:
            fresh = self.reset(rng, idx.size)
            state = dict(state)
            for k in state:
                state[k] = state[k].copy()
                state[k][idx] = fresh[k]
        return state
