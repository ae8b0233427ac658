"""Offscreen frames of a batch of Fetch states with ``mujoco.Renderer`` (for videos).

The edited model keeps every visual geom (collision helpers sit in hidden group 3), so
frames look like gymnasium-robotics'.  Needs an OpenGL backend (``MUJOCO_GL=egl`` on
a GPU machine, ``osmesa`` on a CPU-only one).
"""

from __future__ import annotations

from typing import Optional

import jax
import mujoco
import numpy as np

# gymnasium-robotics' DEFAULT_CAMERA_CONFIG for the Fetch tasks
CAMERA = {"distance": 2.5, "azimuth": 132.0, "elevation": -14.0, "lookat": (1.3, 0.75, 0.55)}


def render_states(env, states, height: int = 240, width: int = 320,
                  camera: Optional[mujoco.MjvCamera] = None) -> np.ndarray:
    """Frames (B, H, W, 3) uint8 for a batch of States (leading axis B; unbatched ok)."""
    sim = jax.tree.map(np.asarray, states.sim)
    qpos = np.atleast_2d(sim.qpos)
    goal = np.atleast_2d(sim.goal)
    m = env.mj_model
    d = mujoco.MjData(m)
    target = env.fetch.ids["target_site"]
    site_pos0 = m.site_pos[target].copy()
    if camera is None:
        camera = mujoco.MjvCamera()
        camera.distance, camera.azimuth, camera.elevation = CAMERA["distance"], CAMERA["azimuth"], CAMERA["elevation"]
        camera.lookat[:] = CAMERA["lookat"]
    frames = []
    try:
        with mujoco.Renderer(m, height=height, width=width) as r:
            for q, g in zip(qpos, goal):
                d.qpos[:] = q
                mujoco.mj_forward(m, d)
                # the red target sphere at the goal (gymnasium-robotics' _render_callback)
                body = m.site_bodyid[target]
                m.site_pos[target] = g - d.xpos[body]
                mujoco.mj_forward(m, d)
                r.update_scene(d, camera)
                frames.append(r.render().copy())
    finally:
        m.site_pos[target] = site_pos0
    return np.stack(frames)
