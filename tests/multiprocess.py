"""Launching the processes of a multi-process (``jax.distributed``) test run on this machine.

Each process of one run gets ``JAX_COORDINATOR_ADDRESS`` on a free local port,
``JAX_NUM_PROCESSES``, ``JAX_PROCESS_ID`` and ``--xla_force_host_platform_device_count``
CPU devices, as :func:`hid_jax.parallel.initialize_distributed` reads them.
"""

from __future__ import annotations

import os
import socket
import subprocess
import time
from pathlib import Path
from typing import Dict, Mapping, Sequence, Tuple

ROOT = Path(__file__).resolve().parents[1]
Job = Tuple[Sequence[str], Dict[str, str]]  # (command, environment)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def single_env() -> Dict[str, str]:
    """This environment on the CPU, with no multi-process variables: a plain single process."""
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(ROOT)}
    for var in ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID", "HID_JAX_DISTRIBUTED"):
        env.pop(var, None)
    return env


def group(name: str, cmd: Sequence[str], processes: int, local_devices: int) -> Dict[str, Job]:
    """``{name0: job, name1: ...}``: the processes of one run of ``cmd`` on a fresh port."""
    flags = (os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={local_devices}").strip()
    port = free_port()
    return {f"{name}{i}": (list(cmd), {**single_env(), "XLA_FLAGS": flags,
                                       "JAX_COORDINATOR_ADDRESS": f"127.0.0.1:{port}",
                                       "JAX_NUM_PROCESSES": str(processes), "JAX_PROCESS_ID": str(i)})
            for i in range(processes)}


def launch(tmp_path: Path, jobs: Mapping[str, Job], timeout_s: float,
           expect: Mapping[str, int] = {}) -> Dict[str, Dict[str, str]]:
    """Run ``jobs`` at once; each must exit with its ``expect`` code (default 0).

    Returns ``{name: {"out": stdout, "err": stderr}}``.  A failed process leaves its peers
    waiting in a collective, so the first unexpected exit (or the timeout) kills the rest.
    """
    procs = {name: subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=(tmp_path / f"{name}.out").open("w"),
                                    stderr=(tmp_path / f"{name}.err").open("w"))
             for name, (cmd, env) in jobs.items()}
    unexpected = lambda name, p: p.returncode is not None and p.returncode != expect.get(name, 0)
    deadline = time.monotonic() + timeout_s
    try:
        while any(p.poll() is None for p in procs.values()):
            if time.monotonic() > deadline or any(unexpected(n, p) for n, p in procs.items()):
                break
            time.sleep(0.2)
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
                p.wait()
    logs = {name: {s: (tmp_path / f"{name}.{s}").read_text() for s in ("out", "err")} for name in procs}
    bad = {name: p.returncode for name, p in procs.items() if p.returncode != expect.get(name, 0)}
    assert not bad, f"exit codes {bad} (killed: -9 = timeout or a failed peer)\n" + "\n".join(
        f"--- {name}\n{logs[name]['out'][-3000:]}\n{logs[name]['err'][-3000:]}" for name in bad)
    return logs
