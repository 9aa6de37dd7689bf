"""Reading PyTorch `torch.save` files without torch.

Both of torch's formats (the zip archive of torch >= 1.6 and the older "legacy" stream) are read
through a restricted unpickler: it rebuilds tensors and plain containers and turns every other
pickled global (argparse.Namespace, optimizer classes, any callable) into an inert `Placeholder`
that is never imported or called. The globals a checkpoint normally carries besides tensors
(`BENIGN_GLOBALS`) become placeholders silently; any other (`posix.system`, a model class) is
named in one UserWarning per file, or refused with MWMError under `strict=True`. Tensor data is
read from a memory map only for the tensors that are returned, so `select="ema"` never touches
the optimizer's storages; each zip record read is checked against its CRC-32.

A damaged file (truncated, bit-flipped, zeroed) raises MWMError naming it: every size, offset
and element count is checked against the file before anything is allocated or sliced.
"""

from __future__ import annotations

import _compat_pickle
import collections
import contextlib
import io
import lzma
import mmap
import os
import pickle
import pickletools
import struct
import sys
import warnings
import zipfile
import zlib
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import ml_dtypes
import numpy as np

from mwmjax.errors import MWMError, damaged

# ---------------------------------------------------------------------------- dtypes
_STORAGE_DTYPES: dict[str, np.dtype] = {
    "DoubleStorage": np.dtype(np.float64),
    "FloatStorage": np.dtype(np.float32),
    "HalfStorage": np.dtype(np.float16),
    "BFloat16Storage": np.dtype(ml_dtypes.bfloat16),
    "LongStorage": np.dtype(np.int64),
    "IntStorage": np.dtype(np.int32),
    "ShortStorage": np.dtype(np.int16),
    "CharStorage": np.dtype(np.int8),
    "ByteStorage": np.dtype(np.uint8),
    "BoolStorage": np.dtype(np.bool_),
    "ComplexFloatStorage": np.dtype(np.complex64),
    "ComplexDoubleStorage": np.dtype(np.complex128),
    "UntypedStorage": np.dtype(np.uint8),  # bytes; _rebuild_tensor_v3 names the tensor dtype
}
_STORAGE_MODULES = ("torch", "torch.cuda", "torch.storage")

# torch.<dtype> globals, as _rebuild_tensor_v3 receives them (uint16/32/64 and float8 are saved that way).
_TORCH_DTYPES: dict[str, np.dtype] = {
    **{n: np.dtype(np.float32) for n in ("float32", "float")},
    **{n: np.dtype(np.float64) for n in ("float64", "double")},
    **{n: np.dtype(np.float16) for n in ("float16", "half")},
    "bfloat16": np.dtype(ml_dtypes.bfloat16),
    **{n: np.dtype(np.int64) for n in ("int64", "long")},
    **{n: np.dtype(np.int32) for n in ("int32", "int")},
    **{n: np.dtype(np.int16) for n in ("int16", "short")},
    "int8": np.dtype(np.int8),
    "uint8": np.dtype(np.uint8),
    "uint16": np.dtype(np.uint16),
    "uint32": np.dtype(np.uint32),
    "uint64": np.dtype(np.uint64),
    "bool": np.dtype(np.bool_),
    **{n: np.dtype(np.complex64) for n in ("complex64", "cfloat")},
    **{n: np.dtype(np.complex128) for n in ("complex128", "cdouble")},
    "float8_e4m3fn": np.dtype(ml_dtypes.float8_e4m3fn),
    "float8_e5m2": np.dtype(ml_dtypes.float8_e5m2),
    "float8_e4m3fnuz": np.dtype(ml_dtypes.float8_e4m3fnuz),
    "float8_e5m2fnuz": np.dtype(ml_dtypes.float8_e5m2fnuz),
}
_LEGACY_MAGIC = 0x1950A86A20F9469CFC6C
_CHUNK_BYTES = 8 << 20  # tensors are copied out of the memory map this much at a time
_LEGACY_PROTOCOL = 1001
# A broadcast view (stride 0) may hold more elements than its storage; beyond this it is refused.
_MAX_EXPANDED_BYTES = 1 << 30

# What the pickle machine raises on a damaged stream (a truncated opcode, an allowed callable
# given garbage arguments, a wrong container for BUILD/APPEND); readers turn these into MWMError.
PICKLE_ERRORS = (pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError, IndexError, KeyError,
                 struct.error, OverflowError, MemoryError, RecursionError)
# What zipfile raises on a damaged archive or record (bad CRC, unknown or encrypted compression).
ZIP_ERRORS = (zipfile.BadZipFile, OSError, EOFError, ValueError, zlib.error, lzma.LZMAError, NotImplementedError,
              RuntimeError)

