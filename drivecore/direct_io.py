"""Sequential bulk writes that bypass the page cache (``O_DIRECT``) where the system allows.

The store's ``images.bin`` and a dataset's image parts are tens of megabytes written once, in
order, then made durable and not read again by the process that wrote them. Written through the
page cache, every byte is copied into a freshly allocated cache page and copied to the disk
again at the fsync: on the development VM (ext4) putting 32 MB of JPEGs into a file and
fsyncing it cost 35 ms of CPU and 56 ms of wall time, more than the MCAP library spends reading
and decoding the whole log. With ``O_DIRECT`` the disk reads the bytes straight from an aligned
user buffer: the same file took 16 ms of CPU and 39 ms of wall time (``bench/direct_io.py``
measures both in the same run). The writes run on a background thread (``os.write`` releases
the GIL), so the caller keeps producing bytes while the disk takes the previous block.

``O_DIRECT`` needs the buffer, the file offset and the length aligned to the device's logical
block (512 B or 4 KiB; :data:`ALIGN` covers both). The writer gathers the bytes into
page-aligned blocks of :data:`BLOCK` bytes and writes whole blocks directly; the last, partial
block goes through the page cache (so a file smaller than a block is a plain write, and no
padding has to be cut back). Where the flag is unknown (macOS,
Windows), refused at open (tmpfs, some overlay and network file systems) or refused by the
first write, the same file continues as an ordinary buffered one: the bytes on disk are the
same either way. ``DRIVECORE_DIRECT_IO=0`` in the environment turns the direct path off.

What a reader sees is unchanged: the file's bytes, length and durability (after :meth:`sync`)
are those of a plain write + fsync. The one difference is the page cache: a process that reads
the file right after it was written reads it from the disk.
"""

from __future__ import annotations

import contextlib
import errno
import mmap
import os
import queue
import threading
from pathlib import Path
from typing import Any

ALIGN = 4096  # a multiple of every common logical block size (512 B, 4 KiB)
BLOCK = 1 << 20  # bytes per direct write: large enough for full disk bandwidth
_BUFFERS = 4  # blocks in flight (filling + queued + being written): backpressure beyond that
ENV = "DRIVECORE_DIRECT_IO"
_O_DIRECT: int = getattr(os, "O_DIRECT", 0)
# Blocks of finished files, kept for the next file of the process (at most _BUFFERS per block
# size: 4 MiB at the default): a fresh anonymous map is faulted in page by page on first touch,
# about a tenth of the copy's cost for every new file.
_POOL: dict[int, list[mmap.mmap]] = {}
_POOL_LOCK = threading.Lock()


def _pooled(block: int) -> mmap.mmap:
    with _POOL_LOCK:
        free = _POOL.get(block)
        if free:
            return free.pop()
    return mmap.mmap(-1, block)


def _release(block: int, bufs: list[mmap.mmap]) -> None:
    with _POOL_LOCK:
        free = _POOL.setdefault(block, [])
        for b in bufs:
            if len(free) < _BUFFERS:
                free.append(b)
            else:
                b.close()


def direct_io_enabled() -> bool:
    """Whether new :class:`DirectFile` objects try ``O_DIRECT`` (the OS has it and
    ``DRIVECORE_DIRECT_IO`` is not ``0``)."""
    return bool(_O_DIRECT) and os.environ.get(ENV, "1").strip().lower() not in ("0", "false", "no", "off")


