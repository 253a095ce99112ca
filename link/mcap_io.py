"""MCAP recording, reading and recovery: the log contract of DESIGN.md.

Every log the CU writes holds JSON channels (message encoding `json`, schema encoding
`jsonschema`) and raw-byte channels (`/mavlink/in`, `/mavlink/out`: message encoding
`mavlink`, no schema). Raw datagrams keep their sender: each sender gets its own channel on the
topic, with the sender in the channel metadata, so a replay parses each sender's bytes with its
own parser exactly as the live run did.

Crash safety: a chunk is closed before it would pass `chunk_size` bytes (uncompressed), and the
recorder flushes (`Writer.flush()`: ends the chunk, writes it out) once `flush_interval_s` of wall
time has passed since the last flush, checked at every write. A writer killed with SIGKILL thus
loses at most the last `flush_interval_s` of messages plus the time to the next write; `recover`
salvages every complete chunk of such a file.

Write failures (a full disk, a file-size limit, a device that went away): the first OSError
while writing marks the recorder broken and is raised as `LogWriteError` (an OSError) naming the
file; later writes raise it again at once without touching the file, and `close()` then only
releases the file (what was flushed before the failure is salvaged by `recover`). `close()` raises
at most once in a recorder's life and never while the recorder is already broken.
`check_log_path(path)` probes a path before a run starts, so an unwritable one is a one-line
error before anything runs.

Times are integer nanoseconds (log time = publish time = the record's `t_ns`).

Reading: chunk CRCs are checked, and any damage is one `LogReadError` line. `require_cu_log` tells
another tool's MCAP from a CU log. Salvaging is `link.mcap_recover` (`recover` here delegates).
~460 lines, a little over the ~400 guide: the recorder, the readers and the checks of one log
contract stay together.
"""
from __future__ import annotations

import json
import os
import struct
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

from mcap.reader import make_reader
from mcap.records import Channel, Message
from mcap.writer import CompressionType, Writer

from link.records import RawRecord

_orjson: Any
try:  # orjson: ~10x faster JSON for the per-tick float arrays, numpy arrays serialised directly
    import orjson as _orjson
except ImportError:  # pragma: no cover - the stdlib does the same, slower
    _orjson = None


def _np_default(o):
    if hasattr(o, "tolist"):
        return o.tolist()
    raise TypeError(f"{type(o).__name__} is not JSON serialisable")


def dumps_json(payload) -> bytes:
    """Compact JSON bytes of a payload (dicts, lists, numbers, strings, numpy arrays/scalars)."""
    if _orjson is not None:
        return _orjson.dumps(payload, option=_orjson.OPT_SERIALIZE_NUMPY | _orjson.OPT_NON_STR_KEYS)
    return json.dumps(payload, separators=(",", ":"), default=_np_default).encode()


def loads_json(data: bytes):
    return _orjson.loads(data) if _orjson is not None else json.loads(data)

RAW_ENCODING = "mavlink"
"""Message encoding of the raw-byte topics (custom: Foxglove lists them but cannot decode)."""
CONFIG_METADATA = "covert.cu.config"
"""Name of the metadata record that holds the effective configuration."""
PROFILE = "covert"
_MSG_OVERHEAD_B = 1 + 8 + 2 + 4 + 8 + 8  # opcode, length, channel, sequence, log/publish time
_REG_OVERHEAD_B = 64  # a schema or channel record's fixed fields and length prefixes, rounded up


class LogWriteError(OSError):
    """Writing the log failed (disk full, read-only, file too large, I/O error, the file removed
    or replaced during the run); one line."""


class LogReadError(ValueError):
    """A log that cannot be read: not an MCAP file, torn, or damaged (bad CRC, bad compression,
    bad record). One line naming the file and what is wrong, with the `covert recover` hint."""


