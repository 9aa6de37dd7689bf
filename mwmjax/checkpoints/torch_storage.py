"""The tensor data behind a torch file: storages, lazy tensors (`TensorRef`) and the containers
that locate a storage's bytes in the zip archive or the legacy stream.

Nothing is read until `TensorRef.materialise`: it checks the tensor's offset, shape and strides
against its storage, and the container checks the storage against the file (and, in a zip, the
record's CRC-32), before any byte is sliced.
"""

from __future__ import annotations

import contextlib
import io
import lzma
import mmap
import struct
import sys
import zipfile
import zlib
from typing import Any

import numpy as np

from mwmjax.checkpoints.torch_format import contiguous_strides
from mwmjax.errors import damaged

_CHUNK_BYTES = 8 << 20  # tensors are copied out of the memory map this much at a time
# A broadcast view (stride 0) may hold more elements than its storage; beyond this it is refused.
_MAX_EXPANDED_BYTES = 1 << 30
# What zipfile raises on a damaged archive or record (bad CRC, unknown or encrypted compression).
ZIP_ERRORS = (zipfile.BadZipFile, OSError, EOFError, ValueError, zlib.error, lzma.LZMAError, NotImplementedError,
              RuntimeError)


class Storage:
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

    def __init__(self, storage: Storage, offset: int, shape: tuple, stride: tuple, dtype: np.dtype):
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
        if self.stride == contiguous_strides(self.shape):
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




def _file_dtype(dt: np.dtype, byteorder: str) -> tuple[np.dtype, np.dtype | None]:
    """(dtype to read the file's bytes with, native integer dtype to convert through or None)."""
    if byteorder == sys.byteorder or dt.itemsize == 1:
        return dt, None
    if dt.type.__module__ == "numpy":  # numpy swaps floats and complex parts itself
        return dt.newbyteorder("<" if byteorder == "little" else ">"), None
    u = np.dtype(f"u{dt.itemsize}")  # ml_dtypes (bfloat16): swap as unsigned ints, then view
    return u.newbyteorder("<" if byteorder == "little" else ">"), u


class Container:
    """The bytes behind storages: a memory-mapped file or an in-memory buffer."""

    def __init__(self, label: str, buf, byteorder: str = "little"):
        self.label, self.buf, self.byteorder = label, buf, byteorder

    def locate(self, storage: Storage) -> tuple[Any, int]:
        raise NotImplementedError

    def release(self, byte_off: int, nbytes: int) -> None:
        # Drop the mapped pages just copied so resident memory holds one copy of the weights.
        if isinstance(self.buf, mmap.mmap) and hasattr(mmap, "MADV_DONTNEED") and nbytes > 0:
            start = byte_off - byte_off % mmap.PAGESIZE
            with contextlib.suppress(OSError, ValueError):
                self.buf.madvise(mmap.MADV_DONTNEED, start, byte_off + nbytes - start)


class ZipContainer(Container):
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
                self._inflated[name] = self.read_member(name)  # zipfile checks the CRC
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

    def read_member(self, name: str) -> bytes:
        info = self.infos[name]
        if info.compress_type != zipfile.ZIP_STORED and info.file_size > 1100 * info.compress_size + (1 << 16):
            raise damaged(self.label, f"record {name!r} claims to inflate {info.compress_size} bytes to "
                                      f"{info.file_size}, more than deflate can; corrupt")
        try:
            return self.zf.read(name)
        except ZIP_ERRORS as e:
            raise damaged(self.label, f"corrupt archive record {name!r}: {e}") from None


class LegacyContainer(Container):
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




class MmapFile(io.RawIOBase):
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

