"""A linear MCAP record scanner for ingest: one pass, one decompression per chunk, no copies.

:class:`mcap.stream_reader.StreamReader` parses every record through a stream object (several
Python calls per field) and copies each message's payload into its own ``bytes``; for a
camera-heavy recording that per-record work costs more than the decompression itself. This
scanner reads the same format (the MCAP specification's record layout) straight from buffers:

* top-level records are read one by one from the file; index and summary records (message
  index, chunk index, statistics, attachments, ...) are skipped with a seek, never parsed;
* a chunk is read whole, decompressed once (``zstandard`` / ``lz4`` as :mod:`mcap` uses them),
  its CRC checked over the decompressed records (the check MCAP defines for chunk content), and
  its records parsed with :func:`struct.unpack_from`; message payloads are ``memoryview``
  slices of the decompressed buffer (no copy per message);
* the few small records that carry metadata (header, schema, channel, metadata, footer, data
  end) are parsed by :mod:`mcap`'s own record classes.

A chunk's records are parsed completely before any is returned, so a chunk is taken or skipped
as a whole. A torn record at the end of a truncated file raises :class:`TruncatedRecord` with
the byte offset where the last complete record ended.
"""

from __future__ import annotations

import io
import struct
import threading
from collections.abc import Callable, Iterator
from typing import IO, Any

import numpy as np

_crc32: Callable[[Any], int]
try:
    # ISA-L's CRC-32 (same polynomial and values as zlib's, ~10x faster on large buffers): the
    # chunk CRC covers every byte of the recording, so it is a large share of the scan
    from isal.isal_zlib import crc32 as _crc32  # type: ignore[import-not-found,no-redef,unused-ignore]
except ImportError:  # optional: zlib gives the same values
    from zlib import crc32 as _crc32

OP_HEADER = 0x01
OP_FOOTER = 0x02
OP_SCHEMA = 0x03
OP_CHANNEL = 0x04
OP_MESSAGE = 0x05
OP_CHUNK = 0x06
OP_METADATA = 0x0C
OP_DATA_END = 0x0F

_REC = struct.Struct("<BQ")  # opcode, record length
_MSG = struct.Struct("<HIQ")  # channel id, sequence, log time (publish time follows, unused)
_CHUNK = struct.Struct("<QQQII")  # start, end, uncompressed size, uncompressed crc, compression length
_U64 = struct.Struct("<Q")
_MSG_HEAD = 2 + 4 + 8 + 8  # fixed fields before a message's payload

# parsed by mcap's record classes (small, rare records whose fields matter)
_PARSED = (OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_METADATA, OP_DATA_END)


class TruncatedRecord(Exception):
    """The file ends inside a record; ``offset`` is where the last complete record ended."""

    def __init__(self, offset: int, detail: str) -> None:
        super().__init__(f"{detail} at byte offset {offset}")
        self.offset = offset
        self.detail = detail


class BadChunk(Exception):
    """A chunk whose content cannot be trusted (CRC mismatch, bad compression or records)."""

    def __init__(self, detail: str, crc: bool) -> None:
        super().__init__(detail)
        self.crc = crc


def _record_class(op: int) -> Any:
    from mcap.records import Channel, DataEnd, Footer, Header, Metadata, Schema

    return {
        OP_HEADER: Header,
        OP_FOOTER: Footer,
        OP_SCHEMA: Schema,
        OP_CHANNEL: Channel,
        OP_METADATA: Metadata,
        OP_DATA_END: DataEnd,
    }[op]


def parse_record(op: int, body: bytes | memoryview) -> Any:
    """One header/schema/channel/metadata/footer/data-end record, parsed by :mod:`mcap`."""
    from mcap.data_stream import ReadDataStream

    return _record_class(op).read(ReadDataStream(io.BytesIO(body)))


_LOCAL = threading.local()


