"""Reading robot logs: ROS 2 MCAP (bag folder or bare ``.mcap``), ROS 2 sqlite3 bag folders and
ROS 1 ``.bag`` files, as raw messages plus a per-topic decoder.

`open_bag(path)` returns a `Bag` with

* ``topics``: ``{name: TopicInfo(name, msgtype, count)}``, every topic of the log;
* ``read_raw(topics)``: ``(topic, log_time_ns, raw)`` for the messages of those topics, in a fixed
  storage order (the same order on every call, which callers use to address messages by ordinal);
* ``decode(topic, raw)``: the deserialised message (attribute access as in ROS:
  ``msg.header.stamp.sec``, ``msg.pose.pose.position.x``, ``msg.data``);
* ``header_stamp_ns(raw)``: the ``std_msgs/Header`` stamp of a message whose first field is a
  Header (all the camera and pose types), read straight from the serialised bytes.

MCAP is read with the ``mcap`` package's record parsers and decoded with ``mcap-ros2-support``;
chunks are located through the summary's chunk index where the file has one, chunks holding none
of the wanted channels are never read, and chunk records are walked with bounds checks so a
corrupted length cannot silently truncate a message. ROS 1 bags and sqlite3 ROS 2 bags are read
with ``rosbags``. Every failure while reading ends in an `MWMError` naming the file.
"""

from __future__ import annotations

import io
import struct
import zlib
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mwmjax.errors import MWMError

MCAP_MAGIC = b"\x89MCAP0\r\n"
ROS1_MAGIC = b"#ROSBAG V2.0\n"
SQLITE_MAGIC = b"SQLite format 3\x00"

# MCAP opcodes used here (https://mcap.dev/spec).
_OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK, _OP_FOOTER = 0x03, 0x04, 0x05, 0x06, 0x02
_REC = struct.Struct("<BQ")
_MSG_HEAD = struct.Struct("<HIQQ")  # channel_id, sequence, log_time, publish_time
_CHUNK_HEAD = struct.Struct("<QQQII")  # start, end, uncompressed_size, crc, len(compression)


@dataclass(frozen=True)
class TopicInfo:
    name: str
    msgtype: str  # normalised "pkg/msg/Name"
    count: int


def normalise_msgtype(name: str) -> str:
    """`sensor_msgs/CompressedImage` and `sensor_msgs/msg/CompressedImage` → the latter."""
    parts = name.strip().split("/")
    if len(parts) == 2:
        parts = [parts[0], "msg", parts[1]]
    return "/".join(parts)


def _err(path: Path, what: str, exc: BaseException | None = None) -> MWMError:
    """An error naming the file; a library's exception text is folded onto the same line."""
    detail = ""
    if exc is not None:
        text = " ".join(str(exc).split())
        text = text if len(text) <= 160 else text[:157] + "..."
        detail = f" ({type(exc).__name__}: {text})" if text else f" ({type(exc).__name__})"
    return MWMError(f"{path}: {what}{detail}")


class Bag:
    """A readable log. Subclasses fill `topics`, `_read_raw`, `_decoder_for` and the stamp layout."""

    kind = "bag"

    def __init__(self, path: Path):
        self.path = path
        self.topics: dict[str, TopicInfo] = {}
        self._decoders: dict[str, Callable[[bytes], Any]] = {}

    def read_raw(self, topics: Sequence[str], verify: bool = True) -> Iterator[tuple[str, int, Any]]:
        """verify=False skips checksums of data an earlier call already verified."""
        try:
            yield from self._read_raw(set(topics), verify)
        except MWMError:
            raise
        except Exception as e:  # any reader failure means the file is damaged
            raise _err(self.path, f"corrupted or truncated {self.kind} data", e) from e

    def decode(self, topic: str, raw) -> Any:
        dec = self._decoders.get(topic)
        try:
            if dec is None:
                dec = self._decoders[topic] = self._decoder_for(topic)
            return dec(raw)
        except MWMError:
            raise
        except Exception as e:
            raise _err(self.path, f"cannot decode a {self.topics[topic].msgtype} message on {topic}",
                       e) from e

    def header_stamp_ns(self, raw) -> int:
        raise NotImplementedError

    def pose_fields(self, raw, msgtype: str) -> tuple:
        """(stamp_ns, x, y, qx, qy, qz, qw) of a pose message straight from its bytes, for the
        standard layouts of POSE_LAYOUTS (callers check it against `decode` once per topic)."""
        raise NotImplementedError

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # subclass hooks
    def _read_raw(self, topics: set[str], verify: bool) -> Iterator[tuple[str, int, Any]]:
        raise NotImplementedError

    def _decoder_for(self, topic: str) -> Callable[[Any], Any]:
        raise NotImplementedError


