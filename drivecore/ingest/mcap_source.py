"""Ingest MCAP recordings: Foxglove protobuf, ROS 2 CDR (``ros2msg``/``ros2idl``), ROS 1 and JSON.

The file is read **linearly** by :mod:`drivecore.ingest.mcap_scan` (no summary or index needed),
so a truncated file (no footer/summary) still gives every message before the damage; the byte
offset where reading stopped is reported. Chunks are decompressed and their CRC checked one by
one: a chunk with a bad CRC is skipped and counted, the rest of the file is read. Message
payloads are handed to the decoders as views into the decompressed chunk (no copy).

Decoders, chosen per schema/message encoding (REFERENCE.md 3.3):

* ``protobuf``: :class:`mcap_protobuf.decoder.DecoderFactory` (classes built from the embedded
  FileDescriptorSet, no generated code);
* ``cdr`` with ``ros2msg`` or ``ros2idl`` schemas: a rosbags typestore built from the embedded
  schema text (``mcap_ros2`` cannot read IDL);
* ``ros1``: :class:`mcap_ros1.decoder.DecoderFactory`;
* ``json``: :func:`json.loads`.

Topic roles come from the topic profile (``IngestOptions.profile``, else chosen by the header
profile and the topics present).
"""

from __future__ import annotations

import json
import logging
import struct
from collections.abc import Callable
from pathlib import Path
from typing import Any

from drivecore.errors import SourceError
from drivecore.ingest.pb_image import compressed_image_reader
from drivecore.ingest.profiles import Profile, builtin_profiles, load_profile
from drivecore.ingest.registry import IngestOptions, IngestReport, register_source
from drivecore.ingest.ros_common import (
    LogAssembler,
    dispatch,
    handler_for,
    malformed,
    needs_decode,
    wire_image_handler,
)
from drivecore.store import SceneStore

logger = logging.getLogger(__name__)

MCAP_MAGIC = b"\x89MCAP0\r\n"


def _ros2_typestore(schema_name: str, encoding: str, text: str) -> Any:
    """A rosbags typestore knowing ``schema_name`` from an embedded ros2msg / ros2idl text."""
    from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg, get_typestore

    store = get_typestore(Stores.EMPTY)
    if encoding == "ros2msg":
        types = get_types_from_msg(text, schema_name)
    else:
        types = {}
        sep = "=" * 80 + "\n"
        if text.startswith(sep + "IDL: "):
            for part in text.split(sep)[1:]:
                _, idl = part.split("\n", 1)
                types.update(get_types_from_idl(idl))
        else:
            types.update(get_types_from_idl(text))
    store.register(types)
    return store


def _json_payload(data: Any) -> Any:
    b = bytes(data)
    # json.loads(bytes) first guesses the encoding (BOMs, NUL bytes); for an object or array
    # whose second byte is not NUL the guess is UTF-8, so decode as it would, without the guess
    if b[:1] in (b"{", b"[") and b[1:2] != b"\x00":
        return json.loads(b.decode("utf-8", "surrogatepass"))
    return json.loads(b)


# protobuf decoders by (schema encoding, name, bytes), kept for the process: the message classes
# built from an embedded FileDescriptorSet depend on those bytes alone, and building them (a
# descriptor pool and its classes, ~0.2 ms a schema) was a few percent of a short log's ingest;
# a multi-file ingest (one recording split into files, a fleet's logs) shares one set. Bounded:
# oldest out first.
_PROTO_DECODERS: dict[tuple[str, str, bytes], Callable[[Any], Any]] = {}
_PROTO_DECODERS_MAX = 256


def clear_decoder_caches() -> None:
    """Forget the process's protobuf decoders (:func:`_proto_decoder`) and wire image readers
    (:func:`drivecore.ingest.pb_image.compressed_image_reader`): the next file builds its own,
    as the first file of a process does (``bench/ingest.py`` measures every ingest so, since the
    bare library read builds its decoders for every file)."""
    from drivecore.ingest.pb_image import _reader_for

    _PROTO_DECODERS.clear()
    _reader_for.cache_clear()


