"""benchmarks.fetch_solver_probe: its reading of the partial solves and of the batch's maximum, by
hand, and the env hook it wraps (FetchEnv._solve is the solve physics_step runs)."""

import jax
import jax.numpy as jnp
import pytest

import envs
from benchmarks import fetch_solver_probe as probe


def test_fewest_iterations_is_the_first_partial_solve_that_matches():
    full = jnp.array([1.0, -2.0, 0.5])
    off = full + jnp.array([0.1, 0.0, 0.0])
    near = full + 1e-7  # within RTOL of the largest entry (2.0)
    assert int(probe.fewest_iterations(jnp.stack([off, near, full]), full)) == 2
    assert int(probe.fewest_iterations(jnp.stack([near, off, full]), full)) == 1
    assert int(probe.fewest_iterations(jnp.stack([off, off, off]), full)) == 4  # none: the full count


def test_batch_pays_the_maximum_of_its_envs():
    # half the substeps need 1 iteration, half need 2: one env pays 1.5 on average, two envs 1.75
    # (P(max = 1) = 1/4), and a large batch pays 2 always
    out = probe.batch_pays([1, 1], batches=(1, 2, 4096))
    assert out["1"] == {"expected_iterations": 1.5, "p_full_count": 0.5}
    assert out["2"] == {"expected_iterations": 1.75, "p_full_count": 0.75}
    assert out["4096"] == {"expected_iterations": 2.0, "p_full_count": 1.0}
    # a count never seen never comes: the figures are lower bounds
    assert probe.batch_pays([3, 1, 0], batches=(10**6,))[str(10**6)]["expected_iterations"] == 2.0


def test_physics_step_solves_through_the_env_hook():
    env = envs.make("FetchReach")
    d = env._data0

    class Called(Exception):
        pass

    def solve(m, data):
        raise Called

    env._solve = solve
    with pytest.raises(Called):
        jax.eval_shape(env.physics_step, d)  # traced only: no compile


def test_cli_rejects_bad_arguments():
    with pytest.raises(SystemExit):
        probe.main(["--envs", "0"])
    with pytest.raises(SystemExit):
        probe.main(["--config", "[1, 2]"])