# Globals that become placeholders without a warning, even under strict=True: what training
# checkpoints carry besides tensors (NWM's argparse.Namespace of arguments, optimizer classes,
# numpy scalars and arrays, devices). None of them is ever imported or called either.
BENIGN_GLOBALS = frozenset({
    ("argparse", "Namespace"),
    ("torch", "device"),
    ("numpy", "dtype"),
    ("numpy", "ndarray"),
    *((f"numpy.{core}.multiarray", n) for core in ("core", "_core") for n in ("scalar", "_reconstruct")),
})
BENIGN_MODULES = ("torch.optim",)  # torch.optim.adamw.AdamW, torch.optim.lr_scheduler.*, ...


def _benign(module: str, name: str) -> bool:
    return (module, name) in BENIGN_GLOBALS or any(module == m or module.startswith(m + ".") for m in BENIGN_MODULES)


class _StorageType:
    """What `torch.FloatStorage` & co. unpickle to: a name and a dtype, nothing callable."""

    def __init__(self, name: str, dtype: np.dtype):
        self.name, self.dtype = name, dtype

    def __repr__(self):
        return f"<torch.{self.name}>"


class _TorchDType:
    """What `torch.float32` & co. unpickle to."""

    def __init__(self, name: str, dtype: np.dtype):
        self.name, self.dtype = name, dtype

    def __repr__(self):
        return f"<torch.{self.name}>"


_STORAGE_TYPES = {n: _StorageType(n, d) for n, d in _STORAGE_DTYPES.items()}
_TORCH_DTYPE_OBJS = {n: _TorchDType(n, d) for n, d in _TORCH_DTYPES.items()}


# ---------------------------------------------------------------------------- placeholders
class Placeholder:
    """Stands in for a pickled object whose class `load_torch` does not rebuild.

    The class is never imported and nothing is called: the placeholder only records what the
    pickle said (`target` = "module.name", `args`, `kwargs`, `state`, `items`, `dictitems`), so
    e.g. an `argparse.Namespace` of training arguments reads back as `ph.state == {"lr": ...}`.
    """

    module = ""
    qualname = ""

    def __new__(cls, *args, **kwargs):
        obj = object.__new__(cls)
        obj.args, obj.kwargs, obj.state, obj.items, obj.dictitems = args, kwargs, None, [], {}
        return obj

    def __init__(self, *args, **kwargs):
        pass  # __new__ recorded the arguments; REDUCE calls both with the same ones

    @property
    def target(self) -> str:
        return f"{self.module}.{self.qualname}"

    def __setstate__(self, state):
        self.state = state

    def append(self, item):
        self.items.append(item)

    def extend(self, items):
        self.items.extend(items)

    def __setitem__(self, key, value):
        self.dictitems[key] = value

    def __repr__(self):
        return f"<Placeholder {self.target}>"


def _placeholder_class(module: str, name: str) -> type:
    # One subclass per global so NEWOBJ (which needs a class) works; the name is only data.
    return type("Placeholder", (Placeholder,), {"module": str(module), "qualname": str(name)})


# ---------------------------------------------------------------------------- storages and tensors
class _Storage:
    """One torch storage: `numel` elements of `dtype` at element `offset` of record `key`."""

    __slots__ = ("container", "key", "dtype", "numel", "offset")

    def __init__(self, container, key: str, dtype: np.dtype, numel: int, offset: int = 0):
        self.container, self.key, self.dtype, self.numel, self.offset = container, key, dtype, numel, offset

    @property
    def nbytes(self) -> int:
        return self.numel * self.dtype.itemsize