def _proto_decoder(schema: Any) -> Callable[[Any], Any] | None:
    """A protobuf decoder (payload -> message) for an MCAP schema record, cached by content."""
    from mcap_protobuf.decoder import DecoderFactory as ProtoFactory

    key = (str(schema.encoding), str(schema.name), bytes(schema.data))
    dec = _PROTO_DECODERS.get(key)
    if dec is None:
        # a factory of its own: its cache is keyed by the schema id, which is per file
        dec = ProtoFactory().decoder_for("protobuf", schema)
        if dec is None:
            return None
        if len(_PROTO_DECODERS) >= _PROTO_DECODERS_MAX:
            _PROTO_DECODERS.pop(next(iter(_PROTO_DECODERS)), None)
        _PROTO_DECODERS[key] = dec
    return dec


class _Decoders:
    """Decoder per (schema id, message encoding), built on first use; None when undecodable."""

    def __init__(self) -> None:
        from mcap_ros1.decoder import DecoderFactory as Ros1Factory

        self.ros1 = Ros1Factory()
        self.cache: dict[tuple[int, str], Any] = {}
        self.errors: dict[tuple[int, str], str] = {}

    def get(self, schema: Any, encoding: str) -> Any:
        key = (schema.id if schema is not None else 0, encoding)
        if key in self.cache:
            return self.cache[key]
        dec: Callable[[bytes], Any] | None = None
        try:
            # payloads arrive as memoryviews into the chunk buffer: protobuf parses them as they
            # are, the other decoders get bytes
            if encoding == "json":
                dec = _json_payload
            elif encoding == "protobuf" and schema is not None:
                dec = _proto_decoder(schema)
            elif encoding == "ros1":
                ros1 = self.ros1.decoder_for(encoding, schema)
                if ros1 is not None:

                    def _ros1(data: Any, _d: Any = ros1) -> Any:
                        return _d(bytes(data))

                    dec = _ros1
            elif encoding == "cdr" and schema is not None and schema.encoding in ("ros2msg", "ros2idl"):
                name = schema.name if "/msg/" in schema.name else schema.name.replace("/", "/msg/", 1)
                store = _ros2_typestore(name, schema.encoding, schema.data.decode())

                def _cdr(data: Any, _s: Any = store, _n: str = name) -> Any:
                    return _s.deserialize_cdr(bytes(data), _n)

                dec = _cdr

        except Exception as e:  # a broken embedded schema makes that channel undecodable, not the log
            self.errors[key] = f"{type(e).__name__}: {e}"
            dec = None
        self.cache[key] = dec
        return dec


def _choose_profile(header_profile: str, channels: list[tuple[str, str]], options: IngestOptions) -> Profile:
    if options.profile:
        return load_profile(options.profile)
    best, best_n = None, -1
    order = (
        ["foxglove", "autoware", "generic-ros"]
        if header_profile == ""
        else ["autoware", "generic-ros", "foxglove"]
    )
    for name in order + [n for n in builtin_profiles() if n not in order]:
        prof = load_profile(name)
        n = sum(1 for topic, typ in channels if prof.role_of(topic, typ)[0] is not None)
        if n > best_n:
            best, best_n = prof, n
    assert best is not None
    return best