# ----------------------------------------------------------------------------- MCAP (ROS 2, CDR)


def _decompress(path: Path, compression: str, data, size: int) -> bytes | memoryview:
    if compression == "":
        return data
    if compression == "lz4":
        import lz4.frame

        out = lz4.frame.decompress(bytes(data))
    elif compression == "zstd":
        try:
            from compression import zstd  # Python >= 3.14
        except ImportError:
            from backports import zstd  # installed with rosbags
        out = zstd.decompress(bytes(data))
    else:
        raise _err(path, f"MCAP chunk compression {compression!r} is not supported (use zstd, lz4 or none)")
    if len(out) != size:
        raise _err(path, f"corrupted MCAP chunk: {len(out)} bytes after decompression, header says {size}")
    return out


class _McapFile:
    """One MCAP file: channels, schemas, counts and a bounded-memory message walk."""

    def __init__(self, path: Path):
        from mcap.exceptions import McapError
        from mcap.reader import SeekingReader

        self.path = path
        self.size = path.stat().st_size
        self._f = open(path, "rb")
        try:
            head = self._f.read(len(MCAP_MAGIC))
            self._f.seek(max(0, self.size - len(MCAP_MAGIC)))
            tail = self._f.read(len(MCAP_MAGIC))
            if head != MCAP_MAGIC:
                raise _err(path, "not an MCAP file (bad magic bytes)")
            if tail != MCAP_MAGIC or self.size < 2 * len(MCAP_MAGIC) + 9:
                raise _err(path, "truncated MCAP file: it does not end with the MCAP footer magic "
                                 "(recording interrupted? re-index it with `mcap recover`)")
            self._f.seek(0)
            try:
                summary = SeekingReader(self._f, record_size_limit=self.size).get_summary()
            except (McapError, struct.error, UnicodeDecodeError, ValueError, KeyError, EOFError) as e:
                raise _err(path, "corrupted MCAP summary section", e) from e
            self.channels: dict[int, Any] = {}
            self.schemas: dict[int, Any] = {}
            self.counts: dict[int, int] = {}
            self.chunk_indexes = []
            if summary is not None:
                self.channels = dict(summary.channels)
                self.schemas = dict(summary.schemas)
                self.chunk_indexes = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
                for ci in self.chunk_indexes:
                    if ci.chunk_start_offset + ci.chunk_length > self.size:
                        raise _err(path, "corrupted MCAP chunk index (a chunk lies past the end of the file)")
                if summary.statistics is not None:
                    self.counts = dict(summary.statistics.channel_message_counts)
            self.indexed = bool(self.chunk_indexes)
            if summary is None or summary.statistics is None or not self.channels:
                # No usable summary: learn channels and counts with one streaming pass.
                self.counts = {}
                for cid, _, _ in self.messages(None):
                    self.counts[cid] = self.counts.get(cid, 0) + 1
        except BaseException:
            self._f.close()
            raise

    def close(self):
        self._f.close()

    def messages(self, channel_ids: set[int] | None, verify: bool = True
                 ) -> Iterator[tuple[int, int, memoryview]]:
        """(channel_id, log_time_ns, data) in file order; `None` means every channel; verify:
        check chunk CRCs where the file has them."""
        if self.indexed:
            for ci in self.chunk_indexes:
                if channel_ids is not None and ci.message_index_offsets and not (
                        channel_ids & set(ci.message_index_offsets)):
                    continue  # the chunk holds none of the wanted channels
                self._f.seek(ci.chunk_start_offset)
                op, length = _REC.unpack(self._read_exact(9))
                if op != _OP_CHUNK or (ci.chunk_length and 9 + length != ci.chunk_length):
                    raise _err(self.path, f"corrupted MCAP: no chunk record at offset {ci.chunk_start_offset}")
                yield from self._chunk_messages(self._read_exact(length), channel_ids, verify)
        else:
            yield from self._stream(channel_ids, verify)

    def _read_exact(self, n: int) -> bytes:
        data = self._f.read(n)
        if len(data) != n:
            raise _err(self.path, "truncated MCAP file (a record runs past the end of the file)")
        return data

    def _stream(self, channel_ids, verify):
        from mcap.data_stream import ReadDataStream
        from mcap.records import Channel, Schema

        self._f.seek(len(MCAP_MAGIC))
        pos = len(MCAP_MAGIC)
        while True:
            op, length = _REC.unpack(self._read_exact(9))
            pos += 9
            if length > self.size - pos:
                raise _err(self.path, f"corrupted MCAP record at offset {pos - 9} (length {length})")
            body = self._read_exact(length)
            pos += length
            if op == _OP_FOOTER:
                return
            if op == _OP_CHUNK:
                yield from self._chunk_messages(body, channel_ids, verify)
            elif op == _OP_MESSAGE:
                cid, _, log_time, _ = _MSG_HEAD.unpack_from(body, 0)
                if channel_ids is None or cid in channel_ids:
                    yield cid, log_time, memoryview(body)[_MSG_HEAD.size:]
            elif op == _OP_SCHEMA:
                s = Schema.read(ReadDataStream(io.BytesIO(body)))
                self.schemas[s.id] = s
            elif op == _OP_CHANNEL:
                c = Channel.read(ReadDataStream(io.BytesIO(body)))
                self.channels[c.id] = c

    def _chunk_messages(self, body: bytes, channel_ids, verify=True):
        from mcap.data_stream import ReadDataStream
        from mcap.records import Channel, Schema

        if len(body) < _CHUNK_HEAD.size:
            raise _err(self.path, "corrupted MCAP chunk header")
        _, _, usize, crc, clen = _CHUNK_HEAD.unpack_from(body, 0)
        p = _CHUNK_HEAD.size
        if p + clen + 8 > len(body):
            raise _err(self.path, "corrupted MCAP chunk header")
        compression = bytes(body[p:p + clen]).decode("utf-8", "replace")
        p += clen
        (rlen,) = struct.unpack_from("<Q", body, p)
        p += 8
        if p + rlen != len(body):
            raise _err(self.path, "corrupted MCAP chunk (records length does not match the chunk length)")
        buf = _decompress(self.path, compression, memoryview(body)[p:], usize)
        if verify and crc != 0 and zlib.crc32(buf) != crc:
            raise _err(self.path, "corrupted MCAP chunk (CRC mismatch)")
        view = memoryview(buf)
        n, pos = len(view), 0
        while pos < n:
            if pos + 9 > n:
                raise _err(self.path, "corrupted MCAP chunk (record header cut off)")
            op, length = _REC.unpack_from(view, pos)
            pos += 9
            if length > n - pos:
                raise _err(self.path, f"corrupted MCAP chunk (a record of {length} bytes overruns the chunk)")
            if op == _OP_MESSAGE:
                if length < _MSG_HEAD.size:
                    raise _err(self.path, "corrupted MCAP chunk (message record too short)")
                cid, _, log_time, _ = _MSG_HEAD.unpack_from(view, pos)
                if channel_ids is None or cid in channel_ids:
                    yield cid, log_time, view[pos + _MSG_HEAD.size:pos + length]
            elif op == _OP_SCHEMA:
                s = Schema.read(ReadDataStream(io.BytesIO(bytes(view[pos:pos + length]))))
                self.schemas[s.id] = s
            elif op == _OP_CHANNEL:
                c = Channel.read(ReadDataStream(io.BytesIO(bytes(view[pos:pos + length]))))
                self.channels[c.id] = c
            pos += length


