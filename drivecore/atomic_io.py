"""Atomic writes: temp file in the same folder, fsync, rename.

A reader never sees a half-written file under its final name, so "file exists" means "file is
complete". A crash leaves at most a ``.tmp-*`` file, which the next write replaces.

``durable=False`` leaves the fsync out: the rename is still atomic for a killed process (the
page cache holds the whole file), but after a machine crash the file may be missing, empty or
torn. Only for files that are a cache of what can be recomputed, read by code that treats an
unreadable copy as absent (e.g. a dataset merge's per-shard done records).
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any


@contextlib.contextmanager
def atomic_open(path: str | Path, mode: str = "wb", *, durable: bool = True) -> Iterator[IO[Any]]:
    """Open a temp file beside ``path``; on clean exit it is fsynced (unless ``durable=False``)
    and renamed onto ``path``."""
    if "w" not in mode:
        raise ValueError("atomic_open is for writing")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".tmp-{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, mode) as f:
            yield f
            f.flush()
            if durable:
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def atomic_write_bytes(path: str | Path, data: bytes, *, durable: bool = True) -> None:
    with atomic_open(path, "wb", durable=durable) as f:
        f.write(data)


def atomic_write_text(path: str | Path, text: str, *, durable: bool = True) -> None:
    atomic_write_bytes(path, text.encode("utf-8"), durable=durable)


def atomic_write_json(path: str | Path, obj: Any, *, durable: bool = True) -> None:
    """Pretty, sorted, newline-terminated JSON, so that equal content gives equal bytes."""
    atomic_write_text(
        path, json.dumps(obj, indent=2, sort_keys=True, ensure_ascii=False) + "\n", durable=durable
    )


def clean_temp_files(folder: str | Path) -> int:
    """Remove leftovers of interrupted atomic writes in ``folder``; returns how many."""
    n = 0
    folder = Path(folder)
    if not folder.exists():
        return 0
    for p in folder.glob(".tmp-*"):
        with contextlib.suppress(OSError):
            p.unlink()
            n += 1
    return n