def _chunk_buffer(size: int) -> bytearray:
    """A buffer of at least ``size`` bytes for a chunk's decompressed records, reused from this
    thread's last two when no view of one is alive.

    A fresh multi-megabyte buffer per chunk is faulted in page by page as the decompressor
    writes it: on the ingest bench that was ~2900 page faults per 34 MB log, against 190 with
    reuse (``perf stat -e page-faults``). Reuse is safe because a ``bytearray`` knows its
    exports: resizing one that any memoryview (a message payload, a slice of one, a numpy or
    Arrow buffer made from one) still refers to raises :class:`BufferError`, and then the next
    buffer, or a new one, is taken. Two are kept, since the caller usually still holds the last
    record of the previous chunk while the next one is read."""
    pool: list[bytearray] | None = getattr(_LOCAL, "chunks", None)
    if pool is None:
        pool = _LOCAL.chunks = []
    for buf in pool:
        if len(buf) >= size:
            try:
                buf.append(0)  # a resize: refused while a view exists
                del buf[-1]
                return buf
            except BufferError:
                continue
    buf = bytearray(size + (size >> 3))  # headroom, so that slightly larger chunks fit
    if len(pool) >= 2:
        pool.pop(0)
    pool.append(buf)
    return buf


def _zstd() -> Any:
    """This thread's zstd decompressor: one per thread (they are not thread-safe), reused for
    every chunk, as a new one costs about as much as decompressing a small chunk."""
    d = getattr(_LOCAL, "zstd", None)
    if d is None:
        import zstandard

        d = _LOCAL.zstd = zstandard.ZstdDecompressor()
    return d


def decompress(compression: str, data: memoryview, size: int) -> bytes | memoryview:
    """A chunk's records, uncompressed (``size`` bytes as its header says), in a buffer of their
    own (``data`` may be a view into a read buffer that is reused for the next chunk); zstd
    chunks into a reused buffer (:func:`_chunk_buffer`), whose view is returned."""
    if compression == "":
        return bytes(data)
    if compression == "zstd":
        out = memoryview(_chunk_buffer(size))[:size]
        with _zstd().stream_reader(data, closefd=False) as reader:
            pos = 0
            while pos < size:
                n = reader.readinto(out[pos:])
                if n == 0:
                    break
                pos += n
            if pos < size or reader.read(1):
                raise BadChunk(
                    f"chunk decompresses to {'fewer' if pos < size else 'more'} bytes than its "
                    f"header says ({size})",
                    crc=False,
                )
        return out
    if compression == "lz4":
        import lz4.frame

        return lz4.frame.decompress(data)  # type: ignore[no-any-return]
    raise BadChunk(f"unsupported chunk compression {compression!r}", crc=False)


