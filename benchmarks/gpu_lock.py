"""One GPU timing at a time across benchmark processes, and none while others still compile.

``scripts/gpu_bench.sh`` starts several benchmark processes at once so that their XLA
compiles (CPU-bound, minutes for MJX) overlap; each wraps its warm-up and timed runs in
``exclusive(path)``.  XLA's GPU autotuner runs kernels on the GPU *during* compilation, so
a timing taken while another process compiles is perturbed (seen on an H100: a physics-only
run timed at half the speed of the full step that contains it).  Hence ``exclusive`` first
registers this process as compiled and waits until ``$GPU_LOCK_WAIT_FOR`` processes have
(or ``$GPU_LOCK_MAX_WAIT_S`` seconds, default 300, for jobs that crashed), then takes an
exclusive ``flock``.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import time
from pathlib import Path
from typing import Iterator, Optional


def _wait_for_compiles(lock: Path) -> None:
    want = int(os.environ.get("GPU_LOCK_WAIT_FOR", "0") or 0)
    marker = lock.parent / f"{lock.name}.{os.getpid()}.compiled"
    if want <= 0 or marker.exists():
        return
    marker.touch()
    deadline = time.time() + float(os.environ.get("GPU_LOCK_MAX_WAIT_S", "300"))
    while len(list(lock.parent.glob(f"{lock.name}.*.compiled"))) < want and time.time() < deadline:
        time.sleep(1.0)


@contextlib.contextmanager
def exclusive(path: Optional[str]) -> Iterator[None]:
    """Wait for the other jobs' compiles, then hold an exclusive ``flock`` on ``path`` (no-op when empty)."""
    if not path:
        yield
        return
    _wait_for_compiles(Path(path))
    with open(path, "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)
