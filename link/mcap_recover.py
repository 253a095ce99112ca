"""Salvaging torn and damaged MCAP logs (`covert recover`; `link.mcap_io.recover` calls this).

The file is read as bytes (mmap) and parsed record by record with the mcap library's own record
readers; every chunk's CRC is checked. Where no valid record starts (16 zero bytes in the middle,
a torn tail, a zero-filled end after a crash) the scan looks for the next byte that starts a valid
chunk or metadata record and goes on from there, so damage costs the chunks it hits, not the rest.
"""
from __future__ import annotations

import mmap
import os
import struct
import tempfile
from io import BytesIO
from typing import Any

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, Message, Metadata, Schema
from mcap.stream_reader import breakup_chunk
from mcap.writer import Writer

from link.mcap_io import MCAP_MAGIC, PROFILE, LogReadError

_OPCODES = {int(o): o for o in Opcode}
_READERS: dict[int, Any] = {Opcode.SCHEMA: Schema, Opcode.CHANNEL: Channel, Opcode.CHUNK: Chunk, Opcode.METADATA: Metadata}
_SKIP_OK = {Opcode.HEADER, Opcode.MESSAGE_INDEX, Opcode.CHUNK_INDEX, Opcode.ATTACHMENT, Opcode.ATTACHMENT_INDEX,
            Opcode.STATISTICS, Opcode.METADATA_INDEX, Opcode.SUMMARY_OFFSET, Opcode.DATA_END}
_CHUNK_FIXED = 8 + 8 + 8 + 4 + 4  # start, end, uncompressed size, crc, compression length
_FOOTER = object()  # what the scan yields for the footer: the writer finished the file


def _parse_at(buf, pos: int, n: int):
    """The record at buf[pos]: (records it holds, end) -- a chunk's contents CRC-checked -- or
    None when no valid record starts there. The footer ends the file: ([], n)."""
    if pos + 9 > n:
        return None
    op = buf[pos]
    (length,) = struct.unpack_from("<Q", buf, pos + 1)
    end = pos + 9 + length
    if op not in _OPCODES or end > n:
        return None
    if op == Opcode.FOOTER:
        return [_FOOTER], n
    if op == Opcode.CHUNK:  # cheap shape checks before decompressing anything
        if length < _CHUNK_FIXED + 8:
            return None
        (clen,) = struct.unpack_from("<I", buf, pos + 9 + _CHUNK_FIXED - 4)
        if clen > 16 or length != _CHUNK_FIXED + clen + 8 + struct.unpack_from("<Q", buf, pos + 9 + _CHUNK_FIXED + clen)[0]:
            return None
    cls = _READERS.get(op)
    if cls is None:
        return ([], end) if op in _SKIP_OK else None
    try:
        stream = ReadDataStream(BytesIO(bytes(buf[pos + 9:end])))
        rec = cls.read(stream)
        if stream.count != length:
            return None
        if isinstance(rec, Chunk):
            if rec.compression not in ("", "lz4", "zstd"):
                return None
            return breakup_chunk(rec, validate_crc=True), end
        return [rec], end
    except Exception:  # a damaged record fails in many ways (struct, lz4/zstd, CRC, UTF-8, EOF)
        return None


def _scan_records(buf, n: int, counts: dict):
    """Every valid record of an MCAP file in buf[:n] (past its magic), in file order. A stretch
    that holds no valid record (damage, a torn tail) is skipped to the next valid chunk or
    metadata record: counted in `damaged` / `skipped_bytes`."""
    pos = len(MCAP_MAGIC)
    while pos < n:
        got = _parse_at(buf, pos, n)
        if got is not None:
            recs, pos = got
            yield from recs
            continue
        bad = pos
        pos += 1
        while pos < n:
            a, b = buf.find(b"\x06", pos, n), buf.find(b"\x0c", pos, n)
            cand = min(x for x in (a, b, n) if x >= 0)
            pos = cand
            if pos >= n or _parse_at(buf, pos, n) is not None:
                break
            pos += 1
        counts["damaged"] += 1
        counts["skipped_bytes"] += pos - bad
        counts["torn_tail"] = pos >= n
        if counts["error"] is None:
            counts["error"] = f"no valid record at byte {bad}"


