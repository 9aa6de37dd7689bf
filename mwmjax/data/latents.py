"""Pre-encoded datasets: every frame passed once through the tokenizer, so training reads
latents instead of encoding images at every step (with a VAE, encoding costs about as much as
the CDiT step it feeds).

`LatentDataset` is a TrajectoryDataset whose `frames` are latents (k, h, w, c) — the posterior
means, already shifted and scaled as the tokenizer's `encode` returns them — so the sample
builders work on it unchanged; `latent_batch` renames a builder's image fields to the
`*_latents` fields the training steps accept. `encode_dataset` builds one, `save_latents` /
`load_latents` keep it in one .npz (written atomically) tagged with the tokenizer it came from,
and `cached_latents` reuses a file only when that tag matches.
"""

from __future__ import annotations

import io
import json
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from mwmjax.data.nwm_format import InMemoryTrajectories
from mwmjax.errors import MWMError
from mwmjax.files import write_bytes

FORMAT = "mwmjax-latents-v1"
RENAME = {"obs": "obs_latents", "goals": "goal_latents", "targets": "target_latents"}


class LatentDataset(InMemoryTrajectories):
    """latents_list[i]: (N_i, h, w, c) float32; poses_list[i]: (N_i, 3)."""

    def __init__(self, latents_list: Sequence[np.ndarray], poses_list: Sequence[np.ndarray],
                 names: Sequence[str] | None = None):
        if len(latents_list) != len(poses_list) or not latents_list:
            raise MWMError(f"LatentDataset: {len(latents_list)} latent arrays for {len(poses_list)} pose arrays")
        self._latents = [np.asarray(z, np.float32) for z in latents_list]
        self._poses = [np.asarray(p, np.float64) for p in poses_list]
        for i, (z, p) in enumerate(zip(self._latents, self._poses)):
            if z.ndim != 4 or len(z) != len(p) or p.shape[1:] != (3,):
                raise MWMError(f"LatentDataset trajectory {i}: latents {z.shape} and poses {p.shape} do not match")
        self._names = list(names) if names is not None else [f"latent trajectory {i}" for i in range(len(self._latents))]
        self.num_trajectories = len(self._latents)
        self.latent_shape = self._latents[0].shape[1:]

    def frames(self, i: int, idxs: Sequence[int]) -> np.ndarray:
        return self._latents[i][np.asarray(idxs, dtype=np.int64)]


def latent_batch(batch: dict) -> dict:
    """A builder's batch over a LatentDataset with its frame fields named as latents."""
    return {RENAME.get(k, k): v for k, v in batch.items()}


def encode_dataset(ds, encode: Callable[[np.ndarray], np.ndarray], batch_size: int = 64, log=None) -> LatentDataset:
    """Every frame of every trajectory of ds through encode ((n, H, W, 3) -> (n, h, w, c)); the
    last chunk of a trajectory is padded to batch_size so encode compiles once."""
    from mwmjax.data.nwm_format import traj_name

    latents, poses, names = [], [], []
    for i in range(ds.num_trajectories):
        n = ds.traj_len(i)
        out = []
        for a in range(0, n, batch_size):
            idx = np.arange(a, min(a + batch_size, n))
            x = ds.frames(i, idx)
            pad = batch_size - len(idx)
            if pad:
                x = np.concatenate([x, np.repeat(x[-1:], pad, 0)])
            out.append(np.asarray(encode(x))[: len(idx)])
        latents.append(np.concatenate(out))
        poses.append(ds.poses(i))
        names.append(traj_name(ds, i))
        if log is not None:
            log(f"encoded {traj_name(ds, i)} ({i + 1}/{ds.num_trajectories})")
    return LatentDataset(latents, poses, names)


def save_latents(path, lds: LatentDataset, tag: dict) -> Path:
    """One .npz: latents and poses per trajectory, names, and `tag` (what made them), atomically."""
    arrays = {"meta": np.frombuffer(json.dumps({"format": FORMAT, "tag": tag, "names": lds._names}).encode(), np.uint8)}
    for i in range(lds.num_trajectories):
        arrays[f"latents_{i}"], arrays[f"poses_{i}"] = lds._latents[i], lds._poses[i]
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return write_bytes(path, buf.getvalue())


def load_latents(path) -> tuple[LatentDataset, dict]:
    """-> (LatentDataset, tag)."""
    try:
        with np.load(path, allow_pickle=False) as f:
            meta = json.loads(bytes(f["meta"]).decode())
            if meta.get("format") != FORMAT:
                raise MWMError(f"{path} is not an mwmjax latent file")
            n = len(meta["names"])
            lat = [f[f"latents_{i}"] for i in range(n)]
            poses = [f[f"poses_{i}"] for i in range(n)]
    except (OSError, ValueError, KeyError) as e:
        raise MWMError(f"cannot read latent file {path} ({e}); delete it to re-encode") from None
    return LatentDataset(lat, poses, meta["names"]), meta["tag"]


def cached_latents(path, tag: dict, make: Callable[[], LatentDataset], log=print, save: bool = True) -> LatentDataset:
    """The LatentDataset at path if it was made with `tag`, else make() it and (if `save`) save it there."""
    path = Path(path)
    if path.exists():
        lds, saved = load_latents(path)
        if json.dumps(saved, sort_keys=True) == json.dumps(tag, sort_keys=True):
            return lds
        log(f"{path} was encoded with another tokenizer or data; re-encoding")
    lds = make()
    if save:
        save_latents(path, lds, tag)
    return lds