def check_log_path(path, create_folder: bool = True):
    """Probe that a log can be written at `path` before a run starts; returns it as a Path.

    The folder is created when missing (create_folder) -- an error if it cannot be -- and the file
    is opened and a few bytes written and flushed, so a read-only place, a folder that is a file
    and a full device (/dev/full) all fail here. A probe file that did not exist before is removed
    again. Raises ValueError (one line: the path and the reason).
    """
    import pathlib
    p = pathlib.Path(os.fspath(path))
    folder = p.parent if str(p.parent) else pathlib.Path(".")
    try:
        if p.is_dir():
            raise IsADirectoryError(21, "is a folder, expected a .mcap file path")
        if folder.exists() and not folder.is_dir():
            raise NotADirectoryError(20, f"Not a directory: {str(folder)!r} is a file")
        if create_folder:
            os.makedirs(folder, exist_ok=True)
        elif not folder.is_dir():
            raise FileNotFoundError(2, f"the folder {str(folder)!r} does not exist")
        existed = p.exists()
        with open(p, "ab") as f:  # append: probing an existing file does not truncate it
            if p.is_file():  # a regular file: leave its bytes as they were
                size = f.tell()
                f.write(b"\x89MCAP0\r\n")
                f.flush()
                os.fsync(f.fileno())
                f.truncate(size)
            else:  # a device (/dev/full, /dev/null): a real write shows whether it takes data
                f.write(b"\x89MCAP0\r\n")
                f.flush()
        if not existed and p.is_file():
            p.unlink()
    except OSError as e:
        raise ValueError(f"cannot write the log {str(p)!r}: {e.strerror or e}; choose another --log") from None
    return p


def _sender_text(sender) -> str:
    if sender is None:
        return ""
    if isinstance(sender, (tuple, list)):
        return ":".join(str(x) for x in sender)
    return str(sender)


def _sender_from_text(text: str):
    """Inverse of `_sender_text` for ('host', port) tuples; other strings come back unchanged."""
    if not text:
        return None
    host, sep, port = text.rpartition(":")
    if sep and port.isdigit():
        return (host, int(port))
    return text


