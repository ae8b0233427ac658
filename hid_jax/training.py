"""The chunk loop every trainer shares, with checkpoint / resume and clean stops on signals.

    trainer = make_train(env, config)                   # hid_jax.discrete or hid_jax.continuous
    runner, metrics = run(trainer, seed_keys)           # seeds vmapped; metrics (seeds, chunks, ...)

    ckpt = checkpoint.Checkpointing("runs/x/checkpoints/DQN", every=5, fingerprint={"env": ...})
    with stop_on_signals():                             # SIGINT / SIGTERM -> save after this chunk, raise Interrupted
        runner, metrics = run(trainer, seed_keys, on_chunk, checkpoint=ckpt)

A chunk (``trainer.chunk``: ``eval_every`` jitted iterations and an evaluation) is the
unit of work, of host interaction and of checkpointing: between chunks the host may
report progress (``on_chunk``), save the runner pytree + chunk counter + metric history,
and stop.  Resuming restores exactly those and continues the same loop, so a resumed run
is bit-identical to an uninterrupted one on the same devices.  Nothing runs on the host
inside a chunk.

``run(..., compile_apart=True)`` (one device) runs the same chunk as separately compiled
programs: each part of an iteration (``Trainer.iteration_parts``) and the evaluation, all
compiled at once in threads, the iterations called from the host.  The values are the same
(tested on the CPU: bit for bit).  It is for GPU hosts with many cores, where each of a Fetch
chunk's parts (rollout, Interaction TEST, evaluation: each traces MJX) can compile on its own
core; on a 2-core CPU the FetchPush chunk compiles and runs slower this way (``benchmarks/README.md``).

Every run is data parallel over a device mesh (``run(..., mesh=...)`` or ``devices=...``,
default all devices; one device is the same program): see :mod:`hid_jax.parallel`.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Callable, Dict, NamedTuple, Optional, Sequence, Tuple, Union

import jax
import jax.numpy as jnp

from hid_jax import parallel


class Trainer(NamedTuple):
    """What ``make_train`` returns (every trainer): pure ``init`` / ``chunk`` plus sizes.

    ``policy(runner, obs) -> actions``, where a trainer provides it, is the deterministic
    policy its evaluation uses (one seed's runner, a batch of observations): for tools
    that act with a restored runner, such as ``experiments/render.py``.
    """

    init: Callable[[jax.Array], Any]
    chunk: Callable[[Any], Tuple[Any, Dict[str, jax.Array]]]
    config: Any
    num_chunks: int
    policy: Optional[Callable[[Any, Any], jax.Array]] = None
    stacked_axes: int = 0  # axes init stacks in front of one runner (hid_jax.sweep.vmap_configs: 1)
    # Where a trainer provides them, the pure functions one iteration is made of, by name, for
    # benchmarks that time each part (hid_jax.continuous: collect, relabel_test_store, update,
    # evaluate; hid_jax.ppo: collect, evaluate).
    stages: Optional[Dict[str, Callable]] = None
    # The chunk's pieces for run(..., compile_apart=True): one iteration as a chain of parts,
    # part_0(runner) -> x_1, ..., part_n(x_n) -> (runner, metrics), and the evaluation.
    iteration_parts: Optional[Tuple[Callable, ...]] = None
    evaluate: Optional[Callable[[Any], Dict[str, jax.Array]]] = None


def chunked_trainer(init: Callable[[jax.Array], Any],
                    iteration: Union[Callable[[Any, Any], Tuple[Any, Dict]], Sequence[Callable]],
                    evaluate: Callable[[Any], Dict[str, jax.Array]], config: Any,
                    policy: Optional[Callable[[Any, Any], jax.Array]] = None) -> Trainer:
    """The :class:`Trainer` whose chunk is ``config.eval_every`` iterations in ``lax.scan``
    followed by ``evaluate``: ``{"train": per-iteration metrics, **evaluate(runner)}``.

    ``iteration`` is ``(runner, _) -> (runner, metrics)``, or the chain of parts it is made of
    (:attr:`Trainer.iteration_parts`), which ``compile_apart`` compiles one by one.
    """
    parts = (lambda runner: iteration(runner, None),) if callable(iteration) else tuple(iteration)
    if not parts:
        raise ValueError("chunked_trainer: the iteration has no parts")

    def one_iteration(runner, _):
        return chain(parts)(runner)

    def chunk(runner):
        runner, metrics = jax.lax.scan(one_iteration, runner, None, length=config.eval_every)
        return runner, {"train": metrics, **evaluate(runner)}

    return Trainer(init=init, chunk=chunk, config=config, num_chunks=config.num_iterations // config.eval_every,
                   policy=policy, iteration_parts=parts, evaluate=evaluate)


def chain(parts: Sequence[Callable]) -> Callable:
    """``x -> parts[-1](...parts[0](x))``: an iteration from its parts."""

    def chained(x):
        for part in parts:
            x = part(x)
        return x

    return chained


# ------------------------------------------------------------------ stopping on signals

class Interrupted(Exception):
    """Raised by :func:`run` after a stop request, once the current chunk is done (and saved).

    ``exit_code`` is the shell convention 128 + signal number (130 for SIGINT, 143 for
    SIGTERM); ``chunk`` is the number of chunks done; ``saved`` whether a checkpoint holds them.
    """

    def __init__(self, signum: int, chunk: int, saved: bool, directory: Optional[str] = None):
        self.signum, self.chunk, self.saved, self.directory = signum, chunk, saved, directory
        self.exit_code = 128 + int(signum)
        if directory is None:
            where = "nothing saved (checkpointing is off)"
        else:
            where = f"checkpoint saved in {directory}" if saved else f"nothing to save yet for {directory}"
        super().__init__(f"stopped by {_signal_name(signum)} after chunk {chunk}; {where}")


def _signal_name(signum: int) -> str:
    try:
        return signal.Signals(signum).name
    except ValueError:
        return f"signal {signum}"


_stop_lock = threading.Lock()
_stop_signum: Optional[int] = None


def request_stop(signum: int = signal.SIGTERM) -> None:
    """Ask every running :func:`run` loop (all threads) to save and stop after its current chunk."""
    global _stop_signum
    with _stop_lock:
        if _stop_signum is None:
            _stop_signum = int(signum)


def stop_requested() -> Optional[int]:
    """The signal number of a pending stop request, or None."""
    return _stop_signum


def _agreed_stop(signum: Optional[int]) -> Optional[int]:
    """This process's stop request, made the same in every process of a multi-process run.

    Each process catches its own signals, possibly in different chunks; saving is collective,
    so all must stop after the same chunk: one tiny all-gather per chunk, and any process's
    request stops them all (a no-op with one process).
    """
    asked = parallel.process_values(signum or 0)
    return int(asked[asked > 0][0]) if (asked > 0).any() else None


def clear_stop() -> None:
    global _stop_signum
    with _stop_lock:
        _stop_signum = None


@contextlib.contextmanager
def stop_on_signals(signals=(signal.SIGINT, signal.SIGTERM)):
    """While active, SIGINT / SIGTERM request a stop instead of killing the process.

    A second SIGINT while the first is pending raises KeyboardInterrupt (the way out of a
    long compile).  Handlers are restored and the request cleared on exit.  Only the main
    thread can install handlers; elsewhere this is a no-op.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        del frame
        if signum == signal.SIGINT and stop_requested() is not None:
            raise KeyboardInterrupt
        request_stop(signum)

    previous = {s: signal.signal(s, handler) for s in signals}
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
        clear_stop()


# ------------------------------------------------------------------ the loop

def jitted(trainer: Trainer, mesh: Optional[jax.sharding.Mesh] = None):
    """``jit(vmap(init))`` and ``jit(vmap(chunk))`` placed on ``mesh`` (default: every device), made
    once per trainer and mesh: running the same trainer again (a resume in the same process,
    another length) does not recompile.

    Both pin their outputs to :func:`hid_jax.parallel.runner_shardings` (buffers sharded along
    their batch axis, the rest replicated; metrics replicated), so the runner keeps one placement
    from ``init`` through every chunk and the checkpoint restore uses the same one.
    Public for callers that drive the chunks themselves and look at the runner between them
    (:mod:`benchmarks.reach_noise_probe`); :func:`run` is the usual way in.
    """
    mesh = parallel.make_mesh() if mesh is None else mesh
    cached = getattr(trainer.chunk, "_hid_jax_jitted", None)
    if cached is None or cached[0] is not trainer.init:
        cached = (trainer.init, {})
        try:
            trainer.chunk._hid_jax_jitted = cached
        except AttributeError:  # e.g. a bound method: no cache
            pass
    if mesh not in cached[1]:
        place = lambda runner: _constrain(runner, parallel.runner_shardings(runner, mesh, _batch_axes(trainer)))
        rep = parallel.replicated(mesh)

        def init(keys):
            return place(jax.vmap(trainer.init)(keys))

        def chunk(runner):
            runner, metrics = jax.vmap(trainer.chunk)(runner)
            return place(runner), jax.tree.map(lambda m: jax.lax.with_sharding_constraint(m, rep), metrics)

        cached[1][mesh] = (jax.jit(init), jax.jit(chunk))
    return cached[1][mesh]


def _constrain(tree, shardings):
    return jax.tree.map(jax.lax.with_sharding_constraint, tree, shardings)


def compiled_apart(trainer: Trainer, mesh: jax.sharding.Mesh, abstract_runner: Any) -> Callable:
    """The chunk of ``jitted(trainer, mesh)`` as separately compiled programs: each of
    ``trainer.iteration_parts`` and ``trainer.evaluate`` (seeds vmapped), compiled at once in
    threads (XLA's compiles release the GIL), then called ``eval_every`` times from the host.

    Same values as the one-program chunk (tested), for a compile about as long as the slowest
    part's.  One device only: every value then has the one replicated placement, so the
    programs can be compiled ahead of time from shapes alone.  Unlike :func:`jitted`'s chunk,
    nothing is cached: each call compiles again.  :func:`run` calls the two stages,
    :func:`lowered_apart` and :func:`compile_lowered`, itself.
    """
    return compile_lowered(trainer, lowered_apart(trainer, mesh, abstract_runner))


def lowered_apart(trainer: Trainer, mesh: jax.sharding.Mesh, abstract_runner: Any) -> list:
    """The first stage of :func:`compiled_apart`: the parts and the evaluation traced and lowered
    (each part's input is the previous one's output), not compiled; the evaluation last."""
    if parallel.num_shards(mesh) != 1:
        raise ValueError(f"compile_apart needs a one-device mesh, got {parallel.num_shards(mesh)} devices "
                         f"(the parts' placements are not worked out for several)")
    if trainer.iteration_parts is None or trainer.evaluate is None:
        raise ValueError("compile_apart: this trainer has no iteration_parts / evaluate "
                         "(build it with training.chunked_trainer)")
    rep = parallel.replicated(mesh)
    placed = lambda tree: jax.tree.map(lambda s: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=rep), tree)
    lowered, x = [], abstract_runner
    with jax.set_mesh(mesh):
        for part in trainer.iteration_parts:
            lowered.append(jax.jit(jax.vmap(part)).lower(placed(x)))
            x = lowered[-1].out_info
        # the evaluation sees the runner an iteration returns (the scan invariant)
        lowered.append(jax.jit(jax.vmap(trainer.evaluate)).lower(placed(abstract_runner)))
    return lowered


