"""The NWM dataset format and the trajectory-dataset protocol (per-dataset settings:
`mwmjax.dataset_spec`).

On disk (NWM / visualnav-transformer preprocessing):

    <root>/<traj>/0.jpg, 1.jpg, ... N-1.jpg
    <root>/<traj>/traj_data.pkl        {"position": (N, 2), "yaw": (N,)}, world frame, fixed rate

and split files listing trajectory names one a line, in either layout:

    <root>/<split>/traj_names.txt                          (ours)
    data_splits/<dataset>/<split>/traj_names.txt           (NWM's, next to <root> or under
                                                            <root>, or under `splits_root`)

Every source of training data (an NWM folder, arrays from the built-in world) is a
`TrajectoryDataset`: `num_trajectories`, `traj_len(i)`, `frames(i, idxs)` → (k, H, W, 3)
float32 in [-1, 1], `poses(i)` → (N, 3) (x, y, yaw). The sample builders only see that.

Bad data is never trained on silently. At open time (cheap: one listdir and one pickle per
trajectory) a missing folder, unreadable or malformed traj_data.pkl, non-finite pose or missing
frame file is reported naming the file, then the trajectory is skipped (`on_bad="skip"`, logged
and listed in `.skipped`) or the open fails (`on_bad="error"`, MWMError). A frame that fails to
decode raises `BadFrameError` (an MWMError naming the file) from `frames`; the batch iterator
decides to skip or fail on it. traj_data.pkl is read with a restricted unpickler
(`checkpoints.load_numpy_pickle`: numpy arrays and plain containers only), so a pickle that
names any other global is refused, never run.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Protocol, runtime_checkable

import cv2
import numpy as np

from mwmjax.checkpoints.numpy_pickle import load_numpy_pickle
from mwmjax.data.transforms import load_frame, to_unit_range
from mwmjax.dataset_spec import DatasetSpec, load_dataset_spec
from mwmjax.errors import MWMError, damaged

log = logging.getLogger("mwmjax.data")

ON_BAD = ("skip", "error")
TRAJ_DATA = "traj_data.pkl"


# ---------------------------------------------------------------------------- protocol and errors
class BadFrameError(MWMError):
    """A frame file that cannot be read or decoded; `.path` names it."""

    def __init__(self, path, reason: str = "cannot be decoded (corrupt or truncated image)"):
        self.path = str(path)
        super().__init__(f"frame {self.path} {reason}; replace the file or open the data with on_bad='skip'")


@runtime_checkable
class TrajectoryDataset(Protocol):
    """What the sample builders read. Poses are (x, y, yaw) in a fixed world frame."""

    num_trajectories: int

    def traj_len(self, i: int) -> int: ...

    def frames(self, i: int, idxs: Sequence[int]) -> np.ndarray:  # (k, H, W, 3) float32 in [-1, 1]
        ...

    def poses(self, i: int) -> np.ndarray:  # (N, 3) float64
        ...


def check_on_bad(on_bad: str) -> str:
    if on_bad not in ON_BAD:
        raise MWMError(f"on_bad must be one of {ON_BAD}, got {on_bad!r}")
    return on_bad


def report_bad(on_bad: str, message: str, skipped: list | None = None) -> None:
    """Fail with `message` (on_bad="error") or log it and record it in `skipped` ("skip")."""
    if on_bad == "error":
        raise MWMError(f"{message}; fix the data or pass on_bad='skip' to skip it")
    log.warning("skipping bad data: %s", message)
    if skipped is not None:
        skipped.append(message)


def traj_name(ds, i: int) -> str:
    """A printable name of trajectory i of any TrajectoryDataset."""
    f = getattr(ds, "traj_name", None)
    return f(i) if callable(f) else f"trajectory {i}"


def _as_float_array(v, what: str) -> np.ndarray:
    a = np.asarray(v)
    if a.dtype == object:  # some NWM pickles (go_stanford) hold one small array per row
        a = np.array([np.asarray(r, dtype=np.float64).reshape(-1) for r in a], dtype=np.float64)
    try:
        return a.astype(np.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{what} is not numeric ({e})") from e


def poses_from_traj_data(traj_data) -> np.ndarray:
    """traj_data.pkl contents → (N, 3) float64 (x, y, yaw). Raises ValueError if malformed."""
    if not isinstance(traj_data, dict) or "position" not in traj_data or "yaw" not in traj_data:
        raise ValueError("needs a dict with 'position' (N, 2) and 'yaw' (N,)")
    pos = _as_float_array(traj_data["position"], "position")
    yaw = _as_float_array(traj_data["yaw"], "yaw")
    if yaw.ndim == 2 and yaw.shape[1] == 1:
        yaw = yaw[:, 0]
    if pos.ndim != 2 or pos.shape[1] < 2:
        raise ValueError(f"position has shape {pos.shape}, expected (N, 2)")
    if yaw.ndim != 1:
        raise ValueError(f"yaw has shape {yaw.shape}, expected (N,)")
    if len(pos) != len(yaw):
        raise ValueError(f"position has {len(pos)} rows but yaw has {len(yaw)}")
    if len(pos) == 0:
        raise ValueError("the trajectory is empty")
    return np.concatenate([pos[:, :2], yaw[:, None]], axis=1)


def _first_nonfinite(poses: np.ndarray) -> int | None:
    bad = np.flatnonzero(~np.isfinite(poses).all(axis=1))
    return int(bad[0]) if bad.size else None


# ---------------------------------------------------------------------------- split files
def _candidate_split_files(root: Path, split: str, names: Sequence[str], traj_names: str, splits_root) -> list[Path]:
    out = []
    if os.sep in split or "/" in split or split.endswith(".txt"):
        p = Path(split)
        out.append(p if p.suffix == ".txt" else p / traj_names)
    out.append(root / split / traj_names)
    for n in names:
        bases = [Path(splits_root)] if splits_root is not None else []
        for base in bases + [root / "data_splits", root.parent / "data_splits"]:
            out.append(base / n / split / traj_names)
    if splits_root is not None:
        out.append(Path(splits_root) / split / traj_names)
    seen, uniq = set(), []
    for p in out:
        if p not in seen:
            seen.add(p)
            uniq.append(p)
    return uniq


def find_split_file(root, split: str, spec: DatasetSpec, traj_names: str = "traj_names.txt", splits_root=None) -> Path:
    """The traj_names.txt of `split` for the dataset at `root` (see the module doc's layouts)."""
    tried = _candidate_split_files(Path(root), str(split), [spec.name, *spec.aliases], traj_names, splits_root)
    for p in tried:
        if p.is_file():
            return p
    raise MWMError(f"no split file for split {split!r} of dataset {spec.name!r}; looked for: " + ", ".join(map(str, tried)))


def read_traj_names(path) -> list[str]:
    """One trajectory name a line (UTF-8); blank lines ignored. A name is a relative path below
    the data folder: an absolute path, a `..` part or a NUL character is refused."""
    try:
        with open(path, "rb") as f:
            text = f.read().decode("utf-8")
    except OSError as e:
        raise MWMError(f"split file {path}: cannot read ({e.strerror or e})") from None
    except UnicodeDecodeError as e:
        raise damaged(path, f"a split file is UTF-8 text, byte {e.start} is not") from None
    names = [ln.strip() for ln in text.splitlines() if ln.strip()]
    for n in names:
        if "\0" in n or os.path.isabs(n) or ".." in Path(n).parts:
            raise damaged(path, f"trajectory name {n!r:.80} is not a folder below the data folder")
    return names


# ---------------------------------------------------------------------------- on-disk dataset
class NWMFolderDataset:
    """An NWM-format folder as a TrajectoryDataset; frames are decoded and transformed on each
    call (nothing cached). Thread-safe: `frames` may run in many threads at once.

    root: the data folder; split: "train"/"test"/... (looked up as in `find_split_file`), a
    path to a split folder or traj_names.txt, or None for every sub-folder holding
    traj_data.pkl; spec: a DatasetSpec or its name; image_size: model input size (int or (H, W));
    reduced_decode: opt-in faster JPEG decoding at half size (see transforms.load_frame).
    """

    def __init__(
        self,
        root,
        split: str | None = None,
        spec: DatasetSpec | str = "scand",
        image_size=224,
        *,
        on_bad: str = "error",
        traj_names: str = "traj_names.txt",
        splits_root=None,
        reduced_decode: bool = False,
    ):
        self.root = Path(root)
        self.reduced_decode = bool(reduced_decode)
        self.spec = load_dataset_spec(spec)
        self.image_size = image_size
        self.on_bad = check_on_bad(on_bad)
        self.skipped: list[str] = []
        if not self.root.is_dir():
            raise MWMError(f"dataset folder {self.root} does not exist")
        if split is None:
            self.split_file = None
            names = sorted(p.name for p in self.root.iterdir() if (p / TRAJ_DATA).is_file())
        else:
            self.split_file = find_split_file(self.root, split, self.spec, traj_names, splits_root)
            names = read_traj_names(self.split_file)
        self._names: list[str] = []
        self._poses: list[np.ndarray] = []
        for n in names:
            poses = self._open_trajectory(n)
            if poses is not None:
                self._names.append(n)
                self._poses.append(poses)
        if not self._names:
            where = self.split_file or self.root
            raise MWMError(f"no usable trajectory in {where} ({len(names)} listed, {len(self.skipped)} skipped)")
        self.num_trajectories = len(self._names)

    def _open_trajectory(self, name: str) -> np.ndarray | None:
        folder = self.root / name
        pkl = folder / TRAJ_DATA
        if not folder.is_dir():
            return report_bad(self.on_bad, f"trajectory folder {folder} does not exist", self.skipped)
        if not pkl.is_file():
            return report_bad(self.on_bad, f"{pkl} is missing", self.skipped)
        try:
            poses = poses_from_traj_data(load_numpy_pickle(pkl))
        except MWMError as e:  # damaged, or names a global other than numpy's
            return report_bad(self.on_bad, str(e), self.skipped)
        except ValueError as e:  # not {"position": (N, 2), "yaw": (N,)}
            return report_bad(self.on_bad, f"{pkl} cannot be read: {e}", self.skipped)
        row = _first_nonfinite(poses)
        if row is not None:
            return report_bad(self.on_bad, f"{pkl} has a non-finite pose at row {row} ({poses[row].tolist()})", self.skipped)
        present = set(os.listdir(folder))
        missing = [t for t in range(len(poses)) if f"{t}.jpg" not in present]
        if missing:
            return report_bad(
                self.on_bad,
                f"frame {folder / f'{missing[0]}.jpg'} is missing ({len(missing)} of {len(poses)} frames of {name} missing)",
                self.skipped,
            )
        return poses

    def traj_name(self, i: int) -> str:
        return str(self.root / self._names[i])

    def traj_len(self, i: int) -> int:
        return len(self._poses[i])

    def poses(self, i: int) -> np.ndarray:
        return self._poses[i]

    def frame_path(self, i: int, t: int) -> Path:
        return self.root / self._names[i] / f"{int(t)}.jpg"

    def frames(self, i: int, idxs: Sequence[int]) -> np.ndarray:
        """idxs: (k,) frame numbers → (k, H, W, 3) float32 RGB in [-1, 1]; each distinct frame is
        decoded once. Raises BadFrameError naming an unreadable or undecodable file."""
        idxs = [int(t) for t in np.asarray(idxs, dtype=np.int64).reshape(-1)]
        decoded: dict[int, np.ndarray] = {}
        for t in idxs:
            if t in decoded:
                continue
            path = self.frame_path(i, t)
            try:
                img = load_frame(path, self.image_size, self.reduced_decode)
            except OSError as e:
                raise BadFrameError(path, f"cannot be read ({e.strerror or e})") from e
            except cv2.error as e:  # OpenCV refuses some damaged headers by raising
                raise BadFrameError(path, f"cannot be decoded ({str(e).strip()[:120]})") from None
            if img is None:
                raise BadFrameError(path)
            decoded[t] = img
        return np.stack([decoded[t] for t in idxs])


# ---------------------------------------------------------------------------- in-memory datasets
class InMemoryTrajectories:
    """The accessors of a TrajectoryDataset held in memory: a subclass fills `_names` (str per
    trajectory) and `_poses` ((N_i, 3) per trajectory) and defines `frames`."""

    _names: list[str]
    _poses: list[np.ndarray]

    def traj_name(self, i: int) -> str:
        return self._names[i]

    def traj_len(self, i: int) -> int:
        return len(self._poses[i])

    def poses(self, i: int) -> np.ndarray:
        return self._poses[i]


class ArrayDataset(InMemoryTrajectories):
    """Pre-decoded trajectories as a TrajectoryDataset (the built-in world, tests).

    frames_list[i]: (N_i, H, W, 3) float32 in [-1, 1] (or uint8 0..255, mapped on read), already
    at the model size; poses_list[i]: (N_i, 3) (x, y, yaw). Non-finite poses, mismatched lengths
    or image sizes are reported as `on_bad` says.
    """

    def __init__(self, frames_list, poses_list, *, on_bad: str = "error", names: Sequence[str] | None = None):
        self.on_bad = check_on_bad(on_bad)
        self.skipped: list[str] = []
        if len(frames_list) != len(poses_list):
            raise MWMError(f"ArrayDataset: {len(frames_list)} frame arrays but {len(poses_list)} pose arrays")
        names = list(names) if names is not None else [f"array trajectory {i}" for i in range(len(frames_list))]
        self._frames, self._poses, self._names = [], [], []
        hw = None
        for n, fr, po in zip(names, frames_list, poses_list):
            fr, po = np.asarray(fr), np.asarray(po, dtype=np.float64)
            if fr.ndim != 4 or fr.shape[-1] != 3:
                report_bad(self.on_bad, f"{n}: frames have shape {fr.shape}, expected (N, H, W, 3)", self.skipped)
                continue
            if po.ndim != 2 or po.shape[1] != 3 or len(po) != len(fr) or len(po) == 0:
                report_bad(self.on_bad, f"{n}: poses have shape {po.shape}, expected ({len(fr)}, 3)", self.skipped)
                continue
            row = _first_nonfinite(po)
            if row is not None:
                report_bad(self.on_bad, f"{n}: non-finite pose at row {row} ({po[row].tolist()})", self.skipped)
                continue
            if hw is not None and fr.shape[1:3] != hw:
                report_bad(self.on_bad, f"{n}: frames are {fr.shape[1:3]}, the others {hw}", self.skipped)
                continue
            hw = fr.shape[1:3]
            self._frames.append(fr)
            self._poses.append(po)
            self._names.append(n)
        if not self._frames:
            raise MWMError(f"ArrayDataset: no usable trajectory ({len(self.skipped)} skipped)")
        self.num_trajectories = len(self._frames)
        self.image_size = hw

    def frames(self, i: int, idxs: Sequence[int]) -> np.ndarray:
        fr = self._frames[i][np.asarray(idxs, dtype=np.int64)]
        if fr.dtype == np.uint8:
            return to_unit_range(fr)
        return fr.astype(np.float32, copy=False)
