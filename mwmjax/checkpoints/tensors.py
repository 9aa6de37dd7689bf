"""safetensors files (`load_safetensors` / `save_safetensors`, the safetensors package's numpy
API) and mwmjax's own pytree format on top of them (`save_tree` / `load_tree`): a nested
dict/list/tuple of arrays in one safetensors file ("/"-joined keys, structure and user metadata in
the JSON header), bit-exact in every dtype. jax is imported only for typed PRNG keys.

Integrity: `save_safetensors` records in the header's metadata (`CHECKSUM_KEY`) a CRC-32 over
the other metadata entries and every tensor's name, dtype, shape and bytes; `load_safetensors`
(and so `load_tree`, world models, training checkpoints, adapters) checks it unless
`verify=False`, so a bit flip or an overwritten block anywhere in the file is an MWMError, not
silently different weights. Files without the entry (written before it existed, or by other
tools) load unchecked, without a warning. CRC-32 rather than sha256: on a CPU without SHA
instructions it is much the cheaper, a fraction of the cost of reading the file (timings:
docs/benchmarks.md, "Checkpoint reading"). It detects accidents, not tampering: anyone can
rewrite it.
"""

from __future__ import annotations

import json
import math
import os
import struct
import zlib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import ml_dtypes
import numpy as np

from mwmjax.errors import MWMError, damaged
from mwmjax.files import atomic_write

# ---------------------------------------------------------------------------- safetensors
_SAFETENSORS_EXTRA = {"F8_E4M3": ml_dtypes.float8_e4m3fn, "F8_E5M2": ml_dtypes.float8_e5m2}
_ITEMSIZE = {"BOOL": 1, "U8": 1, "I8": 1, "F8_E4M3": 1, "F8_E5M2": 1, "I16": 2, "U16": 2, "F16": 2, "BF16": 2,
             "I32": 4, "U32": 4, "F32": 4, "I64": 8, "U64": 8, "F64": 8}
_MAX_HEADER = 100_000_000  # the safetensors package's own limit
CHECKSUM_KEY = "mwmjax.crc32"
_CHUNK = 8 << 20
_SKIP_CHECK = "re-download or re-create it (or pass verify=False to load it unchecked)"


def checksum(tensors: Mapping[str, np.ndarray], metadata: Mapping[str, str]) -> str:
    """CRC-32 (8 hex digits) of the metadata entries but `CHECKSUM_KEY`, then of every tensor's
    name, dtype, shape and little-endian bytes, in name order."""
    names = sorted(tensors)
    arrays = [np.asarray(tensors[k]) for k in names]
    head = json.dumps([sorted((k, v) for k, v in metadata.items() if k != CHECKSUM_KEY),
                       [[k, a.dtype.name, list(a.shape)] for k, a in zip(names, arrays)]])
    crc = zlib.crc32(head.encode())
    for a in arrays:
        if a.dtype.byteorder == ">":
            a = a.astype(a.dtype.newbyteorder("<"))
        flat = np.ascontiguousarray(a).reshape(-1).view(np.uint8)
        for i in range(0, flat.size, _CHUNK):
            crc = zlib.crc32(flat[i : i + _CHUNK], crc)
    return f"{crc:08x}"


def _as_numpy(x) -> np.ndarray:
    a = np.asarray(x)
    if a.dtype == object:
        raise MWMError(f"cannot store an object array (from {type(x).__name__}) in safetensors")
    return a if a.flags.c_contiguous else np.array(a, order="C")  # (ascontiguousarray makes 0-d arrays 1-d)


def save_safetensors(path, tensors: Mapping[str, Any], metadata: Mapping[str, str] | None = None) -> None:
    """Write {name: array} (numpy or jax, any dtype safetensors has, bf16 included) atomically,
    with their `checksum` in the metadata under `CHECKSUM_KEY`."""
    path = Path(path)
    if metadata is not None and not all(isinstance(k, str) and isinstance(v, str) for k, v in metadata.items()):
        raise MWMError(f"safetensors metadata for {path} must map str to str (json.dumps other values)")
    arrays = {}
    for k, v in tensors.items():
        if not isinstance(k, str):
            raise MWMError(f"safetensors tensor names must be str, got {k!r} for {path}")
        arrays[k] = _as_numpy(v)
    meta = {k: v for k, v in (metadata or {}).items() if k != CHECKSUM_KEY}
    meta[CHECKSUM_KEY] = checksum(arrays, meta)
    import safetensors.numpy

    with atomic_write(path) as tmp:
        try:
            safetensors.numpy.save_file(arrays, str(tmp), metadata=meta)
        except Exception as e:  # SafetensorError, ValueError for an unsupported dtype, ...
            raise MWMError(f"cannot write {path} as safetensors: {e}") from None


def read_safetensors_metadata(path) -> dict[str, str]:
    """The `__metadata__` str->str dict of a safetensors file ({} when it has none), without the
    checksum entry."""
    meta = _safetensors_header(Path(path))[0].get("__metadata__") or {}
    return {k: v for k, v in meta.items() if k != CHECKSUM_KEY}


