"""One GPU timing at a time across benchmark processes.

``scripts/gpu_bench.sh`` starts several benchmark processes at once so that their XLA
compiles (CPU-bound, minutes for MJX) overlap; each wraps its warm-up and timed runs in
``exclusive(path)`` so that no two timings share the GPU.
"""

from __future__ import annotations

import contextlib
import fcntl
from typing import Iterator, Optional


@contextlib.contextmanager
def exclusive(path: Optional[str]) -> Iterator[None]:
    """Hold an exclusive ``flock`` on ``path`` (no-op when ``path`` is empty)."""
    if not path:
        yield
        return
    with open(path, "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)