def compile_lowered(trainer: Trainer, lowered: Sequence[Any]) -> Callable:
    """The second stage of :func:`compiled_apart`: the XLA compiles, the long part, all at once."""
    with ThreadPoolExecutor(len(lowered)) as pool:
        *parts, evaluate = pool.map(lambda program: program.compile(), lowered)
    return _chunk_of(trainer, parts, evaluate)


def apart_metrics(trainer: Trainer, lowered: Sequence[Any]) -> Any:
    """The shapes of the chunk's metrics (as :func:`_chunk_of` stacks them) from
    :func:`lowered_apart`'s outputs, without a second trace of the whole chunk (FetchPush PEHID
    on a 2-core CPU: 135 s from ``run`` to the first XLA compile with it, 83 s without;
    benchmarks/README.md)."""
    _, metrics = lowered[-2].out_info  # an iteration's last part returns (runner, metrics)
    axis = _batch_axes(trainer)
    stacked = lambda s: jax.ShapeDtypeStruct(s.shape[:axis] + (trainer.config.eval_every,) + s.shape[axis:], s.dtype)
    return {"train": jax.tree.map(stacked, metrics), **lowered[-1].out_info}


def _batch_axes(trainer: Trainer) -> int:
    """The runner's leading batch axes: seeds (and configs).  lax.scan stacks iterations right after them."""
    return 1 + trainer.stacked_axes


