"""Render a few FetchPush / FetchSlide states offscreen and save a PNG strip (rendering smoke check).

    MUJOCO_GL=egl python -m benchmarks.fetch_render_check --out frames.png
"""

import argparse
import sys

import jax
import jax.numpy as jnp
import numpy as np

import envs
from experiments.render import gl_problem


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="fetch_frames.png")
    args = p.parse_args()
    problem = gl_problem()  # why an offscreen renderer cannot start here (e.g. no libEGL), before any env is built
    if problem:
        sys.exit(f"fetch_render_check: {problem}")
    rows = []
    for task in ["FetchPush", "FetchSlide"]:
        env = envs.make(task)
        states = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(0), 3))
        rows.append(np.concatenate(list(env.render(states, height=160, width=200)), axis=1))
    import imageio.v2 as imageio

    imageio.imwrite(args.out, np.concatenate(rows, axis=0))
    print("wrote", args.out, rows[0].shape)


if __name__ == "__main__":
    main()