class DirectFile:
    """A new file written sequentially, bypassing the page cache where possible.

    ``write`` takes any contiguous byte buffer; ``tell`` is the number of bytes written so far.
    :meth:`finish` writes the last bytes (after it the file holds exactly what was written);
    :meth:`sync` makes the file durable (``fsync``); :meth:`close` finishes and closes. A write
    error of the background thread is raised by the next call. ``direct`` tells whether the
    file is still written with ``O_DIRECT`` (it may fall back to buffered writes mid-way).
    """

    def __init__(self, path: str | Path, *, block: int = BLOCK) -> None:
        if block <= 0 or block % ALIGN:
            raise ValueError(f"block must be a positive multiple of {ALIGN}, got {block}")
        self.path = Path(path)
        self.block = block
        flags = os.O_WRONLY | os.O_CREAT | os.O_TRUNC | getattr(os, "O_CLOEXEC", 0)
        self.direct = False
        fd = -1
        if direct_io_enabled():
            try:
                fd = os.open(self.path, flags | _O_DIRECT, 0o644)
                self.direct = True
            except OSError as e:
                if e.errno not in (errno.EINVAL, errno.EOPNOTSUPP, errno.ENOTSUP):
                    raise
        if fd < 0:
            fd = os.open(self.path, flags, 0o644)
        self._fd = fd
        self._size = 0  # bytes accepted by write()
        self._pos = 0  # bytes in the current block
        self._cur: mmap.mmap | None = None
        self._spare: queue.Queue[mmap.mmap] = queue.Queue()
        self._made = 0
        self._todo: queue.Queue[tuple[mmap.mmap, int] | None] = queue.Queue()
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None
        self._finished = False
        self.closed = False

    # ---------------------------------------------------------------- writing
    def write(self, data: Any) -> int:
        """Append ``data`` (bytes, bytearray, memoryview, ...); returns its length."""
        cur, pos = self._cur, self._pos
        kind = type(data)
        if (
            cur is not None
            and (
                kind is bytes
                or (kind is memoryview and data.format == "B" and data.ndim == 1 and data.c_contiguous)
            )
            and pos + len(data) < self.block
        ):
            # the common case (an image that fits the current block), without the checks below:
            # a current block exists only before finish(), and errors are raised at block ends
            n = len(data)
            cur[pos : pos + n] = data
            self._pos = pos + n
            self._size += n
            return n
        if self._finished:
            raise ValueError(f"{self.path}: write after finish()")
        self._raise_pending()
        mv = memoryview(data)
        if not mv.c_contiguous:
            raise ValueError("DirectFile.write needs a contiguous buffer")
        mv = mv.cast("B") if mv.format != "B" or mv.ndim != 1 else mv
        n = len(mv)
        i = 0
        while i < n:
            if self._cur is None:
                self._cur = self._take_buffer()
            k = min(self.block - self._pos, n - i)
            self._cur[self._pos : self._pos + k] = mv[i : i + k]
            self._pos += k
            i += k
            if self._pos == self.block:
                self._submit(self._cur, self.block)
                self._cur, self._pos = None, 0
        self._size += n
        return n

    def tell(self) -> int:
        return self._size

    def writable(self) -> bool:
        return True

    def flush(self) -> None:
        """Nothing to flush before :meth:`finish` (a partial block cannot be written directly);
        raises a pending write error."""
        self._raise_pending()

    def fileno(self) -> int:
        return self._fd

    def finish(self) -> None:
        """Write everything still buffered and wait for it; the file then holds exactly the
        bytes written (not yet fsynced: :meth:`sync`)."""
        if self._finished:
            self._raise_pending()
            return
        self._finished = True
        tail, n = self._cur, self._pos
        self._cur, self._pos = None, 0
        self._stop_thread()
        try:
            self._raise_pending()
            if tail is not None and n:
                if self.direct:
                    # the last, partial block through the page cache: no padding to a whole
                    # block and cut back, and a small file costs what a plain write does
                    # (the direct blocks before it are at other offsets, so the two mix safely)
                    import fcntl  # POSIX only, as O_DIRECT is

                    fl = fcntl.fcntl(self._fd, fcntl.F_GETFL)
                    fcntl.fcntl(self._fd, fcntl.F_SETFL, fl & ~_O_DIRECT)
                self._write_all(memoryview(tail)[:n])
        finally:
            self._give_back(tail)

    def sync(self) -> None:
        """:meth:`finish`, then fsync: the bytes and the length are on the disk."""
        self.finish()
        os.fsync(self._fd)

    def close(self) -> None:
        if self.closed:
            return
        try:
            self.finish()
        finally:
            self.closed = True
            os.close(self._fd)

    def abort(self) -> None:
        """Stop without finishing (the file is left partial; the caller removes it)."""
        if self.closed:
            return
        self._finished = True
        self._stop_thread()
        self._give_back(self._cur)
        self._cur = None
        self.closed = True
        os.close(self._fd)

    def __enter__(self) -> DirectFile:
        return self

    def __exit__(self, exc_type: object, exc: object, tb: object) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    # ---------------------------------------------------------------- internals
    def _take_buffer(self) -> mmap.mmap:
        # anonymous maps are page-aligned, as O_DIRECT needs; at most _BUFFERS are made, then
        # the caller waits for the writer thread to hand one back
        if self._made < _BUFFERS:
            with contextlib.suppress(queue.Empty):
                return self._spare.get_nowait()
            self._made += 1
            return _pooled(self.block)
        buf = self._spare.get()
        self._raise_pending()
        return buf

    def _give_back(self, extra: mmap.mmap | None) -> None:
        """Hand this file's blocks (all back from the stopped thread) to the next file."""
        bufs = [] if extra is None else [extra]
        while True:
            try:
                bufs.append(self._spare.get_nowait())
            except queue.Empty:
                break
        self._made = 0
        _release(self.block, bufs)

    def _submit(self, buf: mmap.mmap, n: int) -> None:
        if self._thread is None:
            self._thread = threading.Thread(
                target=self._run, name=f"direct-write-{self.path.name}", daemon=True
            )
            self._thread.start()
        self._todo.put((buf, n))

    def _run(self) -> None:
        while True:
            item = self._todo.get()
            if item is None:
                return
            buf, n = item
            try:
                if self._error is None:
                    self._write_all(memoryview(buf)[:n])
            except BaseException as e:  # raised in the caller's thread by the next call
                self._error = e
            finally:
                self._spare.put(buf)

    def _stop_thread(self) -> None:
        if self._thread is not None:
            self._todo.put(None)
            self._thread.join()
            self._thread = None

    def _write_all(self, mv: memoryview) -> None:
        off = 0
        while off < len(mv):
            try:
                off += os.write(self._fd, mv[off:])
            except OSError as e:
                if not (self.direct and e.errno == errno.EINVAL):
                    raise
                # the file system took the flag at open but refuses direct writes: go on
                # buffered (every write so far was whole blocks, so nothing is lost)
                import fcntl  # POSIX only, as O_DIRECT is

                fl = fcntl.fcntl(self._fd, fcntl.F_GETFL)
                fcntl.fcntl(self._fd, fcntl.F_SETFL, fl & ~_O_DIRECT)
                self.direct = False

    def _raise_pending(self) -> None:
        if self._error is not None:
            e, self._error = self._error, None
            self._finished = True
            raise e


