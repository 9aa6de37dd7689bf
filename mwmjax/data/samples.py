"""Sample builders: what one training or evaluation example is, for any TrajectoryDataset.

Each builder is a frozen config with two pure functions:
- `index(ds, on_bad, skipped=None)` → (M, 4) int64 rows (trajectory, current frame, lo, hi): every usable
  current frame, built once; a trajectory too short for the builder is reported as `on_bad`
  says (NWM dropped those without a word);
- `sample(ds, row, rng)` → dict of numpy arrays for one row, a function of (ds, row, rng)
  only: no global state, all randomness from the given `numpy.random.Generator`.

Frames are (H, W, 3) float32 in [-1, 1]; actions follow `mwmjax.data.actions` (normalised
dx, dy; yaw in radians). The current frame is `t`; context frames are
t − s·(ctx−1), ..., t − s, t with s the dataset's context_spacing (NWM: s = 1).

- Stage1Samples (NWM TrainingDataset): ctx frames + `goals_per_obs` goal frames at offsets drawn
  uniformly in [max(min, −t), min(max, N−1−t)] (default [−64, 64]); actions = normalised goal
  pose in the current frame; rel_t = offset / 128. NWM's index stops `len_traj_pred` (64) frames
  before the end, kept here.
- RolloutSamples (NWM EvalDataset): ctx frames + the next L frames + per-frame deltas (L, 3) of
  the normalised future poses (their cumulative sum is the normalised pose of each future frame).
- PlanningSamples (NWM TrajectoryEvalDataset): ctx frames, the goal frame `goal_offset` (8)
  ahead, ground-truth actions (8, 3) and goal pose (3,), unnormalised (spacing units).
- AccSamples (MWM Stage II): ctx frames + N (8) future targets — sorted distinct offsets drawn in
  [1, window] (window 16, MWM's code), or every `gap` frames (gap, 2·gap, …: the evaluation's
  rollout stride) — and one action per target: "relative" (MWM's code, Stage I's meaning: the
  target's normalised pose in the previous chosen frame, the first in the current frame) or
  "nwm" (NWM's rollout deltas: differences of the start-frame normalised poses); rel_t = offset
  gap / 128.
- FrameSamples (tokenizer training): one frame, optionally a random square crop of it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mwmjax.data.actions import get_delta, normalize_actions, relative_poses, step_actions
from mwmjax.data.nwm_format import check_on_bad, report_bad, traj_name
from mwmjax.dataset_spec import DatasetSpec
from mwmjax.errors import MWMError

REL_T_SCALE = 128.0  # NWM's fixed relative-time divisor
ACC_ACTIONS = ("relative", "nwm")


def context_times(t: int, context_size: int, spacing: int) -> np.ndarray:
    """(ctx,) frame numbers of the context ending at the current frame t, oldest first."""
    return t - spacing * np.arange(context_size - 1, -1, -1, dtype=np.int64)


def build_index(ds, begin: int, end_margin: int, stride: int, on_bad: str, what: str, skipped: list | None = None) -> np.ndarray:
    """(M, 4) rows (traj, t, 0, 0) for t in range(begin, N − end_margin, stride) of every
    trajectory; a trajectory giving no row is reported (and its message added to `skipped`)."""
    check_on_bad(on_bad)
    rows = []
    for i in range(ds.num_trajectories):
        n = ds.traj_len(i)
        ts = np.arange(begin, n - end_margin, stride, dtype=np.int64)
        if ts.size == 0:
            need = begin + end_margin + 1
            report_bad(on_bad, f"{traj_name(ds, i)} has {n} frames, fewer than the {need} a {what} sample needs", skipped)
            continue
        r = np.zeros((ts.size, 4), np.int64)
        r[:, 0], r[:, 1] = i, ts
        rows.append(r)
    if not rows:
        raise MWMError(f"no trajectory is long enough for {what} samples (need {begin + end_margin + 1} frames)")
    return np.concatenate(rows)


def _check_common(context_size: int, stride: int):
    if context_size < 1:
        raise MWMError(f"context_size must be >= 1, got {context_size}")
    if stride < 1:
        raise MWMError(f"traj_stride must be >= 1, got {stride}")


def _f32(x) -> np.ndarray:
    return np.asarray(x, dtype=np.float32)


def _context_index(ds, spec: DatasetSpec, context_size: int, end_margin: int, stride: int, what: str, on_bad: str,
                   skipped: list | None) -> np.ndarray:
    """`build_index` for samples whose context reaches (context_size - 1) spacings back."""
    begin = (context_size - 1) * spec.context_spacing
    return build_index(ds, begin, end_margin, stride, on_bad, what, skipped)


def _frames(ds, spec: DatasetSpec, context_size: int, i: int, t: int, times) -> tuple:
    """Trajectory i's context frames at t (ctx, H, W, 3), its frames at `times` (T, H, W, 3),
    read in one call, and its world poses (n, 3)."""
    imgs = ds.frames(i, np.concatenate([context_times(t, context_size, spec.context_spacing), times]))
    return imgs[:context_size], imgs[context_size:], ds.poses(i)


def _normalized(spec: DatasetSpec, poses_to, pose_from) -> np.ndarray:
    """Poses in the frame of `pose_from`, in spacing units, normalised to the spec's action bounds."""
    act = relative_poses(poses_to, pose_from, spec.metric_waypoint_spacing)
    return normalize_actions(act, spec.action_min, spec.action_max)


