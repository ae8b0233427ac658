"""VIN-style GridWorld navigation (Tamar et al.), generated on device.

Every ``reset`` draws a new map: a border wall plus ``max_obstacles`` random
rectangles with sides 1..``max_obstacle_side``, dropping any rectangle that would
cover the goal (the VIN generator's rule, so "up to" that many remain).  As in the
VIN generator, a rectangle's top-left cell is uniform over rows and columns
1..size-1, so some rectangles fall partly or wholly on the border: about 37% of the
interior cells of a 16x16 map are obstacles (42% when they started at 1..size-2,
before 2026-12-16).  The start
is drawn uniformly among free cells that can reach the goal and differ from it; a
map whose goal is walled in is redrawn.  Eight actions move to the 8 neighbours
(N, S, E, W, NE, NW, SE, SW); a move into an obstacle is not executed.  Reward is
``goal_reward`` (+10) on reaching the goal and ``step_reward`` (-0.02) otherwise;
the episode ends at the goal or after ``episode_length`` (50) steps.

Goals are cells, ``(row, col)`` int32, and the achieved goal m(s) is the agent's
cell (the paper's identity-mapping case).  The observation is the map as a
``(size, size, 2)`` uint8 image (channel 0 obstacles, channel 1 the goal) plus
``obs["position"]``, the agent's cell, the form a VIN takes.  ``with_goal``
moves the goal channel too.

``bfs_distances`` gives exact shortest-path lengths on the 8-neighbour graph,
jitted; it serves the ground-truth TEST and the VIN success metric
(``evaluation_budget``: VIN's test rollout holds twice as many states as the
optimal path, so an optimal path of n moves allows 2n + 1).
"""

from __future__ import annotations

import dataclasses
from typing import Dict

import jax
import jax.numpy as jnp
from flax import struct

from envs.core import Discrete, EnvConfig, EnvSpec, GoalEnv, State

# Distance reported for cells that cannot reach the target (and for obstacles).
UNREACHABLE = 1_000_000

# (d_row, d_col) of the 8 actions, in this order: N, S, E, W, NE, NW, SE, SW.
ACTION_DELTAS = jnp.array(
    [[-1, 0], [1, 0], [0, 1], [0, -1], [-1, 1], [-1, -1], [1, 1], [1, -1]], dtype=jnp.int32
)
ACTION_NAMES = ("N", "S", "E", "W", "NE", "NW", "SE", "SW")

# Seed of the fixed evaluation maps; training keys never derive from it.
EVAL_SEED = 20_191_213


@dataclasses.dataclass(frozen=True)
class GridWorldConfig(EnvConfig):
    size: int = 16
    max_obstacles: int = 50
    max_obstacle_side: int = 2
    episode_length: int = 50
    goal_reward: float = 10.0
    step_reward: float = -0.02

    def validate(self) -> None:
        def bad(field, why):
            raise ValueError(f"GridWorld: {field} {why}, got {getattr(self, field)!r}")

        if not isinstance(self.size, int) or not 5 <= self.size <= 64:
            bad("size", "must be an int in [5, 64] (the paper uses 8, 16 and 28)")
        if not isinstance(self.max_obstacles, int) or self.max_obstacles < 0:
            bad("max_obstacles", "must be a non-negative int")
        if not isinstance(self.max_obstacle_side, int) or not 1 <= self.max_obstacle_side <= self.size - 2:
            bad("max_obstacle_side", "must be an int in [1, size - 2]")
        if not isinstance(self.episode_length, int) or self.episode_length < 1:
            bad("episode_length", "must be a positive int")


@struct.dataclass
class GridWorldSim:
    obstacles: jax.Array  # (H, W) bool, border included
    position: jax.Array  # (2,) int32
    goal: jax.Array  # (2,) int32


def neighbour_values(d: jax.Array) -> jax.Array:
    """(H, W, 8): the value of ``d`` at each action's destination cell, in ACTION_DELTAS order
    (outside the grid counts as UNREACHABLE).  On a distance map, its argmin is an optimal action."""
    h, w = d.shape
    padded = jnp.pad(d, 1, constant_values=UNREACHABLE)
    return jnp.stack([padded[1 + dr : 1 + dr + h, 1 + dc : 1 + dc + w] for dr, dc in ACTION_DELTAS.tolist()], -1)


