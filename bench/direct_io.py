"""Bulk image writes: a plain buffered write + fsync against :class:`drivecore.direct_io.DirectFile`.

    .venv/bin/python bench/direct_io.py [--mb 32] [--image-kb 10.6] [--repeats 9] [--dir DIR]

The workload is what the scene store's ``images.bin`` gets from an ingest: ``--mb`` megabytes of
JPEG-sized chunks (``--image-kb`` each, 10.6 kB: a 640x360 JPEG of the ingest bench), written
in order to a new file and made durable. Three variants, interleaved round by round (the
host is shared), each file deleted untimed before its next write:

* ``plain``: ``open(..., "wb")``, one ``write`` per image, ``flush`` + ``fsync`` (the store's
  writer before ``drivecore.direct_io``);
* ``direct``: ``DirectFile`` with ``O_DIRECT`` (aligned 1 MiB blocks written by a background
  thread, the padded tail cut back with ``ftruncate``), then ``sync``;
* ``direct 4 MiB blocks``: the same with the block size of the store's ``images.bin``
  (:data:`drivecore.store.IMAGES_BLOCK`: fewer, larger device requests);
* ``direct-off``: ``DirectFile`` with ``DRIVECORE_DIRECT_IO=0`` (the same blocks through the
  page cache: its fallback on file systems without ``O_DIRECT``).

CPU seconds are those of this process, all threads (``time.process_time``); wall seconds
include waiting for the disk. Medians over ``--repeats`` rounds and the ratios to ``plain``.
The file's bytes are checked to be the same for every variant.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench._common import table, write_json  # noqa: E402
from drivecore import direct_io  # noqa: E402
from drivecore.direct_io import DirectFile  # noqa: E402
from drivecore.store import IMAGES_BLOCK  # noqa: E402


def plain(path: Path, chunks: list[bytes]) -> None:
    with open(path, "wb") as f:
        for c in chunks:
            f.write(c)
        f.flush()
        os.fsync(f.fileno())


def direct(path: Path, chunks: list[bytes], block: int = direct_io.BLOCK) -> None:
    with DirectFile(path, block=block) as f:
        for c in chunks:
            f.write(c)
        f.sync()


def direct_images_block(path: Path, chunks: list[bytes]) -> None:
    direct(path, chunks, block=IMAGES_BLOCK)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mb", type=float, default=32.0)
    ap.add_argument("--image-kb", type=float, default=10.6)
    ap.add_argument("--repeats", type=int, default=9)
    ap.add_argument("--dir", default="", help="folder on the file system to test (default: a temp folder)")
    a = ap.parse_args()
    size = int(a.image_kb * 1000)
    n = max(1, int(a.mb * 1e6 / size))
    rng = os.urandom
    chunks = [rng(size) for _ in range(n)]
    want = hashlib.sha256(b"".join(chunks)).hexdigest()
    root = Path(tempfile.mkdtemp(prefix="bench-dio-", dir=a.dir or None))
    variants = {
        "plain": ("1", plain),
        "direct": ("1", direct),
        f"direct {IMAGES_BLOCK >> 20} MiB blocks (images.bin)": ("1", direct_images_block),
        "direct-off": ("0", direct),
    }
    cpu: dict[str, list[float]] = {k: [] for k in variants}
    wall: dict[str, list[float]] = {k: [] for k in variants}
    used_direct = False
    old = os.environ.get(direct_io.ENV)
    try:
        for _ in range(a.repeats):
            for name, (flag, fn) in variants.items():
                os.environ[direct_io.ENV] = flag
                p = root / f"{name}.bin"
                p.unlink(missing_ok=True)
                c0, t0 = time.process_time(), time.perf_counter()
                fn(p, chunks)
                wall[name].append(time.perf_counter() - t0)
                cpu[name].append(time.process_time() - c0)
                if hashlib.sha256(p.read_bytes()).hexdigest() != want:
                    raise SystemExit(f"{name}: the file's bytes differ from what was written")
            os.environ[direct_io.ENV] = "1"
            probe = DirectFile(root / "probe.bin")
            used_direct = probe.direct
            probe.close()
    finally:
        if old is None:
            os.environ.pop(direct_io.ENV, None)
        else:
            os.environ[direct_io.ENV] = old
        for p in root.iterdir():
            p.unlink()
        root.rmdir()
    med_c = {k: statistics.median(v) for k, v in cpu.items()}
    med_w = {k: statistics.median(v) for k, v in wall.items()}
    rows = [
        {
            "variant": k,
            "cpu_s": med_c[k],
            "wall_s": med_w[k],
            "cpu_vs_plain": med_c[k] / med_c["plain"],
            "wall_vs_plain": med_w[k] / med_w["plain"],
        }
        for k in variants
    ]
    print(
        f"{n} chunks of {size} B ({n * size / 1e6:.1f} MB) into {a.dir or tempfile.gettempdir()}; "
        f"O_DIRECT {'used' if used_direct else 'NOT available (fallback measured twice)'}; "
        f"median of {a.repeats}; load average {os.getloadavg()[0]:.2f}"
    )
    print(table(rows, ["variant", "cpu_s", "wall_s", "cpu_vs_plain", "wall_vs_plain"]))
    path = write_json(
        "direct_io",
        {
            "rows": rows,
            "chunks": n,
            "chunk_bytes": size,
            "o_direct": used_direct,
            "repeats": a.repeats,
            "cpu_s_all": cpu,
            "wall_s_all": wall,
        },
    )
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
