"""Zero-copy reading of Foxglove ``CompressedImage`` protobuf messages.

Camera images are nearly all the bytes of a recording. Parsing them with the protobuf runtime
(:mod:`mcap_protobuf`'s classes) copies each image's ``data`` field into a new ``bytes`` and
then every field is fetched through the message object; for a six-camera log that is most of
the per-message work of an ingest. The message has four fields, so this module reads its wire
format directly (the protobuf encoding: varint tags, length-delimited fields) and returns the
image bytes as a ``memoryview`` slice of the payload, which the store hashes and writes as is.

The field numbers and types are taken from the FileDescriptorSet embedded in the MCAP schema,
not assumed: :func:`compressed_image_reader` returns None (and the caller falls back to the
protobuf runtime) when the schema is not the expected shape. The reader follows protobuf's
rules where they matter: unknown fields are skipped, for a repeated scalar field the last value
wins, a repeated sub-message (the timestamp) is merged field by field, strings must be UTF-8.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

# FieldDescriptorProto.Type values (descriptor.proto)
_TYPE_MESSAGE, _TYPE_STRING, _TYPE_BYTES = 11, 9, 12
_TIMESTAMP = ".google.protobuf.Timestamp"

WireImage = tuple[int, str, memoryview, str]
"""(timestamp in ns, 0 when unset; frame_id; image bytes; format)."""


class WireFormatError(ValueError):
    """The payload is not a valid encoding of the message."""


def _varint(buf: memoryview, i: int, n: int) -> tuple[int, int]:
    """The unsigned varint at ``buf[i]`` and the index after it."""
    shift = value = 0
    while True:
        if i >= n:
            raise WireFormatError("truncated varint")
        b = buf[i]
        i += 1
        value |= (b & 0x7F) << shift
        if b < 0x80:
            return value, i
        shift += 7
        if shift >= 70:
            raise WireFormatError("varint too long")


def _skip(buf: memoryview, i: int, n: int, wire: int) -> int:
    """The index after a field of wire type ``wire`` whose value starts at ``buf[i]``."""
    if wire == 0:
        return _varint(buf, i, n)[1]
    if wire == 1:
        i += 8
    elif wire == 2:
        ln, i = _varint(buf, i, n)
        i += ln
    elif wire == 5:
        i += 4
    else:  # groups (3, 4) are not used by proto3 messages; 6 and 7 are invalid
        raise WireFormatError(f"unsupported wire type {wire}")
    if i > n:
        raise WireFormatError("field runs past the message")
    return i


def _fields(schema_data: bytes, full_name: str) -> dict[str, Any] | None:
    """name -> FieldDescriptorProto of message ``full_name`` in a FileDescriptorSet."""
    from google.protobuf import descriptor_pb2

    fds = descriptor_pb2.FileDescriptorSet.FromString(bytes(schema_data))
    for f in fds.file:
        for m in f.message_type:
            if (f"{f.package}.{m.name}" if f.package else m.name) == full_name:
                return {fd.name: fd for fd in m.field}
    return None


def compressed_image_reader(schema_name: str, schema_data: bytes) -> Callable[[Any], WireImage] | None:
    """A parser of ``foxglove.CompressedImage`` payloads for the schema embedded in the file, or
    None when the schema is another message or lacks the expected fields (use protobuf then)."""
    if schema_name != "foxglove.CompressedImage":
        return None
    return _reader_for(bytes(schema_data))


@functools.lru_cache(maxsize=16)
def _reader_for(schema_data: bytes) -> Callable[[Any], WireImage] | None:
    """:func:`compressed_image_reader` of a ``foxglove.CompressedImage`` schema, by its bytes: a
    pure function of them, so it is built once per process and schema (every camera channel of
    a file, and every file of a multi-file ingest, shares one; reading the descriptor set is
    ~0.1 ms each time)."""
    from google.protobuf.timestamp_pb2 import Timestamp as timestamp_cls

    schema_name = "foxglove.CompressedImage"
    try:
        fields = _fields(schema_data, schema_name)
    except Exception:  # noqa: BLE001 - an unreadable descriptor: the caller's generic path decides
        return None
    if fields is None:
        return None
    want = {"timestamp": _TYPE_MESSAGE, "frame_id": _TYPE_STRING, "data": _TYPE_BYTES, "format": _TYPE_STRING}
    for name, typ in want.items():
        fd = fields.get(name)
        if fd is None or fd.type != typ or fd.label == 3:  # LABEL_REPEATED
            return None
    if fields["timestamp"].type_name != _TIMESTAMP:
        return None
    f_ts, f_frame, f_data, f_fmt = (fields[k].number for k in ("timestamp", "frame_id", "data", "format"))

    def parse(payload: Any) -> WireImage:
        buf = payload if type(payload) is memoryview else memoryview(payload)
        i, n = 0, len(buf)
        ts: Any = None
        frame: Any = b""
        fmt: Any = b""
        data = buf[0:0]
        while i < n:
            # one-byte varints (every tag here, and the short lengths) read inline, longer ones
            # (the image's length) by _varint: a call per varint was most of this function's time
            tag = buf[i]
            i += 1
            if tag >= 0x80:
                tag, i = _varint(buf, i - 1, n)
            wire = tag & 7
            if wire != 2:
                i = _skip(buf, i, n, wire)  # unknown field (ours are all length-delimited)
                continue
            if i >= n:
                raise WireFormatError("truncated varint")
            ln = buf[i]
            i += 1
            if ln >= 0x80:
                ln, i = _varint(buf, i - 1, n)
            end = i + ln
            if end > n:
                raise WireFormatError("field runs past the message")
            field = tag >> 3
            if field == f_data:
                data = buf[i:end]
            elif field == f_ts:
                # the timestamp's two varints by the protobuf runtime (one C call, where
                # decoding ~9 varint bytes in Python was half of this function's time); a
                # second occurrence merges into the first, as in ParseFromString
                if ts is None:
                    ts = timestamp_cls()
                try:
                    ts.MergeFromString(buf[i:end])
                except Exception as e:  # noqa: BLE001 - protobuf's DecodeError: a bad payload
                    raise WireFormatError(f"bad timestamp ({e})") from None
            elif field == f_frame:
                frame = buf[i:end]
            elif field == f_fmt:
                fmt = buf[i:end]
            i = end
        try:
            frame_s, fmt_s = str(frame, "utf-8"), str(fmt, "utf-8")
        except UnicodeDecodeError as e:
            raise WireFormatError(f"string field is not UTF-8 ({e})") from None
        t = ts.seconds * 1_000_000_000 + ts.nanos if ts is not None else 0
        return t, frame_s, data, fmt_s

    return parse


__all__ = ["WireFormatError", "WireImage", "compressed_image_reader"]
