from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from drivecore.errors import StoreError
from drivecore.schema import AgentType, CameraInfo, ImageRecord, Log
from drivecore.store import SceneStore
from drivecore.testing import straight_road_log


def _log_with_images() -> Log:
    cam = CameraInfo("CAM_F0", 64, 32, np.eye(3), np.eye(4))
    log = straight_road_log(
        n_steps=40,
        agents=[(30.0, 0.0, 8.0, 0.0, AgentType.VEHICLE), (25.0, 3.5, 0.0, 0.5, AgentType.PEDESTRIAN)],
        light_state=0,
        cameras=[cam],
    )
    log.images = [
        ImageRecord("CAM_F0", int(t), data=bytes([i % 256]) * (100 + i))
        for i, t in enumerate(log.ego.t_ns[::5])
    ]
    return log


def test_round_trip_equals_input(tmp_path: Path) -> None:
    log = _log_with_images()
    store = SceneStore(tmp_path)
    store.write(log)
    r = store.open(log.log_id)
    r.verify()
    back = r.load()
    assert back.meta == log.meta
    assert back.ego.equals(log.ego)
    assert back.agents.equals(log.agents)
    assert back.traffic_lights.equals(log.traffic_lights)
    assert [c.equals(d) for c, d in zip(back.cameras, log.cameras)] == [True]
    assert [ln.id for ln in back.map.lanes] == [ln.id for ln in log.map.lanes]
    for a, b in zip(back.map.lanes, log.map.lanes):
        assert np.array_equal(a.centerline, b.centerline)
        assert (a.successors, a.left_neighbor, a.kind, a.traffic_light_controlled) == (
            b.successors,
            b.left_neighbor,
            b.kind,
            b.traffic_light_controlled,
        )
    assert back.route.lane_ids == log.route.lane_ids
    assert len(back.images) == len(log.images)
    for im in log.images:
        assert r.image_bytes(im.camera, im.t_ns) == im.data


def test_metadata_read_does_not_load_images(tmp_path: Path, monkeypatch) -> None:
    log = _log_with_images()
    SceneStore(tmp_path).write(log)
    r = SceneStore(tmp_path).open(log.log_id)
    opened: list[str] = []
    real_open = open

    def spy(path, *a, **k):
        opened.append(str(path))
        return real_open(path, *a, **k)

    monkeypatch.setattr("builtins.open", spy)
    assert r.meta.log_id == log.log_id
    assert r.counts["images"] == len(log.images)
    assert not any(p.endswith("images.bin") for p in opened)


def test_two_writes_are_byte_identical(tmp_path: Path) -> None:
    log = _log_with_images()
    a, b = SceneStore(tmp_path / "a"), SceneStore(tmp_path / "b")
    a.write(log)
    b.write(log)
    fa = sorted((tmp_path / "a" / log.log_id).iterdir())
    for p in fa:
        assert p.read_bytes() == (tmp_path / "b" / log.log_id / p.name).read_bytes(), p.name


