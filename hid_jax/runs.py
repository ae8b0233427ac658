"""Run folders, the ``summary.json`` schema, plots and the progress display.

Every experiment writes ``RUN_DIR/summary.json``::

    {"experiment", "config", "device", "jax_version", "wall_clock_s",
     "methods": {METHOD: {"success_mean", "success_std", "seeds", "env_steps", ...}}}

plus ``curves.json`` (per-method curves, mean and std over seeds) and PNG plots.
While training it keeps::

    RUN_DIR/config.json            the experiment config (``--resume RUN_DIR`` reads it back)
    RUN_DIR/metrics.jsonl, .csv    one line per evaluation point per method (:class:`MetricsLog`)
    RUN_DIR/checkpoints/METHOD/    checkpoints of each method (:mod:`hid_jax.checkpoint`)

Exit codes of the experiment CLIs: 0 done; 2 bad options, a run folder that would be
overwritten, or a missing / corrupt / incompatible checkpoint; 128 + signal (130 SIGINT,
143 SIGTERM) stopped by a signal after saving a checkpoint.

Several processes of one run (``jax.distributed``, :func:`hid_jax.parallel.initialize_distributed`):
every process runs the same computation and checks the run folder, but only the primary
process (:func:`is_primary`, process 0) creates, clears and writes it -- config.json, the
metric logs, TensorBoard, methods/, summary.json, curves.json, plots -- and shows the
progress display (:func:`say` prints from it alone); :func:`hid_jax.parallel.barrier` makes the
others wait for it.  The folder must be storage that every process sees.  With one process all of
this is the plain single-process behaviour.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import shutil
import struct
import sys
import threading
import time
from pathlib import Path
from typing import Any, Dict, Iterable, List, Mapping, Optional, Sequence

import jax
import numpy as np

from hid_jax import checkpoint, parallel
from hid_jax.hid import PER_K_RATIOS, pooled_ratios, pooled_ratios_per_k, sum_per_k


class RunDirExists(SystemExit):
    """Exit code 2: the run folder cannot be used as asked (exists, or has nothing to resume)."""


CONFIG_FILE = "config.json"
CONFIG_BEFORE_RESUME = "config.json.before-resume"
CHECKPOINTS = "checkpoints"
METRICS_JSONL = "metrics.jsonl"
METRICS_CSV = "metrics.csv"


def _refuse(message: str) -> None:
    print(f"error: {message}", file=sys.stderr)
    raise RunDirExists(2)


# ------------------------------------------------------------------ several processes

def is_primary() -> bool:
    """Whether this process writes the run folder and shows progress: process 0 (always true with one).

    Call it after :func:`hid_jax.parallel.initialize_distributed` (it asks JAX for the process index).
    """
    return jax.process_index() == 0


def say(*args, **kwargs) -> None:
    """``print`` from the primary process only (one copy of each message for a multi-process run)."""
    if is_primary():
        print(*args, **kwargs)


def _agree(problem: Optional[str], what: str) -> Optional[str]:
    """Every process's verdict on the run folder (None: usable) made one: refused if any process refuses.

    With several processes this is a collective (one tiny all-gather), so no process acts on the
    folder before all of them checked it, and all exit together; with one it returns ``problem``.
    """
    refused = parallel.process_values(problem is not None)
    if problem is None and refused.any():
        problem = f"{what}: process {', '.join(map(str, np.flatnonzero(refused)))} refused it (see its message)"
    return problem


def _run_dir_problem(path: Path, overwrite: bool, resume: bool) -> Optional[str]:
    """Why ``path`` can't be used as asked (None: it can); reads, never writes."""
    glob = checkpoint.glob_problem(path)
    if glob:
        return f"run folder {glob}"
    if overwrite and resume:
        return "--overwrite and --resume exclude each other (overwrite starts afresh, resume continues)"
    if resume:
        if not (path / CONFIG_FILE).is_file():
            return f"cannot resume {path}: it is not a run folder (no {CONFIG_FILE})"
        ckpts = path / CHECKPOINTS
        if not ckpts.is_dir() or not any(checkpoint.latest_step(d) for d in ckpts.iterdir() if d.is_dir()):
            return f"cannot resume {path}: it holds no checkpoint yet; start it again with --overwrite true"
        return None
    if path.exists() and any(path.iterdir()) and not overwrite:
        return (f"run folder {path} already exists and is not empty; pass --overwrite true to start it "
                f"afresh, --resume {path} to continue it, or choose another --out")
    return None