def read_mcap(
    path: Path, store: SceneStore, options: IngestOptions, source_name: str = "mcap"
) -> IngestReport:
    """Ingest one MCAP file into ``store``; see the module docstring."""
    from mcap.exceptions import McapError

    from drivecore.ingest import mcap_scan as ms

    path = Path(path)
    size = path.stat().st_size
    if size == 0:
        raise SourceError(path, "empty file")
    with open(path, "rb") as f:
        if f.read(8) != MCAP_MAGIC:
            raise SourceError(path, "not an MCAP file (bad magic bytes)")
        summary_channels = _summary_channels(f)
        schemas: dict[int, Any] = {}
        channels: dict[int, Any] = {}
        decoders = _Decoders()
        header_profile = ""
        profile: Profile | None = None
        asm: LogAssembler | None = None
        pending_meta: list[Any] = []
        routes: dict[int, Any] = {}
        unknown_topics: dict[str, str] = {}
        n_messages = 0
        complete = False

        def start(first_channels: list[tuple[str, str]]) -> LogAssembler:
            nonlocal profile
            # all channels from the summary when the file has one; else those seen so far
            profile = _choose_profile(header_profile, summary_channels or first_channels, options)
            a = LogAssembler(
                path, source_name, store, profile, map_path=options.map_path, cameras=options.cameras
            )
            for md in pending_meta:
                _metadata(a, md)
            return a

        def route(channel_id: int, a: LogAssembler) -> Any:
            """What to do with a channel's messages, decided once per channel id."""
            ch = channels.get(channel_id)
            if ch is None:
                return ("no_channel",)  # not cached: the channel record may still come
            schema = schemas.get(ch.schema_id)
            typ = schema.name if schema is not None else ""
            assert profile is not None
            role, cam = profile.role_of(ch.topic, typ)
            r: Any
            if role is None:
                unknown_topics[ch.topic] = typ or "(no schema)"
                r = ("unhandled",)
            else:
                handler = handler_for(typ, json_encoded=ch.message_encoding == "json")
                if handler is None:
                    a.warn(f"{ch.topic}: no reader for message type {typ!r}; skipped")
                    r = ("unknown_type", f"unknown_type:{typ}")
                else:
                    wire = (
                        compressed_image_reader(typ, schema.data)
                        if role == "camera_image" and ch.message_encoding == "protobuf" and schema is not None
                        else None
                    )
                    if wire is not None:  # images off the wire, no copy (pb_image)
                        handler = wire_image_handler
                        dec = wire
                    else:
                        dec = decoders.get(schema, ch.message_encoding)
                    if dec is None:
                        err = decoders.errors.get((ch.schema_id, ch.message_encoding), "unsupported encoding")
                        a.warn(f"{ch.topic}: cannot decode {ch.message_encoding}/{typ} ({err}); skipped")
                        r = ("undecodable", f"undecodable:{ch.topic}")
                    else:
                        r = (handler, role, cam, dec, ch.topic)
            routes[channel_id] = r
            return r

        def message(channel_id: int, log_time: int, data: Any) -> None:
            nonlocal asm, n_messages
            if asm is None:
                chans = [
                    (c.topic, schemas[c.schema_id].name if c.schema_id in schemas else "")
                    for c in channels.values()
                ]
                asm = start(chans)
            n_messages += 1
            r = routes.get(channel_id) or route(channel_id, asm)
            if len(r) < 5:
                kind = r[0]
                if kind == "no_channel":
                    asm.count("message_without_channel")
                elif kind == "unhandled":
                    asm.count("unhandled_topic_messages")
                else:
                    asm.count(r[1])
                return
            handler, role, cam, dec, topic = r
            if handler is wire_image_handler:
                # a camera image off the wire (most messages of a recording): what dispatch
                # and wire_image_handler do, inline (three calls less per image)
                try:
                    t, frame, view, fmt = dec(data)
                except Exception as e:  # noqa: BLE001 - any decoder failure is one bad message
                    _undecodable(asm, topic, log_time, e)
                    return
                try:
                    asm.on_image(cam or frame or "camera", t if t > 0 else log_time, view, fmt, frame)
                    asm.roles_seen.add(role)
                except (AttributeError, TypeError, ValueError, KeyError, IndexError) as e:
                    malformed(asm, topic, log_time, e)
                return
            if not needs_decode(asm, handler, cam):
                return
            try:
                msg = dec(data)
            except Exception as e:  # noqa: BLE001 - any decoder failure is one bad message
                _undecodable(asm, topic, log_time, e)
                return
            dispatch(asm, handler, role, cam, msg, log_time, topic)

        def record(op: int, rec: Any) -> None:
            nonlocal header_profile, complete
            if op == ms.OP_SCHEMA:
                schemas[rec.id] = rec
            elif op == ms.OP_CHANNEL:
                channels[rec.id] = rec
            elif op == ms.OP_METADATA:
                if asm is None:
                    pending_meta.append(rec)
                else:
                    _metadata(asm, rec)
            elif op == ms.OP_HEADER:
                header_profile = rec.profile
            elif op in (ms.OP_DATA_END, ms.OP_FOOTER):
                complete = True

        problems: list[str] = []
        bad_crc = 0
        offset = 8
        try:
            for item in ms.scan(f, size):
                op = item[0]
                if op == ms.OP_MESSAGE:
                    message(item[1], item[2], item[3])
                elif op == ms.OP_CHUNK:
                    err, offset = item[1], item[2]
                    if err.crc:
                        problems.append(
                            f"chunk ending at byte offset {offset} has a bad CRC; its messages were skipped"
                        )
                    else:
                        problems.append(f"chunk ending at byte offset {offset} unreadable ({err}); skipped")
                    bad_crc += 1
                else:
                    record(op, item[1])
        except ms.TruncatedRecord as e:
            # the file ends inside a record: keep what came before
            reason = "truncated" if not complete else "damaged after the data section"
            problems.append(
                f"{reason} at byte offset {e.offset} of {size} ({e.detail}); recovered {n_messages} messages"
            )
        except (McapError, EOFError, ValueError, OSError, IndexError, struct.error) as e:
            # a malformed top-level record (its length fits in the file, its fields do not)
            problems.append(
                f"unreadable at byte offset {f.tell()} of {size} ({type(e).__name__}: {e}); "
                f"recovered {n_messages} messages"
            )
        except Exception as e:
            problems.append(f"unreadable at byte offset {f.tell()} of {size} ({type(e).__name__}: {e})")

        if asm is None:
            detail = "; ".join(problems) if problems else "no messages"
            raise SourceError(path, f"no readable messages in the MCAP file ({detail})")
        for p in problems:
            asm.warn(p)
            if p.startswith("truncated"):
                asm.count("truncated_file")
        if bad_crc:
            asm.count("chunks_bad", bad_crc)
        if unknown_topics:
            asm.warn(
                "topics without a role in profile "
                f"'{asm.profile.name}' were skipped: "
                + ", ".join(f"{t} ({ty})" for t, ty in sorted(unknown_topics.items())[:20])
            )
        try:
            return asm.finish()
        except SourceError:
            raise
        except Exception as e:
            raise SourceError(
                path, f"could not build a log from the recording ({type(e).__name__}: {e})"
            ) from e


