"""Writing PyTorch `torch.save` files without torch (zip or legacy format), so a file
round-trips through `load_torch` and tests need no torch."""

from __future__ import annotations

import collections
import io
import pickle
import struct
import sys
import uuid
import zipfile
from pathlib import Path

import numpy as np

from mwmjax.checkpoints.torch_format import (
    LEGACY_MAGIC,
    LEGACY_PROTOCOL,
    STORAGE_DTYPES,
    TORCH_DTYPES,
    contiguous_strides,
)
from mwmjax.errors import MWMError
from mwmjax.files import atomic_write


# ---------------------------------------------------------------------------- save_torch_like
class StorageView:
    """A tensor for `save_torch_like` that views a shared 1-D `base` storage like torch's
    `as_strided`: element `offset`, `shape`, `stride` (in elements). Views of the same base
    array object are written as one storage, as torch does for views of one tensor."""

    def __init__(self, base: np.ndarray, offset: int, shape: tuple, stride: tuple):
        if base.ndim != 1:
            raise ValueError("StorageView base must be a 1-D array")
        self.base, self.offset, self.shape, self.stride = base, int(offset), tuple(shape), tuple(stride)


class _Global:
    """Pickles as GLOBAL module.name without importing it (torch need not be installed)."""

    _cache: dict[tuple, _Global] = {}

    def __new__(cls, module: str, name: str):
        key = (module, name)
        if key not in cls._cache:
            obj = object.__new__(cls)
            obj.module, obj.name = module, name
            cls._cache[key] = obj
        return cls._cache[key]

    def __call__(self, *a, **k):  # pickle requires reduce functions to be callable
        raise TypeError(f"{self.module}.{self.name} is a pickling marker")


class _OutStorage:
    def __init__(self, key: str, data: np.ndarray):
        self.key, self.data = key, data  # data: 1-D C-contiguous
        # torch saves the newer dtypes (uint16/32/64, float8) as untyped bytes + _rebuild_tensor_v3
        name = _storage_name(data.dtype)
        self.type_name = name or "UntypedStorage"
        self.numel = data.size if name else data.nbytes  # in the storage type's elements


_UNTYPED_DTYPES = {"uint16", "uint32", "uint64", "float8_e4m3fn", "float8_e5m2", "float8_e4m3fnuz", "float8_e5m2fnuz"}


def _storage_name(dtype: np.dtype) -> str | None:
    for name, d in STORAGE_DTYPES.items():
        if d == dtype and name != "UntypedStorage":
            return name
    return None


class _TorchPickler(pickle._Pickler):  # the pure-Python pickler lets a marker write a raw GLOBAL
    dispatch = pickle._Pickler.dispatch.copy()

    def __init__(self, file, legacy: bool, location: str):
        super().__init__(file, protocol=2)
        self.legacy, self.location = legacy, location
        self.storages: dict[int, _OutStorage] = {}
        self._keep: list = []

    def _storage_for(self, base: np.ndarray) -> _OutStorage:
        if id(base) not in self.storages:
            self._keep.append(base)
            data = np.ascontiguousarray(base).reshape(-1)
            self.storages[id(base)] = _OutStorage(str(len(self.storages)), data)
        return self.storages[id(base)]

    def persistent_id(self, obj):
        if not isinstance(obj, _OutStorage):
            return None
        stype, numel = _Global("torch", obj.type_name), obj.numel
        if self.legacy:
            return ("storage", stype, obj.key, self.location, numel, None)
        return ("storage", stype, obj.key, self.location, numel)

    def reducer_override(self, obj):
        if isinstance(obj, np.ndarray):
            if obj.dtype.name not in TORCH_DTYPES and _storage_name(obj.dtype) is None:
                raise MWMError(f"save_torch_like: dtype {obj.dtype} has no torch equivalent")
            st = self._storage_for(obj)
            return self._rebuild(st, 0, obj.shape, contiguous_strides(obj.shape), obj.dtype)
        if isinstance(obj, StorageView):
            st = self._storage_for(obj.base)
            return self._rebuild(st, obj.offset, obj.shape, obj.stride, obj.base.dtype)
        return NotImplemented

    def _rebuild(self, st, offset, shape, stride, dtype):
        hooks = collections.OrderedDict()
        if _storage_name(dtype) is None:
            return _Global("torch._utils", "_rebuild_tensor_v3"), (
                st, offset, tuple(shape), tuple(stride), False, hooks, _Global("torch", dtype.name))
        return _Global("torch._utils", "_rebuild_tensor_v2"), (st, offset, tuple(shape), tuple(stride), False, hooks)

    def _save_marker(self, obj):
        self.write(pickle.GLOBAL + obj.module.encode() + b"\n" + obj.name.encode() + b"\n")
        self.memoize(obj)

    dispatch[_Global] = _save_marker