@dataclass(frozen=True)
class Stage1Samples:
    """Stage I (teacher-forced diffusion) samples, as NWM's TrainingDataset."""

    spec: DatasetSpec
    context_size: int = 4
    goals_per_obs: int = 4
    min_goal_offset: int = -64
    max_goal_offset: int = 64
    len_traj_pred: int = 64
    traj_stride: int = 1

    def __post_init__(self):
        _check_common(self.context_size, self.traj_stride)
        if self.min_goal_offset > self.max_goal_offset:
            raise MWMError(f"min_goal_offset {self.min_goal_offset} exceeds max_goal_offset {self.max_goal_offset}")
        if self.goals_per_obs < 1:
            raise MWMError(f"goals_per_obs must be >= 1, got {self.goals_per_obs}")

    def index(self, ds, on_bad: str = "error", skipped: list | None = None) -> np.ndarray:
        """(M, 4) rows (traj, t, lo, hi): [lo, hi] is the goal-offset range at t."""
        rows = _context_index(ds, self.spec, self.context_size, self.len_traj_pred, self.traj_stride, "Stage I",
                              on_bad, skipped)
        n = np.array([ds.traj_len(i) for i in range(ds.num_trajectories)], np.int64)[rows[:, 0]]
        rows[:, 2] = np.maximum(self.min_goal_offset, -rows[:, 1])
        rows[:, 3] = np.minimum(self.max_goal_offset, n - 1 - rows[:, 1])
        return rows

    def sample(self, ds, row, rng: np.random.Generator) -> dict:
        """→ obs (ctx, H, W, 3), goals (G, H, W, 3), actions (G, 3), rel_t (G,)."""
        i, t, lo, hi = (int(v) for v in row)
        offsets = rng.integers(lo, hi + 1, size=self.goals_per_obs)
        goal_t = t + offsets
        obs, goals, poses = _frames(ds, self.spec, self.context_size, i, t, goal_t)
        return {
            "obs": obs,
            "goals": goals,
            "actions": _f32(_normalized(self.spec, poses[goal_t], poses[t])),
            "rel_t": _f32(offsets / REL_T_SCALE),
        }


@dataclass(frozen=True)
class RolloutSamples:
    """Rollout / single-step evaluation samples, as NWM's EvalDataset."""

    spec: DatasetSpec
    context_size: int = 4
    num_future: int = 64
    traj_stride: int = 1

    def __post_init__(self):
        _check_common(self.context_size, self.traj_stride)
        if self.num_future < 1:
            raise MWMError(f"num_future must be >= 1, got {self.num_future}")

    def index(self, ds, on_bad: str = "error", skipped: list | None = None) -> np.ndarray:
        return _context_index(ds, self.spec, self.context_size, self.num_future, self.traj_stride, "rollout", on_bad,
                              skipped)

    def sample(self, ds, row, rng: np.random.Generator | None = None) -> dict:
        """→ obs (ctx, H, W, 3), future (L, H, W, 3), deltas (L, 3), poses (1 + L, 3) world poses of
        the current and future frames, traj (), t ()."""
        i, t = int(row[0]), int(row[1])
        fut_t = t + 1 + np.arange(self.num_future, dtype=np.int64)
        obs, future, poses = _frames(ds, self.spec, self.context_size, i, t, fut_t)
        return {
            "obs": obs,
            "future": future,
            "deltas": _f32(get_delta(_normalized(self.spec, poses[fut_t], poses[t]))),
            "poses": np.asarray(poses[np.concatenate([[t], fut_t])], np.float64),
            "traj": np.int32(i),
            "t": np.int32(t),
        }