class McapRecorder:
    """Writes records to an MCAP file. Use as a context manager; `close()` always finishes the file.

    path: the .mcap file (its folder is created). metadata: the effective configuration, a dict of
    JSON-serialisable values, stored as the `covert.cu.config` metadata record (each value JSON-encoded).
    chunk_size: bytes of uncompressed messages per chunk at most (default 256 KiB).
    flush_interval_s: wall-clock seconds between flushes (default 1 s).
    compression: "lz4" (default: half the CPU time of zstd per tick, files ~1.6x larger), "zstd"
    or "none".
    """

    def __init__(self, path, metadata: dict | None = None, chunk_size: int = 256 * 1024,
                 flush_interval_s: float = 1.0, compression: str = "lz4"):
        if chunk_size < 1024:
            raise ValueError(f"chunk_size must be at least 1024 bytes, got {chunk_size}")
        if not flush_interval_s > 0:
            raise ValueError(f"flush_interval_s must be > 0 seconds, got {flush_interval_s}")
        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
        if compression not in comp:
            raise ValueError(f"compression {compression!r} unknown: expected one of {sorted(comp)}")
        self.path = os.fspath(path)
        folder = os.path.dirname(os.path.abspath(self.path))
        try:
            os.makedirs(folder, exist_ok=True)
            self._file = open(self.path, "wb")
        except OSError as e:
            raise ValueError(f"cannot write the log {self.path!r}: {e.strerror or e}") from None
        self.chunk_size = int(chunk_size)
        self.flush_interval_s = float(flush_interval_s)
        # The writer's own threshold is a backstop; `_pending_b` closes chunks before it binds.
        self._writer = Writer(self._file, chunk_size=self.chunk_size, compression=comp[compression])
        self._writer.start(profile=PROFILE, library="covert-cu link.mcap_io")
        self._schemas: dict[str, int] = {}
        self._channels: dict[tuple[str, str], int] = {}
        self._pending_b = 0
        self._seq = 0
        self._last_flush = time.monotonic()
        self.counts: dict[str, int] = {}
        self.flushes = 0
        self._closed = False
        self.error: str | None = None  # the first write failure, once the recorder is broken
        st = os.fstat(self._file.fileno())
        self._ident = (st.st_dev, st.st_ino) if os.path.isfile(self.path) else None  # None: a device
        if metadata:
            self._writer.add_metadata(CONFIG_METADATA, {str(k): json.dumps(v, default=str) for k, v in metadata.items()})

    def add_metadata(self, name: str, metadata: dict) -> None:
        """Another metadata record, values JSON-encoded (e.g. the configuration once what it depends
        on, the discovered origin, is known mid-run). Raises LogWriteError as the writes do."""
        if self.error is not None:
            raise LogWriteError(5, self.error)
        try:
            self._writer.add_metadata(name, {str(k): json.dumps(v, default=str) for k, v in metadata.items()})
        except OSError as e:
            raise self._fail(e) from None

    @property
    def broken(self) -> bool:
        """True once a write to the file failed (see LogWriteError)."""
        return self.error is not None

    def _fail(self, e: OSError) -> LogWriteError:
        if self.error is None:
            self.error = f"writing the log {self.path!r} failed: {e.strerror or e}"
        return LogWriteError(getattr(e, "errno", None) or 5, self.error)

    # -- context manager -------------------------------------------------------------------
    def __enter__(self) -> McapRecorder:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- writing ---------------------------------------------------------------------------
    def write(self, record, t_ns: int | None = None, sender=None) -> None:
        """Write a `RawRecord` (raw bytes, its own `t_ns` unless given) or any `Record` (JSON)."""
        if isinstance(record, RawRecord):
            self.write_raw(record.topic, record.data, record.t_ns if t_ns is None else t_ns, sender)
            return
        if t_ns is None:
            t_ns = getattr(record, "t_ns", None)
            if t_ns is None:
                raise ValueError(f"record on {record.topic!r} has no t_ns: pass t_ns (integer ns)")
        self.write_json(record.topic, record.schema_name, record.json_schema, record.to_json(), t_ns)

    def write_json(self, topic: str, schema_name: str, json_schema: dict, payload: dict, t_ns: int) -> None:
        """One JSON message on `topic` with the named JSON schema."""
        data = dumps_json(payload)
        cid = self._channels.get((topic, ""))
        if cid is None:
            schema_b = b"" if schema_name in self._schemas else json.dumps(json_schema).encode()
            self._make_room(len(data) + len(schema_b) + len(schema_name) + len(topic) + 2 * _REG_OVERHEAD_B)
            try:
                sid = self._schemas.get(schema_name)
                if sid is None:
                    sid = self._writer.register_schema(schema_name, "jsonschema", schema_b)
                    self._schemas[schema_name] = sid
                cid = self._writer.register_channel(topic, "json", sid)
            except OSError as e:
                raise self._fail(e) from None
            self._channels[(topic, "")] = cid
            self._pending_b += len(schema_b) + len(schema_name) + len(topic) + 2 * _REG_OVERHEAD_B
        self._add(cid, topic, data, t_ns)

    def write_raw(self, topic: str, data: bytes, t_ns: int, sender=None) -> None:
        """Raw bytes on `topic` (no schema); `sender` ('host', port) or a string goes in the channel."""
        s = _sender_text(sender)
        cid = self._channels.get((topic, s))
        if cid is None:
            self._make_room(len(data) + len(topic) + len(s) + 2 * _REG_OVERHEAD_B)
            try:
                cid = self._writer.register_channel(topic, RAW_ENCODING, 0, {"sender": s} if s else {})
            except OSError as e:
                raise self._fail(e) from None
            self._channels[(topic, s)] = cid
            self._pending_b += len(topic) + len(s) + 2 * _REG_OVERHEAD_B
        self._add(cid, topic, bytes(data), t_ns)

    def _make_room(self, size: int) -> None:
        if self.error is not None:
            raise LogWriteError(5, self.error)
        if self._pending_b and self._pending_b + size > self.chunk_size:
            self.flush()

    def _add(self, cid: int, topic: str, data: bytes, t_ns: int) -> None:
        if self._closed:
            raise ValueError(f"the log {self.path!r} is closed")
        size = len(data) + _MSG_OVERHEAD_B
        self._make_room(size)
        t = int(t_ns)
        self._seq += 1
        if self.error is not None:
            raise LogWriteError(5, self.error)
        try:
            self._writer.add_message(cid, t, data, t, self._seq & 0xFFFFFFFF)  # sequence: write order
        except OSError as e:
            raise self._fail(e) from None
        self._pending_b += size
        self.counts[topic] = self.counts.get(topic, 0) + 1
        if time.monotonic() - self._last_flush >= self.flush_interval_s:
            self.flush()

    def _check_still_there(self) -> None:
        """Raise (the recorder broken) when the log file was removed or replaced under us: writes to
        an unlinked file succeed, and the run would end in a success with no log."""
        if self._ident is None:
            return
        try:
            st = os.stat(self.path)
            gone = (st.st_dev, st.st_ino) != self._ident
        except OSError:
            gone = True
        if gone:
            raise self._fail(FileNotFoundError(2, "the file was removed or replaced during the run"))

    def flush(self) -> None:
        """End the chunk in progress and push everything to the file (no fsync).
        Raises LogWriteError if the file does not take it, or was removed or replaced (its folder
        too) since it was opened; the recorder is then broken."""
        if self.error is not None:
            raise LogWriteError(5, self.error)
        try:
            self._writer.flush()
        except OSError as e:
            raise self._fail(e) from None
        self._check_still_there()
        self._pending_b = 0
        self._last_flush = time.monotonic()
        self.flushes += 1

    def close(self) -> None:
        """Finish the file (summary, index) and close it. Idempotent; raises LogWriteError at
        most once, only when finishing is what fails, and never for a recorder already broken
        (its error is in `error`)."""
        if self._closed:
            return
        self._closed = True
        failure = None
        if self.error is None:
            try:
                self._writer.finish()
                self._check_still_there()
            except OSError as e:
                failure = e if isinstance(e, LogWriteError) else self._fail(e)
        try:
            self._file.close()  # a broken file's buffer cannot be flushed: the OS file is closed anyway
        except OSError as e:
            if failure is None and self.error is None:
                failure = self._fail(e)
        if failure is not None:
            raise failure from None


