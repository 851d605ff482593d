"""Shard fast paths: image ids from a scene store's index, gathered reads, images left to an
earlier log, store fingerprints from the log manifests, the C-encoder canonical JSON."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import drivecore.shards.writer as writer_mod
import drivecore.store as store_mod
from drivecore.errors import StoreError
from drivecore.hashing import image_id
from drivecore.schema import CameraInfo
from drivecore.shards import open_dataset, read_manifest, verify_dataset
from drivecore.shards.errors import ShardError
from drivecore.store import LogReader, SceneStore
from drivecore.testing import straight_road_log
from tests.drivecore.test_shards_fixtures import jpeg, log_content, make_writer

CAMS2 = ("CAM_F0", "CAM_R0")


def _store(tmp: Path, n_logs: int = 2, shared_first: bool = False) -> tuple[Path, list[list[tuple]]]:
    """Logs with two cameras and three frames each; with ``shared_first`` every log's first
    front image has the same bytes (an image two logs share)."""
    cams = [CameraInfo(c, 32, 24, np.eye(3), np.eye(4)) for c in CAMS2]
    store = SceneStore(tmp / "store")
    all_images = []
    for k in range(n_logs):
        log = straight_road_log(n_steps=30, cameras=cams, log_id=f"log-{k:03d}")
        t0 = int(log.ego.t_ns[0])
        images = [
            (
                c.name,
                t0 + f * 100_000_000,
                jpeg(1000 if shared_first and f == 0 and i == 0 else 100 * k + 10 * f + i),
            )
            for f in range(3)
            for i, c in enumerate(cams)
        ]
        store.write(log, images)
        all_images.append(images)
    return tmp / "store", all_images


def _row(sample: str, ids: list[str]) -> dict:
    return {**log_content(0, 1, 1)[1][0], "sample_id": sample, "image_ids": ids}


def _files(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_store_images_ids_from_the_index_and_same_bytes_as_add_image(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    store, images = _store(tmp_path)
    reader = LogReader(store / "log-000")
    refs = [(c, t) for c, t, _ in images[0]][::-1]  # any order; ids come back in that order
    data, bounds = reader.read_images(refs)
    got = [data[bounds[i] : bounds[i + 1]].tobytes() for i in range(len(refs))]
    assert got == [b for _, _, b in images[0]][::-1]

    # reference: bytes added one by one and hashed by the writer
    ref = make_writer(tmp_path / "ref", cameras=CAMS2, splits={"train": 1.0})
    with ref.log("log-000") as lw:
        ids_ref = [lw.add_image(reader.image_bytes(c, t), c, t, 32, 24) for c, t in refs]
        lw.add(_row("s", ids_ref[:2][::-1]))
    ref.finalize()

    # the fast path must not hash any image bytes
    def no_hash(data: bytes) -> str:
        raise AssertionError("image bytes hashed again")

    monkeypatch.setattr(writer_mod, "image_id", no_hash)
    fast = make_writer(tmp_path / "fast", cameras=CAMS2, splits={"train": 1.0})
    with fast.log("log-000") as lw:
        ids = lw.add_store_images(reader, refs, {"CAM_F0": (32, 24), "CAM_R0": (32, 24)})
        assert ids == ids_ref == [image_id(b) for b in got]
        lw.add(_row("s", ids[:2][::-1]))
    fast.finalize()
    a, b = _files(tmp_path / "ref"), _files(tmp_path / "fast")
    assert a.keys() == b.keys()
    for k in a:
        if k not in ("manifest.json", "README.md"):  # they name their own folder
            assert a[k] == b[k], k
    ds = open_dataset(tmp_path / "fast")
    assert [ds.image_bytes(i) for i in ds[0]["image_ids"]] == got[:2][::-1]


def test_check_image_index_refuses_altered_or_truncated_stores(tmp_path: Path) -> None:
    store, images = _store(tmp_path)
    LogReader(store / "log-000").check_image_index()  # intact
    idx = store / "log-000" / "images.parquet"
    idx.write_bytes(idx.read_bytes()[:-1] + b"\x00")
    w = make_writer(tmp_path / "ds", cameras=CAMS2, splits={"train": 1.0})
    with pytest.raises(StoreError, match="images.parquet"):
        with w.log("log-000") as lw:
            lw.add_store_images(LogReader(store / "log-000"), [(c, t) for c, t, _ in images[0]])
    blob = store / "log-001" / "images.bin"
    blob.write_bytes(blob.read_bytes()[:-5])
    with pytest.raises(StoreError, match="images.bin"):
        LogReader(store / "log-001").check_image_index()


def test_images_left_to_an_earlier_log_give_the_same_dataset_without_a_rewrite(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    store, images = _store(tmp_path, n_logs=3, shared_first=True)
    readers = [LogReader(store / f"log-{k:03d}") for k in range(3)]
    shared_id = image_id(images[0][0][2])

    def write(out: Path, declare: bool) -> None:
        w = make_writer(out, cameras=CAMS2, splits={"train": 1.0})
        for k, r in enumerate(readers):
            with w.log(r.log_id) as lw:
                if declare and k > 0:
                    lw.stored_elsewhere([shared_id])
                ids = lw.add_store_images(r, [(c, t) for c, t, _ in images[k]])
                lw.add(_row(f"{r.log_id}/a", ids[:2]))
                lw.add(_row(f"{r.log_id}/b", ids[2:4]))
        w.finalize()

    rewrites: list[str] = []
    real = writer_mod._write_shard

    def spy(w: object, entry: dict, markers: object, images: bool) -> dict:
        if images:
            rewrites.append(entry["path"])
        return real(w, entry, markers, images)  # type: ignore[arg-type]

    monkeypatch.setattr(writer_mod, "_write_shard", spy)
    write(tmp_path / "plain", declare=False)
    assert rewrites == ["images/images-00001.parquet", "images/images-00002.parquet"]
    rewrites.clear()
    write(tmp_path / "declared", declare=True)
    assert rewrites == []  # every image part became its shard by a link
    a, b = _files(tmp_path / "plain"), _files(tmp_path / "declared")
    assert a.keys() == b.keys()
    for k in a:
        if k not in ("manifest.json", "README.md"):
            assert a[k] == b[k], k
    m = read_manifest(tmp_path / "declared")
    assert m["counts"]["images"] == 4 + 3 + 3  # the shared front image once
    verify_dataset(tmp_path / "declared", full=True)


def test_image_left_to_a_missing_log_is_an_error(tmp_path: Path) -> None:
    store, images = _store(tmp_path, n_logs=2, shared_first=True)
    r = LogReader(store / "log-001")
    w = make_writer(tmp_path / "ds", cameras=CAMS2, splits={"train": 1.0})
    with w.log(r.log_id) as lw:
        lw.stored_elsewhere([image_id(images[0][0][2])])
        ids = lw.add_store_images(r, [(c, t) for c, t, _ in images[1]])
        lw.add(_row("x", ids[:2]))
    with pytest.raises(ShardError, match="earlier log"):
        w.finalize()
    w.discard_log(r.log_id)
    assert not w.has_log(r.log_id)


def test_store_fingerprint_from_manifests_without_reading_images(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    store, images = _store(tmp_path)
    (store / "notes.json").write_text('{"a": 1}')
    real = writer_mod.file_sha256

    def guarded(p: str | Path, *a: object) -> str:
        assert Path(p).name != "images.bin", "image bytes hashed for the fingerprint"
        return real(p)

    monkeypatch.setattr(writer_mod, "file_sha256", guarded)
    fp = writer_mod._store_fingerprint(store)
    total = sum(f.stat().st_size for f in store.rglob("*") if f.is_file())
    assert fp["size"] == total and fp["scheme"] == "scene-store-manifests"
    assert writer_mod._store_fingerprint(store) == fp  # deterministic
    (store / "notes.json").write_text('{"a": 2}')  # a loose file is covered
    fp2 = writer_mod._store_fingerprint(store)
    assert fp2["sha256"] != fp["sha256"]
    SceneStore(store).write(straight_road_log(n_steps=30, log_id="log-new"))  # a new log is covered
    assert writer_mod._store_fingerprint(store)["sha256"] != fp2["sha256"]
    one = writer_mod._store_fingerprint(store / "log-000")  # a single log folder
    assert one["path"] == str(store / "log-000") and len(one["sha256"]) == 64


_scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(10**20), 10**20),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=6),
    st.sampled_from([np.float64(1.5), np.int64(3), np.bool_(True), Path("a/b"), np.float32(0.1)]),
)
_keys = st.one_of(st.text(max_size=4), st.integers(0, 20), st.sampled_from([True, 1.5, None]))


@settings(max_examples=300, deadline=None)
@given(
    st.recursive(
        _scalars,
        lambda inner: st.one_of(
            st.lists(inner, max_size=4),
            st.tuples(inner, inner),
            st.dictionaries(_keys, inner, max_size=4),
        ),
        max_leaves=20,
    )
)
def test_fast_canonical_json_is_canonical_json(obj: object) -> None:
    from drivecore.hashing import canonical_json
    from drivecore.shards.columns import fast_canonical_json

    try:
        want = canonical_json(obj)
    except (TypeError, ValueError) as e:
        with pytest.raises(type(e)):
            fast_canonical_json(obj)
        return
    assert fast_canonical_json(obj) == want


def test_gathered_reads_join_images_adjacent_in_the_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Images that follow each other in ``images.bin`` as in the request are one read; any
    order, repeats and gaps still give each image's own bytes."""
    store, images = _store(tmp_path)
    reader = LogReader(store / "log-000")
    by_key = {(c, t): b for c, t, b in images[0]}
    in_file = [(c, t) for c, t, _ in images[0]]  # the order the store appended them
    reads: list[int] = []
    real = store_mod._runs_of

    def counting(spans: list, starts: list) -> object:
        runs = list(real(spans, starts))
        reads.append(len(runs))
        return iter(runs)

    monkeypatch.setattr(store_mod, "_runs_of", counting)
    for refs, n_reads in (
        (in_file, 1),
        (in_file[::-1], len(in_file)),
        (in_file[:2] + in_file[3:], 2),  # a gap
        ([in_file[0], in_file[0], in_file[1]], 2),  # a repeat starts a new read
    ):
        data, bounds = reader.read_images(refs)
        assert [data[bounds[i] : bounds[i + 1]].tobytes() for i in range(len(refs))] == [
            by_key[k] for k in refs
        ]
        assert reads[-1] == n_reads
    bin_path = store / "log-000" / "images.bin"
    bin_path.write_bytes(bin_path.read_bytes()[:-10])
    with pytest.raises(StoreError, match="truncated"):
        reader.read_images(in_file)