def _chunk_of(trainer: Trainer, parts: Sequence[Callable], evaluate: Callable) -> Callable:
    """The host-side chunk over separately compiled parts: ``eval_every`` iterations, then the evaluation."""
    stack_axis = _batch_axes(trainer)

    def chunk(runner):
        history = []
        for _ in range(trainer.config.eval_every):
            runner, metrics = chain(parts)(runner)
            history.append(metrics)
        train = jax.tree.map(lambda *xs: jnp.stack(xs, axis=stack_axis), *history)
        return runner, {"train": train, **evaluate(runner)}

    return chunk


def run(trainer: Trainer, keys: jax.Array, on_chunk: Optional[Callable[[int, Dict], None]] = None,
        checkpoint: Optional[Any] = None, mesh: Optional[jax.sharding.Mesh] = None,
        devices: Optional[Sequence[Any]] = None, compile_apart: bool = False):
    """Train all seeds (``keys``, one per seed) in parallel; returns (runner, stacked metrics).

    Host work happens only between jitted chunks (``on_chunk(i, metrics)`` for each new
    chunk ``i``, e.g. a progress display or the metrics log), never per environment step.
    ``checkpoint`` (a :class:`hid_jax.checkpoint.Checkpointing`) saves the runner, the chunk
    counter and the metric history every ``every`` chunks, at the end and on a stop request;
    with ``resume`` it first restores the latest checkpoint (or raises CheckpointError).
    A stop request (:func:`stop_on_signals`) ends the loop after the current chunk with
    :class:`Interrupted`.  Metrics are stacked as (seeds, chunks, ...).

    Devices: data parallel over ``mesh`` (a :func:`hid_jax.parallel.make_mesh`), or a mesh
    over ``devices``; default every device (of every process after
    :func:`hid_jax.parallel.initialize_distributed`).  Environments and buffers are split
    along the batch axis, parameters replicated; see :mod:`hid_jax.parallel`.  Sizes that do
    not divide over the devices raise ValueError before anything compiles.  With several
    processes every process makes this same call with the same ``keys`` (checked: ValueError
    otherwise); the returned buffers then span the processes (:func:`hid_jax.parallel.fetch`).
    ``compile_apart``: the chunk as separately compiled programs (:func:`compiled_apart`, one device).
    """
    if mesh is not None and devices is not None:
        raise ValueError("run: give mesh or devices, not both")
    mesh = parallel.make_mesh(devices) if mesh is None else mesh
    init, chunk = jitted(trainer, mesh)
    keys = parallel.put(keys, parallel.replicated(mesh))  # the same seed keys in every process
    abstract = jax.eval_shape(init, keys)  # traced, not compiled: capacities checked, a refused resume costs no compile
    if compile_apart:  # the parts traced once, here: their outputs give the metrics' shapes
        lowered = lowered_apart(trainer, mesh, abstract)
        abstract_metrics = apart_metrics(trainer, lowered)
    else:
        with jax.set_mesh(mesh):
            abstract_metrics = jax.eval_shape(chunk, abstract)[1]  # the batch sizes are checked here, before compiling
    shardings = parallel.runner_shardings(abstract, mesh, _batch_axes(trainer))
    # init's outputs may name a replicated leaf P(None) where the chunk's say P(): equal placements,
    # unequal jit cache keys.  One parallel.put gives every runner (fresh, restored) the chunk's.
    fresh = lambda: parallel.put(init(keys), shardings)
    manager = None
    if checkpoint is None:
        runner, start, history = fresh(), 0, []
    else:
        from hid_jax import checkpoint as ckpt_lib

        manager = ckpt_lib.open_manager(checkpoint, trainer, keys, abstract)
        if checkpoint.resume:
            try:
                runner, start, history = manager.restore(abstract, abstract_metrics, shardings=shardings,
                                                         metric_sharding=parallel.replicated(mesh))
                runner = parallel.put(runner, shardings)  # as fresh() does: the same jit cache entry
            except BaseException:
                manager.close()
                raise
        else:
            runner, start, history = fresh(), 0, []
    try:
        if compile_apart and start < trainer.num_chunks:  # after the restore: a refused resume compiles nothing
            chunk = compile_lowered(trainer, lowered)
        # stopped before this run began (agreed, so no process enters the first chunk's collectives alone)
        early = _agreed_stop(stop_requested()) if start < trainer.num_chunks else None
        if early is not None:
            raise Interrupted(early, start, manager is not None and start > 0,
                              str(checkpoint.directory) if manager is not None else None)
        for i in range(start, trainer.num_chunks):
            with jax.set_mesh(mesh):
                runner, metrics = chunk(runner)
            history.append(metrics)
            if on_chunk is not None:
                on_chunk(i, metrics)
            done = i + 1
            signum = _agreed_stop(stop_requested())
            if manager is not None and (done % checkpoint.every == 0 or done == trainer.num_chunks
                                        or signum is not None):
                manager.save(done, runner, history)
            if signum is not None and done < trainer.num_chunks:
                if manager is not None:
                    manager.wait()
                raise Interrupted(signum, done, manager is not None,
                                  str(checkpoint.directory) if manager is not None else None)
    finally:
        if manager is not None:
            manager.close()  # waits for a pending asynchronous save
    if not history:
        raise ValueError("run: the trainer has no chunks to run (num_chunks == 0)")
    stacked = jax.tree.map(lambda *xs: jnp.stack(xs, axis=1), *history)  # (seeds, chunks, ...)
    return runner, stacked