@dataclass(frozen=True)
class LogMessage:
    """One message read back. data: a dict for JSON topics, bytes for raw ones.
    sender: the raw datagram's sender (('host', port), a string, or None).
    sequence: the order the recorder wrote it in (1, 2, ...; 0 for logs from other writers)."""

    topic: str
    t_ns: int
    data: Any
    sender: Any = None
    sequence: int = 0


def _decode(channel: Channel, message: Message) -> LogMessage:
    if channel.message_encoding == "json":
        data = loads_json(message.data)
    else:
        data = bytes(message.data)
    return LogMessage(channel.topic, int(message.log_time), data, _sender_from_text(channel.metadata.get("sender", "")),
                      int(message.sequence))


def _open_for_reading(path):
    path = os.fspath(path)
    if not os.path.exists(path):
        raise FileNotFoundError(f"no log at {path!r}")
    if os.path.isdir(path):
        raise LogReadError(f"{path!r} is a folder, expected an MCAP log file")
    return open(path, "rb")


def _damaged(path, e: BaseException) -> LogReadError:
    with open(path, "rb") as f:
        magic = f.read(len(MCAP_MAGIC)) == MCAP_MAGIC
    if not magic:
        return LogReadError(f"{path!r} is not an MCAP log (no MCAP magic at its start)")
    return LogReadError(f"{path!r} is damaged or incomplete ({type(e).__name__}: {e}); "
                        f"`covert recover {path}` salvages its good chunks")


