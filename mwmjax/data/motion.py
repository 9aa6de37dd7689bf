"""How a dataset's robot moves: speed and yaw rate over fixed windows of its trajectories.

A world model's hardest cases are the frames its context never showed, and how much of the
scene is new after one second depends on how fast the robot drives and turns. These statistics
put a dataset (or the built-in world's operator) beside another one in those terms.

    window_rates(poses, fps, window_s) -> (speed (n,), yaw_rate (n,))   per window, m/s and rad/s
    motion_stats(trajectories, fps, window_s) -> dict                    medians, tails, fractions

Poses are (N, 3) arrays of (x, y, yaw) in metres and radians at `fps` frames per second (NWM's
traj_data.pkl at its stored rate). A window spans round(window_s · fps) frames and starts at
every frame; speed is the straight-line displacement over the window divided by its duration
(so a robot that turns in place has speed 0), yaw rate the wrapped yaw change divided by it
(so a turn of more than π within one window is under-counted: pick a window short enough).
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from mwmjax.errors import MWMError
from mwmjax.geometry import wrap_angle

QUANTILES = (0.5, 0.9, 0.99)
STATIONARY_SPEED = 0.05  # m/s below which a window counts as standing still
FAST_TURN = 0.5  # rad/s above which a window counts as a fast turn (about 29°/s)


def window_frames(fps: float, window_s: float) -> int:
    """Frames between a window's first and last pose."""
    if not fps > 0 or not window_s > 0:
        raise MWMError(f"motion statistics need fps > 0 and a window > 0 s, got fps={fps}, window={window_s}")
    n = int(round(window_s * fps))
    if n < 1:
        raise MWMError(f"a {window_s} s window at {fps} fps spans no frame: use a window of at least {1 / fps:g} s")
    return n


def window_rates(poses: np.ndarray, fps: float, window_s: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """poses (N, 3) -> (speed, |yaw rate|), each (max(N − w, 0),) for the w-frame windows starting at every frame."""
    poses = np.asarray(poses, np.float64)
    if poses.ndim != 2 or poses.shape[1] != 3:
        raise MWMError(f"poses must be (N, 3) (x, y, yaw), got shape {poses.shape}")
    w = window_frames(fps, window_s)
    dt = w / fps
    if len(poses) <= w:
        return np.zeros(0), np.zeros(0)
    d = poses[w:] - poses[:-w]
    return np.hypot(d[:, 0], d[:, 1]) / dt, np.abs(wrap_angle(d[:, 2])) / dt


def _summary(values: np.ndarray, unit: str) -> dict:
    out = {f"p{round(q * 100)}": float(np.quantile(values, q)) for q in QUANTILES}
    return {"unit": unit, "mean": float(values.mean()), "median": out.pop("p50"), **out}


def motion_stats(trajectories: Iterable[np.ndarray], fps: float, window_s: float = 1.0) -> dict:
    """Speed and yaw-rate statistics over every window of every trajectory (poses (N, 3) each).

    -> {"windows": n, "trajectories": m, "window_s", "fps", "speed": {unit, mean, median, p90, p99},
        "yaw_rate": {...}, "stationary_fraction", "fast_turn_fraction"} (thresholds: STATIONARY_SPEED, FAST_TURN).
    """
    speeds, turns, m = [], [], 0
    for poses in trajectories:
        v, w = window_rates(poses, fps, window_s)
        speeds.append(v)
        turns.append(w)
        m += 1
    v, w = (np.concatenate(a) if a else np.zeros(0) for a in (speeds, turns))
    if v.size == 0:
        raise MWMError(f"no trajectory is longer than a {window_s} s window at {fps} fps: nothing to measure")
    return {"windows": int(v.size), "trajectories": m, "window_s": float(window_s), "fps": float(fps),
            "speed": _summary(v, "m/s"), "yaw_rate": _summary(w, "rad/s"),
            "stationary_fraction": float(np.mean(v < STATIONARY_SPEED)),
            "fast_turn_fraction": float(np.mean(w > FAST_TURN))}
