"""Run folders, the ``summary.json`` schema, plots and the progress display.

Every experiment writes ``RUN_DIR/summary.json``::

    {"experiment", "config", "device", "jax_version", "wall_clock_s",
     "methods": {METHOD: {"success_mean", "success_std", "seeds", "env_steps", ...}}}

plus ``curves.json`` (per-method curves, mean and std over seeds) and PNG plots.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from pathlib import Path
from typing import Any, Dict, Iterable, List, Mapping, Optional, Sequence

import jax
import numpy as np


class RunDirExists(SystemExit):
    pass


def prepare_run_dir(out: str, overwrite: bool) -> Path:
    """Create ``out``; refuse (exit code 2) to reuse a non-empty folder unless ``overwrite``."""
    path = Path(out)
    if path.exists() and any(path.iterdir()) and not overwrite:
        print(f"error: run folder {path} already exists and is not empty; pass --overwrite true "
              f"or choose another --out", file=sys.stderr)
        raise RunDirExists(2)
    path.mkdir(parents=True, exist_ok=True)
    return path


def device_description() -> str:
    devices = jax.devices()
    kinds = sorted({d.device_kind for d in devices})
    return f"{len(devices)} x {', '.join(kinds)} ({devices[0].platform})"


def to_jsonable(x: Any) -> Any:
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return {k: to_jsonable(v) for k, v in dataclasses.asdict(x).items()}
    if isinstance(x, Mapping):
        return {str(k): to_jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [to_jsonable(v) for v in x]
    if isinstance(x, (np.ndarray, jax.Array)):
        return np.asarray(x).tolist()
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    return x


def write_json(path: Path, data: Any) -> None:
    """Write atomically (temp file + rename) so a crash never leaves half a file."""
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(to_jsonable(data), indent=2))
    os.replace(tmp, path)


def write_summary(run_dir: Path, experiment: str, config: Any, methods: Mapping[str, Mapping[str, Any]],
                  wall_clock_s: float, extra: Optional[Mapping[str, Any]] = None) -> Dict[str, Any]:
    summary = {
        "experiment": experiment,
        "config": to_jsonable(config),
        "device": device_description(),
        "jax_version": jax.__version__,
        "wall_clock_s": wall_clock_s,
        "methods": to_jsonable(methods),
    }
    if extra:
        summary.update(to_jsonable(extra))
    write_json(run_dir / "summary.json", summary)
    return summary


def mean_std(x: np.ndarray, axis: int = 0):
    x = np.asarray(x, dtype=np.float64)
    return x.mean(axis=axis), x.std(axis=axis)


def plot_curves(path: Path, title: str, xlabel: str, ylabel: str,
                curves: Mapping[str, Mapping[str, Sequence[float]]], reference: Optional[Mapping[str, float]] = None) -> None:
    """One figure: for each label, ``{"x", "mean", "std"}`` as a line with a band; dotted paper references."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for i, (label, c) in enumerate(curves.items()):
        x, m, s = np.asarray(c["x"]), np.asarray(c["mean"]), np.asarray(c["std"])
        line, = ax.plot(x, m, label=label)
        ax.fill_between(x, m - s, m + s, alpha=0.2, color=line.get_color())
        if reference and label in reference:
            ax.axhline(reference[label], ls=":", color=line.get_color())
    ax.set_title(title + ("  (dotted: paper)" if reference else ""))
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


class Progress:
    """A rich progress bar with ETA and a live metric line; quiet when not a terminal."""

    def __init__(self, total: int, description: str):
        from rich.progress import BarColumn, MofNCompleteColumn, Progress as RichProgress, TextColumn, \
            TimeElapsedColumn, TimeRemainingColumn

        self._progress = RichProgress(
            TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
            TimeElapsedColumn(), TextColumn("eta"), TimeRemainingColumn(), TextColumn("{task.fields[status]}"),
            disable=not sys.stdout.isatty(),
        )
        self._task = self._progress.add_task(description, total=total, status="")
        self._plain = not sys.stdout.isatty()  # logs and CI: one plain line per update instead of a live bar
        self._done, self._total, self._start = 0, total, time.time()

    def __enter__(self):
        self._progress.__enter__()
        return self

    def __exit__(self, *exc):
        return self._progress.__exit__(*exc)

    def advance(self, status: str = "", description: Optional[str] = None) -> None:
        kw = {"status": status}
        if description is not None:
            kw["description"] = description
        self._progress.update(self._task, advance=1, **kw)
        self._done += 1
        if self._plain:
            elapsed = time.time() - self._start
            eta = elapsed / self._done * (self._total - self._done)
            print(f"[{self._done}/{self._total} {elapsed:6.0f}s eta {eta:5.0f}s] {description or ''}: {status}", flush=True)

    def reset(self, total: int, description: str) -> None:
        self._progress.reset(self._task, total=total, description=description, status="")
