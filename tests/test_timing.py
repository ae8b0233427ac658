"""benchmarks.timing: compiled() matches the jitted function; timed_calls() warms up, times, threads state."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from benchmarks.timing import compiled, timed_calls


def test_compiled_gives_the_same_result():
    f = lambda x, y: jnp.sin(x) * y + 1.0  # noqa: E731
    x, y = jnp.arange(5.0), jnp.float32(2.0)
    fn, seconds = compiled(f, x, y)
    assert callable(fn) and seconds >= 0.0
    assert jnp.allclose(fn(x, y), f(x, y))


def test_timed_calls_counts_warmup_and_repeats():
    g = jax.jit(lambda x: x * 2.0)
    calls = []

    def fn(x):
        calls.append(1)
        return g(x)

    x = jnp.ones(3)
    for best in (False, True):
        calls.clear()
        seconds, out = timed_calls(fn, (x,), 4, best=best)
        assert seconds > 0.0 and len(calls) == 1 + 4
        assert jnp.allclose(out, 2.0)  # every call got the same args
    calls.clear()
    timed_calls(fn, (x,), 1, warmup=0)
    assert len(calls) == 1


def test_timed_calls_threads_state_and_takes_the_lock(tmp_path):
    step = jax.jit(lambda n, k: (n + 1, k))
    lock = tmp_path / "gpu.lock"
    seconds, (n, k) = timed_calls(step, (jnp.int32(0), jnp.int32(7)), 3, str(lock), carry=lambda out: out)
    assert seconds > 0.0 and int(n) == 1 + 3 and int(k) == 7  # warm-up + 3 timed calls, carried
    assert lock.exists()
    seconds, (n, _) = timed_calls(step, (jnp.int32(0), jnp.int32(7)), 2, carry=lambda out: out[:1] + (7,), best=True)
    assert int(n) == 3