def prepare_run_dir(out: str, overwrite: bool, resume: bool = False) -> Path:
    """Create ``out`` for a fresh run, or check it for ``resume``; exit code 2 when it can't be used.

    Fresh: a non-empty folder is refused unless ``overwrite``, which first deletes its
    checkpoints and metric logs (the files this project writes there; nothing else).
    Resume: ``out`` must be a run folder (``config.json``) with at least one checkpoint.
    Several processes: every process checks (and exits 2 if any of them refuses), then the
    primary alone clears and creates the folder while the others wait at a barrier.
    """
    path = Path(out)
    problem = _agree(_run_dir_problem(path, overwrite, resume), f"run folder {path}")
    if problem is not None:
        _refuse(problem)
    if resume:
        return path
    if is_primary():
        if overwrite and path.is_dir():
            for name in (CHECKPOINTS, "methods", "tb"):
                shutil.rmtree(path / name, ignore_errors=True)
            for name in (METRICS_JSONL, METRICS_CSV, CONFIG_FILE, CONFIG_BEFORE_RESUME, "summary.json", "curves.json"):
                (path / name).unlink(missing_ok=True)
        path.mkdir(parents=True, exist_ok=True)
    parallel.barrier("hid_jax.runs.prepare_run_dir")  # the folder is ready before any process uses it
    return path


def save_config(run_dir: Path, config: Any, resume: bool = False) -> None:
    """``RUN_DIR/config.json``: the experiment config, read back by ``--resume`` (primary process only).

    With ``resume`` the file it replaces is kept as ``config.json.before-resume`` until the run
    ends: if the resume is refused (a CheckpointError inside :func:`exit_codes`), the old
    file comes back, so a refused resume leaves the folder as it was.
    """
    if is_primary():
        path = Path(run_dir) / CONFIG_FILE
        if resume and path.exists():
            shutil.copyfile(path, path.with_name(CONFIG_BEFORE_RESUME))
        write_json(path, config)


def load_config(run_dir: Path) -> Dict[str, Any]:
    path = Path(run_dir) / CONFIG_FILE
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as err:
        _refuse(f"cannot read {path}: {err}")


def checkpoint_dir(run_dir: Path, method: str) -> Path:
    """Where a method's checkpoints live: ``RUN_DIR/checkpoints/<method, file-safe>``, a variant's
    brackets as parentheses (``PEHID[hid_weight=0.1]`` -> ``PEHID(hid_weight=0.1)``): orbax cannot
    save under a path with glob characters (:data:`hid_jax.checkpoint.GLOB_REPLACEMENTS`)."""
    return Path(run_dir) / CHECKPOINTS / safe_name(method).translate(str.maketrans(checkpoint.GLOB_REPLACEMENTS))


def group_checkpoint_dir(run_dir: Path, methods: Sequence[str]) -> Path:
    """The checkpoint folder of methods trained as one program (one method: its own folder)."""
    return checkpoint_dir(run_dir, " + ".join(methods))


def safe_name(name: str) -> str:
    return name.replace(" ", "_").replace("/", "_")


@contextlib.contextmanager
def exit_codes(run_dir: Optional[Path] = None):
    """Turn a CheckpointError into exit code 2 and a stop by signal into 128 + signal, with a message
    (naming ``--resume run_dir`` as the way to continue).  A CheckpointError (a refused resume)
    also restores the config.json that :func:`save_config` replaced."""
    from hid_jax.checkpoint import CheckpointError
    from hid_jax.training import Interrupted

    before = None if run_dir is None else Path(run_dir) / CONFIG_BEFORE_RESUME
    try:
        yield
    except CheckpointError as err:
        if before is not None and is_primary() and before.exists():
            os.replace(before, before.with_name(CONFIG_FILE))  # refused: the folder's config as it was
        print(f"error: {err}", file=sys.stderr)
        raise SystemExit(2) from err
    except Interrupted as stop:
        hint = f"; continue with --resume {run_dir}" if run_dir is not None and stop.saved else ""
        print(f"interrupted: {stop}{hint}", file=sys.stderr)
        raise SystemExit(stop.exit_code) from stop
    finally:
        if before is not None and is_primary():
            before.unlink(missing_ok=True)