def _safetensors_header(path: Path) -> tuple[dict, int]:
    """-> (the JSON header, checked against the file's size, byte offset of the data)."""
    if not path.is_file():
        raise MWMError(f"{path}: no such file; check the path")
    try:
        with open(path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            raw = f.read(8)
            if len(raw) < 8:
                raise damaged(path, "not a safetensors file: shorter than its 8-byte header length")
            (n,) = struct.unpack("<Q", raw)
            if n > _MAX_HEADER or n > size - 8:
                raise damaged(path, f"not a safetensors file: header length {n} does not fit a {size}-byte file")
            text = f.read(n)
    except OSError as e:
        raise MWMError(f"{path}: cannot read ({e.strerror or e})") from None
    try:
        header = json.loads(text)
    except (ValueError, RecursionError) as e:  # JSONDecodeError and UnicodeDecodeError are ValueErrors
        raise damaged(path, f"not a safetensors file: bad JSON header: {str(e):.120}") from None
    _check_header(path, header, size - 8 - n)
    return header, 8 + n


def _check_header(path: Path, header, data_len: int) -> None:
    """Every entry well-formed and inside the data (the safetensors package checks this too; the
    raw float8 reader and the CRC rely on it)."""
    if not isinstance(header, dict):
        raise damaged(path, "not a safetensors file: the header is not a JSON object")
    meta = header.get("__metadata__")
    if meta is not None and not (isinstance(meta, dict) and all(isinstance(v, str) for v in meta.values())):
        raise damaged(path, "its __metadata__ is not a str -> str mapping")
    for k, v in header.items():
        if k == "__metadata__":
            continue
        ok = (isinstance(v, dict) and isinstance(v.get("dtype"), str) and isinstance(v.get("shape"), list)
              and all(type(d) is int and d >= 0 for d in v["shape"]) and isinstance(v.get("data_offsets"), list)
              and len(v["data_offsets"]) == 2 and all(type(o) is int for o in v["data_offsets"]))
        if not ok:
            raise damaged(path, f"header entry {k!r:.60} is not {{dtype, shape, data_offsets}}")
        start, end = v["data_offsets"]
        want = math.prod(v["shape"]) * _ITEMSIZE.get(v["dtype"], 0)
        if not 0 <= start <= end <= data_len or (v["dtype"] in _ITEMSIZE and end - start != want):
            raise damaged(path, f"tensor {k!r:.60} ({v['dtype']:.10} {v['shape']}) at bytes {start}..{end} does not "
                                f"fit the {data_len} bytes of data")


def load_safetensors(path, verify: bool = True) -> dict[str, np.ndarray]:
    """Read a safetensors file -> {name: numpy array} in the file's order (bf16 via ml_dtypes).
    verify: check the CRC-32 recorded under `CHECKSUM_KEY`, when the file has one."""
    path = Path(path)
    header, data_start = _safetensors_header(path)
    import safetensors

    out = {}
    try:
        with safetensors.safe_open(str(path), framework="np") as f:
            keys = set(f.keys())
            order = sorted(keys, key=lambda k: header[k]["data_offsets"][0])
            for k in order:
                if header[k]["dtype"] in _SAFETENSORS_EXTRA:
                    out[k] = _read_raw_tensor(path, header[k], data_start)
                else:
                    out[k] = f.get_tensor(k)
    except (safetensors.SafetensorError, ValueError, TypeError, KeyError) as e:  # a malformed file
        raise damaged(path, f"cannot read as safetensors: {str(e):.200}") from None
    except OSError as e:
        raise MWMError(f"{path}: cannot read ({e.strerror or e})") from None
    meta = header.get("__metadata__") or {}
    if verify and CHECKSUM_KEY in meta and checksum(out, meta) != meta[CHECKSUM_KEY]:
        raise damaged(path, "its tensors or header differ from the CRC-32 recorded when it was written "
                            "(a bit flip or an overwritten block)", _SKIP_CHECK)
    return out


def _read_raw_tensor(path: Path, info: dict, data_start: int) -> np.ndarray:
    start, end = info["data_offsets"]
    with open(path, "rb") as f:
        f.seek(data_start + start)
        data = f.read(end - start)
    return np.frombuffer(data, dtype=_SAFETENSORS_EXTRA[info["dtype"]]).reshape(info["shape"]).copy()


# ---------------------------------------------------------------------------- own tree format
_TREE_FORMAT = "mwmjax.tree/1"


def save_tree(path, tree, metadata: Any = None) -> None:
    """Save a pytree of arrays (nested dict / list / tuple; leaves numpy or jax arrays, numpy
    scalars, typed jax PRNG keys, None, or JSON scalars) in one safetensors file, bit-exact.

    Tensors are named by their "/"-joined path ("blocks/0/attn/qkv/kernel"); the structure and
    `metadata` (anything json.dumps takes) go in the header. Dict keys must be str without "/".
    """
    path = Path(path)
    arrays: dict[str, np.ndarray] = {}

    def enc(x, keypath: list[str]):
        name = "/".join(keypath)
        if isinstance(x, Mapping):
            items = []
            for k, v in x.items():
                if not isinstance(k, str) or "/" in k:
                    raise MWMError(f"save_tree {path}: dict key {k!r} at {name or '<root>'} must be a str without '/'")
                items.append([k, enc(v, keypath + [k])])
            return {"t": "dict", "items": items}
        if isinstance(x, (list, tuple)):
            if type(x) not in (list, tuple):
                raise MWMError(f"save_tree {path}: {type(x).__name__} at {name or '<root>'} is not a plain list or tuple")
            return {"t": type(x).__name__, "items": [enc(v, keypath + [str(i)]) for i, v in enumerate(x)]}
        if x is None or isinstance(x, (bool, int, float, str)):
            return {"t": "py", "v": x}
        key = name or "_"
        if type(x).__module__.startswith(("jax", "jaxlib")):
            import jax

            if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
                arrays[key] = _as_numpy(jax.random.key_data(x))
                return {"t": "prng_key", "key": key, "impl": str(jax.random.key_impl(x))}
        if isinstance(x, np.generic):
            arrays[key] = _as_numpy(x)
            return {"t": "scalar", "key": key}
        if hasattr(x, "__array__") and hasattr(x, "dtype") and hasattr(x, "shape"):
            arrays[key] = _as_numpy(x)
            return {"t": "array", "key": key}
        raise MWMError(f"save_tree {path}: leaf {name or '<root>'} is a {type(x).__name__}, not an array")

    skeleton = enc(tree, [])
    try:
        meta_json = json.dumps(metadata)
        tree_json = json.dumps(skeleton)
    except (TypeError, ValueError) as e:
        raise MWMError(f"save_tree {path}: metadata is not JSON-serialisable ({e})") from None
    save_safetensors(path, arrays, {"format": _TREE_FORMAT, "tree": tree_json, "metadata": meta_json})


def load_tree(path, verify: bool = True) -> tuple[Any, Any]:
    """Read a file written by `save_tree` -> (tree with numpy arrays, metadata).
    verify: check the file's CRC-32 (see the module doc; files written before it have none)."""
    path = Path(path)
    meta = _safetensors_header(path)[0].get("__metadata__") or {}
    if meta.get("format") != _TREE_FORMAT:
        if verify and CHECKSUM_KEY in meta:
            load_safetensors(path)  # a damaged format entry is reported as damage
        raise MWMError(f"{path}: not an mwmjax tree file (format {meta.get('format')!r:.60}); was it written by save_tree?")
    arrays = load_safetensors(path, verify)
    try:
        skeleton, metadata = json.loads(meta["tree"]), json.loads(meta["metadata"])
        return _decode(skeleton, arrays, path), metadata
    except (KeyError, ValueError, RecursionError) as e:  # JSONDecodeError is a ValueError
        raise damaged(path, f"corrupt tree header: {type(e).__name__}: {str(e):.120}") from None


def _decode(node, arrays: dict, path: Path):
    """A `save_tree` skeleton node -> its value; anything malformed is a damaged file."""
    t = node.get("t") if isinstance(node, dict) else None
    if t in ("dict", "list", "tuple"):
        items = node.get("items")
        if not isinstance(items, list):
            raise damaged(path, f"a {t} node of the tree header has no item list")
        if t != "dict":
            out = [_decode(v, arrays, path) for v in items]
            return out if t == "list" else tuple(out)
        if not all(isinstance(kv, list) and len(kv) == 2 and isinstance(kv[0], str) for kv in items):
            raise damaged(path, "a dict node of the tree header has an item that is not a [key, node] pair")
        return {k: _decode(v, arrays, path) for k, v in items}
    if t == "py":
        v = node.get("v")
        if v is not None and not isinstance(v, (bool, int, float, str)):
            raise damaged(path, f"a plain leaf of the tree header holds {type(v).__name__}")
        return v
    if t in ("array", "scalar", "prng_key"):
        key = node.get("key")
        if not isinstance(key, str) or key not in arrays:
            raise damaged(path, f"tensor {key!r:.60} named in the header is missing")
        a = np.array(arrays[key])  # a writable copy owned by the caller
        if t == "array":
            return a
        if t == "scalar":
            if a.ndim != 0:
                raise damaged(path, f"scalar {key!r:.60} has shape {a.shape}")
            return a[()]
        import jax

        try:
            return jax.random.wrap_key_data(a, impl=str(node.get("impl")))
        except (ValueError, TypeError) as e:
            raise damaged(path, f"PRNG key {key!r:.60}: {str(e):.120}") from None
    raise damaged(path, f"unknown node {str(node):.60} in the tree header")
