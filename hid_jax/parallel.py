"""Data parallelism over devices: one mesh, one set of placement rules, one hook for the trainers.

    mesh = parallel.make_mesh()                         # all devices (all hosts after initialize_distributed)
    runner, metrics = training.run(trainer, keys, mesh=mesh)     # or devices=jax.devices()[:1]

Design: GSPMD through ``jax.sharding`` rather than ``shard_map``.  A 1-D mesh with the
axis ``"batch"`` spans the devices; :func:`hid_jax.training.run` places the runner
(:func:`runner_shardings`): network parameters, optimiser states, normalisers, PRNG keys
and counters replicated, the data of the replay buffers sharded along their
episode / item axis; the jitted chunk keeps those shardings in and out.  Inside the
chunk the trainers' code is unchanged apart from :func:`shard_batch`, called at three
generic places (the reset env batch in ``rollout.collect_episodes`` and the sampled
batches in ``replay``), which pins a batch axis to the mesh where propagation alone
could leave it replicated.  XLA then partitions the rollout, relabelling and TEST
over the env axis, and the losses are means over a sharded batch, so the gradient
is a local partial sum plus an all-reduce that XLA inserts.

Why not ``shard_map`` with ``pmean``: it would make per-device code explicit
(``batch / N`` rows per device, local buffers, local sampling), so the sampled data,
and hence the learning result, would depend on the device count.  With GSPMD the
program is the same on 1 or N devices -- the same random numbers (partitionable
threefry), the same uniform sampling over the whole buffer -- and only the placement
differs, so N devices reproduce 1 device up to the order of float sums.

What XLA makes of it (checked on the compiled HLO, tests/test_multidevice.py): the
rollout and TEST run on ``num_envs / N`` envs per device; sampling a batch from a
buffer sharded along the sampled axis is a masked local gather on each device plus
an all-reduce of the *batch* (never an all-gather of the buffer; the episode replay's
uniform transition draw all-gathers only the episode lengths, 4 bytes per episode), after which the
losses run on ``batch / N`` rows per device and the gradients are all-reduced; adding
to a buffer all-gathers only the new episodes / candidate pairs.  (For a buffer barely
larger than the batch XLA's cost model may all-gather that tiny buffer instead.)
The evaluation rollout on its fixed start states stays replicated.

The hooks act only while a mesh is set (``jax.set_mesh``, as ``run`` does while it
traces and runs the chunk); elsewhere -- a plain ``jax.jit`` of ``trainer.chunk``,
``trainer.init`` -- they are the identity, so one device is no separate code path.

Every sharded size must divide by the device count (``num_envs``, the sampled batch
sizes, the buffer capacities); otherwise :class:`ValueError` names both numbers,
raised while tracing, before anything compiles.

Several hosts (or several processes on one machine): start one process per host with the
same code, config and seed, and call :func:`initialize_distributed` in each before
anything touches a device::

    JAX_COORDINATOR_ADDRESS=host0:1234 JAX_NUM_PROCESSES=2 JAX_PROCESS_ID=0 python train.py  # host 0
    JAX_COORDINATOR_ADDRESS=host0:1234 JAX_NUM_PROCESSES=2 JAX_PROCESS_ID=1 python train.py  # host 1

(or ``HID_JAX_DISTRIBUTED=auto`` where JAX detects the cluster: SLURM, Open MPI).
:func:`make_mesh` then spans every device of every process and ``training.run`` is the
same call in every process (one program, SPMD): the batch axis crosses the hosts, so the
envs and buffers are split over all devices and the gradient all-reduce crosses the
network (on CPU through gloo, this JAX's default for cross-process CPU collectives).
Host values entering a run (the seed keys) go through :func:`put`, which places them on
devices of other processes too and checks that every process passed the same value.
The returned runner holds global arrays whose buffers are spread over the processes:
:func:`fetch` (a collective) turns any of it into whole numpy arrays; metrics are
replicated and readable in every process.  Checkpoints need a directory that every
process sees (:mod:`hid_jax.checkpoint`).  tests/test_multihost.py runs 2 CPU processes
x 2 devices and gets the result of 1 device in 1 process.
"""

from __future__ import annotations

import os
from typing import Any, Optional, Sequence

import jax
import numpy as np
from jax.sharding import AxisType, Mesh, NamedSharding, PartitionSpec as P

AXIS = "batch"


# ------------------------------------------------------------------ the mesh

