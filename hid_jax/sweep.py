"""Configs that differ only in numeric hyperparameters, trained as one program under ``vmap``.

    configs = [DiscreteConfig(rl="dqn"), DiscreteConfig(rl="dqn", her_prob=0.8)]   # DQN, DQN+HER
    trainer = sweep.vmap_configs(lambda c: make_train(env, c), configs)
    runner, metrics = training.run(trainer, seed_keys)   # metrics (seeds, chunks, configs, ...)
    dqn, dqn_her = sweep.split(metrics, len(configs))    # each (seeds, chunks, ...), as if run alone

Why: a small method (GridWorld: batch 32 x 10 seeds) is bound by kernel launches rather than
arithmetic, so one more vmap axis costs a GPU little more than one config and saves a whole
run per extra config.  As in rejax, the hyperparameters become array leaves of the config:
every config is first built concretely (so each is validated as usual), then
``make_train`` is traced with the differing fields as tracers (``MethodFlags.checked_action_space``
skips validating a config with traced fields).

Which fields may differ: the config class's ``VMAPPABLE``, the fields its ``make_train`` uses
only in arithmetic (never to pick a code path or a shape); any other difference raises.
All configs of a seed share its key (common random numbers): equal hyperparameters give
identical runs, and differences between configs are not seed noise.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Dict, List, Sequence

import jax
import jax.numpy as jnp

from hid_jax.training import Trainer


def differing_fields(configs: Sequence[Any]) -> List[str]:
    """The fields whose values are not the same in every config, in declaration order."""
    first = configs[0]
    return [f.name for f in dataclasses.fields(first)
            if any(getattr(c, f.name) != getattr(first, f.name) for c in configs[1:])]


def check_vmappable(configs: Sequence[Any]) -> List[str]:
    """The differing fields; ValueError unless the configs share a class and differ only in its ``VMAPPABLE``."""
    if not configs:
        raise ValueError("vmap_configs needs at least one config")
    kinds = {type(c) for c in configs}
    if len(kinds) > 1:
        raise ValueError(f"vmap_configs: configs of different classes {sorted(k.__name__ for k in kinds)}")
    allowed = getattr(type(configs[0]), "VMAPPABLE", ())
    fields = differing_fields(configs)
    fixed = [f for f in fields if f not in allowed]
    if fixed:
        raise ValueError(f"vmap_configs: {type(configs[0]).__name__} fields {fixed} differ between the configs "
                         f"but choose code paths or shapes; only {list(allowed)} may differ")
    return fields


def vmap_configs(make_train: Callable[[Any], Trainer], configs: Sequence[Any]) -> Trainer:
    """One :class:`Trainer` for ``configs`` (differing only in ``VMAPPABLE`` fields), stacked on a
    new leading runner axis; its chunk metrics carry that axis first.  ``policy`` is None (a
    stacked runner is not one policy; split the runner to act with one)."""
    fields = check_vmappable(configs)
    trainers = [make_train(c) for c in configs]  # concrete: validates each config
    base = trainers[0]
    if any(t.num_chunks != base.num_chunks for t in trainers):
        raise ValueError("vmap_configs: the configs train for different numbers of chunks")
    values: Dict[str, jax.Array] = {f: jnp.asarray([getattr(c, f) for c in configs]) for f in fields}

    def traced(row: Dict[str, jax.Array]) -> Trainer:
        # make_train's own eager set-up (evaluation starts, sizes read with int()) stays eager
        # inside the trace; only what depends on the traced fields is staged.
        with jax.ensure_compile_time_eval():
            return make_train(dataclasses.replace(configs[0], **row))

    n = len(configs)

    def init(key):  # axis_size: identical configs leave no differing field to map over
        return jax.vmap(lambda row: traced(row).init(key), axis_size=n)(values)

    def chunk(runner):
        return jax.vmap(lambda row, r: traced(row).chunk(r), axis_size=n)(values, runner)

    def stacked(piece: Callable[[Trainer], Callable]) -> Callable:
        """One of the trainer's pieces (an iteration part, the evaluation), mapped over the configs."""
        return lambda x: jax.vmap(lambda row, x: piece(traced(row))(x), axis_size=n)(values, x)

    parts = None
    if base.iteration_parts is not None:
        parts = tuple(stacked(lambda t, i=i: t.iteration_parts[i]) for i in range(len(base.iteration_parts)))
    evaluate = None if base.evaluate is None else stacked(lambda t: t.evaluate)
    return Trainer(init=init, chunk=chunk, config=base.config, num_chunks=base.num_chunks, policy=None,
                   stacked_axes=1, iteration_parts=parts, evaluate=evaluate)


def split(tree: Any, num_configs: int, axis: int = 2) -> List[Any]:
    """Per-config slices of a stacked pytree: ``axis`` 2 for :func:`training.run`'s metrics
    (seeds, chunks, configs, ...), 1 for its runner (seeds, configs, ...), 0 for one chunk's
    metrics of one seed."""
    return [jax.tree.map(lambda x: x.take(i, axis=axis), tree) for i in range(num_configs)]  # numpy stays numpy