def chunk_records(body: bytes | memoryview, validate_crc: bool = True) -> list[tuple[Any, ...]]:
    """The records of one chunk record body: ``(OP_MESSAGE, channel_id, log_time, payload)``
    with ``payload`` a memoryview, or ``(op, parsed record)`` for schemas and channels.

    Raises :class:`BadChunk` when the CRC does not match or the records do not tile the
    decompressed data."""
    mv = memoryview(body)
    try:
        _, _, size, crc, clen = _CHUNK.unpack_from(body, 0)
        p = _CHUNK.size
        compression = bytes(mv[p : p + clen]).decode()
        p += clen
        (rlen,) = _U64.unpack_from(body, p)
        p += 8
    except (struct.error, UnicodeDecodeError) as e:
        raise BadChunk(f"malformed chunk header ({e})", crc=False) from e
    if p + rlen > len(body):
        raise BadChunk("chunk records run past the chunk", crc=False)
    try:
        data = decompress(compression, mv[p : p + rlen], size)
    except BadChunk:
        raise
    except Exception as e:  # noqa: BLE001 - any decompressor failure means a damaged chunk
        raise BadChunk(f"chunk does not decompress ({type(e).__name__}: {e})", crc=False) from e
    if len(data) != size:
        raise BadChunk(f"chunk decompresses to {len(data)} bytes, its header says {size}", crc=False)
    # crc 0 means "not computed" (MCAP specification)
    if validate_crc and crc != 0 and _crc32(data) != crc:
        raise BadChunk("bad CRC", crc=True)
    view = memoryview(data)
    out: list[tuple[Any, ...]] = []
    i, n = 0, len(view)
    unpack_rec, unpack_msg = _REC.unpack_from, _MSG.unpack_from
    try:
        while i < n:
            op, ln = unpack_rec(view, i)
            start, end = i + 9, i + 9 + ln
            if end > n:
                raise BadChunk(f"record at chunk offset {i} runs past the chunk", crc=False)
            if op == OP_MESSAGE:
                if ln < _MSG_HEAD:
                    raise BadChunk(f"message record at chunk offset {i} too short", crc=False)
                ch, _, log_time = unpack_msg(view, start)
                out.append((OP_MESSAGE, ch, log_time, view[start + _MSG_HEAD : end]))
            elif op in (OP_SCHEMA, OP_CHANNEL):
                try:
                    out.append((op, parse_record(op, view[start:end])))
                except Exception as e:  # noqa: BLE001 - a malformed record makes the chunk unusable
                    raise BadChunk(
                        f"malformed record at chunk offset {i} ({type(e).__name__})", crc=False
                    ) from e
            i = end  # other record types inside a chunk are skipped (MCAP: readers ignore unknown ones)
    except struct.error as e:
        raise BadChunk(f"malformed chunk records ({e})", crc=False) from e
    return out


def scan(f: IO[bytes], size: int) -> Iterator[tuple[Any, ...]]:
    """Top-level records of an MCAP file opened at offset 0 (magic already checked by the caller).

    Yields ``(OP_MESSAGE, channel_id, log_time, payload)`` for messages (those in chunks
    included), ``(op, parsed record)`` for header/schema/channel/metadata/footer/data end and
    ``(OP_CHUNK, BadChunk, end_offset)`` for a chunk that was skipped. Stops after the footer.
    The file position after each yielded record's container is ``f.tell()``.
    """
    f.seek(8)
    pos = 8
    read = f.read
    # compressed chunk bodies are read into one reused buffer (a fresh multi-megabyte bytes per
    # chunk costs page faults); only the decompressed records outlive the next read
    buf = np.empty(0, np.uint8)
    while True:
        head = read(9)
        if len(head) < 9:
            if not head:
                raise TruncatedRecord(pos, "file ends without a footer")
            raise TruncatedRecord(pos, "torn record header")
        op, ln = _REC.unpack(head)
        end = pos + 9 + ln
        if end > size:
            raise TruncatedRecord(pos, "record runs past the end of the file")
        if op == OP_CHUNK:
            if len(buf) < ln:
                # uninitialised (a bytearray is zero-filled first: megabytes of memset per
                # chunk size seen), with headroom so that slightly larger chunks fit
                buf = np.empty(ln + (ln >> 3), np.uint8)
            body = buf.data[:ln]
            if f.readinto(body) < ln:  # type: ignore[attr-defined]
                raise TruncatedRecord(pos, "torn chunk")
            pos = end
            try:
                recs = chunk_records(body)
            except BadChunk as e:
                yield (OP_CHUNK, e, end)
                continue
            yield from recs
        elif op == OP_MESSAGE:
            raw = read(ln)
            if len(raw) < ln or ln < _MSG_HEAD:
                raise TruncatedRecord(pos, "torn message")
            pos = end
            ch, _, log_time = _MSG.unpack_from(raw, 0)
            yield (OP_MESSAGE, ch, log_time, memoryview(raw)[_MSG_HEAD:])
        elif op in _PARSED:
            rec = read(ln)
            if len(rec) < ln:
                raise TruncatedRecord(pos, "torn record")
            pos = end
            yield (op, parse_record(op, rec))
            if op == OP_FOOTER:
                return
        else:
            # indexes, statistics, attachments: not needed to build the log
            f.seek(ln, io.SEEK_CUR)
            pos = end
