"""An experiment CLI as several processes of one run: ``python -m experiments.bitflip`` started twice
(2 CPU processes x 2 devices, ``jax.distributed`` through the environment variables that
``experiments.common.join_processes`` reads) gives the run folder and results of the same
command in one process on one device; process 0 alone writes the folder; ``--resume`` continues
the two-process run from its shared checkpoints; a refused run folder exits 2 in both processes.

Per process, as a user would launch it::

    XLA_FLAGS=--xla_force_host_platform_device_count=2 JAX_COORDINATOR_ADDRESS=127.0.0.1:PORT \\
        JAX_NUM_PROCESSES=2 JAX_PROCESS_ID=0 python -m experiments.bitflip ...   # and JAX_PROCESS_ID=1
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tests import multiprocess as mp

PROCESSES, LOCAL_DEVICES = 2, 2
TIMEOUT_S = 240  # per phase; a phase takes about 40 s on a busy 2-core box
# The tiny bit-flip run: 4 bits (7-step episodes), 16 envs x 5 iterations = 560 env steps per chunk.
TINY = ["--preset", "quick", "--n-bits", "4", "--eval-every", "5", "--methods", "HER", "--seeds", "1",
        "--checkpoint-every", "1"]
CHUNK_FRAMES = 560


def _single(args) -> tuple:
    return [sys.executable, "-m", "experiments.bitflip", *args], mp.single_env()


def _pair(name: str, args) -> dict:
    """The two processes of one run of the bit-flip CLI."""
    return mp.group(name, [sys.executable, "-m", "experiments.bitflip", *args], PROCESSES, LOCAL_DEVICES)


def _launch(tmp_path: Path, jobs: dict, expect: dict) -> dict:
    return mp.launch(tmp_path, jobs, TIMEOUT_S, expect)


def _metrics(run_dir: Path) -> list:
    return [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]


def _same_results(got: dict, want: dict) -> None:
    """summary.json methods (and their metric lines) agree up to float summation order."""
    assert got["methods"].keys() == want["methods"].keys()
    for name, w in want["methods"].items():
        g = got["methods"][name]
        for key in ("seeds", "env_steps", "episodes"):
            assert g[key] == w[key], (name, key)
        for key in ("success_mean", "success_std", "return_last100_mean", "return_last100_std",
                    "train_success_last100_mean"):
            assert g[key] == pytest.approx(w[key], abs=1e-6), (name, key, g[key], w[key])


def test_bitflip_cli_two_processes_match_one(tmp_path):
    start = time.monotonic()
    part, full = ["--frames", str(CHUNK_FRAMES)], ["--frames", str(2 * CHUNK_FRAMES)]
    mp_dir = tmp_path / "mp"
    # phase 1: one chunk as two processes, beside one-process references of one and two chunks
    logs = _launch(tmp_path, {"ref_part": _single(TINY + part + ["--out", str(tmp_path / "ref_part")]),
                              "ref_full": _single(TINY + full + ["--out", str(tmp_path / "ref_full")]),
                              **_pair("mp", TINY + part + ["--out", str(mp_dir)])}, {})
    phase1 = time.monotonic() - start
    summary = lambda d: json.loads((d / "summary.json").read_text())
    ref_part, ref_full = summary(tmp_path / "ref_part"), summary(tmp_path / "ref_full")
    got = summary(mp_dir)
    assert got["device"] == f"{PROCESSES * LOCAL_DEVICES} x cpu (cpu) in {PROCESSES} processes"
    assert ref_part["device"] == "1 x cpu (cpu)"
    _same_results(got, ref_part)
    # process 0 wrote the folder once and printed the table; process 1 printed nothing of it
    assert [(r["method"], r["chunk"]) for r in _metrics(mp_dir)] == [("HER", 1)]
    assert len((mp_dir / "metrics.csv").read_text().splitlines()) == 2  # header + 1 line
    assert (mp_dir / "methods" / "HER.json").exists() and (mp_dir / "fig1a_bitflip.png").stat().st_size > 0
    assert json.loads((mp_dir / "config.json").read_text())["frames"] == CHUNK_FRAMES
    assert not list(mp_dir.rglob("*.tmp"))
    assert "results in" in logs["mp0"]["out"] and "[1/1" in logs["mp0"]["out"]
    assert "results in" not in logs["mp1"]["out"] and "[1/1" not in logs["mp1"]["out"]

    # phase 2: both processes resume the shared folder to two chunks == the one-process two-chunk run;
    # meanwhile two processes asked to reuse a non-empty folder both exit 2 before compiling
    start2 = time.monotonic()
    logs = _launch(tmp_path, {**_pair("resume", ["--resume", str(mp_dir)] + full),
                              **_pair("refused", TINY + part + ["--out", str(tmp_path / "ref_part")])},
                   {"refused0": 2, "refused1": 2})
    phase2 = time.monotonic() - start2
    for i in range(PROCESSES):
        assert "already exists and is not empty" in logs[f"refused{i}"]["err"]
    _same_results(summary(mp_dir), ref_full)
    lines, ref_lines = _metrics(mp_dir), _metrics(tmp_path / "ref_full")
    assert [(r["method"], r["chunk"]) for r in lines] == [("HER", 1), ("HER", 2)]  # no duplicates
    for got_line, want_line in zip(lines, ref_lines):
        for key in ("episodes", "env_steps", "eval_success_per_seed"):
            assert got_line[key] == want_line[key], key
        for key in ("train_return_mean", "train_success_mean", "train_td_loss"):
            assert got_line[key] == pytest.approx(want_line[key], rel=1e-4, abs=1e-6), key
    curves = lambda d: json.loads((d / "curves.json").read_text())
    np.testing.assert_allclose(np.asarray(curves(mp_dir)["Fig 1a: HER + inverse dynamics"]["HER"]["mean"]),
                               np.asarray(curves(tmp_path / "ref_full")["Fig 1a: HER + inverse dynamics"]["HER"]["mean"]),
                               atol=1e-6)
    assert json.loads((mp_dir / "config.json").read_text())["frames"] == 2 * CHUNK_FRAMES
    assert "results in" in logs["resume0"]["out"] and "results in" not in logs["resume1"]["out"]
    print(f"phase 1 (2 processes + 2 references): {phase1:.1f} s; phase 2 (resume + refusal): {phase2:.1f} s")
