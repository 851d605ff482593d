"""The image check of ingest (structure of every image, a reduced-scale decode of the sampled
ones) judges damaged JPEGs as a full-size colour decode does: an image truncated in the middle
is dropped whether or not it is a sampled one, and for garbage written into the entropy-coded
data the verdict of the 1/8-scale greyscale decode is the full decode's, image by image."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from drivecore.ingest import ros_common as rc
from drivecore.ingest.profiles import load_profile
from drivecore.store import SceneStore


def _photo(seed: int) -> bytes:
    """A 640x360 JPEG with texture everywhere (tens of kB of entropy-coded data, as a camera's)."""
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.integers(0, 255, (360, 640, 3), dtype=np.uint8), (5, 5), 2)
    return cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 85])[1].tobytes()


def _full_decode_ok(data: bytes) -> bool:
    """What a full-size colour decode says (the reference the reduced decode must agree with)."""
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR) is not None


def _assembler(tmp_path: Path) -> rc.LogAssembler:
    return rc.LogAssembler(tmp_path / "x.mcap", "mcap", SceneStore(tmp_path / "s"), load_profile("foxglove"))


GOOD = _photo(0)
SCAN = rc._jpeg_header_end(GOOD)  # where the entropy-coded data starts


def test_fixture_has_a_long_entropy_coded_segment() -> None:
    assert SCAN > 0 and len(GOOD) - SCAN > 20_000
    assert rc.image_decodes(GOOD) and _full_decode_ok(GOOD)


@pytest.mark.parametrize("frac", [0.05, 0.3, 0.5, 0.8, 0.99])
def test_truncated_in_the_middle_is_dropped(tmp_path: Path, frac: float) -> None:
    """Cut inside the entropy-coded data: the end marker is gone, so the structural check fails
    and forces a decode even for an image the sampling would not decode; the decode refuses it,
    as a full decode does, and the image is dropped and counted."""
    cut = SCAN + int((len(GOOD) - SCAN) * frac)
    bad = GOOD[:cut]
    assert not rc.image_structure_ok(bad, "jpeg")
    assert rc.image_decodes(bad) is False and _full_decode_ok(bad) is False
    asm = _assembler(tmp_path)
    asm.on_image("CAM_F0", 1, GOOD, "jpeg", "")  # the sampled first image, caches the header
    asm.on_image("CAM_F0", 2, bad, "jpeg", "")  # not a sampled one
    asm.on_image("CAM_F0", 3, _photo(3), "jpeg", "")
    assert asm.dropped["image_undecodable"] == 1
    assert asm.images["CAM_F0"] == 2
    asm.abort()


@pytest.mark.parametrize("seed", range(12))
def test_entropy_garbage_verdict_matches_a_full_decode(tmp_path: Path, seed: int) -> None:
    """Random bytes (markers among them) over part of the entropy-coded data, or the data cut
    short and closed with an end marker: the reduced decode accepts exactly what the full
    decode accepts, and a sampled image is stored exactly when the full decode accepts it."""
    rng = np.random.default_rng(seed)
    data = bytearray(GOOD)
    if seed % 4 == 3:
        cut = int(rng.integers(SCAN + 1, len(GOOD) - 2))
        damaged = bytes(data[:cut]) + b"\xff\xd9"
    else:
        start = int(rng.integers(SCAN, len(GOOD) - 600))
        n = int(rng.integers(1, 500))
        noise = rng.integers(0, 256, n, dtype=np.uint8)
        if seed % 2:  # sprinkle marker-like bytes (0xFF followed by anything)
            noise[:: max(1, n // 8)] = 0xFF
        data[start : start + n] = noise.tobytes()
        damaged = bytes(data)
    assert rc.image_structure_ok(damaged, "jpeg")  # the structure is intact: only a decode can tell
    full = _full_decode_ok(damaged)
    assert rc.image_decodes(damaged) is full
    asm = _assembler(tmp_path)
    asm.on_image("CAM_F0", 1, damaged, "jpeg", "")  # first image of the camera: decoded
    assert asm.images["CAM_F0"] == int(full)
    assert asm.dropped["image_undecodable"] == int(not full)
    asm.abort()


def test_reduced_decode_agrees_on_every_truncation_point() -> None:
    """Cuts every ~1/40 of the file, with and without an end marker appended: the reduced and
    the full decode give one verdict for each."""
    for cut in range(2, len(GOOD), max(1, len(GOOD) // 40)):
        for data in (GOOD[:cut], GOOD[:cut] + b"\xff\xd9"):
            assert rc.image_decodes(data) is _full_decode_ok(data), cut


@pytest.mark.parametrize(
    "inserted",
    [
        b"\xff\xd8",  # a second SOI
        b"\xff\xc0\x00\x11\x08\x01\x68\x02\x80\x03\x01\x22\x00\x02\x11\x01\x03\x11\x01",  # a second SOF
        b"\xff\xda\x00\x0c\x03\x01\x00\x02\x11\x03\x11\x00\x3f\x00",  # a stray SOS
        b"\xff\xdb\x00\x02",  # an empty quantisation table
        b"\xff\xd9",  # an early end marker
    ],
)
def test_markers_inside_the_entropy_data_judged_as_a_full_decode(inserted: bytes) -> None:
    mid = (SCAN + len(GOOD)) // 2
    damaged = GOOD[:mid] + inserted + GOOD[mid:]
    assert rc.image_decodes(damaged) is _full_decode_ok(damaged)
