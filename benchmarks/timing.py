"""Compile-then-time helpers shared by the benchmark scripts.

Every GPU timing in ``benchmarks/`` follows one recipe: compile ahead of time (outside the
GPU lock, so compiles of parallel jobs overlap), then, holding ``benchmarks.gpu_lock``'s
lock, warm up and time repeated calls, blocking on the results so that asynchronous
dispatch is not mistaken for speed.

    fn, compile_s = compiled(step, state, key)
    s_per_call, (state, key) = timed_calls(fn, (state, key), repeats=3, lock=path, carry=lambda out: out)
"""

from __future__ import annotations

import time
from typing import Any, Callable, Optional, Sequence, Tuple

import jax

from benchmarks.gpu_lock import exclusive


def compiled(fn: Callable, *args: Any) -> Tuple[Callable, float]:
    """``(jax.jit(fn).lower(*args).compile(), seconds the lowering and compile took)``.

    ``fn`` is a plain (not yet jitted) function; the result runs only on arguments of the
    shapes and dtypes of ``args``.
    """
    t0 = time.perf_counter()
    fn = jax.jit(fn).lower(*args).compile()
    return fn, time.perf_counter() - t0


def timed_calls(fn: Callable, args: Sequence[Any], repeats: int, lock: Optional[str] = None, *,
                warmup: int = 1, carry: Optional[Callable[[Any], Sequence[Any]]] = None,
                best: bool = False) -> Tuple[float, Any]:
    """Seconds per call of ``fn(*args)`` and the output of the last call.

    Inside ``exclusive(lock)`` (which first waits for the other jobs' compiles; no lock when
    ``lock`` is empty): ``warmup`` untimed calls, each blocked on, then ``repeats`` timed ones.
    ``best=False``: the timed calls are dispatched back to back, blocked on once at the end,
    and the total is divided by ``repeats``.  ``best=True``: each timed call is blocked on and
    timed alone, and the fastest is returned.  ``carry`` maps a call's output to the next
    call's arguments (state threaded through the calls, warm-up included); without it every
    call gets ``args``.
    """
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")

    def call(args):
        out = fn(*args)
        return out, (args if carry is None else tuple(carry(out)))

    args = tuple(args)
    with exclusive(lock):
        for _ in range(warmup):
            out, args = call(args)
            jax.block_until_ready(out)
        if best:
            times = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                out, args = call(args)
                jax.block_until_ready(out)
                times.append(time.perf_counter() - t0)
            return min(times), out
        t0 = time.perf_counter()
        for _ in range(repeats):
            out, args = call(args)
        jax.block_until_ready(out)
        return (time.perf_counter() - t0) / repeats, out
