"""A batched MJX constraint solve that pays for its few long solves on a compacted sub-batch.

``mjx.solve`` takes Newton steps in a ``lax.while_loop`` until the cost stops improving or
``opt.iterations`` is reached.  Under ``vmap`` that loop runs until its last env is done, so a batch
of thousands pays its slowest env's count at every substep: on FetchPush an env needs 1.3 Newton
iterations on average but a batch of 16k runs 6-8 (``benchmarks/fetch_solver_probe.py``).

``make_compacted_solve`` runs MJX's own iteration and stopping rule and changes only who runs them
where.  Under ``vmap`` (a ``jax.custom_batching.custom_vmap`` rule) the whole batch takes up to
``head`` iterations; the envs MJX's rule has not yet stopped then continue their loop, solver state
and all, in rounds of ``tail`` envs gathered into a sub-batch.  Each env's iterations are the ones
``mjx.solve`` would take (the loop's state, ``Context``, is carried over, not restarted), so the
results equal MJX's to float rounding.  Unbatched it is ``mjx.solve`` itself.

The loop is rebuilt from ``mujoco.mjx._src.solver``'s pieces (private, so mujoco is pinned in
pyproject.toml and tests/test_fetch_solver.py checks the rebuilt solve against ``mjx.solve``):
``mjx.solve`` keeps its loop state inside one ``while_loop``, with no way to stop and resume it.
"""

from __future__ import annotations

import math
from typing import Callable

import jax
import jax.numpy as jnp
import mujoco
from mujoco import mjx
from mujoco.mjx._src import solver as _mjx
from mujoco.mjx._src.types import DisableBit, SolverType


def _start(m: mjx.Model, d: mjx.Data) -> tuple[mjx.Data, _mjx.Context]:
    """``mjx.solve``'s set-up: the better of the warm start and the smooth acceleration, its context."""
    qacc = d.qacc_smooth
    if not m.opt.disableflags & DisableBit.WARMSTART:
        warm = _mjx.Context.create(m, d.replace(qacc=d.qacc_warmstart), grad=False)
        smooth = _mjx.Context.create(m, d.replace(qacc=d.qacc_smooth), grad=False)
        qacc = jnp.where(warm.cost < smooth.cost, d.qacc_warmstart, d.qacc_smooth)
    d = d.replace(qacc=qacc)
    return d, _mjx.Context.create(m, d)


def _going(m: mjx.Model, d: mjx.Data, ctx: _mjx.Context) -> jax.Array:
    """``mjx.solve``'s loop condition: under the iteration cap and still improving."""
    improvement = _mjx._rescale(m, d, ctx.prev_cost - ctx.cost)
    gradient = _mjx._rescale(m, d, _mjx.math.norm(ctx.grad))
    done = (ctx.solver_niter >= m.opt.iterations) | (improvement < m.opt.tolerance) | (gradient < m.opt.tolerance)
    return ~done  # negated as MJX does, so that a NaN cost keeps going as it does there


def _iterate(m: mjx.Model, d: mjx.Data, ctx: _mjx.Context) -> _mjx.Context:
    """One iteration of ``mjx.solve``'s loop: line search, constraint and gradient update, direction."""
    ctx = _mjx._linesearch(m, d, ctx)
    prev_grad, prev_mgrad = ctx.grad, ctx.Mgrad
    ctx = _mjx._update_constraint(m, d, ctx)
    ctx = _mjx._update_gradient(m, d, ctx)
    if m.opt.solver == SolverType.NEWTON:
        search = -ctx.Mgrad
    else:  # conjugate gradient, Polak-Ribiere
        beta = jnp.dot(ctx.grad, ctx.Mgrad - prev_mgrad)
        beta = jnp.maximum(0, beta / jnp.maximum(mujoco.mjMINVAL, jnp.dot(prev_grad, prev_mgrad)))
        search = -ctx.Mgrad + beta * ctx.search
    return ctx.replace(search=search, solver_niter=ctx.solver_niter + 1)


