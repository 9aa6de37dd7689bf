"""Aligning a camera stream with a pose stream at a fixed rate, and cutting the result into
trajectories (pure NumPy; no I/O).

Times are float64 seconds from any common origin. The sample grid is ``g_k = t_img[0] + k / rate``;
sample k takes the latest image at or before ``g_k`` (as NoMaD's ``process_bags`` takes the latest
image) and the pose *at that image's stamp*, interpolated linearly in position and along the
shorter arc in yaw, so every frame is paired with the pose it was taken from.

A sample is dropped when
* ``no_pose``: its stamp lies outside the pose stream;
* ``pose_gap``: the two poses around it are more than ``max_gap`` apart;
* ``image_gap``: it would repeat the previous sample's image (the camera skipped a grid period);
* ``reversing``: the robot's forward speed over the next period, ``(p(s + 1/rate) - p(s))`` along
  the heading at ``s``, is below ``-stop_speed`` (NoMaD/NWM drop backward motion);
* ``stationary``: the speed over the next period is below ``stop_speed`` for a run of samples
  lasting at least ``stop_duration`` (short pauses are kept).
Trajectories are the maximal runs of kept samples with no image or pose gap longer than
``max_gap`` between neighbours; runs shorter than ``min_length`` frames are dropped (``short``).
Positions are the pose topic's own (absolute odometry) coordinates.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mwmjax.geometry import wrap_angle

REASONS = ("kept", "no_pose", "pose_gap", "image_gap", "reversing", "stationary", "short")
KEPT, NO_POSE, POSE_GAP, IMAGE_GAP, REVERSING, STATIONARY, SHORT = range(len(REASONS))


@dataclass(frozen=True)
class SyncConfig:
    rate: float = 4.0  # Hz of the output trajectories
    max_gap: float = 0.5  # s; a longer silence on the camera or pose topic cuts the trajectory
    stop_speed: float = 0.05  # m/s; below it the robot counts as stopped (and as reversing below -it)
    stop_duration: float = 1.0  # s; stops at least this long are cut out
    min_length: int = 8  # frames; shorter pieces are dropped


@dataclass(frozen=True)
class Plan:
    """The sampled stream and its cut into trajectories. K = number of grid samples."""

    grid: np.ndarray  # (K,) sample times
    image_index: np.ndarray  # (K,) index into the image times given to `plan_trajectories`
    stamp: np.ndarray  # (K,) stamp of each sample's image
    position: np.ndarray  # (K, 2) pose at the stamp (NaN where there is none)
    yaw: np.ndarray  # (K,)
    reason: np.ndarray  # (K,) int index into REASONS; KEPT exactly for samples inside `pieces`
    pieces: tuple  # ((start, stop), ...) sample ranges of the trajectories, stop exclusive
    cuts: tuple  # ({"reason", "start", "end", "samples"}, ...) in time order


def quat_to_yaw(x, y, z, w):
    """Rotation about z of a quaternion (radians, counter-clockwise), as NoMaD's quat_to_yaw."""
    return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def interpolate_pose(pose_t, pose_xy, pose_yaw, t):
    """Linear pose interpolation. pose_t: (P,) increasing; pose_xy: (P, 2); pose_yaw: (P,); t: (K,).

    Returns xy (K, 2), yaw (K,) in [-π, π), inside (K,) bool (t within [pose_t[0], pose_t[-1]]),
    and j (K,) the index of the pose at or before t (clipped to [0, P-1])."""
    t = np.asarray(t, dtype=np.float64)
    P = len(pose_t)
    j = np.searchsorted(pose_t, t, side="right") - 1
    inside = (j >= 0) & (t <= pose_t[-1])
    j = np.clip(j, 0, P - 1)
    j1 = np.minimum(j + 1, P - 1)
    span = pose_t[j1] - pose_t[j]
    frac = np.where(span > 0, (t - pose_t[j]) / np.where(span > 0, span, 1.0), 0.0)
    frac = np.clip(frac, 0.0, 1.0)
    xy = pose_xy[j] + frac[:, None] * (pose_xy[j1] - pose_xy[j])
    yaw = wrap_angle(pose_yaw[j] + frac * wrap_angle(pose_yaw[j1] - pose_yaw[j]))
    return xy, yaw, inside, j


def _runs(mask):
    """(start, stop) of the runs of True in a 1-D bool array."""
    m = np.concatenate([[False], np.asarray(mask, bool), [False]])
    d = np.flatnonzero(m[1:] != m[:-1])
    return list(zip(d[::2].tolist(), d[1::2].tolist()))