class TensorRef:
    """A tensor whose data has not been read: dtype/shape/stride/offset as torch pickled them."""

    __slots__ = ("storage", "offset", "shape", "stride", "dtype")

    def __init__(self, storage: _Storage, offset: int, shape: tuple, stride: tuple, dtype: np.dtype):
        self.storage, self.offset, self.shape, self.stride, self.dtype = storage, offset, shape, stride, dtype

    def __repr__(self):
        return f"TensorRef(shape={self.shape}, dtype={self.dtype}, storage={self.storage.key!r})"

    def materialise(self) -> np.ndarray:
        """Read the tensor into a new C-contiguous array (the storage's bytes are only viewed)."""
        st, dt = self.storage, self.dtype
        label = st.container.label
        buf, byte_off = st.container.locate(st)
        count = st.nbytes // dt.itemsize
        n = int(np.prod(self.shape, dtype=np.int64))
        if n == 0:
            return np.empty(self.shape, dt)
        last = self.offset + sum((d - 1) * s for d, s in zip(self.shape, self.stride))
        if self.offset < 0 or min(self.stride, default=0) < 0 or last >= count:
            raise damaged(label, f"a tensor of shape {self.shape} (offset {self.offset}, stride {self.stride}) "
                                 f"reaches past its storage {st.key!r} of {count} elements; corrupt")
        if n > count and n * dt.itemsize > _MAX_EXPANDED_BYTES:
            raise damaged(label, f"a tensor of shape {self.shape} expands its storage {st.key!r} of {count} "
                                 f"elements to {n * dt.itemsize} bytes; corrupt")
        file_dt, swap_as = _file_dtype(dt, st.container.byteorder)
        try:
            flat = np.frombuffer(buf, dtype=file_dt, count=count, offset=byte_off)
        except ValueError as e:  # the buffer is shorter than the storage: locate's checks make this unreachable
            raise damaged(label, f"storage {st.key!r}: {e}") from None
        out = np.empty(self.shape, swap_as or dt)
        if self.stride == _contiguous_strides(self.shape):
            # Copy in chunks, dropping each chunk's mapped pages, so at most one chunk is resident twice.
            dst, step = out.reshape(-1), max(1, _CHUNK_BYTES // dt.itemsize)
            for i in range(0, n, step):
                j = min(n, i + step)
                dst[i:j] = flat[self.offset + i : self.offset + j]
                st.container.release(byte_off + (self.offset + i) * dt.itemsize, (j - i) * dt.itemsize)
        else:
            out[...] = np.lib.stride_tricks.as_strided(
                flat[self.offset :], self.shape, [s * dt.itemsize for s in self.stride], writeable=False
            )
            st.container.release(byte_off, st.nbytes)
        del flat
        return out.view(dt) if swap_as is not None else out


def _contiguous_strides(shape: tuple) -> tuple:
    strides, acc = [], 1
    for d in reversed(shape):
        strides.append(acc)
        acc *= d
    return tuple(reversed(strides))


def _file_dtype(dt: np.dtype, byteorder: str) -> tuple[np.dtype, np.dtype | None]:
    """(dtype to read the file's bytes with, native integer dtype to convert through or None)."""
    if byteorder == sys.byteorder or dt.itemsize == 1:
        return dt, None
    if dt.type.__module__ == "numpy":  # numpy swaps floats and complex parts itself
        return dt.newbyteorder("<" if byteorder == "little" else ">"), None
    u = np.dtype(f"u{dt.itemsize}")  # ml_dtypes (bfloat16): swap as unsigned ints, then view
    return u.newbyteorder("<" if byteorder == "little" else ">"), u


class _Container:
    """The bytes behind storages: a memory-mapped file or an in-memory buffer."""

    def __init__(self, label: str, buf, byteorder: str = "little"):
        self.label, self.buf, self.byteorder = label, buf, byteorder

    def locate(self, storage: _Storage) -> tuple[Any, int]:
        raise NotImplementedError

    def release(self, byte_off: int, nbytes: int) -> None:
        # Drop the mapped pages just copied so resident memory holds one copy of the weights.
        if isinstance(self.buf, mmap.mmap) and hasattr(mmap, "MADV_DONTNEED") and nbytes > 0:
            start = byte_off - byte_off % mmap.PAGESIZE
            with contextlib.suppress(OSError, ValueError):
                self.buf.madvise(mmap.MADV_DONTNEED, start, byte_off + nbytes - start)


class _ZipContainer(_Container):
    def __init__(self, label, buf, zf: zipfile.ZipFile, prefix: str, byteorder: str, verify: bool):
        super().__init__(label, buf, byteorder)
        self.zf, self.prefix, self.verify = zf, prefix, verify
        self.infos = {i.filename: i for i in zf.infolist()}
        self._inflated: dict[str, bytes] = {}
        self._checked: set[str] = set()

    def locate(self, storage):
        name = f"{self.prefix}data/{storage.key}"
        info = self.infos.get(name)
        if info is None:
            raise damaged(self.label, f"the archive has no record {name!r} for a tensor's storage; incomplete")
        need = storage.offset * storage.dtype.itemsize + storage.nbytes
        if info.file_size < need:
            raise damaged(self.label, f"record {name!r} holds {info.file_size} bytes, its tensor needs {need}; corrupt")
        if info.compress_type != zipfile.ZIP_STORED:  # torch never compresses; a re-zipped file still loads
            if name not in self._inflated:
                self._inflated[name] = self._read_member(name)  # zipfile checks the CRC
            return self._inflated[name], storage.offset * storage.dtype.itemsize
        h = info.header_offset
        if h + 30 > len(self.buf):
            raise damaged(self.label, f"truncated archive: record {name!r} starts past the end of the file")
        sig, name_len, extra_len = struct.unpack_from("<I22xHH", self.buf, h)
        if sig != 0x04034B50:
            raise damaged(self.label, f"corrupt archive: no local header for record {name!r}")
        data_off = h + 30 + name_len + extra_len
        if data_off + info.file_size > len(self.buf):
            raise damaged(self.label, f"truncated archive: record {name!r} ends past the end of the file")
        if self.verify and name not in self._checked:
            self._check_crc(name, data_off, info)
        return self.buf, data_off + storage.offset * storage.dtype.itemsize

    def _check_crc(self, name: str, data_off: int, info: zipfile.ZipInfo) -> None:
        """The record's bytes against the CRC-32 its central-directory entry records (~1.4 GB/s)."""
        crc, view = 0, memoryview(self.buf)
        try:
            for i in range(data_off, data_off + info.file_size, _CHUNK_BYTES):
                crc = zlib.crc32(view[i : min(i + _CHUNK_BYTES, data_off + info.file_size)], crc)
        finally:
            view.release()
        if crc != info.CRC:
            raise damaged(self.label, f"record {name!r} fails its CRC-32 check (a bit flip or overwritten block)",
                          "re-download or re-create it (or pass verify=False to read it anyway)")
        self._checked.add(name)

    def _read_member(self, name: str) -> bytes:
        info = self.infos[name]
        if info.compress_type != zipfile.ZIP_STORED and info.file_size > 1100 * info.compress_size + (1 << 16):
            raise damaged(self.label, f"record {name!r} claims to inflate {info.compress_size} bytes to "
                                      f"{info.file_size}, more than deflate can; corrupt")
        try:
            return self.zf.read(name)
        except ZIP_ERRORS as e:
            raise damaged(self.label, f"corrupt archive record {name!r}: {e}") from None


class _LegacyContainer(_Container):
    """Storages after the key list, each an int64 element count then the raw (little-endian) data."""

    def __init__(self, label, buf):
        super().__init__(label, buf, "little")
        self.data_off: dict[str, int] = {}
        self.counts: dict[str, int] = {}

    def index(self, data_start: int, keys: list, roots: dict) -> None:
        """Offsets follow from the pickled element counts alone, so no storage is read here."""
        pos, label = data_start, self.label
        for key in keys:
            if key not in roots:
                raise damaged(label, f"storage {key!r} is listed but never used by the pickle; corrupt")
            dtype, numel = roots[key]
            self.data_off[key], self.counts[key] = pos + 8, numel
            pos += 8 + numel * dtype.itemsize

    def locate(self, storage):
        if storage.key not in self.data_off:
            raise damaged(self.label, f"storage {storage.key!r} is missing from the file's storage list; corrupt")
        off = self.data_off[storage.key]
        root_bytes = self.counts[storage.key] * storage.dtype.itemsize
        if off + root_bytes > len(self.buf):
            raise damaged(self.label, f"truncated file: storage {storage.key!r} ends past the end of the file")
        (numel,) = struct.unpack_from("<q", self.buf, off - 8)
        if numel != self.counts[storage.key]:
            raise damaged(self.label, f"storage {storage.key!r} says {numel} elements, the pickle "
                                      f"{self.counts[storage.key]}; corrupt")
        return self.buf, off + storage.offset * storage.dtype.itemsize


# ---------------------------------------------------------------------------- restricted unpickler
def _as_str(x) -> str:
    return x.decode("ascii", "replace") if isinstance(x, bytes) else str(x)


def _shape(x, label: str, what: str) -> tuple:
    if not isinstance(x, (tuple, list)) or not all(isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in x):
        raise damaged(label, f"a tensor's {what} is {x!r:.80}, not a tuple of non-negative ints; corrupt")
    return tuple(int(d) for d in x)


def _codecs_encode(obj, encoding="utf-8", errors="strict"):
    # Protocol-2 pickles spell `bytes` as _codecs.encode(str, "latin1"); nothing else is honoured.
    if isinstance(obj, str) and _as_str(encoding).lower().replace("_", "-") in ("latin1", "latin-1", "utf-8", "utf8", "ascii"):
        return obj.encode(_as_str(encoding), "strict")
    return _placeholder_class("_codecs", "encode")(obj, encoding, errors)


def _py3_name(module: str, name: str) -> tuple[str, str]:
    """Python 2 spellings (protocol-2 pickles write `__builtin__`) as the default find_class maps them."""
    if (module, name) in _compat_pickle.NAME_MAPPING:
        return _compat_pickle.NAME_MAPPING[(module, name)]
    return _compat_pickle.IMPORT_MAPPING.get(module, module), name


_SAFE_BUILTINS = {
    ("builtins", "set"): set,
    ("builtins", "frozenset"): frozenset,
    ("builtins", "complex"): complex,
    ("builtins", "bytearray"): bytearray,
    ("builtins", "slice"): slice,
    ("collections", "OrderedDict"): collections.OrderedDict,
    ("_codecs", "encode"): _codecs_encode,
}


class _TorchUnpickler(pickle.Unpickler):
    """Rebuilds tensors (as lazy TensorRefs) and plain containers; everything else is a Placeholder.
    Each placeholder'd global outside BENIGN_GLOBALS is recorded in `refused` ("module.name")."""

    def __init__(self, file, label: str, load_pid: Callable, refused: dict):
        super().__init__(file, encoding="utf-8")
        self.label, self._load_pid, self.refused = label, load_pid, refused
        self._placeholders: dict[tuple, type] = {}
        rebuild = {
            "_rebuild_tensor": self._rebuild_tensor,
            "_rebuild_tensor_v2": self._rebuild_tensor_v2,
            "_rebuild_tensor_v3": self._rebuild_tensor_v3,
            "_rebuild_parameter": self._rebuild_parameter,
            "_rebuild_parameter_with_state": self._rebuild_parameter,
        }
        self._globals = {("torch._utils", k): v for k, v in rebuild.items()}
        self._globals[("torch._tensor", "_rebuild_from_type_v2")] = self._rebuild_from_type_v2
        self._globals[("torch._tensor", "_rebuild_from_type")] = self._rebuild_from_type_v2
        self._globals[("torch", "Size")] = tuple

    def find_class(self, module, name):
        module, name = _py3_name(module, name)
        key = (module, name)
        if key in self._globals:
            return self._globals[key]
        if key in _SAFE_BUILTINS:
            return _SAFE_BUILTINS[key]
        if module in _STORAGE_MODULES and name in _STORAGE_TYPES:
            return _STORAGE_TYPES[name]
        if module == "torch" and name in _TORCH_DTYPE_OBJS:
            return _TORCH_DTYPE_OBJS[name]
        if key not in self._placeholders:
            self._placeholders[key] = _placeholder_class(module, name)
            if not _benign(str(module), str(name)):
                self.refused[f"{module}.{name}"] = None
        return self._placeholders[key]

    def persistent_load(self, pid):
        return self._load_pid(pid)

    # -- rebuild functions: signatures as in torch._utils
    def _tensor(self, storage, offset, size, stride, dtype=None):
        if not isinstance(storage, _Storage):
            raise damaged(self.label, f"a tensor was pickled with storage {storage!r:.80}; corrupt or not a tensor checkpoint")
        if not isinstance(offset, int):
            raise damaged(self.label, f"a tensor's storage offset is {offset!r:.80}; corrupt")
        shape, stride = _shape(size, self.label, "size"), _shape(stride, self.label, "stride")
        if len(shape) != len(stride):
            raise damaged(self.label, f"a tensor has size {shape} but stride {stride}; corrupt")
        return TensorRef(storage, int(offset), shape, stride, dtype if dtype is not None else storage.dtype)

    def _rebuild_tensor(self, storage, storage_offset, size, stride):
        return self._tensor(storage, storage_offset, size, stride)

    def _rebuild_tensor_v2(self, storage, storage_offset, size, stride, requires_grad=False, backward_hooks=None, metadata=None):
        return self._tensor(storage, storage_offset, size, stride)

    def _rebuild_tensor_v3(self, storage, storage_offset, size, stride, requires_grad, backward_hooks, dtype, metadata=None):
        if not isinstance(dtype, _TorchDType):
            raise MWMError(f"{self.label}: a tensor has dtype {dtype!r:.80}, which load_torch does not know")
        return self._tensor(storage, storage_offset, size, stride, dtype.dtype)

    @staticmethod
    def _rebuild_parameter(data, requires_grad=False, backward_hooks=None, state=None):
        return data

    @staticmethod
    def _rebuild_from_type_v2(func, new_type, args, state=None):
        # A tensor subclass: rebuild the plain tensor; the subclass and its state are dropped.
        return func(*args)


# ---------------------------------------------------------------------------- load_torch
def _unpickle_torch(buf, label: str, refused: dict, verify: bool) -> tuple[Any, list]:
    """Unpickle a torch file held in `buf` (mmap or bytes) -> (object with TensorRefs, resources)."""
    head = bytes(buf[:512])
    if head[:4] == b"PK\x03\x04" or head[:4] == b"PK\x05\x06":
        return _unpickle_zip(buf, label, refused, verify)
    if len(head) >= 262 and head[257:262] == b"ustar":
        raise MWMError(
            f"{label}: this is torch's oldest (tar) format, which load_torch does not read;"
            " re-save it with a current torch.save"
        )
    if head[:1] == b"\x80" or head[:1] in (b"(", b"K", b"J", b"L", b"I"):
        return _unpickle_legacy(buf, label, refused)
    raise MWMError(f"{label}: not a PyTorch checkpoint (neither torch's zip archive nor its legacy format)")


def _unpickle_zip(buf, label: str, refused: dict, verify: bool):
    try:
        zf = zipfile.ZipFile(io.BytesIO(buf) if isinstance(buf, bytes) else _MmapFile(buf))
    except ZIP_ERRORS as e:
        raise damaged(label, f"truncated or corrupt zip archive: {e}") from None
    names = zf.namelist()
    pkls = sorted((n for n in names if n == "data.pkl" or n.endswith("/data.pkl")), key=lambda n: n.count("/"))
    if not pkls:
        raise MWMError(f"{label}: a zip archive without data.pkl is not a torch.save file")
    prefix = pkls[0][: -len("data.pkl")]
    container = _ZipContainer(label, buf, zf, prefix, "little", verify)
    if f"{prefix}byteorder" in names:
        container.byteorder = container._read_member(f"{prefix}byteorder").decode("ascii", "replace").strip()
        if container.byteorder not in ("little", "big"):
            raise damaged(label, f"unknown byteorder record {container.byteorder!r:.40}")
    storages: dict[str, _Storage] = {}

    def load_pid(pid):
        if not isinstance(pid, tuple) or len(pid) != 5 or _as_str(pid[0]) != "storage":
            raise damaged(label, f"unexpected persistent id {pid!r:.80} in data.pkl; corrupt")
        _, stype, key, _location, numel = pid
        key = _as_str(key)
        if not isinstance(stype, _StorageType) or not isinstance(numel, int) or numel < 0:
            raise MWMError(
                f"{label}: storage {key!r:.40} has type {stype!r:.60} and size {numel!r:.40}, which load_torch does "
                "not know"
            )
        st = storages.get(key)
        if st is None:
            st = storages[key] = _Storage(container, key, stype.dtype, int(numel))
        elif st.dtype != stype.dtype:
            raise damaged(label, f"storage {key!r:.40} is used as both {st.dtype} and {stype.dtype}; corrupt")
        return st

    pkl = container._read_member(pkls[0])  # zipfile checks its CRC
    obj = _run_unpickler(io.BytesIO(pkl), label, load_pid, refused)
    return obj, [zf]


def _unpickle_legacy(buf, label: str, refused: dict):
    f = io.BytesIO(buf) if isinstance(buf, bytes) else _MmapFile(buf)

    def plain(what):
        return _run_unpickler(f, label, lambda pid: _bad_pid(pid, label), refused, what)

    try:
        magic = plain("magic number")
    except MWMError:
        magic = None
    if magic != _LEGACY_MAGIC:
        raise MWMError(
            f"{label}: not a PyTorch checkpoint (a pickle without torch's magic number;"
            " torch.load would refuse it too)"
        )
    protocol = plain("protocol version")
    if protocol != _LEGACY_PROTOCOL:
        raise damaged(label, f"legacy torch protocol {protocol!r:.40} is not supported (expected {_LEGACY_PROTOCOL})")
    plain("system info")  # torch writes legacy storages little-endian on every host, whatever this says
    roots: dict[str, tuple] = {}
    container = _LegacyContainer(label, buf)
    views: dict[tuple, _Storage] = {}

    def load_pid(pid):
        if not isinstance(pid, tuple) or not pid:
            raise damaged(label, f"unexpected persistent id {pid!r:.80}; corrupt")
        kind = _as_str(pid[0])
        if kind == "module" and len(pid) == 4:  # torch.save(model) keeps module source text: never run
            refused["torch.serialization.module_source"] = None
            return _placeholder_class("torch.serialization", "module_source")(*pid[1:])
        if kind != "storage" or len(pid) != 6:
            raise damaged(label, f"unexpected persistent id {pid!r:.80}; corrupt")
        _, stype, root_key, _location, numel, view_meta = pid
        root_key = _as_str(root_key)
        if not isinstance(stype, _StorageType) or not isinstance(numel, int) or numel < 0:
            raise MWMError(
                f"{label}: storage {root_key!r:.40} has type {stype!r:.60} and size {numel!r:.40}, which load_torch "
                "does not know"
            )
        if root_key in roots and roots[root_key][0] != stype.dtype:
            raise damaged(label, f"storage {root_key!r:.40} is used as both {roots[root_key][0]} and {stype.dtype}; corrupt")
        roots[root_key] = (stype.dtype, int(numel))
        offset, size = 0, int(numel)
        if view_meta is not None:
            if not isinstance(view_meta, tuple) or len(view_meta) != 3:
                raise damaged(label, f"storage view {view_meta!r:.80} of storage {root_key!r:.40}; corrupt")
            _view_key, offset, size = view_meta
            if not all(isinstance(v, int) and v >= 0 for v in (offset, size)) or offset + size > numel:
                raise damaged(label, f"storage view {view_meta!r:.80} lies outside storage {root_key!r:.40}; corrupt")
        k = (root_key, offset, size)
        if k not in views:
            views[k] = _Storage(container, root_key, stype.dtype, size, offset)
        return views[k]

    obj = _run_unpickler(f, label, load_pid, refused, "object")
    keys = plain("storage key list")
    if not isinstance(keys, list):
        raise damaged(label, f"the storage key list is a {type(keys).__name__}; corrupt")
    container.index(f.tell(), [_as_str(k) for k in keys], roots)
    return obj, []


def _bad_pid(pid, label):
    raise damaged(label, f"unexpected persistent id {pid!r:.80} in a header pickle; corrupt")


def check_memo_indices(f, label: str, what: str = "data.pkl") -> None:
    """Walk the opcodes of the pickle at f's position (f is left there) without running them.

    CPython's C unpickler sizes its memo table by the largest index a PUT names, so one damaged
    LONG_BINPUT can make it allocate and clear gigabytes. A pickler numbers its memo entries
    from 0 up, so an index beyond the count of opcodes read so far is damage."""
    start = f.tell()
    try:
        for n, (op, arg, _) in enumerate(pickletools.genops(f)):
            if op.name in ("PUT", "BINPUT", "LONG_BINPUT") and arg > n:
                raise damaged(label, f"its {what} pickle names memo entry {arg} after {n} opcodes; corrupt")
    except PICKLE_ERRORS as e:  # a truncated or unknown opcode: the unpickler would stop there too
        if any(w in str(e) for w in ("exhausted", "remain", "not enough data", "no newline")):  # pickletools' words
            raise damaged(label, f"truncated file: its {what} pickle ends early") from None
        raise damaged(label, f"corrupt {what} pickle: {type(e).__name__}: {str(e):.200}") from None
    finally:
        f.seek(start)


def _run_unpickler(f, label: str, load_pid: Callable, refused: dict, what: str = "data.pkl"):
    check_memo_indices(f, label, what)
    try:
        return _TorchUnpickler(f, label, load_pid, refused).load()
    except MWMError:
        raise
    except PICKLE_ERRORS as e:
        if isinstance(e, EOFError) or "truncated" in str(e) or "ran out" in str(e).lower():
            raise damaged(label, f"truncated file: its {what} pickle ends early") from None
        raise damaged(label, f"corrupt {what} pickle: {type(e).__name__}: {str(e):.200}") from None


class _MmapFile(io.RawIOBase):
    """A read-only file object over an mmap, so zipfile/pickle read it without a second copy."""

    def __init__(self, mm):
        self.mm, self.pos = mm, 0

    def readable(self):
        return True

    def seekable(self):
        return True

    def tell(self):
        return self.pos

    def seek(self, pos, whence=0):
        pos = {0: pos, 1: self.pos + pos, 2: len(self.mm) + pos}[whence]
        if pos < 0:
            raise ValueError(f"negative seek position {pos}")
        self.pos = pos
        return self.pos

    def readinto(self, b):
        n = max(0, min(len(b), len(self.mm) - self.pos))
        b[:n] = self.mm[self.pos : self.pos + n]
        self.pos += n
        return n

    def read(self, n=-1):
        end = len(self.mm) if n is None or n < 0 else min(len(self.mm), self.pos + n)
        data = self.mm[self.pos : end]
        self.pos = max(self.pos, end)
        return data

    def readline(self, size=-1):
        end = self.mm.find(b"\n", self.pos)
        end = len(self.mm) if end < 0 else end + 1
        if size is not None and size >= 0:
            end = min(end, self.pos + size)
        data = self.mm[self.pos : end]
        self.pos = end
        return data


def _materialise(obj, memo: dict, seen: set):
    """Replace every TensorRef under obj by its array (containers are updated in place)."""
    if isinstance(obj, TensorRef):
        if id(obj) not in memo:
            memo[id(obj)] = (obj, obj.materialise())  # keep obj alive so its id is not reused
        return memo[id(obj)][1]
    if isinstance(obj, (dict, list, Placeholder)):
        if id(obj) in seen:
            return obj
        seen.add(id(obj))
        if isinstance(obj, dict):
            for k in list(obj.keys()):
                obj[k] = _materialise(obj[k], memo, seen)
        elif isinstance(obj, list):
            for i, v in enumerate(obj):
                obj[i] = _materialise(v, memo, seen)
        else:
            obj.args = _materialise(obj.args, memo, seen)
            obj.kwargs = _materialise(obj.kwargs, memo, seen)
            obj.state = _materialise(obj.state, memo, seen)
            obj.items = _materialise(obj.items, memo, seen)
            obj.dictitems = _materialise(obj.dictitems, memo, seen)
        return obj
    if type(obj) is tuple:
        return tuple(_materialise(v, memo, seen) for v in obj)
    return obj


def load_torch(path, select: str | Callable[[Any], bool] | None = None, *, strict: bool = False,
               verify: bool = True):
    """Read a `torch.save` file without torch -> its object with every tensor as a numpy array.

    path: a zip-format (torch >= 1.6) or legacy-format file, saved on any device (the storage
      location, e.g. 'cuda:0', is ignored: everything loads on the CPU).
    select: None reads everything; a str returns only that top-level entry (`select="ema"` ->
      the EMA state_dict); a callable is a predicate on top-level keys and returns the dict of
      the entries it keeps. Only the returned tensors are read from disk.
    strict: refuse (MWMError) a file whose pickle names any global outside the allow-list
      (tensors, containers, `BENIGN_GLOBALS`); otherwise those become placeholders and one
      UserWarning names them all. Nothing pickled is ever imported or called either way.
    verify: check every zip record read against its CRC-32 (the legacy format has none).
    Returns nested containers as pickled (dicts, OrderedDicts, lists, tuples); classes other than
    tensors and containers are inert `Placeholder`s. `flatten_state_dict` gives dotted keys.
    """
    path = Path(path)
    label = str(path)
    buf, resources = _open_mmap(path)
    try:
        refused: dict[str, None] = {}  # an ordered set of "module.name"
        obj, more = _unpickle_torch(buf, label, refused, verify)
        resources += more
        _report_refused(label, list(refused), strict)
        if select is not None:
            obj = _select(obj, select, label)
        try:
            out = _materialise(obj, {}, set())
        except RecursionError:
            raise damaged(label, "its pickled object is nested too deeply to be a checkpoint") from None
        del obj
        return out
    finally:
        for r in reversed(resources):
            with contextlib.suppress(BufferError, OSError, ValueError):
                r.close()


def _report_refused(label: str, names: list[str], strict: bool) -> None:
    if not names:
        return
    listed = ", ".join(names[:20]) + (f" and {len(names) - 20} more" if len(names) > 20 else "")
    if strict:
        raise MWMError(f"{label}: refused: its pickle names globals outside the allow-list ({listed}); a weights file "
                       "holds only tensors and containers. Load a file you trust with strict=False (each global "
                       "becomes an inert placeholder; nothing is imported or run)")
    warnings.warn(f"{label}: its pickle names globals outside the allow-list ({listed}); each was replaced by an "
                  "inert placeholder, nothing was imported or run (strict=True refuses such files)", UserWarning,
                  stacklevel=3)


def _select(obj, select, label: str):
    if not isinstance(obj, Mapping):
        raise MWMError(f"{label}: select={select!r} needs a dict at the top of the file, it holds a {type(obj).__name__}")
    if isinstance(select, str):
        if select not in obj:
            keys = [k for k in obj if isinstance(k, str)]
            raise MWMError(f"{label}: no top-level entry {select!r}; it has {keys[:12]}{' ...' if len(keys) > 12 else ''}")
        return obj[select]
    if callable(select):
        kept = collections.OrderedDict() if isinstance(obj, collections.OrderedDict) else {}
        for k, v in obj.items():
            if select(k):
                kept[k] = v
        return kept
    raise MWMError(f"select must be None, a top-level key or a predicate on top-level keys, got {select!r}")


def _open_mmap(path: Path) -> tuple[Any, list]:
    if not path.exists():
        raise MWMError(f"{path}: no such file; check the path")
    if path.is_dir():
        raise MWMError(f"{path}: is a folder, not a checkpoint file")
    try:
        fh = open(path, "rb")
    except OSError as e:
        raise MWMError(f"{path}: cannot open ({e.strerror})") from None
    try:
        size = os.fstat(fh.fileno()).st_size
        if size == 0:
            raise MWMError(f"{path}: empty file, not a checkpoint")
        mm = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
    except BaseException:
        fh.close()
        raise
    return mm, [fh, mm]


def flatten_state_dict(obj, prefix: str = "") -> dict[str, np.ndarray]:
    """Nested dicts/lists/tuples of arrays -> {dotted key: array} in order (non-array leaves dropped).

    {"model": {"x_embedder": {"proj.weight": a}}} -> {"model.x_embedder.proj.weight": a}; list and
    tuple items are numbered like torch's nn.Sequential.
    """
    out: dict[str, np.ndarray] = {}
    inside: set[int] = set()  # containers on the current path: a pickle may build a cycle

    def walk(x, key):
        if isinstance(x, np.ndarray):
            if key in out:
                raise MWMError(f"state dict key {key!r} occurs twice after flattening; rename one of them")
            out[key] = x
            return
        if not isinstance(x, (Mapping, list, tuple)):
            return
        if id(x) in inside:
            raise MWMError(f"state dict entry {key!r:.80} contains itself; not a state dict (a damaged file?)")
        inside.add(id(x))
        for k, v in (x.items() if isinstance(x, Mapping) else enumerate(x)):
            walk(v, f"{key}.{k}" if key else str(k))
        inside.discard(id(x))

    try:
        walk(obj, prefix)
    except RecursionError:
        raise MWMError("a state dict nested too deeply to flatten (a damaged file?)") from None
    return out
