"""Content hashing and seeded randomness.

Every random draw in the toolkit comes from :func:`rng_for`, seeded by
``sha256(global_seed | key | purpose)``; never Python's ``hash()`` (salted per process) and never
an unseeded shuffle. Ids are content-addressed with :func:`sha256_hex` / :func:`stable_id`.

Encoded camera images are the bulk of every log (gigabytes per hour), so their content ids use
XXH3-128 (:func:`image_digest`, via the ``xxhash`` library) rather than sha256: 7-23 GB/s on one
core against 1.1-1.6 GB/s for sha256 with SHA-NI (measured on 20 kB and 56 kB images), and 128
bits make an accidental collision between two different images negligible (~n^2 / 2^129 for n
images). It is not a cryptographic hash: the ids deduplicate and check integrity against
corruption, not against a forger; shard files keep their sha256 in the dataset manifest.
"""

from __future__ import annotations

import dataclasses
import enum
import hashlib
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
from xxhash import xxh3_128_digest

IMAGE_DIGEST = "xxh3-128"
"""Name of the image content-digest algorithm, recorded in store manifests."""
IMAGE_DIGEST_BYTES = 16


def image_digest(data: bytes | bytearray | memoryview) -> bytes:
    """The 16-byte XXH3-128 digest (big-endian, the canonical form) of an encoded image."""
    return xxh3_128_digest(data)


def image_id(data: bytes | bytearray | memoryview) -> str:
    """Content id of an encoded image: the 32 hex digits of its XXH3-128 digest."""
    return image_digest(data).hex()


def image_id_matches(data: bytes | bytearray | memoryview, iid: str) -> bool:
    """Whether ``iid`` is the content id of ``data``. Ids of 64 hex digits are the sha256 ids
    of stores and datasets written before the switch to XXH3-128, and are checked as such."""
    if len(iid) == 64:
        return hashlib.sha256(data).hexdigest() == iid
    return image_id(data) == iid


def sha256_hex(data: bytes | str) -> str:
    if isinstance(data, str):
        data = data.encode("utf-8")
    return hashlib.sha256(data).hexdigest()


def _canon(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: _canon(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, enum.Enum):
        return _canon(obj.value)
    if isinstance(obj, dict):
        return {str(k): _canon(v) for k, v in sorted(obj.items(), key=lambda kv: str(kv[0]))}
    if isinstance(obj, list | tuple):
        return [_canon(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _canon(obj.tolist())
    if isinstance(obj, np.generic):
        return _canon(obj.item())
    if isinstance(obj, float):
        if math.isnan(obj) or math.isinf(obj):
            return repr(obj)
        return obj
    if isinstance(obj, Path):
        return str(obj)
    return obj


def canonical_json(obj: Any) -> str:
    """Deterministic JSON (sorted keys, no whitespace) of dataclasses, dicts, arrays and scalars."""
    return json.dumps(_canon(obj), sort_keys=True, separators=(",", ":"), ensure_ascii=False)


def config_hash(obj: Any, length: int = 16) -> str:
    """Hash of a config (or any JSON-able structure), the first ``length`` hex digits."""
    return sha256_hex(canonical_json(obj))[:length]


def stable_id(*parts: Any, length: int = 16) -> str:
    """Content-addressed id from parts, e.g. ``stable_id(log_id, t_ns, template_id)``."""
    return sha256_hex("|".join(canonical_json(p) if not isinstance(p, str) else p for p in parts))[:length]


def seed_for(global_seed: int, key: str, purpose: str) -> int:
    """A 64-bit seed from ``sha256(global_seed | key | purpose)``."""
    digest = hashlib.sha256(f"{int(global_seed)}|{key}|{purpose}".encode()).digest()
    return int.from_bytes(digest[:8], "little")


def rng_for(global_seed: int, key: str, purpose: str) -> np.random.Generator:
    """A numpy Generator for one (seed, key, purpose); independent of call order and process."""
    return np.random.Generator(np.random.PCG64(seed_for(global_seed, key, purpose)))


def bucket(key: str, n: int, salt: str = "") -> int:
    """A stable bucket in [0, n) for a key (used for split assignment by log)."""
    digest = hashlib.sha256(f"{salt}|{key}".encode()).digest()
    return int.from_bytes(digest[:8], "little") % n


def file_sha256(path: str | Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            b = f.read(chunk)
            if not b:
                break
            h.update(b)
    return h.hexdigest()


def fingerprint(path: str | Path) -> dict[str, Any]:
    """Source fingerprint: path, size and content hash (files) or a hash over a folder's files."""
    p = Path(path)
    if p.is_dir():
        h = hashlib.sha256()
        size = 0
        for f in sorted(q for q in p.rglob("*") if q.is_file()):
            rel = f.relative_to(p).as_posix()
            h.update(rel.encode() + b"\0" + file_sha256(f).encode() + b"\0")
            size += f.stat().st_size
        return {"path": str(p), "size": size, "sha256": h.hexdigest()}
    return {"path": str(p), "size": p.stat().st_size, "sha256": file_sha256(p)}
