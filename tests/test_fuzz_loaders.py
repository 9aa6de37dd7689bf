"""Damaged and foreign files: every reader answers MWMError or a correct load, and quickly.

Each reader gets its fixture, mutated by seeded choices at offsets taken from the file's own
structure (a zip's local headers, records and central directory; a legacy torch file's pickles
and storages; a safetensors file's length, JSON header and tensors; a JPEG's headers and scan):
truncations at the start, middle and end of every region, bit flips and zeroed blocks inside
each, and garbled or wrongly typed JSON for the config files. A case passes when the reader
raises MWMError or returns a correct load:

- formats with a checksum (torch zip records' CRC-32, the project's safetensors files) must load
  bit-identical to the intact file or refuse;
- formats without one (legacy torch, peft's and diffusers' own files, pickles, JPEGs) must load
  with the intact file's structure (keys, shapes, dtypes) or refuse: a flipped weight or pixel
  cannot be told from a real one.

Any other exception, or a case that takes more than CASE_SECONDS of CPU time (CPU, not wall
time: the machine may be shared), fails. The default run makes several hundred mutations;
`-m slow` runs thousands.
"""

from __future__ import annotations

import dataclasses
import functools
import io
import json
import pickle
import pickletools
import random
import shutil
import struct
import time
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import ml_dtypes
import numpy as np
import pytest

from mwmjax import checkpoints, lpips
from mwmjax.checkpoints import diffusers, peft
from mwmjax.errors import MWMError
from mwmjax.model import load_model
from mwmjax.train import checkpoint as train_checkpoint

REPO = Path(__file__).resolve().parents[1]
ASSETS = REPO / "mwmjax" / "assets" / "demo"
CASE_SECONDS = 5.0

Region = tuple[str, int, int]  # (name, first byte, end)
Mutation = tuple[str, Callable[[bytes], bytes]]


# ---------------------------------------------------------------------------- regions of a file
def zip_regions(raw: bytes) -> list[Region]:
    """Local header and data of data.pkl, of the first and the largest tensor record, of every
    small record (byteorder, version), then the central directory and its end record."""
    zf = zipfile.ZipFile(io.BytesIO(raw))
    infos = sorted(zf.infolist(), key=lambda i: i.header_offset)
    out = []
    tensors = [i for i in infos if "/data/" in i.filename]
    chosen = {i.filename for i in infos if not i.filename.split("/")[-2:-1] == ["data"]}
    chosen |= {tensors[0].filename, max(tensors, key=lambda i: i.file_size).filename} if tensors else set()
    for info in infos:
        if info.filename not in chosen:
            continue
        h = info.header_offset
        name_len, extra_len = struct.unpack_from("<26xHH", raw, h)
        data = h + 30 + name_len + extra_len
        out += [(f"local header {info.filename}", h, data), (f"record {info.filename}", data, data + info.compress_size)]
    eocd = raw.rindex(b"PK\x05\x06")
    (cd_size, cd_off) = struct.unpack_from("<II", raw, eocd + 12)
    return out + [("central directory", cd_off, cd_off + cd_size), ("end record", eocd, len(raw))]


def legacy_regions(raw: bytes) -> list[Region]:
    """torch's legacy stream: five pickles (magic, protocol, system info, object, storage keys),
    then the storages (an element count and the data each)."""
    f, out, start = io.BytesIO(raw), [], 0
    for name in ("magic pickle", "protocol pickle", "system info pickle", "object pickle", "storage key pickle"):
        for _ in pickletools.genops(f):
            pass
        out.append((name, start, f.tell()))
        start = f.tell()
    return out + [("storage counts and data", start, len(raw))]


