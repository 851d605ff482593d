"""The store's process-wide map cache (logs whose map files have the same sha256 get a copy of
the map read first) and the route path's resampling from the path's own arc lengths: each
gives what a plain read / ``resample_polyline`` gives, bit for bit."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from drivecore import store as store_mod
from drivecore.geometry import resample_polyline
from drivecore.mapquery import map_index
from drivecore.schema import VectorMap
from drivecore.store import LogReader, SceneStore
from tests.drivecore.test_behavior_batch import paths_ahead
from tests.drivecore.test_behavior_shared import _bits
from tests.drivecore.test_describe_reads import _map_plain, _typed
from tests.drivecore.test_features_logs import straight_log, turn_log


@pytest.fixture(autouse=True)
def _no_cached_maps(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(store_mod, "_MAPS", {})


def _store(tmp_path: Path) -> dict[str, LogReader]:
    s = SceneStore(tmp_path / "store")
    # a and b: one map (the same files); c: another
    for lg in (straight_log(log_id="a"), straight_log(speed=6.0, y=3.5, log_id="b"), turn_log("left")):
        s.write(lg)
    return {r.log_id: r for r in s}


def _arrays(vmap: VectorMap) -> list[np.ndarray]:
    out = [a for ln in vmap.lanes for a in (ln.centerline, ln.left_boundary, ln.right_boundary)]
    out += [e.polygon for e in (*vmap.crosswalks, *vmap.stop_lines, *vmap.areas)]
    return [a for a in out + list(vmap.drivable_area) if a is not None]


def test_logs_of_one_map_get_copies_equal_to_the_read(tmp_path: Path) -> None:
    readers = _store(tmp_path)
    a, b, c = readers["a"], readers["b"], next(r for k, r in readers.items() if k not in "ab")
    assert a._map_key() == b._map_key() != c._map_key()
    maps = {k: r.map for k, r in readers.items()}
    assert len(store_mod._MAPS) == 2  # one per map content
    for k, r in readers.items():
        assert _typed(maps[k]) == _typed(_map_plain(r.folder))
        assert _typed(maps[k].lanes) == _typed(_map_plain(r.folder).lanes)
    ma, mb = maps["a"], maps["b"]
    assert ma is not mb and not ma.is_empty
    # nothing mutable shared: not with each other, not with the kept map
    kept = store_mod._MAPS[a._map_key()]
    for other in (mb, kept):
        assert not any(np.shares_memory(x, y) for x in _arrays(ma) for y in _arrays(other))
        for la, lo in zip(ma.lanes, other.lanes):
            assert la is not lo and la.successors is not lo.successors
            assert la.predecessors is not lo.predecessors and la.stop_line_ids is not lo.stop_line_ids
        assert all(sa.lane_ids is not so.lane_ids for sa, so in zip(ma.stop_lines, other.stop_lines))
        assert ma.lane(ma.lanes[0].id) is ma.lanes[0]  # the copy's own lookup
    # a reader changing its map changes no other reader's
    ma.lanes[0].centerline[:] = -1.0
    ma.lanes[0].successors.append("elsewhere")
    assert _typed(LogReader(b.folder).map) == _typed(_map_plain(b.folder))
    assert _typed(LogReader(a.folder).map) == _typed(_map_plain(a.folder))


def test_map_files_not_as_listed_are_read(tmp_path: Path) -> None:
    readers = _store(tmp_path)
    a, b = readers["a"], readers["b"]
    _ = a.map  # cached
    other = next(r for k, r in readers.items() if k not in "ab")
    # b's lanes file replaced behind its manifest by another map's (another size): read, not cached
    src, dst = other.folder / "lanes.parquet", b.folder / "lanes.parquet"
    assert src.stat().st_size != dst.stat().st_size
    dst.write_bytes(src.read_bytes())
    got = LogReader(b.folder).map
    assert _typed(got) != _typed(a.map) and _typed(got.lanes) == _typed(_map_plain(b.folder).lanes)
    # a missing map file fails as a read does
    (b.folder / "areas.parquet").unlink()
    with pytest.raises(FileNotFoundError):
        _ = LogReader(b.folder).map


def test_the_key_is_the_files_bytes_not_the_manifest(tmp_path: Path) -> None:
    """A map file altered behind its manifest (even to the same size) is read as it is: the
    cache key hashes the files, so the manifest's digests neither give a hit nor prevent one."""
    from drivecore.hashing import file_sha256

    readers = _store(tmp_path)
    a, b = readers["a"], readers["b"]
    manifest = json.loads((b.folder / "manifest.json").read_text())
    for name in store_mod.MAP_FILES:
        manifest["files"][name]["sha256"] = "0" * 64  # wrong: never consulted
    (b.folder / "manifest.json").write_text(json.dumps(manifest))
    r = LogReader(b.folder)
    assert r._map_key() == tuple(file_sha256(b.folder / n) for n in store_mod.MAP_FILES) == a._map_key()
    _ = a.map
    assert _typed(r.map) == _typed(_map_plain(b.folder)) and len(store_mod._MAPS) == 1  # a hit
    lanes = b.folder / "lanes.parquet"
    data = bytearray(lanes.read_bytes())
    data[-40] ^= 0xFF  # the same size, other bytes
    lanes.write_bytes(bytes(data))
    assert LogReader(b.folder)._map_key() != a._map_key()


def test_the_cache_keeps_a_few_maps(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(store_mod, "_MAX_MAPS", 1)
    readers = _store(tmp_path)
    for r in readers.values():
        _ = r.map
        assert len(store_mod._MAPS) == 1
    assert next(iter(store_mod._MAPS)) == r._map_key()


def test_route_resampling_from_the_path_arc_length_equals_resample_polyline() -> None:
    n = 0
    for _, p in paths_ahead((120.0, 33.3, 7.0)):
        for spacing in (1.0, 0.7, 2.5):
            if p.length_m < spacing:
                continue
            k = int(p.length_m // spacing) + 1
            assert _bits(resample_polyline(p.xy, k, p.s)) == _bits(resample_polyline(p.xy, k))
            n += 1
    assert n > 100
    with pytest.raises(ValueError):
        resample_polyline(np.zeros((2, 2)), 0, np.array([0.0, 1.0]))


def test_clearing_the_caches_reads_and_indexes_the_map_again(tmp_path: Path) -> None:
    from drivecore import mapquery
    from drivecore.mapquery import clear_map_indexes
    from drivecore.store import clear_map_cache

    a = _store(tmp_path)["a"]
    key = a.map_content_key()
    first = map_index(a.map, key)
    assert store_mod._MAPS and mapquery._BY_CONTENT[str(key)] is first
    clear_map_cache()
    clear_map_indexes()
    assert not store_mod._MAPS and not mapquery._BY_CONTENT
    again = LogReader(a.folder)
    assert _typed(again.map) == _typed(a.map) and len(store_mod._MAPS) == 1
    second = map_index(again.map, key)
    assert second is not first and mapquery._BY_CONTENT[str(key)] is second
    assert second.current_lane(0.0, 0.0, 0.0) == first.current_lane(0.0, 0.0, 0.0)
