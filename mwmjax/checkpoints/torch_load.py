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

import collections
import contextlib
import io
import mmap
import os
import pickle
import warnings
import zipfile
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from mwmjax.checkpoints.torch_format import LEGACY_MAGIC, LEGACY_PROTOCOL, STORAGE_DTYPES, TORCH_DTYPES
from mwmjax.checkpoints.torch_storage import (
    ZIP_ERRORS,
    LegacyContainer,
    MmapFile,
    Storage,
    TensorRef,
    ZipContainer,
)
from mwmjax.checkpoints.unpickling import (
    PICKLE_ERRORS,
    SAFE_BUILTINS,
    Placeholder,
    as_str,
    check_memo_indices,
    placeholder_class,
    py3_name,
)
from mwmjax.errors import MWMError, damaged

_STORAGE_MODULES = ("torch", "torch.cuda", "torch.storage")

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


_STORAGE_TYPES = {n: _StorageType(n, d) for n, d in STORAGE_DTYPES.items()}
_TORCH_DTYPE_OBJS = {n: _TorchDType(n, d) for n, d in TORCH_DTYPES.items()}

# ---------------------------------------------------------------------------- restricted unpickler
def _shape(x, label: str, what: str) -> tuple:
    if not isinstance(x, (tuple, list)) or not all(isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in x):
        raise damaged(label, f"a tensor's {what} is {x!r:.80}, not a tuple of non-negative ints; corrupt")
    return tuple(int(d) for d in x)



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
        module, name = py3_name(module, name)
        key = (module, name)
        if key in self._globals:
            return self._globals[key]
        if key in SAFE_BUILTINS:
            return SAFE_BUILTINS[key]
        if module in _STORAGE_MODULES and name in _STORAGE_TYPES:
            return _STORAGE_TYPES[name]
        if module == "torch" and name in _TORCH_DTYPE_OBJS:
            return _TORCH_DTYPE_OBJS[name]
        if key not in self._placeholders:
            self._placeholders[key] = placeholder_class(module, name)
            if not _benign(str(module), str(name)):
                self.refused[f"{module}.{name}"] = None
        return self._placeholders[key]

    def persistent_load(self, pid):
        return self._load_pid(pid)

    # -- rebuild functions: signatures as in torch._utils
    def _tensor(self, storage, offset, size, stride, dtype=None):
        if not isinstance(storage, Storage):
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
        zf = zipfile.ZipFile(io.BytesIO(buf) if isinstance(buf, bytes) else MmapFile(buf))
    except ZIP_ERRORS as e:
        raise damaged(label, f"truncated or corrupt zip archive: {e}") from None
    names = zf.namelist()
    pkls = sorted((n for n in names if n == "data.pkl" or n.endswith("/data.pkl")), key=lambda n: n.count("/"))
    if not pkls:
        raise MWMError(f"{label}: a zip archive without data.pkl is not a torch.save file")
    prefix = pkls[0][: -len("data.pkl")]
    container = ZipContainer(label, buf, zf, prefix, "little", verify)
    if f"{prefix}byteorder" in names:
        container.byteorder = container.read_member(f"{prefix}byteorder").decode("ascii", "replace").strip()
        if container.byteorder not in ("little", "big"):
            raise damaged(label, f"unknown byteorder record {container.byteorder!r:.40}")
    storages: dict[str, Storage] = {}

    def load_pid(pid):
        if not isinstance(pid, tuple) or len(pid) != 5 or as_str(pid[0]) != "storage":
            raise damaged(label, f"unexpected persistent id {pid!r:.80} in data.pkl; corrupt")
        _, stype, key, _location, numel = pid
        key = as_str(key)
        if not isinstance(stype, _StorageType) or not isinstance(numel, int) or numel < 0:
            raise MWMError(
                f"{label}: storage {key!r:.40} has type {stype!r:.60} and size {numel!r:.40}, which load_torch does "
                "not know"
            )
        st = storages.get(key)
        if st is None:
            st = storages[key] = Storage(container, key, stype.dtype, int(numel))
        elif st.dtype != stype.dtype:
            raise damaged(label, f"storage {key!r:.40} is used as both {st.dtype} and {stype.dtype}; corrupt")
        return st

    pkl = container.read_member(pkls[0])  # zipfile checks its CRC
    obj = _run_unpickler(io.BytesIO(pkl), label, load_pid, refused)
    return obj, [zf]


def _unpickle_legacy(buf, label: str, refused: dict):
    f = io.BytesIO(buf) if isinstance(buf, bytes) else MmapFile(buf)

    def plain(what):
        return _run_unpickler(f, label, lambda pid: _bad_pid(pid, label), refused, what)

    try:
        magic = plain("magic number")
    except MWMError:
        magic = None
    if magic != LEGACY_MAGIC:
        raise MWMError(
            f"{label}: not a PyTorch checkpoint (a pickle without torch's magic number;"
            " torch.load would refuse it too)"
        )
    protocol = plain("protocol version")
    if protocol != LEGACY_PROTOCOL:
        raise damaged(label, f"legacy torch protocol {protocol!r:.40} is not supported (expected {LEGACY_PROTOCOL})")
    plain("system info")  # torch writes legacy storages little-endian on every host, whatever this says
    roots: dict[str, tuple] = {}
    container = LegacyContainer(label, buf)
    views: dict[tuple, Storage] = {}

    def load_pid(pid):
        if not isinstance(pid, tuple) or not pid:
            raise damaged(label, f"unexpected persistent id {pid!r:.80}; corrupt")
        kind = as_str(pid[0])
        if kind == "module" and len(pid) == 4:  # torch.save(model) keeps module source text: never run
            refused["torch.serialization.module_source"] = None
            return placeholder_class("torch.serialization", "module_source")(*pid[1:])
        if kind != "storage" or len(pid) != 6:
            raise damaged(label, f"unexpected persistent id {pid!r:.80}; corrupt")
        _, stype, root_key, _location, numel, view_meta = pid
        root_key = as_str(root_key)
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
            views[k] = Storage(container, root_key, stype.dtype, size, offset)
        return views[k]

    obj = _run_unpickler(f, label, load_pid, refused, "object")
    keys = plain("storage key list")
    if not isinstance(keys, list):
        raise damaged(label, f"the storage key list is a {type(keys).__name__}; corrupt")
    container.index(f.tell(), [as_str(k) for k in keys], roots)
    return obj, []


def _bad_pid(pid, label):
    raise damaged(label, f"unexpected persistent id {pid!r:.80} in a header pickle; corrupt")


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