def _same_file(a: str, b: str) -> bool:
    """Whether two paths name the same file (links resolved, inodes compared)."""
    if os.path.realpath(a) == os.path.realpath(b):
        return True
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def recover(src, dst) -> dict:
    """Copy every valid chunk of a torn or damaged MCAP file `src` into a finished file `dst`.

    The file is scanned record by record; where a record does not check out (a bad CRC, bad
    compression, a wrong length: damage or a torn tail) the scan skips to the next valid chunk and
    goes on, so damage in the middle costs the chunks it hits, not the rest. Schemas and channels
    are taken from wherever they are found (a damaged chunk's channels also sit in the summary of
    a finished file). `dst` is written to a temporary file beside it and renamed at the end; it
    must not be `src` by any path (links and hard links included). Raises LogReadError for a
    source that is no MCAP, ValueError for a bad `dst`. Returns counts: `messages`, `per_topic`,
    `metadata`, `truncated` (True when anything was skipped), `damaged` (stretches skipped),
    `skipped_bytes`, `torn_tail` (the last stretch ran to the end of the file), `orphans` (messages whose channel was never found), `first_t_ns` /
    `last_t_ns`, `error` (what was met first).
    """
    src_s, dst_s = os.fspath(src), os.fspath(dst)
    if not os.path.exists(src_s):
        raise FileNotFoundError(f"no log at {src_s!r}")
    if not os.path.isfile(src_s):
        raise LogReadError(f"{src_s!r} is not a file, expected an MCAP log")
    with open(src_s, "rb") as f:
        if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            raise LogReadError(f"{src_s!r} is not an MCAP log (no MCAP magic at its start): nothing to recover")
    if os.path.isdir(dst_s) or dst_s.endswith(os.sep):
        raise ValueError(f"recover: the output {dst_s!r} is a folder; give a file path such as "
                         f"{os.path.join(dst_s, 'recovered.mcap')!r}")
    if _same_file(src_s, dst_s):
        raise ValueError(f"recover: the output {dst_s!r} is the input log itself (by another path or link); "
                         "it must be a different file from the input")
    folder = os.path.dirname(os.path.abspath(dst_s))
    if not os.path.isdir(folder):
        raise ValueError(f"recover: cannot write {dst_s!r}: the folder {folder!r} does not exist")
    counts: dict[str, Any] = {"messages": 0, "per_topic": {}, "metadata": 0, "truncated": False, "damaged": 0,
                              "skipped_bytes": 0, "torn_tail": False, "orphans": 0, "first_t_ns": None, "last_t_ns": None, "error": None}
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    new_schema: dict[int, int] = {}
    new_channel: dict[int, int] = {}
    pending: list[Message] = []
    try:
        tmp = tempfile.NamedTemporaryFile(prefix=".recover-", suffix=".mcap", dir=folder, delete=False)
    except OSError as e:
        raise ValueError(f"recover: cannot write in {folder!r}: {e.strerror or e}") from None

    def put(w: Writer, rec: Message) -> bool:
        ch = channels.get(rec.channel_id)
        if ch is None:
            return False
        if ch.id not in new_channel:
            sid = 0
            if ch.schema_id:
                s = schemas.get(ch.schema_id)
                if s is None:
                    return False
                if ch.schema_id not in new_schema:
                    new_schema[ch.schema_id] = w.register_schema(s.name, s.encoding, s.data)
                sid = new_schema[ch.schema_id]
            new_channel[ch.id] = w.register_channel(ch.topic, ch.message_encoding, sid, ch.metadata)
        w.add_message(new_channel[ch.id], rec.log_time, rec.data, rec.publish_time, rec.sequence)
        counts["messages"] += 1
        counts["per_topic"][ch.topic] = counts["per_topic"].get(ch.topic, 0) + 1
        t = int(rec.log_time)
        counts["first_t_ns"] = t if counts["first_t_ns"] is None else min(t, counts["first_t_ns"])
        counts["last_t_ns"] = t if counts["last_t_ns"] is None else max(t, counts["last_t_ns"])
        return True

    try:
        with open(src_s, "rb") as f, tmp:
            size = os.fstat(f.fileno()).st_size
            buf = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) if size else b""
            try:
                w = Writer(tmp, chunk_size=256 * 1024)
                w.start(profile=PROFILE, library="covert-cu link.mcap_io recover")
                finished = False
                for rec in _scan_records(buf, size, counts):
                    if rec is _FOOTER:
                        finished = True
                    elif isinstance(rec, Schema):
                        schemas.setdefault(rec.id, rec)
                    elif isinstance(rec, Channel):
                        channels.setdefault(rec.id, rec)
                    elif isinstance(rec, Metadata):
                        w.add_metadata(rec.name, rec.metadata)
                        counts["metadata"] += 1
                    elif isinstance(rec, Message):
                        if pending or not put(w, rec):
                            pending.append(rec)  # its channel may come later (the summary repeats them)
                            if len(pending) > 100_000:  # an orphan flood: keep memory bounded
                                pending = [m for m in pending if not put(w, m)][-50_000:]
                pending = [m for m in pending if not put(w, m)]
                counts["orphans"] = len(pending)
                if not finished and not counts["torn_tail"]:  # it ends on a record boundary, unfinished
                    counts["torn_tail"] = True
                    counts["damaged"] += 1
                    if counts["error"] is None:
                        counts["error"] = "no footer: the writer did not finish the file"
                w.finish()
            finally:
                if isinstance(buf, mmap.mmap):
                    buf.close()
        os.replace(tmp.name, dst_s)
    except BaseException as e:
        try:
            os.unlink(tmp.name)
        except OSError:
            pass
        if isinstance(e, OSError):
            raise ValueError(f"recover: cannot write {dst_s!r}: {e.strerror or e}") from None
        raise
    counts["truncated"] = counts["damaged"] > 0
    return counts
