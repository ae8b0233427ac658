"""The check the trainers' ``compile_apart`` tests share: the chunk compiled apart trains as one program."""

import chex

from hid_jax.training import run


def assert_compiled_apart_equals_one_program(trainer, keys):
    """``run(compile_apart=True)`` (the iteration's parts and the evaluation as separate programs,
    the iterations called from the host) gives bit for bit, on the CPU, the metrics, buffers and
    parameters of the one-program chunk; returns both metric trees for further checks."""
    runner_a, a = run(trainer, keys)
    runner_b, b = run(trainer, keys, compile_apart=True)
    chex.assert_trees_all_equal(a, b)
    chex.assert_trees_all_equal(runner_a, runner_b)
    return runner_a, a
