"""benchmarks.gpu_lock: no timing starts before every parallel job has compiled, and timings never overlap."""

from __future__ import annotations

import multiprocessing as mp
import time


def _job(lock, delay, out):
    from benchmarks.gpu_lock import exclusive

    time.sleep(delay)  # stands in for a compile of this length
    with exclusive(lock):
        start = time.time()
        time.sleep(0.3)  # the timed GPU work
        out.put((delay, start, time.time()))


def test_timings_wait_for_all_compiles_and_never_overlap(tmp_path, monkeypatch):
    monkeypatch.setenv("GPU_LOCK_WAIT_FOR", "3")
    monkeypatch.setenv("GPU_LOCK_MAX_WAIT_S", "30")
    ctx = mp.get_context("spawn")
    out = ctx.Queue()
    lock = str(tmp_path / "gpu.lock")
    t0 = time.time()
    procs = [ctx.Process(target=_job, args=(lock, d, out)) for d in (0.0, 0.2, 2.0)]
    for p in procs:
        p.start()
    spans = sorted(out.get(timeout=60)[1:] for _ in procs)
    for p in procs:
        p.join(timeout=30)
    assert spans[0][0] - t0 >= 2.0  # the first timing waited for the slowest "compile"
    for (_, end), (start, _) in zip(spans, spans[1:]):
        assert start >= end - 1e-3  # one at a time


def test_no_lock_path_is_a_no_op():
    from benchmarks.gpu_lock import exclusive

    with exclusive(""):
        pass
