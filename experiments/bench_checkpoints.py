"""Benchmark `load_torch` on a synthetic ~1 GB zip-format training checkpoint (no torch needed),
and what integrity checks cost: the zip records' CRC-32 (`verify=False` skips it) and the CRC-32
of the project's own files (`save_tree` / `load_tree` on a --tree-mb file, warm cache).

The file mimics NWM's {model, ema, opt} layout: `model` and `ema` each hold 1/4 of the bytes, the
AdamW state (exp_avg, exp_avg_sq) the other half. Each measurement runs in a fresh subprocess so
its peak RSS is its own: "RSS +" is the peak resident set (VmHWM, reset through
/proc/self/clear_refs just before the load) minus the resident set before the load. "cold" evicts the file from
the page cache first (posix_fadvise DONTNEED on the clean, fsynced file), "warm" reads it from the cache. Each case
runs --repeat times; the table shows the fastest run (the machine is shared) and its peak RSS.

    python experiments/bench_checkpoints.py [--size-mb 1024] [--tree-mb 50] [--repeat 3] [--dir /tmp]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from mwmjax.checkpoints import save_torch_like  # noqa: E402

MIB = 1 << 20


def write_checkpoint(path: Path, size_mb: int) -> int:
    """A {model, ema, opt, epoch} file of about size_mb MiB of float32 -> bytes of tensor data."""
    rows, cols = 1024, 4096  # 16 MiB per tensor, like an XL/2 MLP weight
    n = max(1, size_mb // 16 // 4)  # tensors per quarter
    rng = np.random.default_rng(0)
    seed = rng.standard_normal((rows, cols), dtype=np.float32)
    model = {f"blocks.{i}.mlp.fc1.weight": seed + i for i in range(n)}
    ema = {k: v + 0.5 for k, v in model.items()}
    opt = {"state": {i: {"exp_avg": seed * (i + 2), "exp_avg_sq": seed * (i + 3)} for i in range(n)},
           "param_groups": [{"lr": 1e-4, "params": list(range(n))}]}
    save_torch_like(path, {"model": model, "ema": ema, "opt": opt, "epoch": 1})
    return 4 * n * rows * cols * 4


def evict(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
    finally:
        os.close(fd)


def _status(field: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) * 1024
    raise RuntimeError(f"no {field} in /proc/self/status (this benchmark needs Linux)")


def reset_peak_rss() -> int:
    """Reset the peak-RSS counter to the current RSS (Linux) -> current RSS in bytes.
    (ru_maxrss would not do: it keeps the parent's peak across fork + exec.)"""
    Path("/proc/self/clear_refs").write_text("5")
    return _status("VmRSS")


def peak_rss() -> int:
    return _status("VmHWM")


def child(path: str, mode: str) -> None:
    """Run one load and print {seconds, bytes, rss_before, rss_after} as JSON."""
    import zipfile

    from mwmjax.checkpoints import flatten_state_dict, load_torch, torch_storage

    if mode.endswith("-nomadvise"):
        torch_storage.Container.release = lambda self, off, n: None
    before = reset_peak_rss()
    t0 = time.perf_counter()
    if mode == "ema-noverify":
        out = load_torch(path, select="ema", verify=False)
    elif mode.startswith("ema"):
        out = load_torch(path, select="ema")
    elif mode.startswith("full"):
        out = load_torch(path)
    elif mode == "zipfile-read":  # the obvious reader: read every ema record into bytes, then copy to arrays
        zf = zipfile.ZipFile(path)
        names = [n for n in zf.namelist() if "/data/" in n]
        quarter = len(names) // 4
        out = {n: np.frombuffer(zf.read(n), np.float32).copy() for n in names[quarter : 2 * quarter]}
    else:
        raise SystemExit(f"unknown mode {mode}")
    dt = time.perf_counter() - t0
    nbytes = sum(a.nbytes for a in flatten_state_dict(out).values())
    after = peak_rss()
    print(json.dumps({"seconds": dt, "bytes": nbytes, "rss_before": before, "rss_after": after}))


def run_child(path: Path, mode: str, cold: bool) -> dict:
    if cold:
        evict(path)
    r = subprocess.run([sys.executable, __file__, "--child", str(path), mode], capture_output=True, text=True, check=True)
    return json.loads(r.stdout.strip().splitlines()[-1])


def bench_tree(folder: Path, size_mb: int, repeat: int) -> None:
    """save_tree, then load_tree with and without its CRC-32 check (warm cache, best of `repeat`)."""
    from mwmjax.checkpoints import load_tree, save_tree
    from mwmjax.checkpoints.tensors import checksum

    rng = np.random.default_rng(0)
    n = max(1, size_mb // 4)
    tree = {"blocks": [rng.standard_normal(MIB, dtype=np.float32) for _ in range(n)]}
    path = folder / "tree.safetensors"

    def best(fn):
        times = []
        for _ in range(repeat):
            t0 = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t0)
        return min(times)

    flat = {str(i): a for i, a in enumerate(tree["blocks"])}
    rows = [("save_tree (CRC-32 included)", best(lambda: save_tree(path, tree))),
            ("load_tree, verify=True", best(lambda: load_tree(path))),
            ("load_tree, verify=False", best(lambda: load_tree(path, verify=False))),
            ("checksum alone", best(lambda: checksum(flat, {})))]
    print(f"\ntree file: {path.stat().st_size / MIB:.0f} MiB of float32 in {n} tensors\n")
    print("| operation | seconds | MiB/s |")
    print("|---|---:|---:|")
    for label, sec in rows:
        print(f"| {label} | {sec:.3f} | {path.stat().st_size / MIB / sec:.0f} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size-mb", type=int, default=1024)
    ap.add_argument("--tree-mb", type=int, default=50, help="size of the save_tree/load_tree file (0: skip)")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--dir", default=None, help="where to write the temporary file (default: the system temp folder)")
    ap.add_argument("--child", nargs=2, metavar=("PATH", "MODE"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(*args.child)
        return
    with tempfile.TemporaryDirectory(dir=args.dir, prefix="mwm-bench-ckpt-") as td:
        path = Path(td) / "synthetic.pth.tar"
        t0 = time.perf_counter()
        data_bytes = write_checkpoint(path, args.size_mb)
        write_s = time.perf_counter() - t0
        size = path.stat().st_size
        cases = [("ema", "select='ema'", True), ("ema", "select='ema'", False),
                 ("ema-noverify", "select='ema', verify=False (no CRC-32)", False),
                 ("ema-nomadvise", "select='ema', no madvise (ablation)", False),
                 ("zipfile-read", "zipfile.read + copy of the ema records (baseline)", False),
                 ("full", "select=None (everything)", False)]
        print(f"file: {size / MIB:.0f} MiB zip-format torch checkpoint ({data_bytes / MIB:.0f} MiB float32), "
              f"written by save_torch_like in {write_s:.1f} s ({data_bytes / MIB / write_s:.0f} MiB/s, incl. CRC + fsync)\n")
        print("| load | cache | read MiB | seconds | MiB/s | peak RSS + (MiB) | RSS + / read | RSS + / file |")
        print("|---|---|---:|---:|---:|---:|---:|---:|")
        for mode, label, cold in cases:
            r = min((run_child(path, mode, cold) for _ in range(args.repeat)), key=lambda x: x["seconds"])
            inc = r["rss_after"] - r["rss_before"]
            print(f"| {label} | {'cold' if cold else 'warm'} | {r['bytes'] / MIB:.0f} | {r['seconds']:.2f} | "
                  f"{r['bytes'] / MIB / r['seconds']:.0f} | {inc / MIB:.0f} | {inc / r['bytes']:.2f} | {inc / size:.2f} |")
        path.unlink()
        if args.tree_mb:
            bench_tree(Path(td), args.tree_mb, args.repeat)


if __name__ == "__main__":
    main()
