"""Checkpoints of a training run (orbax-checkpoint) and the fingerprint that guards resuming.

:func:`hid_jax.training.run` takes a :class:`Checkpointing` and saves the complete
training state of all seeds: the runner pytree (network and optimiser states,
replay and HID buffers with their stored environment states, PCHID's K schedule,
PRNG keys, step counters), the number of chunks done and the metric history.
One checkpoint directory per trained method::

    DIR/config.json           the fingerprint: trainer config, env, seed keys, runner
                              structure and the caller's extras (e.g. the experiment config)
    DIR/<chunks done>/state   orbax pytree {"runner": {leaf_00000: ...}, "history": {...}}
    DIR/<chunks done>/meta    JSON: chunk counter, which leaves are PRNG keys, fingerprint hash

Resuming with a longer budget (more iterations) continues a finished run.
Saves are atomic (orbax writes a temporary folder and renames it; a save cut short
by ``kill -9`` is never read back) and only the last ``keep`` are kept.  Resuming
checks the fingerprint first: another config, env or seed set, a missing folder or
an unreadable checkpoint raise :class:`CheckpointError`, which the experiment CLIs
turn into exit code 2 -- never a silent fresh start.

Several processes (``jax.distributed``, tests/test_multihost.py): every process calls
:func:`hid_jax.training.run` with the same ``Checkpointing``, and ``directory`` must be
storage that all of them see (a shared filesystem; on one machine any local path).
Process 0 alone writes ``config.json``, then all processes meet at a barrier; orbax saves
collectively (each process writes the shards of the sharded buffers it holds) and every
process restores its own shards.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Tuple

import jax
import numpy as np

from hid_jax import parallel

FINGERPRINT_FILE = "config.json"
FORMAT = 1
# orbax-checkpoint finalises a save by globbing the step folder's path for OCDBT's per-process
# files; under a path holding a glob character (e.g. a folder named ``PEHID[hid_weight=0.1]``)
# the glob finds nothing, the merge is skipped with a warning, and the saved checkpoint cannot be
# read back.  Such paths are refused up front; a method's checkpoint folder (runs.checkpoint_dir)
# writes each of them as its replacement here.
GLOB_REPLACEMENTS = {"[": "(", "]": ")", "*": "_", "?": "_"}
GLOB_CHARACTERS = "".join(GLOB_REPLACEMENTS)


class CheckpointError(Exception):
    """A checkpoint is missing, unreadable or from another run; experiments exit with code 2."""


@dataclasses.dataclass(frozen=True)
class Checkpointing:
    """How :func:`hid_jax.training.run` checkpoints: where, how often (in chunks), how many to keep.

    ``resume``: restore the latest checkpoint in ``directory`` first (an error if there is
    none).  Without it, ``directory`` must not hold checkpoints already.  ``fingerprint``:
    extra JSON-able facts that must match on resume (the env, the experiment config ...).
    """

    directory: Any
    every: int = 1
    keep: int = 3
    resume: bool = False
    fingerprint: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    async_save: bool = True

    def __post_init__(self):
        problem = glob_problem(self.directory)
        if problem:
            raise ValueError(f"Checkpointing.directory: {problem}")
        for name in ("every", "keep"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                raise ValueError(f"Checkpointing.{name} must be an int >= 1, got {getattr(self, name)!r}")


def glob_problem(directory) -> Optional[str]:
    """Why orbax could not checkpoint under ``directory`` (made absolute), or None: it holds a
    character of GLOB_CHARACTERS."""
    path = str(Path(directory).absolute())
    found = sorted({c for c in path if c in GLOB_CHARACTERS})
    if not found:
        return None
    return (f"{path} holds {' '.join(found)}: orbax-checkpoint globs the checkpoint path when it saves, so "
            f"checkpoints under it could not be read back; use a path without {' '.join(GLOB_CHARACTERS)}")


def env_fingerprint(env) -> Dict[str, Any]:
    """What identifies an environment for resuming: its name, spec and config."""
    from hid_jax.runs import to_jsonable

    return _normalise({"name": env.spec.name, "spec": to_jsonable(env.spec),
                       "config": to_jsonable(getattr(env, "config", None))})


def tree_digest(tree) -> str:
    """A short hash of a pytree's array values (e.g. the evaluation states), for fingerprints.

    Non-array leaves (strings, numbers) are hashed by their type and ``repr``.
    """
    h = hashlib.sha256()
    for x in jax.tree_util.tree_leaves(tree):
        if not hasattr(x, "dtype") and not isinstance(x, (int, float, bool, complex)):  # str, None, ...
            h.update(f"{type(x).__name__}:{x!r}".encode())
            continue
        x = np.asarray(jax.random.key_data(x) if _is_key(x) else x)
        h.update(f"{x.dtype}{x.shape}".encode())
        h.update(np.ascontiguousarray(x).tobytes())
    return h.hexdigest()[:16]


def latest_step(directory) -> Optional[int]:
    """The newest complete checkpoint (chunks done) in ``directory``, or None.

    Only finalised step folders count: orbax renames a save into place when it is
    complete, so half-written ones (temporary names) are ignored.
    """
    steps = all_steps(directory)
    return steps[-1] if steps else None


def all_steps(directory) -> List[int]:
    path = Path(directory)
    if not path.is_dir():
        return []
    return sorted(int(p.name) for p in path.iterdir() if p.is_dir() and p.name.isdigit())


def read_fingerprint(directory) -> Dict[str, Any]:
    """The saved ``config.json`` of a checkpoint directory (CheckpointError if missing / unreadable)."""
    path = Path(directory) / FINGERPRINT_FILE
    if not path.is_file():
        raise CheckpointError(f"{Path(directory)} has no {FINGERPRINT_FILE}: not a checkpoint folder")
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise CheckpointError(f"{path} is unreadable ({err})") from err


def read_fingerprints(root) -> List[Tuple[Path, Dict[str, Any]]]:
    """(folder, saved fingerprint) of every checkpoint folder under ``root`` (e.g. a run's
    ``checkpoints/``), sorted; folders without a readable fingerprint are skipped."""
    root = Path(root)
    out = []
    for d in sorted(root.iterdir()) if root.is_dir() else []:
        try:
            out.append((d, read_fingerprint(d)))
        except CheckpointError:
            continue
    return out


def fingerprint_methods(fingerprint: Mapping[str, Any]) -> List[str]:
    """The methods a checkpoint holds: its fingerprint's ``method``, a name or (a vmapped group) a list."""
    method = fingerprint.get("method")
    return list(method) if isinstance(method, list) else [method]