def plan_trajectories(image_t, pose_t, pose_xy, pose_yaw, cfg: SyncConfig) -> Plan:
    """image_t: (M,) increasing image stamps; pose_t: (P,) strictly increasing; pose_xy: (P, 2);
    pose_yaw: (P,). → `Plan` (see the module docstring for the rules)."""
    image_t = np.asarray(image_t, np.float64)
    pose_t = np.asarray(pose_t, np.float64)
    pose_xy = np.asarray(pose_xy, np.float64).reshape(-1, 2)
    pose_yaw = np.asarray(pose_yaw, np.float64)
    if len(image_t) == 0 or len(pose_t) == 0:
        raise ValueError("need at least one image and one pose")
    period = 1.0 / cfg.rate
    K = int(np.floor((image_t[-1] - image_t[0]) * cfg.rate + 1e-9)) + 1
    grid = image_t[0] + np.arange(K) * period
    idx = np.searchsorted(image_t, grid, side="right") - 1
    stamp = image_t[idx]

    xy, yaw, inside, j = interpolate_pose(pose_t, pose_xy, pose_yaw, stamp)
    pose_dt = np.diff(pose_t)
    big_pose = np.concatenate([pose_dt > cfg.max_gap, [False]])  # interval j = (t_j, t_j+1)
    own_gap = big_pose[j] & (stamp > pose_t[j])

    # Motion over the next period, from the odometry itself (so it does not depend on sampling).
    b = np.minimum(stamp + period, pose_t[-1])
    a = np.where(b - stamp < 0.5 * period, np.maximum(b - period, pose_t[0]), stamp)
    pa, ya, _, _ = interpolate_pose(pose_t, pose_xy, pose_yaw, a)
    pb, _, _, _ = interpolate_pose(pose_t, pose_xy, pose_yaw, b)
    dt = np.where(b - a > 0, b - a, np.inf)
    d = pb - pa
    speed = np.hypot(d[:, 0], d[:, 1]) / dt
    forward = (d[:, 0] * np.cos(ya) + d[:, 1] * np.sin(ya)) / dt

    reason = np.full(K, KEPT, np.int64)
    dup = np.concatenate([[False], idx[1:] == idx[:-1]])
    reason[~inside] = NO_POSE
    reason[(reason == KEPT) & own_gap] = POSE_GAP
    reason[(reason == KEPT) & dup] = IMAGE_GAP
    reason[(reason == KEPT) & (forward < -cfg.stop_speed)] = REVERSING
    still = (reason == KEPT) & (speed < cfg.stop_speed)
    min_still = int(np.ceil(cfg.stop_duration * cfg.rate - 1e-9))
    for s0, s1 in _runs(still):
        if s1 - s0 >= min_still:
            reason[s0:s1] = STATIONARY
    xy = np.where(inside[:, None], xy, np.nan)
    yaw = np.where(inside, yaw, np.nan)

    # Breaks between neighbouring samples: a long silence on either topic between their stamps.
    img_big = np.concatenate([[0], np.cumsum(np.diff(image_t) > cfg.max_gap)])  # up to image i
    pose_big = np.concatenate([[0], np.cumsum(big_pose)])  # intervals before j
    brk_img = np.zeros(K, bool)
    brk_pose = np.zeros(K, bool)
    brk_img[1:] = img_big[idx[1:]] > img_big[idx[:-1]]
    brk_pose[1:] = pose_big[j[1:] + 1] > pose_big[j[:-1]]

    pieces, cuts = [], []
    for s0, s1 in _runs(reason == KEPT):
        start = s0
        for k in range(s0 + 1, s1 + 1):
            if k < s1 and not (brk_img[k] or brk_pose[k]):
                continue
            if k < s1:
                cuts.append({"reason": "image_gap" if brk_img[k] else "pose_gap",
                             "start": float(stamp[k - 1]), "end": float(stamp[k]), "samples": 0})
            if k - start >= cfg.min_length:
                pieces.append((start, k))
            else:
                reason[start:k] = SHORT
                cuts.append({"reason": "short", "start": float(stamp[start]),
                             "end": float(stamp[k - 1]), "samples": k - start})
            start = k
    for code in range(NO_POSE, SHORT):
        for s0, s1 in _runs(reason == code):
            cuts.append({"reason": REASONS[code], "start": float(stamp[s0]),
                         "end": float(stamp[s1 - 1]), "samples": s1 - s0})
    cuts.sort(key=lambda c: (c["start"], c["end"]))
    return Plan(grid=grid, image_index=idx, stamp=stamp, position=xy, yaw=yaw, reason=reason,
                pieces=tuple(pieces), cuts=tuple(cuts))
