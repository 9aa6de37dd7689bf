"""NWM's action maths: local-frame waypoints, [-1, 1] normalisation, deltas, and the CEM
action parameterisation of its planner.

One implementation serves the host data pipeline (numpy, float64) and the jitted planner
(jax.numpy, float32): each function picks `jax.numpy` when any array argument is a JAX array
(tracers included) and `numpy` otherwise, and never mutates in place.

Conventions (NWM `misc.py` / `datasets.py` / `planning_eval.py`):
- a pose is (x, y, yaw); an action is (dx, dy, dyaw) of a future pose in the frame of the
  current one, dx, dy divided by the dataset's metric_waypoint_spacing, dyaw wrapped to [-π, π);
- normalisation maps dx, dy (not yaw) from [action_min, action_max] to [-1, 1];
- a delta sequence keeps the first row and takes successive differences of the rest, so its
  cumulative sum is the action sequence again.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

# NWM's global `action_stats` (config/data_config.yaml), shared by every dataset.
ACTION_MIN = (-2.5, -4.0)
ACTION_MAX = (5.0, 4.0)


def _xp(*arrays):
    """jax.numpy if any argument is a JAX array or tracer, else numpy."""
    return jnp if any(isinstance(a, jax.Array) for a in arrays) else np


def _bounds(xp, action_min, action_max, dtype):
    return xp.asarray(action_min, dtype=dtype), xp.asarray(action_max, dtype=dtype)


def _float_dtype(xp, x):
    dt = xp.asarray(x).dtype
    return dt if xp.issubdtype(dt, xp.floating) else xp.float64 if xp is np else xp.float32


def angle_difference(theta1, theta2):
    """theta2 − theta1 wrapped to [-π, π) (broadcasting)."""
    xp = _xp(theta1, theta2)
    d = xp.asarray(theta2) - xp.asarray(theta1)
    return d - 2 * np.pi * xp.floor((d + np.pi) / (2 * np.pi))


def to_local_coords(positions, origin, yaw):
    """positions: (..., K, 2) world xy; origin: (..., 2); yaw: (...) → (..., K, 2) in the frame
    at `origin` facing `yaw` (NWM: (positions − origin) · R(yaw), R = [[c, −s], [s, c]])."""
    xp = _xp(positions, origin, yaw)
    positions, origin, yaw = xp.asarray(positions), xp.asarray(origin), xp.asarray(yaw)
    d = positions - origin[..., None, :]
    c, s = xp.cos(yaw)[..., None], xp.sin(yaw)[..., None]
    return xp.stack([d[..., 0] * c + d[..., 1] * s, -d[..., 0] * s + d[..., 1] * c], axis=-1)


def relative_poses(poses, ref_pose, metric_waypoint_spacing: float):
    """poses: (..., K, 3) world (x, y, yaw); ref_pose: (..., 3) → actions (..., K, 3):
    local xy / metric_waypoint_spacing and yaw difference wrapped to [-π, π)."""
    xp = _xp(poses, ref_pose)
    poses, ref_pose = xp.asarray(poses), xp.asarray(ref_pose)
    xy = to_local_coords(poses[..., :2], ref_pose[..., :2], ref_pose[..., 2]) / metric_waypoint_spacing
    dyaw = angle_difference(ref_pose[..., None, 2], poses[..., 2])
    return xp.concatenate([xy, dyaw[..., None]], axis=-1)


def normalize_data(data, action_min=ACTION_MIN, action_max=ACTION_MAX):
    """data: (..., 2) → (..., 2) mapped from [action_min, action_max] to [-1, 1]."""
    xp = _xp(data)
    data = xp.asarray(data)
    lo, hi = _bounds(xp, action_min, action_max, _float_dtype(xp, data))
    return (data - lo) / (hi - lo) * 2 - 1


def unnormalize_data(ndata, action_min=ACTION_MIN, action_max=ACTION_MAX):
    """Inverse of `normalize_data`: (..., 2) in [-1, 1] → (..., 2)."""
    xp = _xp(ndata)
    ndata = xp.asarray(ndata)
    lo, hi = _bounds(xp, action_min, action_max, _float_dtype(xp, ndata))
    return (ndata + 1) / 2 * (hi - lo) + lo


def normalize_actions(actions, action_min=ACTION_MIN, action_max=ACTION_MAX):
    """actions: (..., 3) → (..., 3) with dx, dy normalised to [-1, 1], yaw unchanged."""
    xp = _xp(actions)
    actions = xp.asarray(actions)
    return xp.concatenate([normalize_data(actions[..., :2], action_min, action_max), actions[..., 2:]], axis=-1)


def step_actions(poses, metric_waypoint_spacing: float, action_min=ACTION_MIN, action_max=ACTION_MAX):
    """poses: (..., K+1, 3) world poses of a chain of frames → (..., K, 3): the normalised pose of
    each frame in the previous one's frame — Stage I's action meaning applied step by step (what
    MWM's post-training feeds, and the "relative" rollout convention)."""
    xp = _xp(poses)
    poses = xp.asarray(poses)
    act = relative_poses(poses[..., 1:, None, :], poses[..., :-1, :], metric_waypoint_spacing)[..., 0, :]
    return normalize_actions(act, action_min, action_max)


def get_delta(actions):
    """actions: (..., L, D) → (..., L, D): row 0 kept, row i = actions[i] − actions[i−1]
    (NWM get_delta_np, batched)."""
    xp = _xp(actions)
    actions = xp.asarray(actions)
    return xp.concatenate([actions[..., :1, :], actions[..., 1:, :] - actions[..., :-1, :]], axis=-2)


def calculate_delta_yaw(unnorm_xy):
    """unnorm_xy: (S, L, 2) per-step unnormalised moves → (S, L, 1): heading atan2(dy, dx) of
    each step minus the previous step's heading (the first from heading 0)."""
    xp = _xp(unnorm_xy)
    yaw = xp.arctan2(unnorm_xy[..., 1], unnorm_xy[..., 0])[..., None]
    return get_delta(yaw)


def cem_deltas(samples, len_traj_pred: int = 8, action_min=ACTION_MIN, action_max=ACTION_MAX):
    """NWM's CEM action parameterisation.

    samples: (S, 3) = (normalised dx, normalised dy, final-yaw fraction) → deltas (S, L, 3):
    the normalised (dx, dy) repeated for L steps, yaw of each step from the heading change of the
    unnormalised step, and sample[2]·π added to the last step's yaw.
    """
    xp = _xp(samples)
    samples = xp.asarray(samples)
    xy = xp.broadcast_to(samples[:, None, :2], (samples.shape[0], len_traj_pred, 2))
    yaw = calculate_delta_yaw(unnormalize_data(xy, action_min, action_max))[..., 0]
    last = (xp.arange(len_traj_pred) == len_traj_pred - 1).astype(samples.dtype)
    yaw = yaw + last[None, :] * (samples[:, 2:3] * math.pi)
    return xp.concatenate([xy, yaw[..., None]], axis=-1)


def get_action(deltas, action_min=ACTION_MIN, action_max=ACTION_MAX):
    """deltas: (S, L, 3) normalised per-step deltas → (positions (S, L, 2), yaw (S,)):
    cumulative unnormalised positions (NWM get_action_torch) and the summed yaw."""
    xp = _xp(deltas)
    deltas = xp.asarray(deltas)
    positions = xp.cumsum(unnormalize_data(deltas[..., :2], action_min, action_max), axis=-2)
    return positions, xp.sum(deltas[..., 2], axis=-1)