def _undecodable(asm: LogAssembler, topic: str, log_time: int, e: Exception) -> None:
    asm.count_and_warn_first(
        f"undecodable:{topic}", f"{topic}: message at t_ns={log_time} failed to decode ({e}); skipped"
    )


def _summary_channels(f: Any) -> list[tuple[str, str]]:
    """(topic, schema name) of every channel from the summary section; [] when there is none
    (a truncated file) or it cannot be read."""
    from mcap.reader import make_reader

    try:
        summary = make_reader(f).get_summary()
    except Exception:  # noqa: BLE001 - no usable summary: the linear scan decides
        return []
    if summary is None:
        return []
    return [
        (c.topic, summary.schemas[c.schema_id].name if c.schema_id in summary.schemas else "")
        for c in summary.channels.values()
    ]


def _metadata(asm: LogAssembler, md: Any) -> None:
    if md.name == "drivecore-log" and "log" in md.metadata:
        asm.on_meta_json(md.metadata["log"])


class McapSource:
    """Registered as ``mcap``: one MCAP file -> one log."""

    name = "mcap"

    def detect(self, path: Path) -> bool:
        path = Path(path)
        if not path.is_file():
            return False
        with open(path, "rb") as f:
            return f.read(8) == MCAP_MAGIC and not (path.parent / "metadata.yaml").exists()

    def ingest(self, path: Path, store: SceneStore, options: IngestOptions) -> list[IngestReport]:
        path = Path(path)
        if not path.exists():
            raise SourceError(path, "no such file")
        if path.is_dir():
            raise SourceError(
                path, "is a folder; the mcap source reads one .mcap file (a rosbag2 folder: use ros2bag)"
            )
        return [read_mcap(path, store, options)]


register_source(McapSource())

# The registry's built-in list does not name the mmdet3d source yet; importing it here registers
# it whenever the MCAP source loads (harmless once the registry lists it too).
import drivecore.ingest.mmdet3d_nuscenes  # noqa: E402,F401