# ------------------------------------------------------------------ fingerprints

def _normalise(x: Any) -> Any:
    """JSON round trip: tuples become lists, keys strings, so saved and fresh compare equal."""
    return json.loads(json.dumps(x, sort_keys=True, default=str))


def _digest(x: Any) -> str:
    return hashlib.sha256(json.dumps(x, sort_keys=True).encode()).hexdigest()[:16]


# The length of training is no part of what must match: resuming a finished run of N
# chunks with a budget of 2N continues it (and equals a run of 2N from the start).
LENGTH_FIELDS = (("num_chunks",), ("trainer_config", "num_iterations"))


def comparable(fingerprint: Mapping[str, Any]) -> Dict[str, Any]:
    """The fingerprint without the training length (see LENGTH_FIELDS)."""
    out = json.loads(json.dumps(fingerprint))
    for path in LENGTH_FIELDS:
        node = out
        for k in path[:-1]:
            node = node.get(k, {}) if isinstance(node, dict) else {}
        if isinstance(node, dict):
            node.pop(path[-1], None)
    return out


def _is_key(x) -> bool:
    return hasattr(x, "dtype") and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


def runner_structure(abstract) -> List[str]:
    """One ``path: dtype[shape]`` line per leaf: a change of env or network shows up here."""
    lines = []
    for path, leaf in jax.tree_util.tree_flatten_with_path(abstract)[0]:
        lines.append(f"{jax.tree_util.keystr(path)}: {leaf.dtype}{list(leaf.shape)}")
    return lines


def run_fingerprint(spec: Checkpointing, trainer, keys, abstract_runner) -> Dict[str, Any]:
    from hid_jax.runs import to_jsonable

    seed_keys = np.asarray(jax.random.key_data(keys)) if _is_key(keys) else np.asarray(keys)
    return _normalise({
        "format": FORMAT,
        "trainer_config_type": type(trainer.config).__name__,
        "trainer_config": to_jsonable(trainer.config),
        "num_chunks": trainer.num_chunks,
        "seed_keys": seed_keys.tolist(),
        "runner": runner_structure(abstract_runner),
        **to_jsonable(dict(spec.fingerprint)),
    })


