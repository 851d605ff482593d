"""The build's pass-through image path: ids from the store index (no rehash), images two logs
share stored once without a merge rewrite (same bytes as the rewrite), failed logs recovered."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

import drivecore.shards.writer as writer_mod
import drivevqa.build as build_mod
from drivecore.errors import DriveCoreError
from drivecore.shards import open_dataset, read_manifest, verify_dataset
from drivevqa.build import build
from drivevqa.generate import DriveVQAConfig
from tests.drivecore.test_features_logs import turn_log
from tests.drivevqa.helpers import store_of, with_cameras


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    # with_cameras draws frame k of every log alike: the logs share images (identical bytes)
    logs = [with_cameras(turn_log(t, n_steps=140), every=2) for t in ("left", "right", "straight")]
    return store_of(tmp_path_factory.mktemp("fast"), logs)


def _files(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_shared_images_same_bytes_as_the_merge_rewrite_and_no_rehash(
    store: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    cfg = DriveVQAConfig(stride_s=1.0)
    # reference: no image left to an earlier log (the merge rewrites the parts with repeats)
    with monkeypatch.context() as m:
        m.setattr(build_mod, "_shared_images", lambda *a, **k: {})
        build([store], tmp_path / "ref", cfg, progress=False)
    rewrites: list[str] = []
    real = writer_mod._write_shard

    def spy(w: Any, entry: dict, markers: Any, images: bool) -> dict:
        if images:
            rewrites.append(entry["path"])
        return real(w, entry, markers, images)

    def no_hash(data: bytes) -> str:
        raise AssertionError("pass-through image bytes hashed again")

    monkeypatch.setattr(writer_mod, "_write_shard", spy)
    monkeypatch.setattr(writer_mod, "image_id", no_hash)
    build([store], tmp_path / "fast", cfg, progress=False)
    assert rewrites == []
    a, b = _files(tmp_path / "ref"), _files(tmp_path / "fast")
    assert a.keys() == b.keys()
    for k in a:
        assert a[k] == b[k], k
    m = read_manifest(tmp_path / "fast")
    per_log_images = sum(len(ids) for ids in _image_ids_by_log(tmp_path / "fast").values())
    assert m["counts"]["images"] < per_log_images  # the logs did share images
    verify_dataset(tmp_path / "fast", full=True)
    ds = open_dataset(tmp_path / "fast")
    for i in range(len(ds)):
        for iid in ds[i]["image_ids"]:
            ds.image_bytes(iid)  # checks the bytes against the id


def _image_ids_by_log(path: Path) -> dict[str, set[str]]:
    out: dict[str, set[str]] = {}
    for split in ("train", "val", "test"):
        ds = open_dataset(path, split=split)
        for i in range(len(ds)):
            out.setdefault(ds[i]["log_id"], set()).update(ds[i]["image_ids"])
    return out


def test_a_log_failed_in_the_mapper_is_left_out_and_its_images_stored_by_the_next(
    store: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    failed: list[str] = []
    redone: list[str] = []
    real = writer_mod.DatasetWriter.discard_log

    def spy(self: Any, log_id: str) -> None:
        redone.append(log_id)
        real(self, log_id)

    monkeypatch.setattr(writer_mod.DatasetWriter, "discard_log", spy)

    def mapper(fn: Any, items: list[Any]) -> list[Any]:
        out = []
        for k, it in enumerate(items):
            if fn is build_mod._phase3 and k == 0:  # the first log's write fails
                failed.append(it[1])
                out.append(None)
                continue
            out.append(fn(it))
        return out

    cfg = DriveVQAConfig(stride_s=1.0)
    build([store], tmp_path / "ds", cfg, progress=False, mapper=mapper)
    assert len(failed) == 1 and redone  # a log that left images to the failed one was redone
    m = read_manifest(tmp_path / "ds")
    assert len(m["logs"]) == 2
    verify_dataset(tmp_path / "ds", full=True)
    ds = open_dataset(tmp_path / "ds")
    for i in range(len(ds)):
        for iid in ds[i]["image_ids"]:
            ds.image_bytes(iid)


def test_altered_store_index_is_a_clear_error(store: Path, tmp_path: Path) -> None:
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(store, bad)
    idx = next(bad.glob("*/images.parquet"))
    idx.write_bytes(idx.read_bytes()[:-1] + b"\x01")
    with pytest.raises(DriveCoreError, match="images.parquet"):
        build([bad], tmp_path / "ds", DriveVQAConfig(stride_s=1.0), progress=False)
