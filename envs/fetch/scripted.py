"""Scripted Fetch controllers (ours), written once for NumPy and JAX.

Each controller maps ``(observation, goal, t)`` to an action in [-1, 1]^4 with
branch-free array code (``xp`` is ``numpy`` or ``jax.numpy``), so the same policy
drives gymnasium-robotics (in ``scripts/record_fetch_reference.py``, which loads this
file by path: it imports nothing but the array module) and the MJX envs.  They are a
parity instrument, not strong policies: what matters is that both implementations
give the same success rates with them.

Observation layout (gymnasium-robotics): grip_pos 0:3, object_pos 3:6, rel 6:9,
fingers 9:11, object_rot 11:14, object_velp-grip_velp 14:17, object_velr 17:20,
grip_velp 20:23, gripper_vel 23:25 (Reach: grip 0:3, fingers 3:5, ...).
"""

from __future__ import annotations

GAIN = 10.0          # action per metre of position error (0.05 m per env step at |a| = 1)
SLIDE_MU_G = 0.98    # puck deceleration on the Slide table (friction 0.1 * g)
MAX_SPEED = 1.25     # gripper speed at |a| = 1 (0.05 m per 0.04 s)


def _move(xp, grip, target, gain=GAIN):
    return xp.clip((target - grip) * gain, -1.0, 1.0)


def _with_gripper(xp, a3, g):
    return xp.concatenate([a3, xp.reshape(g, (1,))], axis=-1)


def reach(xp, obs, goal, t):
    """Move the grip site straight to the goal."""
    return _with_gripper(xp, _move(xp, obs[0:3], goal), xp.asarray(0.0))


def push(xp, obs, goal, t):
    """Go behind the block (seen from the goal), lower, push it to the goal."""
    grip, obj = obs[0:3], obs[3:6]
    d = goal[:2] - obj[:2]
    dist = xp.sqrt(xp.sum(d * d)) + 1e-6
    u = d / dist
    behind = obj[:2] - u * 0.05
    z_low, z_high = obj[2], obj[2] + 0.06
    off = grip[:2] - behind
    aligned = xp.sqrt(xp.sum(off * off)) < 0.02
    near_obj = xp.sqrt(xp.sum((grip[:2] - obj[:2]) ** 2)) < 0.06
    low = grip[2] < z_high - 0.015
    # travel high to the pre-push point; lift first when low next to the block
    lift = xp.concatenate([grip[:2], xp.reshape(z_high, (1,))])
    travel = xp.concatenate([behind, xp.reshape(z_high, (1,))])
    descend = xp.concatenate([behind, xp.reshape(z_low, (1,))])
    push_to = xp.concatenate([goal[:2] - u * 0.04, xp.reshape(z_low, (1,))])
    target = xp.where(aligned, xp.where(grip[2] > z_low + 0.01, descend, push_to),
                      xp.where(low & near_obj, lift, travel))
    return _with_gripper(xp, _move(xp, grip, target), xp.asarray(0.0))


def pick_and_place(xp, obs, goal, t):
    """Open above the block, descend, close, carry the block to the goal."""
    grip, obj, fingers = obs[0:3], obs[3:6], obs[9:11]
    width = fingers[0] + fingers[1]
    rel = obj - grip
    xy_err = xp.sqrt(xp.sum(rel[:2] ** 2))
    at_obj = (xy_err < 0.01) & (xp.abs(rel[2]) < 0.01)
    holding = (xy_err < 0.02) & (xp.abs(rel[2]) < 0.02) & (width < 0.06)
    above = xp.concatenate([obj[:2], xp.reshape(obj[2] + 0.08, (1,))])
    lift = xp.concatenate([grip[:2], xp.reshape(obj[2] + 0.08, (1,))])
    low_far = (grip[2] < obj[2] + 0.05) & (xy_err > 0.02)
    approach = xp.where(low_far, lift, xp.where(xy_err > 0.01, above, obj))
    carry = grip + (goal - obj)
    target = xp.where(holding, carry, xp.where(at_obj, grip, approach))
    g = xp.where(holding | at_obj, -1.0, 1.0)
    return _with_gripper(xp, _move(xp, grip, target), g)


def slide(xp, obs, goal, t, strike_at=20, strike_steps=3):
    """Line up behind the puck, then one strike of a speed chosen for the goal distance."""
    grip, obj = obs[0:3], obs[3:6]
    d = goal[:2] - obj[:2]
    dist = xp.sqrt(xp.sum(d * d)) + 1e-6
    u = d / dist
    behind = obj[:2] - u * 0.06
    z_low, z_high = obj[2], obj[2] + 0.06
    off = grip[:2] - behind
    aligned = xp.sqrt(xp.sum(off * off)) < 0.01
    near = xp.sqrt(xp.sum((grip[:2] - obj[:2]) ** 2)) < 0.07
    low = grip[2] < z_high - 0.015
    lift = xp.concatenate([grip[:2], xp.reshape(z_high, (1,))])
    travel = xp.concatenate([behind, xp.reshape(z_high, (1,))])
    descend = xp.concatenate([behind, xp.reshape(z_low, (1,))])
    target = xp.where(aligned, descend, xp.where(low & near, lift, travel))
    line_up = _move(xp, grip, target)
    speed = xp.clip(xp.sqrt(2.0 * SLIDE_MU_G * dist) / MAX_SPEED, 0.0, 1.0)
    strike = xp.concatenate([u * speed, xp.zeros((1,))])
    phase = xp.where(t < strike_at, 0, xp.where(t < strike_at + strike_steps, 1, 2))
    a3 = xp.where(phase == 0, line_up, xp.where(phase == 1, strike, xp.zeros(3)))
    return _with_gripper(xp, a3, xp.asarray(0.0))


def strike(xp, obs, goal, t, speed=0.8, strike_at=5, strike_steps=3):
    """Fixed strike along +x (the strike-distance check): hold, push ``strike_steps`` steps, stop."""
    on = (t >= strike_at) & (t < strike_at + strike_steps)
    a = xp.where(on, speed, 0.0)
    return xp.stack([a, xp.asarray(0.0) * a, xp.asarray(0.0) * a, xp.asarray(0.0) * a])


CONTROLLERS = {"FetchReach": reach, "FetchPush": push, "FetchSlide": slide,
               "FetchPickAndPlace": pick_and_place}