def _diff(saved: Any, now: Any, path: str = "", out: Optional[List[str]] = None, limit: int = 8) -> List[str]:
    out = [] if out is None else out
    if len(out) >= limit:
        return out
    if isinstance(saved, dict) and isinstance(now, dict):
        for k in sorted(set(saved) | set(now)):
            sub = f"{path}.{k}" if path else str(k)
            if k not in saved:
                out.append(f"{sub}: not in the checkpoint, now {now[k]!r}")
            elif k not in now:
                out.append(f"{sub}: saved {saved[k]!r}, not given now")
            else:
                _diff(saved[k], now[k], sub, out, limit)
    elif isinstance(saved, list) and isinstance(now, list) and path == "runner":
        for a, b in zip(saved, now):
            if a != b and len(out) < limit:
                out.append(f"runner leaf: saved {a}, now {b}")
        if len(saved) != len(now):
            out.append(f"runner: saved {len(saved)} leaves, now {len(now)}")
    elif saved != now:
        out.append(f"{path}: saved {_short(saved)}, now {_short(now)}")
    return out[:limit]


def _short(x: Any, n: int = 120) -> str:
    text = repr(x)
    return text if len(text) <= n else text[:n] + "..."


# ------------------------------------------------------------------ the manager

def open_manager(spec: Checkpointing, trainer, keys, abstract_runner, read_only: bool = False) -> "Manager":
    """Check ``spec.directory`` against this run (resume or fresh) and open it for saving
    (``read_only``: for :meth:`Manager.restore` alone; the folder is checked, never written)."""
    return Manager(spec, run_fingerprint(spec, trainer, keys, abstract_runner), read_only=read_only)


def load_runner(directory, trainer, keys, fingerprint: Optional[Mapping[str, Any]] = None,
                step: Optional[int] = None) -> Tuple[Any, int]:
    """(runner, chunks done) of the checkpoint in ``directory`` (the latest, or ``step``), for a
    look at a trained run (rendering, its buffers ...), read only.

    ``trainer`` and ``keys`` must be the run's own (rebuilt from its config as the experiment
    built them): the saved fingerprint's trainer config, seeds and runner structure are checked
    against them, and the ``fingerprint`` entries given (e.g. ``{"env": env_fingerprint(env)}``)
    against the saved ones; its other entries are taken as saved.  The runner has the seed axis first.
    """
    directory = Path(directory)
    saved = read_fingerprint(directory)
    abstract = jax.eval_shape(jax.vmap(trainer.init), keys)  # traced only: no compile
    own = run_fingerprint(Checkpointing(directory), trainer, keys, abstract)
    extras = {name: value for name, value in saved.items() if name not in own}
    extras.update(fingerprint or {})
    manager = open_manager(Checkpointing(directory, resume=True, fingerprint=extras), trainer, keys, abstract,
                           read_only=True)
    try:
        step = latest_step(directory) if step is None else step
        abstract_metrics = saved_metrics(directory, step)
        if abstract_metrics is None:  # tracing the chunk gives the same, slower (half a minute on a CPU)
            abstract_metrics = jax.eval_shape(jax.vmap(trainer.chunk), abstract)[1]
        runner, chunk, _ = manager.restore(abstract, abstract_metrics, step=step)
    finally:
        manager.close()
    return runner, chunk


def saved_metrics(directory, step: int) -> Optional[List[jax.ShapeDtypeStruct]]:
    """One chunk's metric leaves (seed axis first) as saved in checkpoint ``step``'s history, from
    orbax's metadata (nothing is read back); None if the metadata is unreadable."""
    import orbax.checkpoint as ocp

    absl = logging.getLogger("absl")
    level = absl.level
    absl.setLevel(logging.ERROR)  # orbax warns that a StandardSave item has no step metadata file
    try:
        meta = ocp.StandardCheckpointer().metadata(Path(directory).absolute() / str(step) / "state")
        history = getattr(meta, "item_metadata", meta)["history"]
        return [jax.ShapeDtypeStruct(tuple(x.shape[:1]) + tuple(x.shape[2:]), x.dtype)
                for _, x in sorted(history.items())]
    except Exception:  # any orbax failure: the caller traces the chunk instead
        return None
    finally:
        absl.setLevel(level)