def _shift_min(d: jax.Array) -> jax.Array:
    """Min over the 8 neighbours of every cell (outside the grid counts as UNREACHABLE)."""
    return jnp.min(neighbour_values(d), axis=-1)


def bfs_distances(obstacles: jax.Array, target: jax.Array) -> jax.Array:
    """Shortest number of steps from every cell to ``target`` on the 8-neighbour graph.

    Moves are symmetric (a move is blocked only by its destination cell), so the
    distance *to* the target equals the distance *from* it.  Obstacle and
    unreachable cells get ``UNREACHABLE``.  Runs a relaxation to its fixed point
    in a ``while_loop`` (at most one sweep per BFS layer).
    """
    h, w = obstacles.shape
    rows, cols = jnp.arange(h)[:, None], jnp.arange(w)[None, :]
    is_target = (rows == target[0]) & (cols == target[1])
    d0 = jnp.where(is_target & ~obstacles, 0, UNREACHABLE).astype(jnp.int32)

    def body(carry):
        d, _ = carry
        new = jnp.where(obstacles, UNREACHABLE, jnp.minimum(d, jnp.minimum(_shift_min(d) + 1, UNREACHABLE)))
        return new, jnp.any(new != d)

    d, _ = jax.lax.while_loop(lambda c: c[1], body, (d0, jnp.array(True)))
    return d