def _run(m: mjx.Model, d: mjx.Data, ctx: _mjx.Context, cap) -> _mjx.Context:
    """Iterate while MJX's rule says go and fewer than ``cap`` iterations are done."""
    return jax.lax.while_loop(lambda c: _going(m, d, c) & (c.solver_niter < cap),
                              lambda c: _iterate(m, d, c), ctx)


def _finish(d: mjx.Data, ctx: _mjx.Context) -> mjx.Data:
    return d.tree_replace({"qacc": ctx.qacc, "qfrc_constraint": ctx.qfrc_constraint, "_impl.efc_force": ctx.efc_force})


def rebuilt_solve(m: mjx.Model, d: mjx.Data) -> mjx.Data:
    """``mjx.solve`` from this module's pieces (what tests compare against ``mjx.solve``)."""
    d, ctx = _start(m, d)
    return _finish(d, _iterate(m, d, ctx) if m.opt.iterations == 1 else _run(m, d, ctx, m.opt.iterations))


def compacted_loop(m: mjx.Model, d: mjx.Data, head: int, tail: int) -> tuple[mjx.Data, _mjx.Context]:
    """The compacted solve of a batch ``d`` (leading axis: envs): up to ``head`` iterations for all,
    then the envs still going ``tail`` at a time, to ``m.opt.iterations``.  Returns the batch as
    ``mjx.solve`` sets it up and every env's final loop state."""
    batch = jax.tree.leaves(d)[0].shape[0]
    tail = min(batch, tail)
    d, ctx = jax.vmap(lambda x: _start(m, x))(d)
    ctx = jax.vmap(lambda x, c: _run(m, x, c, head))(d, ctx)
    going = jax.vmap(lambda x, c: _going(m, x, c))(d, ctx)

    def one_round(carry):
        going, ctx = carry
        idx = jnp.nonzero(going, size=tail, fill_value=batch)[0]  # batch: no env (dropped below)
        take = jnp.minimum(idx, batch - 1)
        sub_d, sub_ctx = jax.tree.map(lambda x: x[take], (d, ctx))
        sub_ctx = jax.vmap(lambda x, c: _run(m, x, c, m.opt.iterations))(sub_d, sub_ctx)
        ctx = jax.tree.map(lambda f, v: f.at[idx].set(v, mode="drop"), ctx, sub_ctx)
        return going.at[idx].set(False, mode="drop"), ctx

    _, ctx = jax.lax.while_loop(lambda c: jnp.any(c[0]), one_round, (going, ctx))
    return d, ctx


def make_compacted_solve(m: mjx.Model, head: int, tail_fraction: float) -> Callable[[mjx.Model, mjx.Data], mjx.Data]:
    """A drop-in for ``mjx.solve(m, d)`` (``FetchEnv._solve``) that under ``vmap`` runs up to ``head``
    iterations for every env and the rest (to ``m.opt.iterations``) for the envs still going,
    ``ceil(tail_fraction x batch)`` at a time.  ``1 <= head < m.opt.iterations``."""
    total = int(m.opt.iterations)
    if not (type(head) is int and 1 <= head < total):
        raise ValueError(f"make_compacted_solve: head must be an int in [1, {total - 1}] "
                         f"(opt.iterations = {total}), got {head!r}")
    if not (isinstance(tail_fraction, (int, float)) and 0.0 < tail_fraction <= 1.0):
        raise ValueError(f"make_compacted_solve: tail_fraction must be in (0, 1], got {tail_fraction!r}")

    @jax.custom_batching.custom_vmap
    def solve(d: mjx.Data) -> mjx.Data:
        return mjx.solve(m, d)

    @solve.def_vmap
    def solve_batched(axis_size, in_batched, d):
        drop_in.batched_traces += 1
        d = jax.tree.map(lambda x, b: x if b else jnp.broadcast_to(x, (axis_size,) + jnp.shape(x)), d, in_batched[0])
        out = _finish(*compacted_loop(m, d, head, math.ceil(tail_fraction * axis_size)))
        return out, jax.tree.map(lambda _: True, out)

    def drop_in(model: mjx.Model, d: mjx.Data) -> mjx.Data:
        del model  # the m this solve was built for (FetchEnv passes its own)
        return solve(d)

    drop_in.batched_traces = 0  # how often the compacted rule was traced (tests check it ran)
    return drop_in