class Manager:
    """An orbax CheckpointManager over one checkpoint directory, guarded by a fingerprint
    (``read_only``: an existing one, to restore from; nothing in the folder is written or cleaned)."""

    def __init__(self, spec: Checkpointing, fingerprint: Dict[str, Any], read_only: bool = False):
        import orbax.checkpoint as ocp

        if read_only and not spec.resume:
            raise ValueError("Manager: read_only needs spec.resume (an existing checkpoint to read)")

        logging.getLogger("absl").setLevel(logging.WARNING)  # orbax logs every save at INFO
        self.spec, self.fingerprint, self._digest = spec, fingerprint, _digest(comparable(fingerprint))
        self.directory = Path(spec.directory).absolute()
        self.num_chunks = fingerprint["num_chunks"]
        primary = jax.process_index() == 0  # one writer of config.json (two would race on its temp file)
        if spec.resume:
            if not self.directory.is_dir():
                raise CheckpointError(f"nothing to resume: {self.directory} does not exist")
            saved = read_fingerprint(self.directory)
            if comparable(saved) != comparable(fingerprint):
                lines = _diff(comparable(saved), comparable(fingerprint))
                raise CheckpointError(
                    f"the checkpoint in {self.directory} is from an incompatible run (other config, env or "
                    f"seeds); it differs in\n  " + "\n  ".join(lines or ["(details)"]))
            latest = latest_step(self.directory)
            if latest is None:
                raise CheckpointError(f"nothing to resume: no complete checkpoint in {self.directory}")
            if latest > self.num_chunks:
                raise CheckpointError(f"the checkpoint in {self.directory} is at chunk {latest}, beyond this "
                                      f"run's {self.num_chunks} chunks")
            if saved != fingerprint and primary and not read_only:  # a longer budget: record it
                from hid_jax.runs import write_json

                write_json(self.directory / FINGERPRINT_FILE, fingerprint)
        else:
            existing = latest_step(self.directory)
            if existing is not None:
                raise CheckpointError(f"{self.directory} already holds checkpoints (latest: chunk {existing}); "
                                      f"resume it or start in another folder")
            self.directory.mkdir(parents=True, exist_ok=True)
            if primary:
                from hid_jax.runs import write_json

                write_json(self.directory / FINGERPRINT_FILE, fingerprint)
        parallel.barrier("hid_jax.checkpoint.Manager")  # every process checked the folder; config.json written
        self.read_only = read_only
        options = ocp.CheckpointManagerOptions(max_to_keep=spec.keep, create=not read_only,
                                               cleanup_tmp_directories=not read_only, read_only=read_only,
                                               enable_async_checkpointing=spec.async_save)
        self._ocp = ocp
        self._manager = ocp.CheckpointManager(self.directory, options=options, item_names=("state", "meta"))

    # -------------------------------------------------------------- save
    def save(self, step: int, runner, history: List[Any]) -> None:
        """Save ``runner`` and the metric history after ``step`` chunks (asynchronous when enabled)."""
        if self.read_only:
            raise CheckpointError(f"{self.directory} was opened read only")
        leaves = jax.tree_util.tree_leaves(runner)
        keys = {i: str(jax.random.key_impl(x)) for i, x in enumerate(leaves) if _is_key(x)}
        plain = [jax.random.key_data(x) if i in keys else x for i, x in enumerate(leaves)]
        hist = jax.tree.map(lambda *xs: np.stack([_to_host(x) for x in xs], axis=1), *history)
        state = {"runner": _named([_to_host(x) for x in plain]), "history": _named(jax.tree_util.tree_leaves(hist))}
        meta = {"chunk": int(step), "num_chunks": self.num_chunks, "fingerprint": self._digest,
                "key_leaves": {str(i): impl for i, impl in keys.items()}}
        args = self._ocp.args
        self._manager.save(int(step), args=args.Composite(state=args.StandardSave(state), meta=args.JsonSave(meta)),
                           force=True)

    def wait(self) -> None:
        self._manager.wait_until_finished()

    def close(self) -> None:
        self._manager.wait_until_finished()
        self._manager.close()

    # -------------------------------------------------------------- restore
    def restore(self, abstract_runner, abstract_metrics, step: Optional[int] = None, shardings: Any = None,
                metric_sharding: Any = None) -> Tuple[Any, int, List[Any]]:
        """(runner, chunks done, per-chunk metric list) from the latest (or given) checkpoint.

        ``shardings`` (a pytree like the runner, e.g. :func:`hid_jax.parallel.runner_shardings`)
        and ``metric_sharding`` place the restored arrays as a fresh run places them (orbax
        reads each shard where it lives); without them everything goes to this process's first device.
        """
        step = latest_step(self.directory) if step is None else step
        where = self.directory / str(step)
        args = self._ocp.args
        try:
            meta = self._manager.restore(step, args=args.Composite(meta=args.JsonRestore()))["meta"]
        except Exception as err:  # orbax raises many kinds; all mean "cannot read it"
            raise CheckpointError(f"checkpoint {where} is unreadable ({type(err).__name__}: {_short(str(err), 300)}); "
                                  f"delete that folder to resume from an earlier one") from err
        if not isinstance(meta, dict) or meta.get("fingerprint") != self._digest or meta.get("chunk") != step:
            raise CheckpointError(f"checkpoint {where} does not belong to {self.directory / FINGERPRINT_FILE}")
        if not 0 < step <= self.num_chunks:
            raise CheckpointError(f"checkpoint {where} is at chunk {step}, outside 1..{self.num_chunks}")
        key_leaves = {int(i): impl for i, impl in meta.get("key_leaves", {}).items()}

        device = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
        placed = shardings is not None

        def target(x, sharding=device):
            return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding)

        runner_leaves, treedef = jax.tree_util.tree_flatten(abstract_runner)
        if set(key_leaves) != {i for i, x in enumerate(runner_leaves) if _is_key(x)}:
            raise CheckpointError(f"checkpoint {where}: its PRNG-key leaves do not match this runner")
        runner_shardings = (jax.tree_util.tree_leaves(shardings) if placed else [device] * len(runner_leaves))
        if len(runner_shardings) != len(runner_leaves):
            raise ValueError(f"restore: {len(runner_shardings)} shardings for {len(runner_leaves)} runner leaves")
        runner_target = [target(jax.eval_shape(jax.random.key_data, x) if i in key_leaves else x, sh)
                         for i, (x, sh) in enumerate(zip(runner_leaves, runner_shardings))]
        metric_leaves, metric_def = jax.tree_util.tree_flatten(abstract_metrics)
        saved = saved_metrics(self.directory, step)
        now = [jax.ShapeDtypeStruct(x.shape, x.dtype) for x in metric_leaves]
        if saved is not None and saved != now:
            # The metric history is saved by leaf order, not by name: say what differs before orbax does.
            raise CheckpointError(
                f"checkpoint {where} holds a metric history of {len(saved)} leaves, this run's chunk reports "
                f"{len(now)}{'' if len(saved) != len(now) else ' of other shapes'}: it was written by a hid-jax "
                f"whose training metrics differ (one added or removed since); finish it with that version, "
                f"or start the run afresh")
        history_target = [target(jax.ShapeDtypeStruct((x.shape[0], step) + tuple(x.shape[1:]), x.dtype),
                                 metric_sharding or device) for x in metric_leaves]
        try:
            state = self._manager.restore(step, args=args.Composite(state=args.StandardRestore(
                {"runner": _named(runner_target), "history": _named(history_target)})))["state"]
        except Exception as err:
            raise CheckpointError(f"checkpoint {where} is unreadable or does not fit this run "
                                  f"({type(err).__name__}: {_short(str(err), 300)})") from err
        # Placed like init's output, so the compiled chunk is reused as is.
        leaves = [_like(state["runner"][name], x, placed) for name, x in zip(_names(len(runner_leaves)), runner_target)]
        leaves = [jax.random.wrap_key_data(x, impl=key_leaves[i]) if i in key_leaves else x
                  for i, x in enumerate(leaves)]
        runner = jax.tree_util.tree_unflatten(treedef, leaves)
        hist = jax.tree_util.tree_unflatten(metric_def, [_like(state["history"][n], x, placed) for n, x in
                                                         zip(_names(len(metric_leaves)), history_target)])
        history = [jax.tree.map(lambda x, j=j: x[:, j], hist) for j in range(step)]
        return runner, step, history


def _like(x, target, placed: bool = False) -> jax.Array:
    """A restored leaf checked against the target's shape and dtype: with ``placed``, on the
    target's sharding (as orbax restored it); otherwise an uncommitted device array."""
    if not isinstance(x, jax.Array):
        x = np.asarray(x)
    if tuple(x.shape) != tuple(target.shape) or x.dtype != target.dtype:
        raise CheckpointError(f"a restored leaf is {x.dtype}{list(x.shape)}, expected {target.dtype}{list(target.shape)}")
    if not placed:
        return jax.device_put(np.asarray(x))
    if isinstance(x, jax.Array) and x.sharding == target.sharding:
        return x
    return jax.device_put(x, target.sharding)


def _to_host(x):
    """A saved leaf: numpy where this process sees all of it, else the global jax.Array (orbax
    then writes each process's shards)."""
    if isinstance(x, jax.Array) and not (x.is_fully_addressable or x.is_fully_replicated):
        return x
    return np.asarray(x)


def _names(n: int) -> List[str]:
    return [f"leaf_{i:05d}" for i in range(n)]


def _named(leaves) -> Dict[str, Any]:
    return dict(zip(_names(len(leaves)), leaves))