def read_log(path, topics=None, order: str = "log_time") -> Iterator[LogMessage]:
    """Every message of a finished log, optionally only `topics` (an iterable of topic names).

    order: "log_time" (sorted by log time) or "file" (the order the recorder wrote them, which
    for a CU log is the order the live sinks saw them). Chunk CRCs are checked. Raises
    LogReadError (a ValueError, one line) for a file that is not a finished, undamaged MCAP, at
    the point the damage is met (run `covert recover` on it)."""
    if order not in ("log_time", "file"):
        raise ValueError(f"order {order!r}: expected 'log_time' or 'file'")
    path = os.fspath(path)
    with _open_for_reading(path) as f:
        try:
            reader = make_reader(f, validate_crcs=True)
            it = reader.iter_messages(topics=list(topics) if topics is not None else None,
                                      log_time_order=order == "log_time")
            for _schema, channel, message in it:
                yield _decode(channel, message)
        except Exception as e:  # damage fails in many ways (CRC, lz4/zstd, struct, JSON, EOF)
            raise _damaged(path, e) from None


MCAP_MAGIC = b"\x89MCAP0\r\n"


def log_header(path) -> tuple[str, str] | None:
    """(profile, library) from an MCAP file's header record, or None when the file is no MCAP.
    A CU log's profile is "covert"; another tool's log has its own (or "")."""
    with _open_for_reading(path) as f:
        head = f.read(8 + 9 + 4096)
    if not head.startswith(MCAP_MAGIC) or len(head) < 8 + 9 + 4 or head[8] != 0x01:
        return None
    try:
        (n,) = struct.unpack_from("<I", head, 17)
        profile = head[21:21 + n].decode("utf-8", "replace")
        (m,) = struct.unpack_from("<I", head, 21 + n)
        library = head[25 + n:25 + n + m].decode("utf-8", "replace")
    except struct.error:
        return None
    return profile, library


CU_TOPICS = ("/mavlink/in", "/cu/stats")
"""Topics every CU log has (a run that received nothing still has /cu/stats)."""


def log_topics(path) -> set[str]:
    """The topics of a finished log (from its summary: no message is read). LogReadError when it
    is not a finished, readable MCAP."""
    path = os.fspath(path)
    with _open_for_reading(path) as f:
        try:
            summary = make_reader(f).get_summary()
        except Exception as e:  # as in read_log
            raise _damaged(path, e) from None
    if summary is None:
        raise _damaged(path, EOFError("no summary section"))
    return {c.topic for c in summary.channels.values()}


def require_cu_log(path, topics: set[str] | None = None) -> set[str]:
    """Raise LogReadError (one line) unless `path` is an MCAP log recorded by the CU (it has
    /mavlink/in or /cu/stats); returns its topics (`topics`: already read, e.g. by a reader that
    also scans a torn log; default: from the finished log's summary). For `covert evaluate` /
    `replay` up front, so another tool's MCAP is a clear error, not an empty summary."""
    topics = log_topics(path) if topics is None else set(topics)
    if not topics & set(CU_TOPICS):
        profile, library = log_header(path) or ("", "")
        raise LogReadError(f"{os.fspath(path)!r} is an MCAP file written by another tool ({library or 'unnamed'}, "
                           f"profile {profile!r}), not a covert log: it has no {' or '.join(CU_TOPICS)}")
    return topics


def read_metadata(path) -> dict:
    """The effective configuration stored in a log (`covert.cu.config`), values JSON-decoded."""
    path = os.fspath(path)
    with _open_for_reading(path) as f:
        try:
            for md in make_reader(f, validate_crcs=True).iter_metadata():
                if md.name == CONFIG_METADATA:
                    return {k: json.loads(v) for k, v in md.metadata.items()}
        except Exception as e:  # as in read_log
            raise _damaged(path, e) from None
    return {}


def recover(src, dst) -> dict:
    """Copy every valid chunk of a torn or damaged MCAP file `src` into a finished file `dst`:
    `link.mcap_recover.recover` (its own module: a record-level scanner that resyncs past damage)."""
    from link.mcap_recover import recover as _recover
    return _recover(src, dst)