def device_description() -> str:
    devices = jax.devices()
    kinds = sorted({d.device_kind for d in devices})
    processes = f" in {jax.process_count()} processes" if jax.process_count() > 1 else ""
    return f"{len(devices)} x {', '.join(kinds)} ({devices[0].platform}){processes}"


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
    if is_primary():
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
        # None (no value at that x, e.g. a TEST that judged no pair) plots as a gap
        x, m, s = (np.asarray(c[k], np.float64) for k in ("x", "mean", "std"))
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
    """A rich progress bar with ETA and a live metric line; plain lines when not a terminal.

    Shown by the primary process only (:func:`is_primary`); the others keep count silently.
    """

    def __init__(self, total: int, description: str):
        from rich.progress import BarColumn, MofNCompleteColumn, Progress as RichProgress, TextColumn, \
            TimeElapsedColumn, TimeRemainingColumn

        shown = is_primary()
        self._progress = RichProgress(
            TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
            TimeElapsedColumn(), TextColumn("eta"), TimeRemainingColumn(), TextColumn("{task.fields[status]}"),
            disable=not (shown and sys.stdout.isatty()),
        )
        self._task = self._progress.add_task(description, total=total, status="")
        # logs and CI: one plain line per update instead of a live bar
        self._plain = shown and not sys.stdout.isatty()
        self._done, self._total, self._start, self._skipped = 0, total, time.time(), 0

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
            eta = elapsed / max(self._done - self._skipped, 1) * (self._total - self._done)
            print(f"[{self._done}/{self._total} {elapsed:6.0f}s eta {eta:5.0f}s] {description or ''}: {status}", flush=True)

    def skip(self, n: int, description: Optional[str] = None) -> None:
        """Count ``n`` units done earlier (chunks restored by a resume) without letting them speed up the ETA."""
        if n <= 0:
            return
        self._done += n
        self._skipped += n
        self._start = time.time()
        # reset (not advance): rich's speed estimate must not see n units done in no time
        self._progress.reset(self._task, total=self._total, completed=self._done,
                             description=description or self._progress.tasks[0].description, status="resumed")

    def reset(self, total: int, description: str) -> None:
        self._progress.reset(self._task, total=total, description=description, status="")


_log_lock = threading.Lock()
CSV_COLUMNS = ("method", "chunk", "episodes", "env_steps", "eval_success_mean", "eval_success_std",
               "eval_success_per_seed", "train_return_mean", "train_success_mean", "k_mean", "wall_s")


def further_evaluation_metrics(metrics: Mapping[str, Any]) -> Dict[str, Any]:
    """A chunk's ``eval_<name>`` figures beside ``eval_success`` (e.g. discrete's averaging
    diagnostics): logged and summarised as they come, whatever the trainer reports."""
    return {name: v for name, v in metrics.items() if name.startswith("eval_") and name != "eval_success"}