class GridWorld(GoalEnv):
    Config = GridWorldConfig
    terminate_on_success = True

    def __init__(self, config: GridWorldConfig = GridWorldConfig()):
        config.validate()
        self.config = config
        s = config.size
        self._spec = EnvSpec(
            name="GridWorld",
            observation_shape=(s, s, 2),
            goal_shape=(2,),
            action_space=Discrete(8),
            episode_length=config.episode_length,
        )

    @property
    def spec(self) -> EnvSpec:
        return self._spec

    @property
    def goal_dtype(self):
        return jnp.int32

    # --- map generation ---------------------------------------------------
    def _sample_map(self, key: jax.Array):
        c = self.config
        s, m = c.size, c.max_obstacles
        k_goal, k_pos, k_side, k_start = jax.random.split(key, 4)
        goal = jax.random.randint(k_goal, (2,), 1, s - 1)
        top_left = jax.random.randint(k_pos, (m, 2), 1, s)  # VIN: 1..size-1, the border row / column included
        sides = jax.random.randint(k_side, (m, 2), 1, c.max_obstacle_side + 1)
        idx = jnp.arange(s)
        in_rows = (idx[None, :] >= top_left[:, :1]) & (idx[None, :] < top_left[:, :1] + sides[:, :1])
        in_cols = (idx[None, :] >= top_left[:, 1:]) & (idx[None, :] < top_left[:, 1:] + sides[:, 1:])
        rects = in_rows[:, :, None] & in_cols[:, None, :]  # (m, s, s)
        keep = ~rects[:, goal[0], goal[1]]
        obstacles = jnp.any(rects & keep[:, None, None], axis=0)
        border = (idx[:, None] == 0) | (idx[:, None] == s - 1) | (idx[None, :] == 0) | (idx[None, :] == s - 1)
        obstacles = obstacles | border
        dist = bfs_distances(obstacles, goal)
        can_start = (dist > 0) & (dist < UNREACHABLE)
        logits = jnp.where(can_start.reshape(-1), 0.0, -jnp.inf)
        flat = jax.random.categorical(k_start, logits)
        start = jnp.stack([flat // s, flat % s]).astype(jnp.int32)
        return GridWorldSim(obstacles=obstacles, position=start, goal=goal.astype(jnp.int32)), jnp.any(can_start)

    def reset(self, key: jax.Array) -> State:
        key, sub = jax.random.split(key)
        sim, ok = self._sample_map(sub)

        def redraw(carry):
            key, _, _ = carry
            key, sub = jax.random.split(key)
            sim, ok = self._sample_map(sub)
            return key, sim, ok

        _, sim, _ = jax.lax.while_loop(lambda c: ~c[2], redraw, (key, sim, ok))
        return self._finish(sim, jnp.zeros((), jnp.float32), jnp.zeros((), jnp.float32))

    # --- dynamics ---------------------------------------------------------
    def _transition(self, sim: GridWorldSim, action: jax.Array) -> GridWorldSim:
        target = sim.position + ACTION_DELTAS[action]
        target = jnp.clip(target, 0, self.config.size - 1)  # only matters for hand-made maps without a border
        blocked = sim.obstacles[target[0], target[1]]
        return sim.replace(position=jnp.where(blocked, sim.position, target))

    def _set_goal(self, sim: GridWorldSim, goal: jax.Array) -> GridWorldSim:
        return sim.replace(goal=goal.astype(jnp.int32))

    def _observation(self, sim: GridWorldSim) -> Dict[str, jax.Array]:
        s = self.config.size
        idx = jnp.arange(s)
        goal_map = (idx[:, None] == sim.goal[0]) & (idx[None, :] == sim.goal[1])
        image = jnp.stack([sim.obstacles, goal_map], axis=-1).astype(jnp.uint8)
        return {
            "observation": image,
            "position": sim.position,
            "achieved_goal": sim.position,
            "desired_goal": sim.goal,
        }

    def _step_observation(self, prev_obs, sim: GridWorldSim) -> Dict[str, jax.Array]:
        # A step moves only the agent: the map image (obstacles, goal) is carried over, not
        # rebuilt.  Rebuilding it was half the cost of a step (benchmarks/README.md).
        return {**self._observation(sim), "observation": prev_obs["observation"]}

    # --- goals ------------------------------------------------------------
    def achieved_goal(self, state: State) -> jax.Array:
        return state.sim.position

    def desired_goal(self, state: State) -> jax.Array:
        return state.sim.goal

    def is_success(self, achieved_goal: jax.Array, desired_goal: jax.Array) -> jax.Array:
        return jnp.all(achieved_goal == desired_goal, axis=-1).astype(jnp.float32)

    def compute_reward(self, achieved_goal: jax.Array, desired_goal: jax.Array) -> jax.Array:
        c = self.config
        return jnp.where(self.is_success(achieved_goal, desired_goal) > 0, c.goal_reward, c.step_reward)

    # --- ground truth -----------------------------------------------------
    def distance_map(self, state: State) -> jax.Array:
        """(H, W) shortest distances from every cell to the state's desired goal."""
        return bfs_distances(state.sim.obstacles, state.sim.goal)

    def shortest_distance(self, state: State, source: jax.Array, target: jax.Array) -> jax.Array:
        """Shortest number of steps from cell ``source`` to cell ``target`` on ``state``'s map."""
        return bfs_distances(state.sim.obstacles, target)[source[0], source[1]]

    def steps_to(self, sim: GridWorldSim, goal: jax.Array) -> jax.Array:
        """True shortest number of steps from ``sim``'s cell to cell ``goal`` (``UNREACHABLE`` if none)."""
        return bfs_distances(sim.obstacles, goal)[sim.position[0], sim.position[1]]

    def optimal_steps(self, state: State) -> jax.Array:
        """Shortest number of steps from the agent's cell to its goal."""
        return self.distance_map(state)[state.sim.position[0], state.sim.position[1]]

    def evaluation_budget(self, state: State) -> jax.Array:
        """Moves VIN's success metric allows from ``state``: its test rollout has room for twice
        the optimal path's states (start and goal included), so n optimal moves allow 2n + 1.

        VIN counts the states of a Dijkstra path with diagonal moves weighing sqrt(2), which
        can have more states than the fewest-moves path used here: this budget is never larger.
        """
        return 2 * self.optimal_steps(state) + 1  # 2 (n + 1) states: 2n + 1 moves

    def evaluation_set(self, n: int = 1000, seed: int = EVAL_SEED) -> State:
        """A fixed batch of ``n`` maps (States with a leading axis) from a seed no training key uses."""
        if not hasattr(self, "_batched_reset"):
            self._batched_reset = jax.jit(jax.vmap(self.reset))  # compiled once per env object
        return self._batched_reset(jax.random.split(jax.random.key(seed), n))
