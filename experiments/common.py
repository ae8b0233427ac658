"""What every experiment shares: run a set of methods over seeds, summarise, plot, tabulate.

An experiment script defines its config dataclass (typed CLI via
:mod:`hid_jax.cli`), its methods (name -> trainer config) and its figures
(title -> method names); :func:`run_methods` trains each method with all seeds in
parallel and returns per-method results in the ``summary.json`` schema.  The
trainer comes from a per-method factory (default: :func:`hid_jax.discrete.make_train`),
so the discrete scripts, the DDPG-family and the PPO-family Fetch scripts share
this code; every trainer's ``chunk`` returns ``{"train": {...}, "eval_success"}``.

Several processes of one run: every experiment's ``main`` first calls
:func:`join_processes`, which joins a ``jax.distributed`` run described by
``JAX_COORDINATOR_ADDRESS`` / ``JAX_NUM_PROCESSES`` / ``JAX_PROCESS_ID`` (or
``HID_JAX_DISTRIBUTED=auto``) and does nothing otherwise.  Every process then parses the
same options, trains the same methods over one mesh of all their devices and computes the
same results; process 0 alone writes the run folder and prints (:mod:`hid_jax.runs`).
"""

from __future__ import annotations

import ast
import dataclasses
import time
import warnings
from pathlib import Path
from typing import Any, Callable, Dict, Mapping, Optional, Sequence, Tuple

import jax
import jax.numpy as jnp
import numpy as np

from hid_jax import checkpoint, cli, runs, sweep
from hid_jax import parallel as parallelism  # run_methods has an argument named parallel
from hid_jax.cli import field
from hid_jax.discrete import DiscreteConfig, make_train, run
from hid_jax import hid


@dataclasses.dataclass(frozen=True)
class ExperimentConfig:
    """The options every experiment has; each script subclasses it with its own."""

    out: str = field("runs/experiment", "run folder (summary.json, curves.json, PNG plots)")
    overwrite: bool = field(False, "start afresh in a non-empty run folder (deletes its checkpoints and logs)")
    resume: str = field("", "continue the run in this folder (its config.json gives the defaults)")
    checkpoint_every: int = field(10, "evaluations between checkpoints (also saved at the end and on SIGINT/SIGTERM)")
    keep_checkpoints: int = field(3, "checkpoints kept per method")
    tensorboard: bool = field(False, "also write TensorBoard scalars to RUN_DIR/tb")
    seeds: int = field(10, "seeds, trained in parallel under vmap")
    seed: int = field(0, "base PRNG seed")
    methods: str = field("all", "comma-separated method names or figure keys")
    parallel_methods: int = field(1, "methods trained at once (host threads); >1 helps on a GPU")
    vmap_methods: bool = field(True, "train methods that differ only in numeric hyperparameters as one vmapped program")
    compile_apart: bool = field(False, "compile each part of an iteration and the evaluation as its own program, all "
                                        "at once in threads (hid_jax.training.compiled_apart; the same results; one "
                                        "device only; slower on a 2-core CPU, see benchmarks/README.md)")
    preset: str = field("paper", "set by --preset")

    def validate(self) -> None:
        cli.require_positive(self, "seeds", "parallel_methods", "checkpoint_every", "keep_checkpoints")
        cli.require_exclusive(self, "resume", "overwrite")
        if self.compile_apart:  # the device count only then: it starts the backend
            cli.require(jax.device_count() == 1, "compile_apart", f"needs one device, this run has {jax.device_count()}")

    def run_options(self) -> Dict[str, Any]:
        """The checkpoint and compile options of :func:`run_methods`."""
        return dict(resume=bool(self.resume), checkpoint_every=self.checkpoint_every,
                    keep_checkpoints=self.keep_checkpoints, tensorboard=self.tensorboard,
                    compile_apart=self.compile_apart)