class McapBag(Bag):
    """ROS 2 messages in one or more MCAP files (a bag folder's files, in their recorded order)."""

    kind = "MCAP"

    def __init__(self, path: Path, files: Sequence[Path]):
        super().__init__(path)
        self.files: list[_McapFile] = []
        try:
            for f in files:
                self.files.append(_McapFile(f))
        except BaseException:
            self.close()
            raise
        counts: dict[str, int] = {}
        types: dict[str, str] = {}
        self._schema_of: dict[str, Any] = {}
        self._encoding_of: dict[str, str] = {}
        for mf in self.files:
            for cid, ch in mf.channels.items():
                schema = mf.schemas.get(ch.schema_id)
                msgtype = normalise_msgtype(schema.name) if schema is not None else "(no schema)"
                types.setdefault(ch.topic, msgtype)
                counts[ch.topic] = counts.get(ch.topic, 0) + mf.counts.get(cid, 0)
                if schema is not None:
                    self._schema_of.setdefault(ch.topic, schema)
                self._encoding_of.setdefault(ch.topic, ch.message_encoding)
        self.topics = {t: TopicInfo(t, types[t], counts[t]) for t in sorted(types)}

    def close(self):
        for mf in self.files:
            mf.close()

    def _read_raw(self, topics, verify):
        for mf in self.files:
            ids = {cid for cid, ch in mf.channels.items() if ch.topic in topics}
            if not ids:
                continue
            for cid, log_time, data in mf.messages(ids, verify):
                ch = mf.channels.get(cid)
                if ch is not None:
                    yield ch.topic, log_time, data

    def _decoder_for(self, topic):
        from mcap_ros2.decoder import DecoderFactory

        enc = self._encoding_of.get(topic)
        schema = self._schema_of.get(topic)
        if enc != "cdr" or schema is None:
            raise _err(self.path, f"topic {topic} uses message encoding {enc!r}; only ROS 2 CDR "
                                  "messages are supported in MCAP files")
        dec = DecoderFactory().decoder_for(enc, schema)
        if dec is None:
            raise _err(self.path, f"no ROS 2 decoder for schema {schema.name} ({schema.encoding})")
        return lambda raw: dec(bytes(raw))

    def header_stamp_ns(self, raw) -> int:
        return _cdr_stamp(raw)

    def pose_fields(self, raw, msgtype):
        return _cdr_pose(raw, POSE_LAYOUTS[msgtype])