def _storage_bytes(data: np.ndarray, byteorder: str) -> np.ndarray:
    """data as uint8 bytes in `byteorder` (the inverse of how `torch_storage` reads them)."""
    if byteorder != sys.byteorder and data.dtype.itemsize > 1:
        order = "<" if byteorder == "little" else ">"
        if data.dtype.type.__module__ == "numpy":
            data = data.astype(data.dtype.newbyteorder(order))
        else:
            data = data.view(f"u{data.dtype.itemsize}").astype(f"{order}u{data.dtype.itemsize}")
    return data.reshape(-1).view(np.uint8)


def save_torch_like(path, obj, *, legacy: bool = False, location: str = "cpu",
                    archive_name: str | None = None, byteorder: str = "little") -> None:
    """Write `obj` in torch.save's format without torch (numpy arrays and StorageViews become tensors).

    legacy: the pre-1.6 stream format instead of the zip archive; location: the device string
      recorded for each storage (torch.load maps it, load_torch ignores it); archive_name: the
      zip's top folder (torch uses the file's stem); byteorder: "big" only to test readers.
    Other objects are pickled as the standard pickler would (protocol 2), like torch does.
    """
    path = Path(path)
    buf = io.BytesIO()
    pickler = _TorchPickler(buf, legacy, location)
    pickler.dump(obj)
    storages = list(pickler.storages.values())
    with atomic_write(path) as tmp:
        if legacy:
            if byteorder != "little":
                raise MWMError("save_torch_like: the legacy format is always little-endian")
            _write_legacy(tmp, buf.getvalue(), storages)
        else:
            _write_zip(tmp, archive_name or path.name.split(".")[0] or "archive", buf.getvalue(), storages, byteorder)


def _write_legacy(tmp: Path, pkl: bytes, storages: list) -> None:
    sys_info = {"protocol_version": LEGACY_PROTOCOL, "little_endian": True, "type_sizes": {"short": 2, "int": 4, "long": 4}}
    with open(tmp, "wb") as f:
        for header in (LEGACY_MAGIC, LEGACY_PROTOCOL, sys_info):
            f.write(pickle.dumps(header, protocol=2))
        f.write(pkl)
        f.write(pickle.dumps([s.key for s in storages], protocol=2))
        for s in storages:
            f.write(struct.pack("<q", s.numel))
            f.write(memoryview(_storage_bytes(s.data, "little")))


def _write_zip(tmp: Path, archive: str, pkl: bytes, storages: list, byteorder: str) -> None:
    records = [("data.pkl", pkl), (".format_version", b"1"), (".storage_alignment", b"64"), ("byteorder", byteorder.encode())]
    records += [(f"data/{s.key}", s) for s in storages]
    records += [("version", b"3\n"), (".data/serialization_id", uuid.uuid4().hex.encode()[:40])]
    with open(tmp, "wb") as fh, zipfile.ZipFile(fh, "w", zipfile.ZIP_STORED, allowZip64=True) as zf:
        for name, data in records:
            payload = data if isinstance(data, bytes) else _storage_bytes(data.data, byteorder)
            full = f"{archive}/{name}"
            zi = zipfile.ZipInfo(full, date_time=(1980, 1, 1, 0, 0, 0))
            zi.compress_type = zipfile.ZIP_STORED
            zi.file_size = len(payload) if isinstance(payload, bytes) else payload.nbytes
            zip64 = zi.file_size * 1.05 > zipfile.ZIP64_LIMIT  # zipfile's own rule for the local header
            # Pad the local header's extra field so every record's data starts on a 64-byte boundary, like torch.
            header = 30 + len(full.encode()) + 4 + (20 if zip64 else 0)
            pad = -(fh.tell() + header) % 64
            zi.extra = struct.pack("<HH", 0x4246, pad) + b"Z" * pad
            with zf.open(zi, "w", force_zip64=zip64) as w:
                w.write(payload if isinstance(payload, bytes) else memoryview(payload))