def make_mesh(devices: Optional[Sequence[jax.Device]] = None) -> Mesh:
    """A 1-D mesh with axis ``"batch"`` over ``devices`` (default: every device of every process)."""
    devices = list(jax.devices() if devices is None else devices)
    if not devices:
        raise ValueError("make_mesh: no devices given")
    return Mesh(np.asarray(devices, dtype=object), (AXIS,), axis_types=(AxisType.Auto,))


def num_shards(mesh: Mesh) -> int:
    return int(mesh.shape[AXIS])


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


def check_divides(name: str, value: int, devices: int) -> None:
    """Raise ValueError unless ``value`` splits evenly over ``devices``."""
    if int(value) % int(devices):
        raise ValueError(f"{name}={int(value)} does not divide over {int(devices)} devices; "
                         f"pick a multiple of {int(devices)} or fewer devices")


# ------------------------------------------------------------------ the hook inside the trainers

def _active_shards() -> int:
    mesh = jax.sharding.get_abstract_mesh()
    if mesh.empty or AXIS not in mesh.axis_names:
        return 1
    return int(dict(zip(mesh.axis_names, mesh.axis_sizes))[AXIS])


def shard_batch(tree: Any, name: str, axis: int = 0) -> Any:
    """Pin ``axis`` of every leaf of ``tree`` to the mesh's batch axis (identity without a mesh).

    ``name`` is the size being split, for the error when it does not divide (e.g. ``"num_envs"``).
    Under ``vmap`` (the seed axis) the mapped axis stays replicated.
    """
    n = _active_shards()
    leaves = jax.tree_util.tree_leaves(tree)
    if n == 1 or not leaves:
        return tree
    check_divides(name, leaves[0].shape[axis], n)

    def pin(x):
        spec = P(*([None] * axis + [AXIS]))
        return jax.lax.with_sharding_constraint(x, spec)

    return jax.tree.map(pin, tree)


# ------------------------------------------------------------------ placing a runner

def runner_shardings(abstract_runner: Any, mesh: Mesh, leading_axes: int = 1) -> Any:
    """NamedShardings for a (seed-stacked) runner: buffer data sharded, everything else replicated.

    A buffer is any pytree node with a ``data`` field and a class attribute
    ``sharded_axis`` (``replay.EpisodeReplay``: 0, the episode axis; ``replay.ItemBuffer``:
    1, the item axis after the slot axis); ``leading_axes`` counts the axes in front
    (1: the seed axis of ``run``).  Capacities that do not divide raise ValueError.
    """
    n = num_shards(mesh)
    rep = replicated(mesh)
    if n == 1:  # what jit's outputs carry on one device (P(None, "batch") would compare unequal)
        return jax.tree.map(lambda _: rep, abstract_runner)

    def is_buffer(x):
        return hasattr(type(x), "sharded_axis") and hasattr(x, "data")

    def place(path, node):
        if not is_buffer(node):
            return rep
        axis = leading_axes + type(node).sharded_axis
        where = jax.tree_util.keystr(path)

        def leaf(x):
            check_divides(f"the capacity of {type(node).__name__} runner{where}", x.shape[axis], n)
            return NamedSharding(mesh, P(*([None] * axis + [AXIS])))

        return node.replace(data=jax.tree.map(leaf, node.data),
                            **{f: rep for f in _other_fields(node)})

    return jax.tree_util.tree_map_with_path(place, abstract_runner, is_leaf=is_buffer)


def put(tree: Any, shardings: Any) -> Any:
    """``jax.device_put(tree, shardings)`` that also works when the shardings span other processes' devices.

    One device, several local devices and several processes take this one path.  A leaf that
    already lives on the mesh (a ``jit`` output) is resharded in place.  Any other leaf -- numpy,
    an array on this process's devices, a PRNG key array -- is a *host value*: it must be the
    same in every process (seed keys from the same seed), and each process fills only its own
    shards from its copy (``jax.make_array_from_callback``), since a plain ``device_put`` cannot
    place data on devices of another process.  With several processes the host values are
    first compared across processes (``multihost_utils.assert_equal``, one small all-gather),
    so seeds that differ between hosts raise ValueError instead of training divergent copies.
    """
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    targets = treedef.flatten_up_to(shardings) if not isinstance(shardings, jax.sharding.Sharding) \
        else [shardings] * len(leaves)
    on_mesh = lambda x: isinstance(x, jax.Array) and not x.is_fully_addressable
    if jax.process_count() > 1:
        host = [_key_data(x) for x in leaves if not on_mesh(x)]
        if host:
            from jax.experimental import multihost_utils

            try:
                multihost_utils.assert_equal(host, "hid_jax.parallel.put")
            except AssertionError as err:
                raise ValueError("parallel.put: a host value (e.g. the seed keys) differs between processes; "
                                 "every process must pass the same value") from err

    def one(x, sharding):
        if _is_key(x) and not sharding.is_fully_addressable:  # device_put moves key arrays only locally
            return jax.random.wrap_key_data(one(jax.random.key_data(x), sharding), impl=jax.random.key_impl(x))
        if on_mesh(x) or sharding.is_fully_addressable:
            return jax.device_put(x, sharding)
        data = np.asarray(x)
        return jax.make_array_from_callback(data.shape, sharding, lambda index: data[index])

    return treedef.unflatten([one(x, s) for x, s in zip(leaves, targets)])