def safetensors_regions(raw: bytes) -> list[Region]:
    (n,) = struct.unpack_from("<Q", raw)
    header = json.loads(raw[8 : 8 + n])
    spans = sorted(v["data_offsets"] for k, v in header.items() if k != "__metadata__")
    picks = [spans[0], spans[len(spans) // 2], spans[-1]] if spans else []
    tensors = [(f"tensor bytes {i}", 8 + n + a, 8 + n + b) for i, (a, b) in enumerate(picks) if b > a]
    return [("header length", 0, 8), ("JSON header", 8, 8 + n)] + tensors


def jpeg_regions(raw: bytes) -> list[Region]:
    sos = raw.index(b"\xff\xda")
    return [("start and APP0", 0, 20), ("tables and frame header", 20, sos), ("scan", sos, len(raw) - 2),
            ("end marker", len(raw) - 2, len(raw))]


def pickle_regions(raw: bytes) -> list[Region]:
    third = len(raw) // 3
    return [("pickle start", 0, third), ("pickle middle", third, 2 * third), ("pickle end", 2 * third, len(raw))]


def whole(raw: bytes) -> list[Region]:
    return [("file", 0, len(raw))]


# ---------------------------------------------------------------------------- mutations
def byte_mutations(raw: bytes, regions: list[Region], rng: random.Random, flips: int, zeros: int) -> list[Mutation]:
    """Truncation at the start, middle and last byte of each region, `flips` single-bit flips and
    `zeros` zeroed blocks inside each; the empty file; a foreign file (a PNG's first bytes)."""
    out: list[Mutation] = [("empty file", lambda b: b""), ("foreign file", lambda b: b"\x89PNG\r\n\x1a\n" + b[8:64])]
    for name, lo, hi in regions:
        if hi <= lo:
            continue
        for at in sorted({lo, (lo + hi) // 2, hi - 1}):
            out.append((f"{name}: cut at {at}", lambda b, at=at: b[:at]))
        for _ in range(flips):
            at, bit = rng.randrange(lo, hi), rng.randrange(8)
            out.append((f"{name}: flip bit {bit} of byte {at}", lambda b, at=at, bit=bit: _flip(b, at, bit)))
        for _ in range(zeros):
            n = min(hi - lo, rng.choice((4, 64, 4096)))
            at = rng.randrange(lo, hi - n + 1)
            out.append((f"{name}: zero {n} bytes at {at}", lambda b, at=at, n=n: b[:at] + bytes(n) + b[at + n :]))
    return out


def _flip(b: bytes, at: int, bit: int) -> bytes:
    m = bytearray(b)
    m[at] ^= 1 << bit
    return bytes(m)


def json_mutations(raw: bytes, rng: random.Random, flips: int) -> list[Mutation]:
    """Byte-level damage plus well-formed JSON of the wrong shape: another top-level type, each
    key dropped, each value replaced by one of another type, deep nesting, invalid UTF-8."""
    doc = json.loads(raw)
    out = byte_mutations(raw, whole(raw), rng, flips, 1)
    for other in ([], None, "text", 3, [doc]):
        out.append((f"JSON {json.dumps(other)[:20]} instead of an object", lambda b, o=other: json.dumps(o).encode()))
    out.append(("deeply nested JSON", lambda b: b"[" * 100_000 + b"]" * 100_000))
    out.append(("invalid UTF-8", lambda b: b[:10] + b"\xff\xfe" + b[10:]))
    for key, value in doc.items():
        out.append((f"JSON without {key!r}", lambda b, k=key: json.dumps({x: y for x, y in doc.items() if x != k}).encode()))
        for wrong in _wrong_values(value):
            out.append((f"JSON {key!r}: {json.dumps(wrong)[:24]}",
                        lambda b, k=key, w=wrong: json.dumps({**doc, k: w}).encode()))
    return out


def _wrong_values(v) -> list:
    if isinstance(v, bool):
        return ["yes", 2]
    if isinstance(v, int):
        return [str(v), -v - 1, 0, v * 7 + 1, 2**70, 1.5]
    if isinstance(v, float):
        return [str(v), -v, float("nan"), float("inf"), None]
    if isinstance(v, str):
        return [7, "", v[::-1], None]
    if isinstance(v, list):
        return [{}, "x", [None], v[:-1], v + v[-1:]]
    return [1, []]


# ---------------------------------------------------------------------------- comparing loads
def _leaves(x):
    """(tree structure, leaves as numpy) of nested containers, dataclass pytrees and NamedTuples;
    typed PRNG keys as their key data."""
    flat, treedef = jax.tree_util.tree_flatten(x)
    out = []
    for leaf in flat:
        if hasattr(leaf, "dtype") and jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key):
            leaf = jax.random.key_data(leaf)
        out.append(np.asarray(leaf) if hasattr(leaf, "shape") else leaf)
    return treedef, out


def identical(a, b) -> bool:
    (ta, la), (tb, lb) = _leaves(a), _leaves(b)
    if ta != tb:
        return False
    for x, y in zip(la, lb):
        if isinstance(x, np.ndarray) != isinstance(y, np.ndarray):
            return False
        if isinstance(x, np.ndarray):
            if x.dtype != y.dtype or x.shape != y.shape or x.tobytes() != y.tobytes():
                return False
        elif x != y:
            return False
    return True


def same_structure(a, b) -> bool:
    (ta, la), (tb, lb) = _leaves(a), _leaves(b)
    return ta == tb and all(
        (x.dtype, x.shape) == (y.dtype, y.shape) if isinstance(x, np.ndarray) else not isinstance(y, np.ndarray)
        for x, y in zip(la, lb))


# ---------------------------------------------------------------------------- readers
@dataclasses.dataclass(frozen=True)
class Target:
    """One file of a reader's input: where it lives in the prepared folder, its regions, and
    its kind ("bytes", "json" or "text", which add the mutations of that kind)."""

    file: str
    regions: Callable[[bytes], list[Region]] = whole
    kind: str = "bytes"


def mutations(target: Target, raw: bytes, rng: random.Random, flips: int, zeros: int) -> list[Mutation]:
    if target.kind == "json":
        return json_mutations(raw, rng, flips)
    out = byte_mutations(raw, target.regions(raw), rng, flips, zeros)
    if target.kind == "text":
        out += [("a NUL in a line", lambda b: b"a\x00b\n" + b), ("a name leaving the folder", lambda b: b"../../etc\n" + b),
                ("an absolute name", lambda b: b"/etc\n" + b), ("invalid UTF-8", lambda b: b"\xff\xfe\n" + b),
                ("CRLF line ends", lambda b: b.replace(b"\n", b"\r\n")), ("no final newline", lambda b: b.rstrip())]
    return out


@dataclasses.dataclass(frozen=True)
class Reader:
    name: str
    prepare: Callable[[Path], None]  # writes the intact input into a folder
    load: Callable[[Path], Any]  # reads it from that folder
    targets: tuple[Target, ...]
    correct: Callable[[Any, Any], bool]  # (load of a mutated input, load of the intact one) -> a correct load?


def _copy(*names: str, src: Path = REPO / "tests" / "fixtures"):
    def prepare(d: Path):
        for n in names:
            s = src / n
            shutil.copytree(s, d / n) if s.is_dir() else shutil.copyfile(s, d / n)
    return prepare


@functools.cache
def _nwm_base():
    return checkpoints.load_nwm(REPO / "tests" / "fixtures" / "cdit_nwm.pth.tar", num_heads=4)[0]


def _tree(d: Path):
    rng = np.random.default_rng(0)
    tree = {"w": rng.standard_normal((16, 8)).astype(np.float32), "bf": np.arange(6, dtype=np.float32).astype(ml_dtypes.bfloat16),
            "stack": [np.arange(5, dtype=np.int64), (np.float32(2.5), None, "tag", 3)],
            "key": jax.random.key(7), "big": rng.standard_normal(4096).astype(np.float32)}
    checkpoints.save_tree(d / "tree.safetensors", tree, metadata={"step": 3, "note": "fuzz"})


def _train_checkpoint(d: Path):
    from mwmjax import optim

    rng = np.random.default_rng(1)
    params = {"a": rng.standard_normal((32, 8)).astype(np.float32), "b": np.zeros(8, np.float32)}
    opt = optim.AdamWState(np.int32(5), jax.tree_util.tree_map(np.ones_like, params),
                           jax.tree_util.tree_map(np.zeros_like, params))
    train_checkpoint.save(d, stage="stage1", step=5, state={"params": params, "ema": params, "opt": opt},
                          key=jax.random.PRNGKey(3), iterator_state={"epoch": 1, "pos": 4}, config={"train": {"lr": 1}})


def _dataset(d: Path):
    from mwmjax.data.transforms import encode_image
    from mwmjax.sim.synth import write_dataset

    rng = np.random.default_rng(2)
    names = ["a", "b"]
    frames = [[encode_image(rng.integers(0, 255, (24, 32, 3), dtype=np.uint8), ".jpg") for _ in range(6)] for _ in names]
    poses = [np.cumsum(rng.normal(size=(6, 3)), axis=0) for _ in names]
    write_dataset(d / "data", names, frames, poses, names, [], {"fuzz": True})


def _load_dataset(d: Path):
    from mwmjax.data.nwm_format import NWMFolderDataset

    ds = NWMFolderDataset(d / "data", "train", "sim", 16, on_bad="error")
    return {Path(ds.traj_name(i)).name: (ds.poses(i), ds.frames(i, range(ds.traj_len(i))))
            for i in range(ds.num_trajectories)}


def _some_trajectories(got: dict, expected: dict) -> bool:
    """A split file cut at a line end is a valid shorter list: each trajectory it names loads."""
    return set(got) <= set(expected) and all(same_structure(v, expected[k]) for k, v in got.items())


def _plain(got, expected) -> bool:
    """A pickle without a schema: any value built only of containers, numpy values and Python
    scalars (nothing else can come out of the restricted unpickler)."""
    leaves = jax.tree_util.tree_leaves(got, is_leaf=lambda x: x is None)
    return all(x is None or isinstance(x, (np.ndarray, np.generic, str, bytes, int, float, complex)) for x in leaves)


def _numpy_pickle(d: Path):
    obj = {"conv": {"kernel": np.arange(24, dtype=np.float32).reshape(2, 3, 4), "bias": np.float32(0.5)},
           "names": ["a", "b"], "shape": (2, 3)}
    (d / "w.ckpt").write_bytes(pickle.dumps(obj, protocol=4))


@functools.cache
def _wm_base():
    return load_model(ASSETS / "stage1.safetensors")[0].params


READERS = [
    Reader("load_nwm (torch zip)", _copy("cdit_nwm.pth.tar"),
           lambda d: checkpoints.load_nwm(d / "cdit_nwm.pth.tar", num_heads=4),
           (Target("cdit_nwm.pth.tar", zip_regions),), correct=identical),
    Reader("load_lpips (torch zip + legacy)", _copy("alexnet_features_random.pth", "lpips_alex_lin_v0.1.pth"),
           lambda d: lpips.load_lpips("alex", d / "alexnet_features_random.pth", d / "lpips_alex_lin_v0.1.pth"),
           (Target("alexnet_features_random.pth", zip_regions), Target("lpips_alex_lin_v0.1.pth", legacy_regions)),
           correct=same_structure),
    Reader("load_peft (peft's files)", _copy("lora_adapter"), lambda d: peft.load_peft(d / "lora_adapter", _nwm_base()),
           (Target("lora_adapter/adapter_config.json", kind="json"),
            Target("lora_adapter/adapter_model.safetensors", safetensors_regions)), correct=same_structure),
    Reader("load_peft (shipped adapter)", _copy("acc_adapter", src=ASSETS),
           lambda d: peft.load_peft(d / "acc_adapter", _wm_base()),
           (Target("acc_adapter/adapter_model.safetensors", safetensors_regions),), correct=identical),
    Reader("load_vae (diffusers' files)", _copy("vae_tiny"), lambda d: diffusers.load_vae(d / "vae_tiny"),
           (Target("vae_tiny/config.json", kind="json"),
            Target("vae_tiny/diffusion_pytorch_model.safetensors", safetensors_regions)), correct=same_structure),
    Reader("load_tree", _tree, lambda d: checkpoints.load_tree(d / "tree.safetensors"),
           (Target("tree.safetensors", safetensors_regions),), correct=identical),
    Reader("load_model (shipped world model)", _copy("stage1.safetensors", src=ASSETS),
           lambda d: load_model(d / "stage1.safetensors"), (Target("stage1.safetensors", safetensors_regions),),
           correct=identical),
    Reader("training checkpoint", _train_checkpoint,
           lambda d: train_checkpoint.load(d, stage="stage1", config={"train": {"lr": 1}}),
           (Target(train_checkpoint.FILENAME, safetensors_regions),), correct=identical),
    Reader("load_numpy_pickle", _numpy_pickle, lambda d: checkpoints.load_numpy_pickle(d / "w.ckpt"),
           (Target("w.ckpt", pickle_regions),), correct=_plain),
    Reader("NWM dataset folder", _dataset, _load_dataset,
           (Target("data/a/traj_data.pkl", pickle_regions), Target("data/b/3.jpg", jpeg_regions),
            Target("data/train/traj_names.txt", kind="text")), correct=_some_trajectories),
]


def run_reader(reader: Reader, tmp: Path, seed: int, flips: int, zeros: int) -> tuple[int, list[str]]:
    """Every mutation of every target -> (cases run, failures described)."""
    work = tmp / "input"
    work.mkdir()
    reader.prepare(work)
    expected = reader.load(work)
    rng = random.Random(f"{reader.name}/{seed}")
    n, failures = 0, []
    for target in reader.targets:
        raw = (work / target.file).read_bytes()
        for label, mutate in mutations(target, raw, rng, flips, zeros):
            (work / target.file).write_bytes(mutate(raw))
            n += 1
            t0 = time.process_time()
            try:
                got = reader.load(work)
                ok = reader.correct(got, expected)
                outcome = "loaded" if ok else "loaded something else"
            except MWMError:
                ok, outcome = True, "MWMError"
            except Exception as e:  # the failure this test exists to find
                ok, outcome = False, f"{type(e).__name__}: {str(e)[:160]}"
            dt = time.process_time() - t0
            if not ok or dt > CASE_SECONDS:
                failures.append(f"{target.file}: {label}: {outcome} in {dt:.1f} CPU s")
        (work / target.file).write_bytes(raw)
    return n, failures


@pytest.mark.parametrize("reader", READERS, ids=[r.name for r in READERS])
def test_damaged_files_are_refused_or_loaded_correctly(reader, tmp_path):
    n, failures = run_reader(reader, tmp_path, seed=0, flips=3, zeros=1)
    assert n >= 20
    assert not failures, f"{len(failures)} of {n} mutations:\n" + "\n".join(failures[:30])


@pytest.mark.slow
@pytest.mark.parametrize("reader", READERS, ids=[r.name for r in READERS])
def test_damaged_files_thousands(reader, tmp_path):
    n, failures = run_reader(reader, tmp_path, seed=1, flips=60, zeros=12)
    assert not failures, f"{len(failures)} of {n} mutations:\n" + "\n".join(failures[:30])