@dataclasses.dataclass(frozen=True)
class PCHIDExperimentConfig(ExperimentConfig):
    """The options of an experiment that trains PCHID: also its rule for growing K (Algorithm 1,
    :class:`hid_jax.hid.KSchedule`), by default the paper's."""

    k_growth_window: int = field(hid.K_GROWTH_WINDOW, "PCHID: HID gradient steps per window w of the growth rule (K grows when "
                                      "the mean loss of the last two windows differs by < --k-growth-threshold)")
    k_growth_threshold: float = field(hid.K_GROWTH_THRESHOLD, "PCHID: how flat the HID loss must be for K to grow")

    def validate(self) -> None:
        super().validate()
        cli.require_positive(self, "k_growth_window")
        cli.require(self.k_growth_threshold >= 0, "k_growth_threshold", f"must be >= 0, got {self.k_growth_threshold}")

    def curriculum(self) -> Dict[str, Any]:
        """The trainer-config fields of these options."""
        return dict(k_growth_window=self.k_growth_window, k_growth_threshold=self.k_growth_threshold)


def join_processes() -> bool:
    """Join the multi-process run the environment describes, if any (:func:`hid_jax.parallel.initialize_distributed`).

    Call it first in an experiment's ``main``, before anything touches a device.  A no-op in a
    single process and when this process has joined already (``main`` called again); returns
    whether this process is part of a multi-process run.
    """
    if not jax.distributed.is_initialized():
        parallelism.initialize_distributed()
    return jax.distributed.is_initialized()


def seed_keys(seed: int, seeds: int) -> jax.Array:
    """The per-seed keys of a run with ``--seed seed --seeds seeds`` (seed i of a run is row i)."""
    return jax.random.split(jax.random.key(seed), seeds)


def parse_variant(name: str, methods: Optional[Mapping[str, Any]] = None) -> Tuple[str, Dict[str, Any]]:
    """``NAME[field=value;...]`` (a ``--methods`` variant: method NAME with those config fields set
    last) as ``(NAME, {field: value})``, values read as Python literals; a plain name as
    ``(name, {})``.  ValueError for a malformed one, or a NAME not in ``methods`` where given."""
    if "[" not in name and "]" not in name:
        return name, {}
    base, _, rest = name.partition("[")
    if not rest.endswith("]") or "[" in rest[:-1] or "]" in rest[:-1]:
        raise ValueError(f"--methods: {name!r} is not NAME[field=value;...]")
    fields: Dict[str, Any] = {}
    for item in (i.strip() for i in rest[:-1].split(";")):
        field_name, eq, value = (x.strip() for x in item.partition("="))
        if not eq or not field_name.isidentifier():
            raise ValueError(f"--methods: {name!r}: {item!r} is not field=value")
        try:
            fields[field_name] = ast.literal_eval(value)
        except (ValueError, SyntaxError):
            raise ValueError(f"--methods: {name!r}: {value!r} is not a Python literal") from None
    base = base.strip()
    if methods is not None and base not in methods:
        raise ValueError(f"--methods: {name!r}: unknown method {base!r}; methods are {list(methods)}")
    return base, fields


def select_methods(requested: str, methods: Mapping[str, Any], figures: Mapping[str, Sequence[str]]) -> list:
    """Resolve ``--methods``: "all", figure names, method names and variants ``NAME[field=value;...]``
    of a method (:func:`parse_variant`), comma-separated."""
    names: list = []
    for part in [p.strip() for p in requested.split(",") if p.strip()]:
        if parse_variant(part, methods)[1]:
            chosen = [part]
        elif part == "all":
            chosen = list(methods)
        elif part in figures:
            chosen = list(figures[part])
        elif part in methods:
            chosen = [part]
        else:
            raise ValueError(f"--methods: unknown method or figure {part!r}; methods are {list(methods)}, "
                             f"figures are {list(figures)}")
        names += [n for n in chosen if n not in names]
    if not names:
        raise ValueError("--methods selects nothing")
    return names


def paper_value(paper: Mapping[str, Any], name: str) -> Tuple[Any, str]:
    """The paper's value for method ``name`` and how a table shows it: a variant ``NAME[...]``
    gets NAME's value, labelled "(NAME)"; ``(None, "-")`` where the paper has none."""
    base = parse_variant(name)[0]
    key = name if name in paper else base
    if key not in paper:
        return None, "-"
    value = paper[key]
    shown = f"{value:.2f}" if isinstance(value, float) else str(value)
    return value, shown if key == name else f"{shown} ({base})"