def fetch(tree: Any) -> Any:
    """The whole value of every leaf as numpy, in every process (PRNG keys as their raw data).

    Replicated leaves are read from a local copy; leaves sharded over several processes are
    gathered (``multihost_utils.process_allgather``, a collective: every process must call
    this together).  With one process it is ``np.asarray``.  For tests and tools, not for the
    training loop (which never fetches a buffer).
    """
    def one(x):
        x = _key_data(x)
        if isinstance(x, jax.Array) and not x.is_fully_addressable:
            if x.is_fully_replicated:
                return np.asarray(x.addressable_data(0))
            from jax.experimental import multihost_utils

            return np.asarray(multihost_utils.process_allgather(x, tiled=True))
        return np.asarray(x)

    return jax.tree.map(one, tree)


def barrier(name: str) -> None:
    """With several processes, wait until every process got here (a no-op with one)."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


def process_values(value: int) -> np.ndarray:
    """Every process's ``value`` (an int), indexed by process: a tiny all-gather, so a
    collective with several processes; ``[value]`` with one."""
    if jax.process_count() == 1:
        return np.asarray([int(value)])
    from jax.experimental import multihost_utils

    return np.asarray(multihost_utils.process_allgather(np.int32(value))).reshape(-1)


def _is_key(x) -> bool:
    return hasattr(x, "dtype") and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


def _key_data(x):
    return jax.random.key_data(x) if _is_key(x) else x


def _other_fields(node) -> Sequence[str]:
    import dataclasses

    return [f.name for f in dataclasses.fields(node) if f.name != "data"]


def describe(tree: Any) -> dict:
    """``{path: (number of distinct shards, fully replicated)}`` of a placed pytree, for tests and logs."""
    out = {}
    for path, x in jax.tree_util.tree_flatten_with_path(tree)[0]:
        s = x.sharding
        shards = len({tuple((i.start, i.stop) for i in idx) for idx in s.devices_indices_map(x.shape).values()})
        out[jax.tree_util.keystr(path)] = (shards, bool(s.is_fully_replicated))
    return out


# ------------------------------------------------------------------ several hosts

def initialize_distributed(coordinator_address: Optional[str] = None, num_processes: Optional[int] = None,
                           process_id: Optional[int] = None, **kwargs) -> bool:
    """Join a multi-host run (``jax.distributed.initialize``) when there is one; returns whether it did.

    Arguments win over the environment variables ``JAX_COORDINATOR_ADDRESS`` (host:port of
    process 0), ``JAX_NUM_PROCESSES`` and ``JAX_PROCESS_ID``.  With none of them set, and
    no cluster that JAX detects by itself (``HID_JAX_DISTRIBUTED=auto``: SLURM, Open MPI,
    TPU pods), this is a single-process no-op.  Call it first, before anything touches a
    device; :func:`make_mesh` then spans the devices of every process.
    """
    env = os.environ
    coordinator_address = coordinator_address or env.get("JAX_COORDINATOR_ADDRESS") or None
    if num_processes is None and env.get("JAX_NUM_PROCESSES"):
        num_processes = int(env["JAX_NUM_PROCESSES"])
    if process_id is None and env.get("JAX_PROCESS_ID"):
        process_id = int(env["JAX_PROCESS_ID"])
    auto = env.get("HID_JAX_DISTRIBUTED", "").lower() == "auto"
    if coordinator_address is None and num_processes is None and process_id is None and not auto:
        return False
    if num_processes == 1 and not auto:
        return False  # one process: nothing to join
    jax.distributed.initialize(coordinator_address=coordinator_address, num_processes=num_processes,
                               process_id=process_id, **kwargs)
    return True