class MetricsLog:
    """``RUN_DIR/metrics.jsonl`` and ``metrics.csv``: one line per evaluation point of one method.

    A JSON line holds method, chunk (evaluations done), episodes, env_steps, the eval
    success (mean, std, per seed), the mean of every training metric of the chunk
    (``train_<name>``, e.g. ``train_return_mean`` / ``k_mean`` for the last K; the TEST's
    ``train_test_accuracy`` / ``train_test_recall`` and the fresh pairs' ``train_hid_loss_fresh``
    are pooled from the chunk's sums instead, None where there was nothing: ``hid.pooled_ratios``;
    the latter per k too, as the list ``train_hid_loss_fresh_per_k``, beside the count of pairs
    behind each entry, ``train_hid_fresh_pairs_per_k``) and wall_s
    (training time of this method, carried over a resume), and the seed mean of any other
    ``eval_<name>`` figure of the chunk.  Thread-safe: several methods
    may share one run folder.  ``tensorboard=True`` also writes scalars to RUN_DIR/tb/METHOD
    (:func:`tensorboard_scalars`).
    Only the primary process writes (:func:`is_primary`); the others compute the same lines.
    """

    def __init__(self, run_dir, method: str, episodes_per_chunk: int, env_steps_per_chunk: int,
                 tensorboard: bool = False):
        self.run_dir, self.method = Path(run_dir), method
        self.episodes_per_chunk, self.env_steps_per_chunk = episodes_per_chunk, env_steps_per_chunk
        self._wall_offset, self._start = 0.0, time.time()
        self.restored_wall_s: List[float] = []  # wall_s of the chunks kept by truncate, in order
        self._tb, self._writes = None, is_primary()
        self._tb_dir = self.run_dir / "tb" / safe_name(method) if tensorboard else None
        if tensorboard:
            try:
                import tensorboardX.event_file_writer  # noqa: F401  (opened at the first write)
            except ImportError as err:
                raise ValueError("--tensorboard needs the tensorboardX package (pip install tensorboardX)") from err

    def _events(self):
        """This method's TensorBoard events file, opened at its first write (after a resume's
        :meth:`truncate` has read the earlier ones)."""
        if self._tb is None:
            from tensorboardX.event_file_writer import EventsWriter
            self._tb_dir.mkdir(parents=True, exist_ok=True)
            # tensorboardX's synchronous events file, not its SummaryWriter: that one queues events
            # for a thread, and its flush() does not wait for the queue, so a chunk's scalars (the
            # last chunk's, at exit) could be lost; this writes them before append returns.  The
            # name's own stamp is in whole seconds (a resume within the same second would overwrite
            # the file): the nanoseconds keep each file apart and in order.
            self._tb = EventsWriter(str(self._tb_dir / "events"), filename_suffix=f".{time.time_ns()}")
        return self._tb

    @property
    def wall_s(self) -> float:
        """Training time of this method so far, over all sessions (resumes included)."""
        return self._wall_offset + time.time() - self._start

    def record(self, i: int, metrics: Mapping[str, Any]) -> Dict[str, Any]:
        """The log line for chunk ``i`` (0-based) from ``run``'s per-chunk metrics (seeds leading)."""
        m = jax.device_get(metrics)
        success = np.asarray(m["eval_success"], np.float64).reshape(-1)
        train = {k: np.asarray(v, np.float64) for k, v in m.get("train", {}).items()}
        rec: Dict[str, Any] = {
            "method": self.method, "chunk": i + 1, "episodes": (i + 1) * self.episodes_per_chunk,
            "env_steps": (i + 1) * self.env_steps_per_chunk,
            "eval_success_mean": float(success.mean()), "eval_success_std": float(success.std()),
            "eval_success_per_seed": success.tolist(),
        }
        if "episode_return" in train:
            rec["train_return_mean"] = float(train["episode_return"].mean())
        if "episode_success" in train:
            rec["train_success_mean"] = float(train["episode_success"].mean())
        if "k" in train:
            rec["k_mean"] = float(train["k"][..., -1].mean())  # K at the end of the chunk
        for name, v in train.items():
            if name not in ("episode_return", "episode_success", "k") and v.ndim == 2:
                rec["train_" + name] = float(v.mean())
        for name, value in pooled_ratios(train).items():  # over the chunk's iterations and seeds
            rec["train_" + name] = value
        for name, values in pooled_ratios_per_k(train).items():
            rec["train_" + name + "_per_k"] = values
        for _, den in PER_K_RATIOS.values():  # how many pairs each per-k entry stands on
            if den in train:
                rec["train_" + den + "_per_k"] = sum_per_k(train[den]).tolist()
        for name, v in further_evaluation_metrics(m).items():
            rec[name] = float(np.mean(v))
        rec["wall_s"] = round(self.wall_s, 3)
        return rec

    def append(self, i: int, metrics: Mapping[str, Any]) -> Dict[str, Any]:
        rec = self.record(i, metrics)
        if not self._writes:
            return rec
        with _log_lock:
            jsonl, csv = self.run_dir / METRICS_JSONL, self.run_dir / METRICS_CSV
            with jsonl.open("a") as f:
                f.write(json.dumps(rec) + "\n")
            new = not csv.exists()
            with csv.open("a") as f:
                if new:
                    f.write(",".join(CSV_COLUMNS) + "\n")
                f.write(_csv_row(rec) + "\n")
        if self._tb_dir is not None:
            from tensorboardX.proto.event_pb2 import Event
            from tensorboardX.summary import scalar
            events = self._events()
            for name, v in tensorboard_scalars(rec).items():
                events.write_event(Event(wall_time=time.time(), step=rec["episodes"], summary=scalar(name, v)))
            events.flush()
        return rec

    def truncate(self, chunks_done: int) -> None:
        """Before resuming at ``chunks_done``: drop this method's lines past it (no duplicates after
        the resumed chunks are logged again) and carry its wall time on; the kept chunks' wall_s
        go to ``restored_wall_s`` (NaN for a chunk without a line).  With TensorBoard, the same
        cut in its events (:meth:`_rewrite_events`)."""
        with _log_lock:
            lines = read_metrics(self.run_dir)
            keep = [r for r in lines if r.get("method") != self.method or r.get("chunk", 0) <= chunks_done]
            mine = [r for r in keep if r.get("method") == self.method]
            self._wall_offset = float(mine[-1].get("wall_s", 0.0)) if mine else 0.0
            by_chunk = {r.get("chunk"): float(r.get("wall_s", float("nan"))) for r in mine}
            self.restored_wall_s = [by_chunk.get(c, float("nan")) for c in range(1, chunks_done + 1)]
            self._start = time.time()
            if self._writes and (self.run_dir / METRICS_JSONL).exists():
                write_text(self.run_dir / METRICS_JSONL, "".join(json.dumps(r) + "\n" for r in keep))
                write_text(self.run_dir / METRICS_CSV,
                           ",".join(CSV_COLUMNS) + "\n" + "".join(_csv_row(r) + "\n" for r in keep))
            if self._tb_dir is not None and self._writes:
                self._rewrite_events(chunks_done * self.episodes_per_chunk)

    def _rewrite_events(self, last_step: int) -> None:
        """Resume the TensorBoard log at ``last_step``: the earlier files' events up to it (their
        own wall times kept) go into a new file, and the earlier files are removed.  Exact under
        every TensorBoard loader: a purge mark alone is honoured by the Python loader only, and a
        tag left out of the re-logged chunks (a None) would keep its stale points elsewhere.  The
        new file opens with a purge mark too, for a TensorBoard that is watching the run live."""
        from tensorboardX.proto.event_pb2 import Event, SessionLog
        old = sorted(self._tb_dir.glob("events.out.tfevents.*")) if self._tb_dir.is_dir() else []
        kept = [e for e in read_events(old) if e.step <= last_step]
        events = self._events()
        events.write_event(Event(wall_time=time.time(), step=last_step + 1,
                                 session_log=SessionLog(status=SessionLog.START)))
        for event in kept:
            events.write_event(event)
        events.flush()
        for path in old:  # only once the new file holds their events: a crash here loses nothing
            path.unlink()