def _address(buf: mmap.mmap) -> int:
    import ctypes

    return ctypes.addressof(ctypes.c_char.from_buffer(buf))


def write_whole_file(path: str | Path, buf: mmap.mmap, nbytes: int, *, sync: bool = True) -> None:
    """Write the first ``nbytes`` of ``buf`` as the whole content of the new file ``path``
    (created or truncated), fsynced when ``sync``; the same bytes as a :class:`DirectFile`.

    For bytes already gathered in one page-aligned buffer (an anonymous map: a Parquet file
    encoded in place, :func:`drivecore.shards.writer._write_parquet`): the whole blocks go to
    the disk straight from ``buf`` with ``O_DIRECT`` (no copy into blocks of a writer thread),
    the last partial block through the page cache, as :meth:`DirectFile.finish` does. Falls back
    to a plain write where ``O_DIRECT`` is off or refused, as :class:`DirectFile` does."""
    if nbytes < 0 or nbytes > len(buf):
        raise ValueError(f"nbytes {nbytes} outside the buffer's {len(buf)}")
    flags = os.O_WRONLY | os.O_CREAT | os.O_TRUNC | getattr(os, "O_CLOEXEC", 0)
    whole = nbytes - nbytes % ALIGN
    fd = -1
    direct = False
    if whole and direct_io_enabled() and _address(buf) % ALIGN == 0:
        try:
            fd = os.open(path, flags | _O_DIRECT, 0o644)
            direct = True
        except OSError as e:
            if e.errno not in (errno.EINVAL, errno.EOPNOTSUPP, errno.ENOTSUP):
                raise
    if fd < 0:
        fd = os.open(path, flags, 0o644)
    try:
        mv = memoryview(buf)
        off = 0
        if direct:
            import fcntl  # POSIX only, as O_DIRECT is

            try:
                while off < whole:
                    off += os.write(fd, mv[off:whole])
            except OSError as e:
                if e.errno != errno.EINVAL:
                    raise
                # the file system took the flag at open but refuses direct writes: go on buffered
                # from the last whole block written (every direct write so far was whole blocks)
                off -= off % ALIGN
                os.lseek(fd, off, os.SEEK_SET)
            fcntl.fcntl(fd, fcntl.F_SETFL, fcntl.fcntl(fd, fcntl.F_GETFL) & ~_O_DIRECT)
        while off < nbytes:
            off += os.write(fd, mv[off:nbytes])
        if sync:
            os.fsync(fd)
    finally:
        os.close(fd)
