"""Data-pipeline throughput: Stage I samples/s (ctx 4 + 4 goals, 224×224) from a synthetic
NWM-format folder of 640×480 JPEGs, for several thread counts, plus the in-memory dataset and
the resize filter's distance to a PIL-style antialiased bilinear filter (what NWM's torchvision
Resize applies to PIL images). Prints Markdown tables.

    python experiments/bench_data.py [--trajs 4] [--frames 120] [--batches 12] [--workers 1,2,4]
"""

from __future__ import annotations

import argparse
import os
import pickle
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from mwmjax.data import ArrayDataset, BatchIterator, NWMFolderDataset, Stage1Samples
from mwmjax.data import transforms as T
from mwmjax.dataset_spec import load_dataset_spec


def synthetic_frame(rng, h=480, w=640) -> np.ndarray:
    """A camera-like image: smooth colour structure plus fine texture (JPEG cost of real frames)."""
    low = rng.integers(0, 256, (h // 16, w // 16, 3), dtype=np.uint8)
    img = cv2.resize(low, (w, h), interpolation=cv2.INTER_CUBIC).astype(np.int16)
    img += rng.integers(-12, 13, (h, w, 3), dtype=np.int16)
    return np.clip(img, 0, 255).astype(np.uint8)


def write_folder(root: Path, trajs: int, frames: int, seed=0) -> None:
    rng = np.random.default_rng(seed)
    names = []
    for i in range(trajs):
        d = root / f"traj_{i}"
        d.mkdir(parents=True)
        for t in range(frames):
            ok, buf = cv2.imencode(".jpg", synthetic_frame(rng), [cv2.IMWRITE_JPEG_QUALITY, 90])
            (d / f"{t}.jpg").write_bytes(buf.tobytes())
        yaw = np.cumsum(rng.normal(0, 0.1, frames))
        xy = np.cumsum(np.stack([np.cos(yaw), np.sin(yaw)], 1) * 0.3, 0)
        with open(d / "traj_data.pkl", "wb") as f:
            pickle.dump({"position": xy, "yaw": yaw}, f)
        names.append(d.name)
    (root / "train").mkdir()
    (root / "train" / "traj_names.txt").write_text("\n".join(names) + "\n")


def best_s(f, n=10, repeats=5) -> float:
    """Best-of-`repeats` mean seconds of f() (robust to other load on a shared machine)."""
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(n):
            f()
        best = min(best, (time.perf_counter() - t0) / n)
    return best


def samples_per_s(ds, builder, batch, batches, workers) -> float:
    with BatchIterator(ds, builder, batch, seed=0, num_workers=workers, prefetch=max(2, workers)) as it:
        next(it)  # warm-up: thread start, first decodes
        t0 = time.perf_counter()
        for _ in range(batches):
            next(it)
        return batches * batch / (time.perf_counter() - t0)


def pil_bilinear(img: np.ndarray, out_h: int, out_w: int) -> np.ndarray:
    """PIL's antialiased bilinear resize (triangle filter whose support grows with the scale),
    separable, in float: a reference for the filter torchvision applies to PIL images."""

    def weights(n_in, n_out):
        scale = n_in / n_out
        fs = max(scale, 1.0)
        w = np.zeros((n_out, n_in))
        for i in range(n_out):
            c = (i + 0.5) * scale
            lo, hi = max(int(c - fs + 0.5), 0), min(int(c + fs + 0.5), n_in)
            j = np.arange(lo, hi)
            k = np.clip(1 - np.abs((j - c + 0.5) / fs), 0, None)
            w[i, lo:hi] = k / k.sum()
        return w

    wy, wx = weights(img.shape[0], out_h), weights(img.shape[1], out_w)
    out = np.einsum("ij,jkc->ikc", wy, img.astype(np.float64))
    out = np.einsum("lk,ikc->ilc", wx, out)
    return np.clip(np.rint(out), 0, 255)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--trajs", type=int, default=4)
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--batches", type=int, default=12)
    ap.add_argument("--workers", default="1,2,4")
    args = ap.parse_args()
    spec = load_dataset_spec("scand")
    builder = Stage1Samples(spec, context_size=4, goals_per_obs=4)

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        write_folder(root, args.trajs, args.frames)
        ds = NWMFolderDataset(root, "train", spec, image_size=224)
        data = np.fromfile(str(ds.frame_path(0, 5)), np.uint8)
        bgr = T.decode_bgr(data)
        t_dec = best_s(lambda: T.decode_bgr(data))
        t_tr = best_s(lambda: T.preprocess_bgr(bgr, 224))
        t_half = best_s(lambda: T.preprocess_bgr(T.decode_bgr(data, 2), 224))

        print(f"cpu cores visible: {os.cpu_count()}; JPEG {data.size / 1024:.0f} KiB, 640x480; "
              f"one frame, one thread: decode {t_dec * 1e3:.2f} ms, crop+resize+[-1,1] {t_tr * 1e3:.2f} ms; "
              f"reduced_decode: both {t_half * 1e3:.2f} ms\n")
        print("| source | threads | batch | frames/sample | samples/s | frames/s |")
        print("|---|---|---|---|---|---|")
        for w in [int(x) for x in args.workers.split(",")]:
            sps = samples_per_s(ds, builder, args.batch, args.batches, w)
            print(f"| NWM folder (JPEG 640x480 → 224) | {w} | {args.batch} | 8 | {sps:.1f} | {8 * sps:.0f} |")
        fast = NWMFolderDataset(root, "train", spec, image_size=224, reduced_decode=True)
        for w in (1, 2):
            sps = samples_per_s(fast, builder, args.batch, args.batches, w)
            print(f"| NWM folder, reduced_decode=True | {w} | {args.batch} | 8 | {sps:.1f} | {8 * sps:.0f} |")
        arr = ArrayDataset(
            [ds.frames(i, range(ds.traj_len(i))) for i in range(ds.num_trajectories)],
            [ds.poses(i) for i in range(ds.num_trajectories)],
        )
        for w in (0, 2):
            sps = samples_per_s(arr, builder, args.batch, args.batches * 4, w)
            print(f"| ArrayDataset (pre-decoded 224) | {w} | {args.batch} | 8 | {sps:.1f} | {8 * sps:.0f} |")

        img = cv2.cvtColor(T.decode_bgr(data), cv2.COLOR_BGR2RGB)
        ref = pil_bilinear(img, 224, 224)
        print("\n| filter (640x480 → 224x224) | mean abs diff to PIL-style bilinear (0-255 levels) | max |")
        print("|---|---|---|")
        for name, interp in (("INTER_AREA (used)", cv2.INTER_AREA), ("INTER_LINEAR", cv2.INTER_LINEAR)):
            out = cv2.resize(img, (224, 224), interpolation=interp).astype(np.float64)
            d = np.abs(out - ref)
            print(f"| {name} | {d.mean():.2f} | {d.max():.0f} |")
        half = cv2.cvtColor(T.decode_bgr(data, 2), cv2.COLOR_BGR2RGB)
        d = np.abs(cv2.resize(half, (224, 224), interpolation=cv2.INTER_AREA).astype(np.float64) - ref)
        print(f"| reduced_decode (half-size JPEG decode) + INTER_AREA | {d.mean():.2f} | {d.max():.0f} |")


if __name__ == "__main__":
    main()