def with_variant_fields(config: Any, fields: Mapping[str, Any]) -> Any:
    """``config`` (a dataclass) with a ``--methods`` variant's ``fields`` set (:func:`parse_variant`);
    ``config`` itself for none.  ValueError for a field the config lacks."""
    unknown = sorted(set(fields) - {f.name for f in dataclasses.fields(config)})
    if unknown:
        raise ValueError(f"{type(config).__name__} has no field(s) {unknown} (--methods variant)")
    return dataclasses.replace(config, **fields)


def validate_methods(names: Sequence[str], build: Callable[[str], Any]) -> None:
    """Build and validate each method's config (``build(name)``), so that a bad value or field of a
    ``--methods`` variant is refused when the options are parsed, before anything compiles."""
    for name in names:
        try:
            build(name).validate()
        except ValueError as err:
            raise ValueError(f"--methods {name}: {err}") from None


def figures_with_variants(figures: Mapping[str, Mapping[str, Any]], names: Sequence[str]) -> Dict[str, Dict[str, Any]]:
    """Each figure with every variant in ``names`` (``NAME[...]``) drawn right after its NAME."""
    def listed(methods):
        out = []
        for m in methods:
            out += [m] + [n for n in names if n.startswith(m + "[") and n not in methods]
        return out
    return {title: {**f, "methods": listed(f["methods"])} for title, f in figures.items()}


def discrete_status(name: str, config: Any, i: int, metrics: Dict[str, Any]) -> str:
    """The progress line of a discrete-task chunk: episodes so far, greedy success, return, K."""
    success = float(jnp.mean(metrics["eval_success"]))
    ret = float(jnp.mean(metrics["train"]["episode_return"]))
    k = float(jnp.mean(metrics["train"]["k"][:, -1]))
    episodes = (i + 1) * config.eval_every * config.num_envs
    line = f"ep {episodes}  eval success {success:.2f}  return {ret:.2f}  K {k:.0f}"
    if "eval_follows_hid" in metrics:  # averaged outputs: how often the HID net decides
        line += f"  follows HID {float(jnp.mean(metrics['eval_follows_hid'])):.2f}"
    return line