# Pose message types → number of strings between the Header and the Pose (Odometry's
# child_frame_id); the Pose (position xyz, orientation xyzw as 7 float64) follows.
POSE_LAYOUTS = {"nav_msgs/msg/Odometry": 1, "geometry_msgs/msg/PoseStamped": 0,
                "geometry_msgs/msg/PoseWithCovarianceStamped": 0}


def _cdr_pose(raw, strings: int) -> tuple:
    """Plain CDR (XCDR1): values aligned to their size, relative to the end of the 4-byte
    encapsulation header."""
    if raw[0] != 0 or raw[1] not in (0, 1):
        raise ValueError(f"unsupported CDR representation {bytes(raw[:2]).hex()}")
    e = "<" if raw[1] == 1 else ">"
    sec, nsec = struct.unpack_from(e + "iI", raw, 4)
    p = 8
    for _ in range(1 + strings):
        p = (p + 3) & ~3
        (n,) = struct.unpack_from(e + "I", raw, 4 + p)
        p += 4 + n
    p = (p + 7) & ~7
    x, y, _, qx, qy, qz, qw = struct.unpack_from(e + "7d", raw, 4 + p)
    return sec * 1_000_000_000 + nsec, x, y, qx, qy, qz, qw


def _cdr_stamp(raw) -> int:
    """Header stamp of a CDR message: 4-byte encapsulation, then int32 sec, uint32 nanosec."""
    if len(raw) < 12:
        raise ValueError("message too short for a std_msgs/Header")
    little = raw[1] & 1  # representation id 0x0001 CDR_LE / 0x0003 PL_CDR_LE
    sec, nsec = struct.unpack_from("<iI" if little else ">iI", raw, 4)
    return sec * 1_000_000_000 + nsec


# ----------------------------------------------------------------------------- rosbags readers


class _RosbagsBag(Bag):
    """Shared part of the ROS 1 and ROS 2 (sqlite3 / compressed) readers from `rosbags`."""

    def _init_topics(self):
        counts: dict[str, int] = {}
        types: dict[str, str] = {}
        for c in self._reader.connections:
            types.setdefault(c.topic, normalise_msgtype(c.msgtype))
            counts[c.topic] = counts.get(c.topic, 0) + (c.msgcount or 0)
        self.topics = {t: TopicInfo(t, types[t], counts[t]) for t in sorted(types)}

    def close(self):
        try:
            self._reader.close()
        except Exception:
            pass

    def _read_raw(self, topics, verify):
        conns = [c for c in self._reader.connections if c.topic in topics]
        if not conns:
            return
        for c, t, raw in self._reader.messages(connections=conns):
            yield c.topic, t, raw


