"""Image parts from a store's gathered read: bytes read once, in the part's order, only for the
images the part stores, and the part's data column a view of the read buffer (no copy)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

import drivecore.shards.writer as writer_mod
from drivecore.hashing import image_id
from drivecore.schema import CameraInfo
from drivecore.store import LogReader, SceneStore
from drivecore.testing import straight_road_log
from tests.drivecore.test_shards_fixtures import jpeg, log_content, make_writer

CAMS = ("CAM_F0", "CAM_L0", "CAM_R0")


def _store(tmp: Path) -> tuple[Path, list[list[tuple[str, int, bytes]]]]:
    """Two logs, three cameras, four frames; in log 1 the first front frame has log 0's bytes
    (an image two logs share) and its second left and right frames have the same bytes (one
    image under two cameras)."""
    cams = [CameraInfo(c, 32, 24, np.eye(3), np.eye(4)) for c in CAMS]
    store = SceneStore(tmp / "store")
    out = []
    for k in range(2):
        log = straight_road_log(n_steps=40, cameras=cams, log_id=f"log-{k:03d}")
        t0 = int(log.ego.t_ns[0])
        images = []
        for f in range(4):
            for i, c in enumerate(cams):
                seed = 100 * k + 10 * f + i
                if k == 1 and f == 0 and i == 0:
                    seed = 0  # log 0's first front image
                if k == 1 and f == 1 and i == 2:
                    seed = 100 * k + 10 * f + 1  # the left camera's bytes
                images.append((c.name, t0 + f * 100_000_000, jpeg(seed)))
        store.write(log, images)
        out.append(images)
    return tmp / "store", out


def _row(sample: str, ids: list[str], cams: list[str]) -> dict[str, Any]:
    return {**log_content(0, 1, 1)[1][0], "sample_id": sample, "image_ids": ids, "cameras": cams}


def _files(root: Path) -> dict[str, bytes]:
    return {
        p.relative_to(root).as_posix(): p.read_bytes()
        for p in sorted(root.rglob("*"))
        if p.is_file() and p.name not in ("manifest.json", "README.md")  # they name their folder
    }


def _write(out: Path, store: Path, images: list[list[tuple[str, int, bytes]]], fast: bool) -> None:
    w = make_writer(out, cameras=CAMS, splits={"train": 1.0})
    shared = image_id(images[0][0][2])
    for k in range(2):
        r = LogReader(store / f"log-{k:03d}")
        # rows in reverse time order, so the gathered read must reorder for the part
        refs = [(c, t) for c, t, _ in images[k]][::-1]
        with w.log(r.log_id) as lw:
            if k == 1:
                lw.stored_elsewhere([shared])
            if fast:
                ids = lw.add_store_images(r, refs)
            else:
                ids = [lw.add_image(r.image_bytes(c, t), c, t) for c, t in refs]
            by = dict(zip(refs, ids))
            for f, t in enumerate(sorted({t for _, t in refs})):
                lw.add(_row(f"{r.log_id}/{f}", [by[(c, t)] for c in CAMS], list(CAMS)))
    w.finalize()


def test_gathered_image_parts_are_the_same_bytes_read_once_without_a_copy(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    store, images = _store(tmp_path)
    _write(tmp_path / "plain", store, images, fast=False)

    reads: list[list[tuple[str, int]]] = []
    real_read = LogReader.read_images

    def spy_read(self: LogReader, keys: Any) -> Any:
        keys = list(keys)
        reads.append(keys)
        return real_read(self, keys)

    views: list[bool] = []
    real_contig = writer_mod._contiguous

    def spy_contig(spans: Any, n: int) -> Any:
        got = real_contig(spans, n)
        views.append(got is not None)
        return got

    monkeypatch.setattr(LogReader, "read_images", spy_read)
    monkeypatch.setattr(writer_mod, "_contiguous", spy_contig)
    _write(tmp_path / "fast", store, images, fast=True)

    a, b = _files(tmp_path / "plain"), _files(tmp_path / "fast")
    assert a.keys() == b.keys() and all(a[k] == b[k] for k in a)
    # log 0: all 12 images in (t_ns, camera) order; log 1: not the image log 0 stores, and the
    # right camera's copy of the left camera's bytes only once
    assert reads[0] == sorted(((c, t) for c, t, _ in images[0]), key=lambda k: (k[1], k[0]))
    t0 = images[1][0][1]
    assert (CAMS[0], t0) not in reads[1] and len(reads[1]) == 12 - 2
    # the data column of log 0's part is a view of its read buffer; log 1's skips the
    # duplicate (its part still stores every other image) and may be either
    assert views[0] is True
