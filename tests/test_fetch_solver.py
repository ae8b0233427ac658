"""envs.fetch.solver: the rebuilt loop is mjx.solve bit for bit; the compacted solve gives MJX's results
(bit for bit when the sub-batch is the whole batch; in sub-batches of a few envs, MJX's own results at
that batch size), runs its batched rule under vmap only (nested vmaps too), and rejects bad settings."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from mujoco import mjx

import envs
from envs.fetch import solver

FAST_FC3 = dict(substeps=10, ls_iterations=4, finger_condim=3)


def _checking_solve(m, seen, head, tail):
    """A drop-in for ``FetchEnv._solve`` that, at every solve of a vmapped step, runs on the same batch
    MJX's solve (whose result it returns, so the trajectory is MJX's), the rebuilt loop, the rebuilt loop
    in chunks of ``tail`` envs (MJX at the sub-batch's size) and the compacted loop with sub-batches of
    ``tail`` envs and of the whole batch, and appends to ``seen`` each env's |qacc - MJX's| and iteration
    counts."""

    @jax.custom_batching.custom_vmap
    def check(d):
        return mjx.solve(m, d)

    @check.def_vmap
    def check_batched(n, in_batched, d):
        d = jax.tree.map(lambda x, b: x if b else jnp.broadcast_to(x, (n,) + jnp.shape(x)), d, in_batched[0])
        mjx_out = jax.vmap(lambda x: mjx.solve(m, x))(d)

        def rebuilt(x):
            x, ctx = solver._start(m, x)
            return solver._run(m, x, ctx, m.opt.iterations)

        ref = jax.vmap(rebuilt)(d)
        chunked = jax.lax.map(jax.vmap(rebuilt), jax.tree.map(lambda x: x.reshape((n // tail, tail) + x.shape[1:]), d))
        chunked = jax.tree.map(lambda x: x.reshape((n,) + x.shape[2:]), chunked)
        compact = solver.compacted_loop(m, d, head, tail)[1]
        whole = solver.compacted_loop(m, d, head, n)[1]
        err = lambda c: jnp.abs(c.qacc - mjx_out.qacc).max(axis=1)
        jax.debug.callback(lambda *a: seen.append([np.asarray(v) for v in a]),
                           err(ref), err(whole), err(chunked), err(compact),
                           ref.solver_niter, chunked.solver_niter, compact.solver_niter)
        return mjx_out, jax.tree.map(lambda _: True, mjx_out)

    return lambda model, d: check(d)


@pytest.mark.slow
def test_compacted_solve_is_mjx_solve_on_a_batch_with_contacts():
    """At every solve of 64 FetchPush envs x 13 random actions (the blocks get hit: contacts and the
    long solves they bring): the rebuilt loop and the compacted solve with the whole batch as its
    sub-batch equal MJX's bit for bit, and so does every env the head stops.  In sub-batches of 4 the
    rest differ from MJX at 64 envs as MJX at 4 envs does (a batch of another size rounds otherwise, and
    an env whose improvement is near the tolerance then stops an iteration sooner or later): measured on
    a 2-core CPU, the same worst env, 4.42 in qacc for both (|qacc| 81, 4 vs 5 iterations); compacted
    18% of envs differ, MJX at 4 70%."""
    env = envs.make("FetchPush", **FAST_FC3)
    head, tail, batch, steps, seen = 2, 4, 64, 13, []
    env._solve = _checking_solve(env.mx, seen, head, tail)
    step = jax.jit(jax.vmap(env.step))
    state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(0), batch))
    block = env.fetch.ids["object_qpos"]
    block0 = np.asarray(state.sim.qpos)[:, block:block + 3]
    for a in np.random.default_rng(0).uniform(-1, 1, (steps, batch, 4)).astype(np.float32):
        state = step(state, jnp.asarray(a))
    jax.block_until_ready(state)
    assert len(seen) == steps * FAST_FC3["substeps"]
    rebuilt, whole, chunked, compact, niter, niter_chunked, niter_compact = (np.stack(x) for x in zip(*seen))
    assert not rebuilt.any() and not whole.any()  # exact
    assert not compact[niter <= head].any()  # the envs the head stopped: exact
    going = (niter > head).sum(axis=1)
    assert going.min() >= 1 and (going > tail).mean() > 0.5, going  # every solve has a tail, most several rounds
    assert niter.max() <= env.mx.opt.iterations
    assert compact.max() <= 2 * chunked.max(), (compact.max(), chunked.max())
    assert (compact > 0).mean() <= (chunked > 0).mean()
    assert (niter_compact != niter).mean() <= (niter_chunked != niter).mean()
    assert np.abs(np.asarray(state.sim.qpos)[:, block:block + 3] - block0).max() > 1e-3  # blocks were hit


def test_nested_vmap_compacts_the_inner_batch_exactly():
    """seeds x envs, as the trainers vmap them: the rule runs at the envs' level and, with the whole
    batch as its sub-batch, the solve equals MJX's bit for bit (FetchReach's weld, random velocities;
    head 1 leaves every env that needs more to the rounds)."""
    env = envs.make("FetchReach", solve_head=1, solve_tail=1.0)
    m = env.mx

    def before_solve(qvel):
        d = env._data0.replace(qvel=qvel)
        for stage in (mjx.fwd_position, mjx.fwd_velocity, mjx.fwd_actuation, mjx.fwd_acceleration):
            d = stage(m, d)
        return d

    def iterations(d):
        d, ctx = solver._start(m, d)
        return solver._run(m, d, ctx, m.opt.iterations).solver_niter

    def both(qvel):  # one program: a compile of FetchReach's solve costs ~30 s on a 2-core CPU
        d = before_solve(qvel)
        return mjx.solve(m, d), env._solve(m, d), iterations(d)

    out, out_c, niter = jax.jit(jax.vmap(jax.vmap(both)))(jax.random.normal(jax.random.key(1), (2, 3, m.nv)))
    assert env._solve.batched_traces == 1
    for x, y in zip(jax.tree.leaves(out), jax.tree.leaves(out_c)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert int(niter.max()) > 1  # some went through the rounds


def test_unbatched_it_is_mjx_solve():
    env = envs.make("FetchReach", solve_head=2)
    d = env._data0
    out = jax.eval_shape(lambda x: env._solve(env.mx, x), d)
    assert jax.tree.structure(out) == jax.tree.structure(d)
    assert env._solve.batched_traces == 0
    jax.eval_shape(jax.vmap(lambda x: env._solve(env.mx, x)), jax.tree.map(lambda x: jnp.stack([x, x]), d))
    assert env._solve.batched_traces == 1


@pytest.mark.parametrize("fields, word", [
    ({"solve_head": 8}, "solve_head"),        # the head must leave iterations for the tail (8)
    ({"solve_head": -1}, "solve_head"),
    ({"solve_head": 1.0}, "solve_head"),
    ({"solve_head": 3, "iterations": 3}, "solve_head"),
    ({"solve_tail": 0.0}, "solve_tail"),
    ({"solve_tail": 1.5}, "solve_tail"),
    ({"solve_tail": True}, "solve_tail"),
])
def test_bad_settings_are_clear_errors(fields, word):
    with pytest.raises(ValueError, match=word):
        envs.make("FetchReach", **fields)


def test_make_compacted_solve_checks_its_arguments():
    m = envs.make("FetchReach").mx
    with pytest.raises(ValueError, match="head"):
        solver.make_compacted_solve(m, 0, 0.1)
    with pytest.raises(ValueError, match="head"):
        solver.make_compacted_solve(m, int(m.opt.iterations), 0.1)
    with pytest.raises(ValueError, match="tail_fraction"):
        solver.make_compacted_solve(m, 2, 0.0)
