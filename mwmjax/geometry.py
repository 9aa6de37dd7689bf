"""Plane geometry: the angle wrap shared by the data pipeline, the simulator, ingest, planning and
the metrics, and the poses of a plan (start frame, world frame, the action between two poses).

A pose is (x, y, yaw). Importing this module loads no JAX (`wrap_angle` works on floats and numpy
arrays as well); the pose functions take and return JAX arrays and import it when called.
"""

from __future__ import annotations

import math


def wrap_angle(a):
    """Angles → [−π, π) as (a + π) mod 2π − π, for floats, numpy arrays and JAX arrays alike."""
    if isinstance(a, (list, tuple)):
        import numpy as np

        a = np.asarray(a)
    return (a + math.pi) % (2 * math.pi) - math.pi


def plan_poses(positions, deltas, spacing: float):
    """The plan's poses in the start frame, metric: positions (..., L, 2) in spacing units and
    deltas (..., L, 3) -> (..., L, 3) (x, y in metres, cumulative yaw)."""
    import jax.numpy as jnp

    return jnp.concatenate([jnp.asarray(positions) * spacing, jnp.cumsum(jnp.asarray(deltas)[..., 2:3], axis=-2)], axis=-1)


def to_world(start_pose, local_poses):
    """Start-frame poses (..., L, 3) -> world poses, start_pose (..., 3) (x, y, yaw)."""
    import jax.numpy as jnp

    start_pose, local_poses = jnp.asarray(start_pose), jnp.asarray(local_poses)
    c, s = jnp.cos(start_pose[..., 2])[..., None], jnp.sin(start_pose[..., 2])[..., None]
    x = start_pose[..., None, 0] + c * local_poses[..., 0] - s * local_poses[..., 1]
    y = start_pose[..., None, 1] + s * local_poses[..., 0] + c * local_poses[..., 1]
    yaw = start_pose[..., None, 2] + local_poses[..., 2]
    return jnp.stack([x, y, wrap_angle(yaw)], axis=-1)


def action_to(pose, target):
    """The robot action (dx, dy, dyaw) in the frame of `pose` (..., 3) that lands on `target`."""
    import jax.numpy as jnp

    pose, target = jnp.asarray(pose), jnp.asarray(target)
    d = target[..., :2] - pose[..., :2]
    c, s = jnp.cos(pose[..., 2]), jnp.sin(pose[..., 2])
    return jnp.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1],
                      wrap_angle(target[..., 2] - pose[..., 2])], axis=-1)