class Ros1Bag(_RosbagsBag):
    kind = "ROS 1 bag"

    def __init__(self, path: Path):
        from rosbags.rosbag1 import Reader
        from rosbags.typesys import Stores, get_typestore

        super().__init__(path)
        self._reader = Reader(path)
        try:
            self._reader.open()
        except Exception as e:
            raise _err(path, "corrupted or truncated ROS 1 bag (cannot read its index)", e) from e
        self._store = get_typestore(Stores.ROS1_NOETIC)
        self._init_topics()

    def _decoder_for(self, topic):
        msgtype = next(c.msgtype for c in self._reader.connections if c.topic == topic)
        return lambda raw: self._store.deserialize_ros1(raw, msgtype)

    def header_stamp_ns(self, raw) -> int:
        # ROS 1 Header: uint32 seq, uint32 secs, uint32 nsecs, little-endian.
        if len(raw) < 12:
            raise ValueError("message too short for a std_msgs/Header")
        sec, nsec = struct.unpack_from("<II", raw, 4)
        return sec * 1_000_000_000 + nsec

    def pose_fields(self, raw, msgtype):
        # ROS 1: no alignment; Header = seq, secs, nsecs, frame_id; strings are u32 length + bytes.
        sec, nsec = struct.unpack_from("<II", raw, 4)
        p = 12
        for _ in range(1 + POSE_LAYOUTS[msgtype]):
            (n,) = struct.unpack_from("<I", raw, p)
            p += 4 + n
        x, y, _, qx, qy, qz, qw = struct.unpack_from("<7d", raw, p)
        return sec * 1_000_000_000 + nsec, x, y, qx, qy, qz, qw


class Rosbag2Bag(_RosbagsBag):
    kind = "ROS 2 bag"

    def __init__(self, path: Path):
        from rosbags.rosbag2 import Reader
        from rosbags.typesys import Stores, get_typestore

        super().__init__(path)
        try:
            self._reader = Reader(path)
            self._reader.open()
        except Exception as e:
            raise _err(path, "cannot open ROS 2 bag", e) from e
        self._store = get_typestore(Stores.ROS2_HUMBLE)
        self._init_topics()

    def _decoder_for(self, topic):
        msgtype = next(c.msgtype for c in self._reader.connections if c.topic == topic)
        return lambda raw: self._store.deserialize_cdr(raw, msgtype)

    def header_stamp_ns(self, raw) -> int:
        return _cdr_stamp(raw)

    def pose_fields(self, raw, msgtype):
        return _cdr_pose(raw, POSE_LAYOUTS[msgtype])


# ----------------------------------------------------------------------------- opening


def bag_name(path: str | Path) -> str:
    """Trajectory name stem of a log: the folder name of a ROS 2 bag, else the file stem."""
    p = Path(path)
    stem = p.name if p.is_dir() else p.stem
    return "".join(ch if ch.isalnum() or ch in "-._" else "_" for ch in stem) or "bag"


def open_bag(path: str | Path) -> Bag:
    """A ROS 2 bag folder (metadata.yaml), a `.mcap` file or a ROS 1 `.bag` file → `Bag`."""
    p = Path(path)
    if not p.exists():
        raise MWMError(f"{p}: no such file or folder")
    if p.is_dir():
        return _open_rosbag2_folder(p)
    with open(p, "rb") as f:
        head = f.read(16)
    if head.startswith(MCAP_MAGIC):
        return McapBag(p, [p])
    if head.startswith(ROS1_MAGIC):
        return Ros1Bag(p)
    if head.startswith(b"#ROSBAG"):
        raise MWMError(f"{p}: unsupported ROS bag version {head[:13]!r} (only V2.0 bags are readable; "
                       "re-record or `rosbag fix` it)")
    if head.startswith(SQLITE_MAGIC):
        raise MWMError(f"{p}: this is the sqlite3 file of a ROS 2 bag; pass the bag folder (with its "
                       "metadata.yaml) instead")
    what = "an empty file" if not head else "not a ROS bag"
    raise MWMError(f"{p}: {what}: expected a ROS 2 bag folder (metadata.yaml + .mcap/.db3), an .mcap "
                   "file or a ROS 1 .bag file")


def _open_rosbag2_folder(p: Path) -> Bag:
    import yaml

    meta_path = p / "metadata.yaml"
    if not meta_path.is_file():
        raise MWMError(f"{p}: folder is not a ROS 2 bag (no metadata.yaml); pass the .mcap/.bag file "
                       "itself or the bag folder")
    try:
        meta = yaml.safe_load(meta_path.read_text())["rosbag2_bagfile_information"]
        storage = meta.get("storage_identifier", "")
        compression = meta.get("compression_mode", "") or ""
        rel = meta.get("relative_file_paths") or [f["path"] for f in meta.get("files", [])]
    except Exception as e:
        raise _err(meta_path, "unreadable ROS 2 bag metadata", e) from e
    if storage == "mcap" and compression in ("", "NONE", "none"):
        files = [p / r for r in rel]
        missing = [str(f) for f in files if not f.is_file()]
        if missing:
            raise MWMError(f"{p}: bag file(s) listed in metadata.yaml are missing: {', '.join(missing)}")
        return McapBag(p, files)
    # sqlite3 storage, or file/message compression: rosbags handles all of these.
    return Rosbag2Bag(p)
