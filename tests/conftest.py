"""Shared pytest setup for the suite."""
import chex
import pytest


@pytest.fixture(autouse=True)
def _trace_counts_per_test():
    """``chex.assert_max_traces`` counts per test, not per worker process.

    Its counters are global and keyed by source text. In the full suite under pytest-xdist,
    ``tests/test_fetch_env.py``'s cached FetchPush ``step`` was once counted twice while it traces
    once when its tests run alone or as one file: what other tests do in a long worker (JAX's
    trace and dispatch caches are global and bounded) can bring a second trace that is no retrace
    bug of the function. Each test starts from zero, so ``n=1`` means "traced at most once in this
    test".
    """
    chex.clear_trace_counter()
    yield