def test_corruption_is_named(tmp_path: Path) -> None:
    log = _log_with_images()
    SceneStore(tmp_path).write(log)
    target = tmp_path / log.log_id / "ego.parquet"
    data = bytearray(target.read_bytes())
    data[len(data) // 2] ^= 0xFF
    target.write_bytes(bytes(data))
    with pytest.raises(StoreError, match="ego.parquet"):
        SceneStore(tmp_path).open(log.log_id).verify()


KILL_SCRIPT = r"""
import os, sys, time
from drivecore.store import SceneStore
from drivecore.testing import straight_road_log
store = SceneStore(sys.argv[1])
log = straight_road_log(n_steps=40)
w = store.writer(log.log_id)
for i in range(1000):
    w.add_image("CAM_F0", i, b"x" * 1000)
    if i == 500:
        print("midway", flush=True)
        time.sleep(60)
"""


def test_killed_write_leaves_no_manifest_and_rerun_completes(tmp_path: Path) -> None:
    p = subprocess.Popen(
        [sys.executable, "-c", KILL_SCRIPT, str(tmp_path)], stdout=subprocess.PIPE, text=True
    )
    assert p.stdout is not None and p.stdout.readline().strip() == "midway"
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    store = SceneStore(tmp_path)
    assert store.log_ids() == []
    assert not list(tmp_path.rglob("manifest.json"))
    with pytest.raises(StoreError):
        store.open("straight-log")
    log = straight_road_log(n_steps=40)
    store.write(log)
    assert store.log_ids() == ["straight-log"]
    assert store.open("straight-log").load().ego.equals(log.ego)


def test_wrong_schema_version_is_refused(tmp_path: Path) -> None:
    log = straight_road_log(n_steps=30)
    SceneStore(tmp_path).write(log)
    m = tmp_path / log.log_id / "manifest.json"
    m.write_text(m.read_text().replace('"schema_version": "1', '"schema_version": "9'))
    with pytest.raises(StoreError, match="schema version"):
        SceneStore(tmp_path).open(log.log_id)


def test_image_file_corruption_is_named_without_a_whole_file_hash(tmp_path: Path) -> None:
    """images.bin is covered through its images' digests: a flipped byte, a truncation and
    appended bytes are all caught, naming the file."""
    import json

    log = _log_with_images()
    SceneStore(tmp_path).write(log)
    folder = tmp_path / log.log_id
    manifest = json.loads((folder / "manifest.json").read_text())
    assert manifest["files"]["images.bin"]["image_digest"] == "xxh3-128"
    assert "digests_sha256" in manifest["files"]["images.bin"]
    good = (folder / "images.bin").read_bytes()
    flipped = bytearray(good)
    flipped[len(good) // 3] ^= 0x01
    for bad in (bytes(flipped), good[:-1] + b"\x00", good[:-1]):
        (folder / "images.bin").write_bytes(bad)
        with pytest.raises(StoreError, match="images.bin"):
            SceneStore(tmp_path).open(log.log_id).verify()
    (folder / "images.bin").write_bytes(good)
    SceneStore(tmp_path).open(log.log_id).verify()


def test_manifest_with_whole_file_sha256_still_verifies(tmp_path: Path) -> None:
    """Stores written before the digest scheme list a whole-file sha256 for images.bin."""
    import json

    from drivecore.hashing import file_sha256

    log = _log_with_images()
    SceneStore(tmp_path).write(log)
    folder = tmp_path / log.log_id
    m = json.loads((folder / "manifest.json").read_text())
    m["files"]["images.bin"] = {
        "bytes": (folder / "images.bin").stat().st_size,
        "sha256": file_sha256(folder / "images.bin"),
    }
    (folder / "manifest.json").write_text(json.dumps(m))
    SceneStore(tmp_path).open(log.log_id).verify()
    (folder / "images.bin").write_bytes(b"\x00" * m["files"]["images.bin"]["bytes"])
    with pytest.raises(StoreError, match="images.bin"):
        SceneStore(tmp_path).open(log.log_id).verify()


def test_writer_takes_buffers_and_refuses_duplicates_out_of_order(tmp_path: Path) -> None:
    import xxhash

    log = straight_road_log(n_steps=10)
    w = SceneStore(tmp_path).writer(log.log_id)
    a = np.arange(50, dtype=np.uint8)
    rec = w.add_image("CAM_F0", 300, a)  # a uint8 array: written without a copy
    assert rec.digest == xxhash.xxh3_128_hexdigest(a.tobytes())  # the library's own hex form
    w.add_image("CAM_F0", 100, memoryview(b"early"))  # out of order: still accepted
    w.add_image("CAM_B0", 100, bytearray(b"other camera, same time"))
    for cam, t in (("CAM_F0", 300), ("CAM_F0", 100), ("CAM_B0", 100)):
        with pytest.raises(StoreError, match="two images"):
            w.add_image(cam, t, b"again")
    w.finish(log)
    r = SceneStore(tmp_path).open(log.log_id)
    r.verify()
    assert r.image_bytes("CAM_F0", 300) == a.tobytes()
    assert r.image_bytes("CAM_F0", 100) == b"early"
    # the index is sorted by (t_ns, camera name) whatever the arrival order
    assert [(i.camera, i.t_ns) for i in r.images] == [("CAM_B0", 100), ("CAM_F0", 100), ("CAM_F0", 300)]


def test_append_image_writes_what_add_image_writes(tmp_path: Path) -> None:
    """The record-less append (the streaming ingest's) gives the same store, widths, heights,
    formats, offsets and all, and returns the raw digest of the record's hex id."""
    log = straight_road_log(n_steps=10)
    frames = [("CAM_F0", 300, b"\xff\xd8a", "jpeg", 640, 360), ("CAM_B0", 100, b"\x89PNGb", "png", 32, 24)]
    frames.append(("CAM_F0", 100, b"\xff\xd8cc", "jpeg", 640, 360))  # out of order
    a = SceneStore(tmp_path / "a").writer(log.log_id)
    b = SceneStore(tmp_path / "b").writer(log.log_id)
    for cam, t, data, fmt, w, h in frames:
        rec = a.add_image(cam, t, data, fmt, w, h)
        assert b.append_image(cam, t, data, fmt, w, h).hex() == rec.digest
    with pytest.raises(StoreError, match="two images"):
        b.append_image("CAM_F0", 100, b"again")
    a.finish(log)
    b.finish(log)
    files = sorted(p.relative_to(tmp_path / "a") for p in (tmp_path / "a").rglob("*") if p.is_file())
    assert files and all(
        (tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes() for f in files
    )
    got = [
        (i.camera, i.t_ns, i.format, i.width, i.height)
        for i in SceneStore(tmp_path / "b").open(log.log_id).images
    ]
    assert got == [
        ("CAM_B0", 100, "png", 32, 24),
        ("CAM_F0", 100, "jpeg", 640, 360),
        ("CAM_F0", 300, "jpeg", 640, 360),
    ]


def test_image_index_memory_does_not_hold_per_image_objects(tmp_path: Path) -> None:
    """The writer's per-image bookkeeping stays ~100 bytes (compact columns, no dicts)."""
    import tracemalloc

    w = SceneStore(tmp_path).writer("mem")
    data = b"\xff\xd8" + b"\x00" * 64
    for t in range(200):  # warm-up: first allocations of every column
        w.add_image("CAM_F0", t, data)
    tracemalloc.start()
    before = tracemalloc.get_traced_memory()[0]
    for t in range(200, 10_200):
        w.add_image(("CAM_F0", "CAM_B0")[t % 2], t, data)
    grown = tracemalloc.get_traced_memory()[0] - before
    tracemalloc.stop()
    w.abort()
    assert grown / 10_000 < 160, grown / 10_000


def test_image_file_synced_before_the_manifest_and_sync_errors_raised(tmp_path: Path, monkeypatch) -> None:
    """images.bin is fsynced (beside the table writes) before the manifest is written; a failing
    fsync fails the write and leaves no complete log."""
    import drivecore.store as store_mod

    log = _log_with_images()
    events: list[str] = []
    real_fsync = os.fsync

    def fsync(fd: int) -> None:
        name = (
            os.path.basename(os.readlink(f"/proc/self/fd/{fd}")) if os.path.exists("/proc/self/fd") else "?"
        )
        events.append(f"fsync:{name}")
        real_fsync(fd)

    real_json = store_mod.atomic_write_json

    def write_json(path, obj):  # type: ignore[no-untyped-def]
        events.append(f"json:{Path(path).name}")
        return real_json(path, obj)

    monkeypatch.setattr(store_mod.os, "fsync", fsync)
    monkeypatch.setattr(store_mod, "atomic_write_json", write_json)
    SceneStore(tmp_path / "ok").write(log)
    if events[0] != "fsync:?":
        assert events.index("fsync:images.bin") < events.index("json:manifest.json")

    def failing(fd: int) -> None:
        raise OSError(5, "simulated I/O error")

    monkeypatch.setattr(store_mod.os, "fsync", failing)
    store = SceneStore(tmp_path / "bad")
    w = store.writer(log.log_id)
    with pytest.raises(OSError, match="simulated"):
        w.finish(log)
    w.abort()
    assert store.log_ids() == [] and store.incomplete() == []


def test_store_of_sha256_image_ids_still_reads_and_verifies(tmp_path: Path) -> None:
    """Stores written before the switch to XXH3-128 have a ``sha256`` index column and the
    manifest key ``images_sha256``: their ids come through unchanged and verify still checks
    each image against its sha256."""
    import hashlib
    import json

    import pyarrow as pa
    import pyarrow.parquet as pq

    from drivecore.hashing import file_sha256

    log = _log_with_images()
    SceneStore(tmp_path).write(log)
    folder = tmp_path / log.log_id
    t = pq.read_table(folder / "images.parquet")
    blob = (folder / "images.bin").read_bytes()
    offs, lens = t.column("offset").to_pylist(), t.column("length").to_pylist()
    digests = [hashlib.sha256(blob[o : o + n]).digest() for o, n in zip(offs, lens)]
    i = t.column_names.index("digest")
    t = t.set_column(i, "sha256", pa.array([d.hex() for d in digests]))
    pq.write_table(t, folder / "images.parquet")
    m = json.loads((folder / "manifest.json").read_text())
    order = sorted(range(len(offs)), key=lambda k: offs[k])
    whole = hashlib.sha256(b"".join(digests[k] for k in order)).hexdigest()
    m["files"]["images.bin"] = {"bytes": len(blob), "images_sha256": whole}
    m["files"]["images.parquet"] = {
        "bytes": (folder / "images.parquet").stat().st_size,
        "sha256": file_sha256(folder / "images.parquet"),
    }
    (folder / "manifest.json").write_text(json.dumps(m))

    r = SceneStore(tmp_path).open(log.log_id)
    r.verify()
    r.check_image_index()
    assert [im.digest for im in r.images] == [d.hex() for d in digests]
    assert {v[2] for v in r.image_rows.values()} == {d.hex() for d in digests}
    bad = bytearray(blob)
    bad[offs[0]] ^= 0xFF
    (folder / "images.bin").write_bytes(bytes(bad))
    with pytest.raises(StoreError, match="images.bin"):
        SceneStore(tmp_path).open(log.log_id).verify()


def test_map_content_key_is_the_sha256_of_the_map_files(tmp_path: Path) -> None:
    from drivecore.hashing import file_sha256
    from drivecore.store import MAP_FILES

    log = straight_road_log(n_steps=10)
    SceneStore(tmp_path).write(log)
    r = SceneStore(tmp_path).open(log.log_id)
    key = r.map_content_key()
    assert key == "|".join(file_sha256(r.folder / n) for n in MAP_FILES)
    # as the store wrote them: the manifest's digests of the same files
    assert key == "|".join(r.manifest["files"][n]["sha256"] for n in MAP_FILES)
    injected = SceneStore(tmp_path).open(log.log_id)
    injected.__dict__["map"] = log.map  # a map not read from files: no key
    assert injected.map_content_key() is None
