"""safetensors files (`load_safetensors` / `save_safetensors`, the safetensors package's numpy
API) and mwmjax's own pytree format on top of them (`save_tree` / `load_tree`): a nested
dict/list/tuple of arrays in one safetensors file ("/"-joined keys, structure and user metadata in
the JSON header), bit-exact in every dtype. jax is imported only for typed PRNG keys."""

from __future__ import annotations

import json
import os
import struct
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import ml_dtypes
import numpy as np

from mwmjax.errors import MWMError
from mwmjax.files import atomic_write

# ---------------------------------------------------------------------------- safetensors
_SAFETENSORS_EXTRA = {"F8_E4M3": ml_dtypes.float8_e4m3fn, "F8_E5M2": ml_dtypes.float8_e5m2}


def _as_numpy(x) -> np.ndarray:
    a = np.asarray(x)
    if a.dtype == object:
        raise MWMError(f"cannot store an object array (from {type(x).__name__}) in safetensors")
    return a if a.flags.c_contiguous else np.array(a, order="C")  # (ascontiguousarray makes 0-d arrays 1-d)


def save_safetensors(path, tensors: Mapping[str, Any], metadata: Mapping[str, str] | None = None) -> None:
    """Write {name: array} (numpy or jax, any dtype safetensors has, bf16 included) atomically."""
    path = Path(path)
    if metadata is not None and not all(isinstance(k, str) and isinstance(v, str) for k, v in metadata.items()):
        raise MWMError(f"safetensors metadata for {path} must map str to str (json.dumps other values)")
    arrays = {}
    for k, v in tensors.items():
        if not isinstance(k, str):
            raise MWMError(f"safetensors tensor names must be str, got {k!r} for {path}")
        arrays[k] = _as_numpy(v)
    import safetensors.numpy

    with atomic_write(path) as tmp:
        try:
            safetensors.numpy.save_file(arrays, str(tmp), metadata=dict(metadata) if metadata else None)
        except Exception as e:  # SafetensorError, ValueError for an unsupported dtype, ...
            raise MWMError(f"cannot write {path} as safetensors: {e}") from None


def read_safetensors_metadata(path) -> dict[str, str]:
    """The `__metadata__` str->str dict of a safetensors file ({} when it has none)."""
    return _safetensors_header(Path(path)).get("__metadata__") or {}


def _safetensors_header(path: Path) -> dict:
    if not path.is_file():
        raise MWMError(f"{path}: no such file; check the path")
    with open(path, "rb") as f:
        raw = f.read(8)
        if len(raw) < 8:
            raise MWMError(f"{path}: not a safetensors file (shorter than its 8-byte header length)")
        (n,) = struct.unpack("<Q", raw)
        if n > 100_000_000 or n > os.fstat(f.fileno()).st_size - 8:
            raise MWMError(f"{path}: not a safetensors file (header length {n} is impossible)")
        try:
            header = json.loads(f.read(n))
        except (ValueError, UnicodeDecodeError) as e:
            raise MWMError(f"{path}: not a safetensors file (bad JSON header: {e})") from None
    if not isinstance(header, dict):
        raise MWMError(f"{path}: not a safetensors file (header is not a JSON object)")
    return header


def load_safetensors(path) -> dict[str, np.ndarray]:
    """Read a safetensors file -> {name: numpy array} in the file's order (bf16 via ml_dtypes)."""
    path = Path(path)
    header = _safetensors_header(path)
    import safetensors

    out = {}
    try:
        with safetensors.safe_open(str(path), framework="np") as f:
            keys = set(f.keys())
            order = sorted(keys, key=lambda k: header.get(k, {}).get("data_offsets", [0])[0])
            for k in order:
                if header.get(k, {}).get("dtype") in _SAFETENSORS_EXTRA:
                    out[k] = _read_raw_tensor(path, header, k)
                else:
                    out[k] = f.get_tensor(k)
    except MWMError:
        raise
    except Exception as e:  # SafetensorError on a truncated / malformed file
        raise MWMError(f"{path}: cannot read as safetensors ({e})") from None
    return out


def _read_raw_tensor(path: Path, header: dict, key: str) -> np.ndarray:
    info = header[key]
    with open(path, "rb") as f:
        (hlen,) = struct.unpack("<Q", f.read(8))
        start, end = info["data_offsets"]
        f.seek(8 + hlen + start)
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


def load_tree(path) -> tuple[Any, Any]:
    """Read a file written by `save_tree` -> (tree with numpy arrays, metadata)."""
    path = Path(path)
    meta = read_safetensors_metadata(path)
    if meta.get("format") != _TREE_FORMAT:
        raise MWMError(f"{path}: not an mwmjax tree file (format {meta.get('format')!r}); was it written by save_tree?")
    arrays = load_safetensors(path)
    try:
        skeleton, metadata = json.loads(meta["tree"]), json.loads(meta["metadata"])
    except (KeyError, ValueError) as e:
        raise MWMError(f"{path}: corrupt tree header ({e})") from None

    def dec(node):
        t = node["t"]
        if t == "dict":
            return {k: dec(v) for k, v in node["items"]}
        if t in ("list", "tuple"):
            items = [dec(v) for v in node["items"]]
            return items if t == "list" else tuple(items)
        if t == "py":
            return node["v"]
        if node["key"] not in arrays:
            raise MWMError(f"{path}: tensor {node['key']!r} named in the header is missing")
        a = np.array(arrays[node["key"]])  # a writable copy owned by the caller
        if t == "scalar":
            return a[()]
        if t == "prng_key":
            import jax

            return jax.random.wrap_key_data(a, impl=node["impl"])
        return a

    return dec(skeleton), metadata