def run_methods(env, method_configs: Mapping[str, Any], seeds: int, seed: int,
                eval_states=None, eval_budget=None, eval_steps=None, parallel: int = 1,
                run_dir: Optional[Path] = None,
                make_trainer: Optional[Callable[[str, Any], Any]] = None,
                status: Callable[[str, Any, int, Dict[str, Any]], str] = discrete_status,
                env_steps_per_iteration: Optional[Callable[[Any], int]] = None,
                resume: bool = False, checkpoint_every: int = 10, keep_checkpoints: int = 3,
                tensorboard: bool = False, eval_fingerprint: Any = None,
                vmap_methods: bool = False, compile_apart: bool = False) -> Dict[str, Dict[str, Any]]:
    """Train every method (all seeds in parallel under ``vmap``) with a live progress display.

    ``make_trainer(name, config)`` builds a method's trainer (a vmapped group builds every
    member with its first member's name, so the name may pick the family, not the numbers; default: the discrete
    trainer with ``eval_states`` / ``eval_budget`` / ``eval_steps``); ``status(name,
    config, chunk_index, metrics)`` is its progress line after each chunk;
    ``env_steps_per_iteration(config)`` goes to :func:`summarise`.
    ``parallel > 1`` trains that many methods (groups) at once from host threads: one small
    method leaves a GPU mostly idle between kernel launches, and JAX releases the
    GIL while compiling and running, so several methods share the device well.
    Results do not depend on it.  Returns, per method, summary statistics plus raw
    curves (per seed) for plotting; with ``run_dir`` each method's result is also
    written to ``run_dir/methods/NAME.json`` as soon as it finishes.

    With ``run_dir``, every method checkpoints its complete training state to
    ``run_dir/checkpoints/NAME`` (a vmapped group: ``A_+_B``) every ``checkpoint_every`` chunks, at the end and on
    SIGINT/SIGTERM (:mod:`hid_jax.training`), and logs each evaluation to
    ``run_dir/metrics.jsonl`` / ``.csv``; ``resume`` continues every method from its
    latest checkpoint (a method never checkpointed starts afresh), refusing one made with
    another config, env or evaluation set (``eval_fingerprint``, default the eval states) or
    checkpointed in another group (:func:`check_resume_grouping`).

    With several processes (:func:`join_processes`) every process makes this call and trains
    over one mesh of all their devices; methods then train one after another whatever
    ``parallel`` says (each process must issue the same collectives in the same order), and
    only the primary process writes ``run_dir`` and shows progress.

    ``vmap_methods`` trains methods whose configs differ only in numeric hyperparameters
    (:func:`vmap_groups`) as one program, stacked under ``vmap`` (:mod:`hid_jax.sweep`): the same
    numbers as one by one, for about the cost of one on a GPU that small methods leave idle.
    Such a group checkpoints as one (``checkpoints/A_+_B``); each method's result names its
    group in ``trained_with`` and carries the group's wall-clock.

    ``compile_apart``: each chunk as separately compiled programs (:func:`hid_jax.training.compiled_apart`;
    one device), the same numbers (slower on a 2-core CPU; its GPU gain is not measured yet).
    """
    from concurrent.futures import ThreadPoolExecutor

    if jax.process_count() > 1 and parallel > 1:
        runs.say(f"{jax.process_count()} processes: the methods train one at a time "
                 f"(--parallel-methods {parallel} needs one process)", flush=True)
        parallel = 1

    if make_trainer is None:
        make_trainer = lambda name, config: make_train(env, config, eval_states, eval_budget, eval_steps)
    total_chunks = sum(c.num_iterations // c.eval_every for c in method_configs.values())
    keys = seed_keys(seed, seeds)
    groups = vmap_groups(method_configs) if vmap_methods else [[item] for item in method_configs.items()]
    if run_dir is not None and resume:
        check_resume_grouping(run_dir, groups)
    with runs.Progress(total_chunks, "starting") as progress:

        def train_group(group):
            """One program for the group's methods (``sweep.vmap_configs`` when more than one)."""
            names, configs = [n for n, _ in group], [c for _, c in group]
            if len(group) == 1:
                trainer = make_trainer(names[0], configs[0])
            else:
                trainer = sweep.vmap_configs(lambda config: make_trainer(names[0], config), configs)
            members = lambda tree, axis: [tree] if len(group) == 1 else sweep.split(tree, len(group), axis)
            config = configs[0]  # the group's sizes are shared
            per_iteration = (config.num_envs * env.spec.episode_length if env_steps_per_iteration is None
                             else env_steps_per_iteration(config))
            spec, logs, start_chunk = None, [None] * len(group), 0
            if run_dir is not None:
                ckpt_dir = runs.group_checkpoint_dir(run_dir, names)
                latest = checkpoint.latest_step(ckpt_dir) if resume else None  # None: never checkpointed
                start_chunk = latest or 0
                fingerprint = (eval_states, eval_budget, eval_steps) if eval_fingerprint is None else eval_fingerprint
                spec = checkpoint.Checkpointing(
                    ckpt_dir, every=checkpoint_every, keep=keep_checkpoints, resume=latest is not None,
                    fingerprint={"method": names[0] if len(names) == 1 else names, "env": checkpoint.env_fingerprint(env),
                                 "eval": checkpoint.tree_digest(fingerprint)})
                logs = [runs.MetricsLog(run_dir, name, config.eval_every * config.num_envs,
                                        config.eval_every * per_iteration, tensorboard) for name in names]
                if resume:
                    for name, log in zip(names, logs):
                        log.truncate(start_chunk)  # drop lines logged after the last checkpoint
                        progress.skip(start_chunk, description=name)
            start = time.time()
            chunk_times: list = []
            wall_s = lambda: logs[0].wall_s if logs[0] is not None else time.time() - start

            def on_chunk(i, metrics):
                metrics = parallelism.fetch(metrics)  # replicated: host numpy in every process
                for name, c, log, m in zip(names, configs, logs, members(metrics, 1)):
                    if log is not None:
                        log.append(i, m)
                    progress.advance(status(name, c, i, m), description=name)
                # After the chunk's metrics reached the host; a resumed run carries its log's time on.
                chunk_times.append(wall_s())

            _, metrics = run(trainer, keys, on_chunk, checkpoint=spec, compile_apart=compile_apart)
            metrics = parallelism.fetch(jax.block_until_ready(metrics))
            wall, done = wall_s(), []
            for name, c, m in zip(names, configs, members(metrics, 2)):
                result = summarise(env, c, m, wall, seeds, per_iteration)
                # Wall-clock at each evaluation (the first includes compiling), for time-to-success:
                # chunks restored from a checkpoint take theirs from metrics.jsonl (MetricsLog.truncate,
                # called for every resume, so a fresh run restores none).
                restored = logs[0].restored_wall_s if logs[0] is not None else []
                result["curves"]["wall_clock_s"] = restored + chunk_times
                if len(group) > 1:
                    result["trained_with"] = names  # one program: the wall-clock is the group's
                if run_dir is not None and runs.is_primary():
                    (run_dir / "methods").mkdir(exist_ok=True)
                    runs.write_json(run_dir / "methods" / (runs.safe_name(name) + ".json"), result)
                done.append((name, result))
            return done

        if parallel <= 1:
            done = [train_group(group) for group in groups]
        else:
            with ThreadPoolExecutor(max_workers=parallel) as pool:
                done = list(pool.map(train_group, groups))
    results = dict(item for group in done for item in group)
    return {name: results[name] for name in method_configs}  # in the order asked for


def check_resume_grouping(run_dir: Path, groups: list) -> None:
    """CheckpointError if a method to resume was checkpointed in another group than it would
    train in now (``--vmap-methods`` or ``--methods`` changed): it would silently start afresh."""
    saved_in: Dict[str, tuple] = {}  # method -> (checkpoint folder, the methods saved there)
    for folder, fingerprint in checkpoint.read_fingerprints(Path(run_dir) / runs.CHECKPOINTS):
        members = checkpoint.fingerprint_methods(fingerprint)
        for name in members:
            saved_in[name] = (folder, members)
    for group in groups:
        names = [n for n, _ in group]
        here = runs.group_checkpoint_dir(run_dir, names)
        for name in names:
            if name in saved_in and saved_in[name][0] != here:
                folder, members = saved_in[name]
                how = "alone" if len(names) == 1 else f"vmapped with {[n for n in names if n != name]}"
                raise checkpoint.CheckpointError(
                    f"{name!r} was checkpointed in {folder}, but would now train {how}: resume with "
                    f"--vmap-methods {'true' if len(members) > 1 else 'false'} and --methods {','.join(members)} "
                    "among the methods, as the run was made")


def vmap_groups(method_configs: Mapping[str, Any]) -> list:
    """The methods in groups that can train as one program: same config class, differing only
    in its ``VMAPPABLE`` fields (:mod:`hid_jax.sweep`); groups in order of first appearance."""
    groups: Dict[Any, list] = {}
    for name, config in method_configs.items():
        vmappable = getattr(type(config), "VMAPPABLE", ())
        key = (type(config),) + tuple((f.name, getattr(config, f.name)) for f in dataclasses.fields(config)
                                      if f.name not in vmappable)
        groups.setdefault(key, []).append((name, config))
    return list(groups.values())


def summarise(env, config: Any, metrics: Dict[str, Any], wall_clock_s: float, seeds: int,
              env_steps_per_iteration: Optional[int] = None) -> Dict[str, Any]:
    """Summary numbers and curves of one method from ``run``'s stacked metrics.

    Iterations and chunks are read off the metric shapes; an iteration collects
    ``config.num_envs`` episodes and ``env_steps_per_iteration`` env steps (default
    ``num_envs * episode_length``, whole episodes).
    """
    train = jax.tree.map(np.asarray, metrics["train"])  # (seeds, chunks, iterations per chunk, ...)
    per_chunk = next(iter(train.values())).shape[2]
    flat = {k: v.reshape(v.shape[0], -1, *v.shape[3:]) for k, v in train.items()}  # (seeds, iterations, ...)
    iterations = next(iter(flat.values())).shape[1]
    eval_success = np.asarray(metrics["eval_success"])  # (seeds, chunks)
    episodes_per_iteration = config.num_envs
    if env_steps_per_iteration is None:
        env_steps_per_iteration = config.num_envs * env.spec.episode_length
    chunk_ends = (np.arange(eval_success.shape[1]) + 1) * per_chunk
    final = eval_success[:, -1]
    env_steps = int(iterations * env_steps_per_iteration)
    out: Dict[str, Any] = {
        "success_mean": float(final.mean()),
        "success_std": float(final.std()),
        "success_per_seed": final.tolist(),  # the last evaluation of each seed
        "seeds": seeds,
        "env_steps": env_steps,
        "episodes": int(iterations * episodes_per_iteration),
        "wall_clock_s": wall_clock_s,
        "env_steps_per_s": env_steps * seeds / max(wall_clock_s, 1e-9),
        "config": runs.to_jsonable(config),
        "curves": {
            "episodes": (chunk_ends * episodes_per_iteration).tolist(),
            "env_steps": (chunk_ends * env_steps_per_iteration).tolist(),
            "eval_success_per_seed": eval_success.tolist(),
            "train_return_per_seed": flat["episode_return"].tolist(),
            "train_success_per_seed": flat["episode_success"].tolist(),
        },
    }
    if "k" in flat:
        out["final_k_mean"] = float(flat["k"][:, -1].mean())
        out["curves"]["k_per_seed"] = flat["k"].tolist()
    # Training return / success over the last 100 episodes (the bit-flip figure's metric).
    last_iters = max(1, int(np.ceil(100 / episodes_per_iteration)))
    last = flat["episode_return"][:, -last_iters:].mean(axis=1)
    out["return_last100_mean"] = float(last.mean())
    out["return_last100_std"] = float(last.std())
    last = flat["episode_success"][:, -last_iters:].mean(axis=1)
    out["train_success_last100_mean"] = float(last.mean())
    out["train_success_last100_std"] = float(last.std())
    # The TEST's counts per iteration (the accuracy / recall curves pool them over a window:
    # windowed_test_quality); accuracy and recall pooled over all iterations and seeds (recall left
    # out where no judged pair was truly k-step).
    for name in ("test_correct", "test_considered", "test_hits", "test_positives"):
        if name in flat:
            out["curves"][name + "_per_seed"] = flat[name].tolist()
    if "test_considered" in flat and flat["test_considered"].sum() > 0:
        out.update({k: v for k, v in hid.pooled_test_quality(flat).items() if v is not None})
        out["test_candidates"] = float(flat["test_considered"].sum() / seeds)
    for name, value in runs.further_evaluation_metrics(metrics).items():
        value = np.asarray(value)  # (seeds, chunks)
        out["curves"][name + "_per_seed"] = value.tolist()
        out[name] = float(value[:, -1].mean())
    if "accepted_per_k" in flat:
        out["accepted_per_k"] = flat["accepted_per_k"].sum(axis=1).mean(axis=0).tolist()
    return out


def curve(x, per_seed) -> Dict[str, list]:
    """Mean and std over seeds at each x, of the seeds that have a value there (not NaN);
    None where none has."""
    arr = np.asarray(per_seed, dtype=np.float64)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # an all-NaN column: None below
        mean, std = np.nanmean(arr, axis=0), np.nanstd(arr, axis=0)
    as_list = lambda v: [None if np.isnan(a) else float(a) for a in v]
    return {"x": list(x), "mean": as_list(mean), "std": as_list(std)}


def windowed_test_quality(curves: Mapping[str, Any], metric: str, window: int) -> Optional[np.ndarray]:
    """A TEST's accuracy or recall per seed and iteration, pooled over a trailing window of
    ``window`` iterations (the counts summed, then divided: hid.TEST_QUALITY_COUNTS); NaN where
    the window judged no pair.  None if the run has no TEST counts.  Unlike :func:`smooth`,
    which pads a curve with its first value, the first windows are partial: a sum of counts
    is exact there, where padding would weigh the first iteration several times."""
    num, den = hid.TEST_QUALITY_COUNTS[metric]
    if num + "_per_seed" not in curves or den + "_per_seed" not in curves:
        return None
    sums = []
    for name in (num, den):
        total = np.cumsum(np.asarray(curves[name + "_per_seed"], np.float64), axis=1)
        total[:, window:] = total[:, window:] - total[:, :-window]
        sums.append(total)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(sums[1] > 0, sums[0] / np.where(sums[1] > 0, sums[1], 1.0), np.nan)


def smooth(per_seed, window: int) -> np.ndarray:
    """Trailing moving average along the last axis (per seed)."""
    arr = np.asarray(per_seed, dtype=np.float64)
    if window <= 1:
        return arr
    kernel = np.ones(window) / window
    padded = np.concatenate([np.repeat(arr[:, :1], window - 1, axis=1), arr], axis=1)
    return np.stack([np.convolve(row, kernel, mode="valid") for row in padded])


def write_outputs(run_dir: Path, experiment: str, config: Any, results: Dict[str, Dict[str, Any]],
                  wall_clock_s: float, figures: Mapping[str, Dict[str, Any]],
                  extra: Optional[Mapping[str, Any]] = None) -> Dict[str, Any]:
    """summary.json (schema in :mod:`hid_jax.runs`), curves.json and one PNG per figure.

    The JSON files are written before the plots: matplotlib is the slow part, and a run killed
    while it draws (a job's time limit) keeps its numbers.

    ``figures``: title -> {"file", "methods", "metric" ("eval_success" | "train_return" |
    "train_success" | "test_accuracy" | "test_recall"), "reference" (method -> paper value),
    "smooth", "x" ("episodes", the default, or "env_steps")}.  ``extra`` goes into
    summary.json beside the schema's keys.  Every process returns the summary; the primary
    process alone writes the files.
    """
    methods = {name: {k: v for k, v in r.items() if k != "curves"} for name, r in results.items()}
    curves_out: Dict[str, Any] = {}
    plots = []  # (file, title, xlabel, ylabel, lines, reference), drawn once the JSON is on disk
    for title, fig in figures.items():
        chosen = [m for m in fig["methods"] if m in results]
        if not chosen:
            continue
        x_axis = fig.get("x", "episodes")
        lines = {}
        for m in chosen:
            r = results[m]["curves"]
            metric = fig["metric"]
            if metric == "eval_success":
                lines[m] = curve(r[x_axis], r["eval_success_per_seed"])
            else:
                if metric in ("test_accuracy", "test_recall"):
                    per_seed = windowed_test_quality(r, metric, max(1, fig.get("smooth", 1)))
                    if per_seed is None:
                        continue
                else:
                    key = {"train_return": "train_return_per_seed", "train_success": "train_success_per_seed"}[metric]
                    if key not in r:
                        continue
                    per_seed = smooth(r[key], fig.get("smooth", 1))
                per_iteration = results[m][x_axis] / per_seed.shape[1]
                x = ((np.arange(per_seed.shape[1]) + 1) * per_iteration).tolist()
                lines[m] = curve(x, per_seed)
        if not lines:
            continue
        ylabel = {"eval_success": "success rate", "train_return": "episode return",
                  "train_success": "training success rate", "test_accuracy": "TEST accuracy",
                  "test_recall": "TEST recall"}[fig["metric"]]
        xlabel = {"episodes": "episodes", "env_steps": "env steps per seed"}[x_axis]
        # each line carries its axes, so experiments.plot can redraw the figure with the same labels
        curves_out[title] = {m: {**line, "xlabel": xlabel, "ylabel": ylabel} for m, line in lines.items()}
        plots.append((run_dir / fig["file"], title, xlabel, ylabel, lines, fig.get("reference")))
    summary = runs.write_summary(run_dir, experiment, config, methods, wall_clock_s, extra)  # every process
    if runs.is_primary():
        runs.write_json(run_dir / "curves.json", curves_out)
        for plot in plots:
            runs.plot_curves(*plot)
    return summary


def markdown_table(rows: Sequence[Mapping[str, Any]], columns: Sequence[str]) -> str:
    """A GitHub markdown table of ``rows`` (dicts) with ``columns`` as the header, in order."""
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(str(r.get(c, "")) for c in columns) + " |" for r in rows]
    return "\n".join(lines) + "\n"