def read_events(paths: Sequence[Path]) -> List[Any]:
    """The scalar events of TensorBoard events files (in the order given, oldest first) as
    TensorBoard shows them: a purge mark (session START at step s) drops the earlier events at
    steps >= s, and of two events for one tag and step the first is kept; a torn last record
    (a crash mid-write) ends its file."""
    from tensorboardX.proto.event_pb2 import Event, SessionLog
    out: Dict[tuple, Any] = {}
    for path in paths:
        data, at = Path(path).read_bytes(), 0
        while at + 12 <= len(data):  # TFRecord: 8-byte length, 4-byte CRC, the record, 4-byte CRC
            (length,) = struct.unpack("<Q", data[at:at + 8])
            if at + 16 + length > len(data):
                break
            event = Event.FromString(data[at + 12:at + 12 + length])
            at += 16 + length
            if event.HasField("session_log") and event.session_log.status == SessionLog.START:
                out = {key: e for key, e in out.items() if e.step < event.step}
            elif event.HasField("summary"):
                out.setdefault((event.step, tuple(v.tag for v in event.summary.value)), event)
    return sorted(out.values(), key=lambda e: e.step)


def read_metrics(run_dir) -> List[Dict[str, Any]]:
    """The lines of ``RUN_DIR/metrics.jsonl`` (a torn last line from a crash is skipped)."""
    path = Path(run_dir) / METRICS_JSONL
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except ValueError:
            continue
    return out


def tensorboard_scalars(rec: Mapping[str, Any]) -> Dict[str, float]:
    """A metrics line's figures as TensorBoard scalars: each float (not wall_s) as it is, and each
    entry of a per-k or per-seed list under its own tag (``train_hid_loss_fresh_per_k/k1``,
    ``eval_success_per_seed/seed0``), so one curve per k or seed; None (nothing measured) is left out."""
    out: Dict[str, float] = {}
    for name, v in rec.items():
        if isinstance(v, float) and name != "wall_s":
            out[name] = v
        elif isinstance(v, list) and name.endswith(("_per_k", "_per_seed")):
            tag, first = ("k", 1) if name.endswith("_per_k") else ("seed", 0)
            out.update({f"{name}/{tag}{i}": float(x) for i, x in enumerate(v, first) if x is not None})
    return out


def _csv_row(rec: Mapping[str, Any]) -> str:
    def cell(v):
        if v is None:
            return ""
        if isinstance(v, list):
            return '"' + " ".join(f"{x:g}" for x in v) + '"'
        if isinstance(v, str):
            return '"' + v.replace('"', '""') + '"'
        return f"{v:g}" if isinstance(v, float) else str(v)

    return ",".join(cell(rec.get(c)) for c in CSV_COLUMNS)


def write_text(path: Path, text: str) -> None:
    """Write atomically (temp file + rename)."""
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)
