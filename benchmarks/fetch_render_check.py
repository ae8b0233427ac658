"""Render a few FetchPush / FetchSlide states offscreen and save a PNG strip (rendering smoke check).

    MUJOCO_GL=egl python -m benchmarks.fetch_render_check --out frames.png
"""

import argparse

import jax
import jax.numpy as jnp
import numpy as np

import envs


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="fetch_frames.png")
    args = p.parse_args()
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
