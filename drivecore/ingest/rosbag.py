"""Ingest ROS 2 bags (sqlite3 or mcap storage) and ROS 1 bags through ``rosbags.highlevel.AnyReader``.

Message types come from the definitions embedded in the bag; bags without them (sqlite3 bags
before ROS 2 Iron) fall back to rosbags' Humble store extended with the Autoware messages
(:func:`drivecore.recording.ros_msgs.typestore`). Each topic is decoded on its own: a topic whose
messages do not deserialize is counted and skipped, not fatal (REFERENCE.md 4.5 #2).

Old (Eloquent-era, metadata v4) bag folders can make rosbags iterate 0 messages although the
metadata counts some (REFERENCE.md 4.5 #1); then the storage files are reopened directly.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

from drivecore.errors import SourceError
from drivecore.ingest.profiles import Profile, builtin_profiles, load_profile
from drivecore.ingest.registry import IngestOptions, IngestReport, register_source
from drivecore.ingest.ros_common import LogAssembler, dispatch, handler_for, needs_decode
from drivecore.store import SceneStore

logger = logging.getLogger(__name__)


def _choose_profile(topics: list[tuple[str, str]], options: IngestOptions) -> Profile:
    if options.profile:
        return load_profile(options.profile)
    best, best_n = load_profile("generic-ros"), 0
    for name in ["autoware", "generic-ros"] + [
        n for n in builtin_profiles() if n not in ("autoware", "generic-ros")
    ]:
        prof = load_profile(name)
        n = sum(1 for t, ty in topics if prof.role_of(t, ty)[0] is not None)
        if n > best_n:
            best, best_n = prof, n
    return best


def _storage_files(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.suffix in (".db3", ".mcap"))


def _bag_paths(path: Path) -> tuple[list[Path], bool]:
    """(paths for AnyReader, is_ros2)."""
    if path.is_dir():
        if not (path / "metadata.yaml").exists() and not _storage_files(path):
            raise SourceError(path, "not a rosbag2 folder (no metadata.yaml and no .db3/.mcap file)")
        return [path], True
    if path.suffix == ".bag":
        with open(path, "rb") as f:
            if not f.read(13).startswith(b"#ROSBAG V2.0"):
                raise SourceError(path, "not a ROS 1 bag (missing '#ROSBAG V2.0' header)")
        return [path], False
    if path.suffix in (".db3", ".mcap"):
        return [path], True
    raise SourceError(
        path, "not a ROS bag (expected a rosbag2 folder, a .db3/.mcap storage file or a .bag file)"
    )


def _open_reader(paths: list[Path]) -> Any:
    from rosbags.highlevel import AnyReader

    from drivecore.recording.ros_msgs import typestore

    reader = AnyReader(paths, default_typestore=typestore(2))
    reader.open()
    return reader


def open_bag(path: str | Path) -> Any:
    """An open ``AnyReader`` for a bag (folder, storage file or .bag), applying the reopen
    workaround for old metadata folders. The caller closes it."""
    path = Path(path)
    paths, _ = _bag_paths(path)
    try:
        reader = _open_reader(paths)
    except Exception as e:  # rosbags raises its own error types for unreadable bags
        if not (path.is_dir() and _storage_files(path)):
            raise SourceError(path, f"cannot open bag ({type(e).__name__}: {e})") from None
        try:
            return _open_reader(_storage_files(path))
        except Exception as e2:
            raise SourceError(path, f"cannot open bag ({type(e2).__name__}: {e2})") from None
    counted = sum(max(int(c.msgcount), 0) for c in reader.connections)
    if counted > 0 and path.is_dir() and _storage_files(path) and next(iter(reader.messages()), None) is None:
        # rosbags gotcha (REFERENCE 4.5 #1): old metadata folders iterate nothing
        reader.close()
        reader = _open_reader(_storage_files(path))
    return reader


def count_messages(path: str | Path) -> int:
    """How many messages rosbags iterates from a bag (with the reopen workaround)."""
    reader = open_bag(path)
    try:
        return sum(1 for _ in reader.messages())
    finally:
        reader.close()


def read_bag(path: Path, store: SceneStore, options: IngestOptions, source_name: str) -> IngestReport:
    """Ingest one bag into ``store``."""
    path = Path(path)
    if not path.exists():
        raise SourceError(path, "no such file or folder")
    if path.is_file() and path.stat().st_size == 0:
        raise SourceError(path, "empty file")
    reader = open_bag(path)
    try:
        return _ingest_open(path, reader, store, options, source_name)
    finally:
        if reader.stack is not None:
            reader.close()


def _ingest_open(
    path: Path, reader: Any, store: SceneStore, options: IngestOptions, source_name: str
) -> IngestReport:
    topics = [(c.topic, c.msgtype) for c in reader.connections]
    profile = _choose_profile(topics, options)
    asm = LogAssembler(path, source_name, store, profile, map_path=options.map_path, cameras=options.cameras)
    # rosbag2 custom_data written by our writer holds the log metadata
    for r in getattr(reader, "readers", []):
        custom = (getattr(r, "metadata", None) or {}).get("custom_data") or {}
        if isinstance(custom, dict) and "drivecore.log_meta" in custom:
            asm.on_meta_json(custom["drivecore.log_meta"])
    routes: dict[int, Any] = {}
    unknown: dict[str, str] = {}
    wanted = []
    for c in reader.connections:
        role, cam = profile.role_of(c.topic, c.msgtype)
        if role is None:
            unknown[c.topic] = c.msgtype
            asm.count("unhandled_topic_messages", max(int(c.msgcount), 0))
            continue
        handler = handler_for(c.msgtype)
        if handler is None:
            asm.count(f"unknown_type:{c.msgtype}", max(int(c.msgcount), 0))
            asm.warn(f"{c.topic}: no reader for message type {c.msgtype!r}; skipped")
            continue
        routes[id(c)] = (handler, role, cam)
        wanted.append(c)
    if not wanted:
        # nothing the profile knows: say which roles are missing (check_roles raises)
        asm.check_roles()
    try:
        if wanted:
            for conn, t_ns, raw in reader.messages(connections=wanted):
                handler, role, cam = routes[id(conn)]
                if not needs_decode(asm, handler, cam):
                    continue
                try:
                    msg = reader.deserialize(raw, conn.msgtype)
                except Exception as e:  # noqa: BLE001 - one undecodable message / topic
                    asm.count_and_warn_first(
                        f"undecodable:{conn.topic}",
                        f"{conn.topic}: message does not deserialize ({e}); skipped",
                    )
                    continue
                dispatch(asm, handler, role, cam, msg, t_ns, conn.topic)
    except SourceError:
        asm.abort()
        raise
    except Exception as e:
        # a storage read error part-way: keep what was read, say where it stopped
        asm.warn(f"reading stopped early ({type(e).__name__}: {e}); kept the messages before")
        asm.count("read_error")
    if unknown:
        asm.warn(
            f"topics without a role in profile '{profile.name}' were skipped: "
            + ", ".join(f"{t} ({ty})" for t, ty in sorted(unknown.items())[:20])
        )
    try:
        return asm.finish()
    except SourceError:
        raise
    except Exception as e:
        raise SourceError(path, f"could not build a log from the recording ({type(e).__name__}: {e})") from e


class Ros2BagSource:
    """Registered as ``ros2bag``: a rosbag2 folder (or one .db3 / rosbag2 .mcap file)."""

    name = "ros2bag"

    def detect(self, path: Path) -> bool:
        path = Path(path)
        if path.is_dir():
            return (path / "metadata.yaml").exists() and bool(_storage_files(path))
        if path.suffix == ".db3":
            with open(path, "rb") as f:
                return f.read(16).startswith(b"SQLite format 3")
        return False

    def ingest(self, path: Path, store: SceneStore, options: IngestOptions) -> list[IngestReport]:
        return [read_bag(Path(path), store, options, self.name)]


class Ros1BagSource:
    """Registered as ``ros1bag``: a ROS 1 ``.bag`` file."""

    name = "ros1bag"

    def detect(self, path: Path) -> bool:
        path = Path(path)
        if not path.is_file():
            return False
        with open(path, "rb") as f:
            return f.read(13).startswith(b"#ROSBAG V2.0")

    def ingest(self, path: Path, store: SceneStore, options: IngestOptions) -> list[IngestReport]:
        path = Path(path)
        if path.is_file() and path.suffix != ".bag":
            raise SourceError(path, "ROS 1 bags must have the .bag suffix (rosbags reads them by suffix)")
        return [read_bag(path, store, options, self.name)]


register_source(Ros2BagSource())
register_source(Ros1BagSource())