@dataclass(frozen=True)
class PlanningSamples:
    """Planning evaluation samples, as NWM's TrajectoryEvalDataset."""

    spec: DatasetSpec
    context_size: int = 4
    goal_offset: int = 8
    len_traj_pred: int = 8
    traj_stride: int = 1

    def __post_init__(self):
        _check_common(self.context_size, self.traj_stride)
        if self.goal_offset < 1 or self.len_traj_pred < 1:
            raise MWMError("goal_offset and len_traj_pred must be >= 1")

    def index(self, ds, on_bad: str = "error", skipped: list | None = None) -> np.ndarray:
        return _context_index(ds, self.spec, self.context_size, max(self.len_traj_pred, self.goal_offset),
                              self.traj_stride, "planning", on_bad, skipped)

    def sample(self, ds, row, rng: np.random.Generator | None = None) -> dict:
        """→ obs (ctx, H, W, 3), goal (H, W, 3), actions (L, 3), goal_pose (3,), traj (), t ().
        actions are the true future poses 1..L in the current frame, unnormalised (xy in
        spacing units), comparable with `get_action` of planned deltas."""
        i, t = int(row[0]), int(row[1])
        goal_t = t + self.goal_offset
        obs, goal_img, poses = _frames(ds, self.spec, self.context_size, i, t, [goal_t])
        fut_t = t + 1 + np.arange(self.len_traj_pred, dtype=np.int64)
        act = relative_poses(poses[fut_t], poses[t], self.spec.metric_waypoint_spacing)
        goal = relative_poses(poses[goal_t][None], poses[t], self.spec.metric_waypoint_spacing)[0]
        return {
            "obs": obs,
            "goal": goal_img[0],
            "actions": _f32(act),
            "goal_pose": _f32(goal),
            "traj": np.int32(i),
            "t": np.int32(t),
        }


@dataclass(frozen=True)
class AccSamples:
    """Stage II (ACC post-training) samples: N future frames in a window, with per-step actions."""

    spec: DatasetSpec
    context_size: int = 4
    num_future: int = 8
    window: int = 16
    gap: int | None = None  # None: random sorted offsets in [1, window]; g: offsets g, 2g, …, N·g
    actions: str = "relative"  # "relative" (Stage I's meaning, MWM's code) | "nwm" (NWM's rollout deltas)
    traj_stride: int = 1

    def __post_init__(self):
        _check_common(self.context_size, self.traj_stride)
        if self.actions not in ACC_ACTIONS:
            raise MWMError(f"ACC actions must be one of {ACC_ACTIONS}, got {self.actions!r}")
        if self.gap is not None and (self.gap < 1 or self.gap * self.num_future > self.window):
            raise MWMError(f"gap {self.gap} × num_future {self.num_future} must be within window {self.window} "
                           "(raise data.window or lower data.gap)")
        if not 1 <= self.num_future <= self.window:
            raise MWMError(f"num_future ({self.num_future}) must be in [1, window={self.window}]")

    def index(self, ds, on_bad: str = "error", skipped: list | None = None) -> np.ndarray:
        return _context_index(ds, self.spec, self.context_size, self.window, self.traj_stride, "ACC", on_bad, skipped)

    def offsets(self, rng: np.random.Generator) -> np.ndarray:
        """(N,) sorted future offsets of one sample."""
        if self.gap is not None:
            return self.gap * np.arange(1, self.num_future + 1)
        return np.sort(rng.choice(self.window, size=self.num_future, replace=False)) + 1

    def sample(self, ds, row, rng: np.random.Generator) -> dict:
        """→ obs (ctx, H, W, 3), targets (N, H, W, 3), deltas (N, 3), rel_t (N,)."""
        i, t = int(row[0]), int(row[1])
        offsets = self.offsets(rng)
        tgt_t = t + offsets
        obs, targets, poses = _frames(ds, self.spec, self.context_size, i, t, tgt_t)
        if self.actions == "relative":
            sp, lo, hi = self.spec.metric_waypoint_spacing, self.spec.action_min, self.spec.action_max
            deltas = step_actions(poses[np.concatenate([[t], tgt_t])], sp, lo, hi)
        else:
            deltas = get_delta(_normalized(self.spec, poses[tgt_t], poses[t]))
        gaps = np.diff(offsets, prepend=0)
        return {
            "obs": obs,
            "targets": targets,
            "deltas": _f32(deltas),
            "rel_t": _f32(gaps / REL_T_SCALE),
        }


@dataclass(frozen=True)
class FrameSamples:
    """Single frames for training a tokenizer (`mwm train vae`): every frame of every trajectory,
    optionally cut to a random `crop`×`crop` square (a cheap early phase at a smaller size)."""

    crop: int | None = None

    def __post_init__(self):
        if self.crop is not None and self.crop < 1:
            raise MWMError(f"crop must be None or >= 1, got {self.crop}")

    def index(self, ds, on_bad: str = "error", skipped: list | None = None) -> np.ndarray:
        return build_index(ds, 0, 0, 1, on_bad, "frame", skipped)

    def sample(self, ds, row, rng: np.random.Generator) -> dict:
        """→ images (H, W, 3), or (crop, crop, 3)."""
        img = ds.frames(int(row[0]), np.array([int(row[1])]))[0]
        if self.crop is not None:
            h, w = img.shape[:2]
            if self.crop > min(h, w):
                raise MWMError(f"crop {self.crop} is larger than the {h}x{w} frames; lower vae.crop")
            y, x = rng.integers(0, h - self.crop + 1), rng.integers(0, w - self.crop + 1)
            img = img[y:y + self.crop, x:x + self.crop]
        return {"images": _f32(img)}
