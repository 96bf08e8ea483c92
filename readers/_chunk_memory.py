"""Where a chunk's bytes live while its messages are read: reused buffers and a map of the file.

Why: a multi-megabyte buffer fresh from the allocator is new memory, and every 4 KiB page of it
costs a page fault and a zeroing on first touch: ~1 ms per 4 MB measured on the dev VM, as much
as decompressing it. It hits hardest in a reading thread, whose allocator arena gives freed
memory back to the kernel eagerly. So:

- `BufferPool` hands out decompression buffers and takes each back once nothing refers to it any
  more (no payload view of it lives: views hold a reference to the buffer's owner array, so its
  reference count says when it is free). In steady state no chunk touches fresh memory.
- `decompress_into` decompresses zstd / lz4 straight into such a buffer.
- `FileMap` maps the file read-only, so compressed data is decompressed, and views into
  uncompressed chunks are read, in the page cache itself: no copy out of the kernel at all.
  Windows of the file are mapped one at a time and unmapped once no view into them is left, so
  resident memory stays flat in log length. Caveat of any map: truncating the file while it is
  being read ends the process (SIGBUS) instead of raising; logs are written next to their final
  name and renamed (`readers.writer`), never truncated in place.
"""

from __future__ import annotations

import mmap
import os
import sys
from typing import IO

import lz4.frame
import numpy as np
import zstandard

__all__: list[str] = []  # private to readers._mcap_indexed

WINDOW_BYTES = 32 << 20  # of the file mapped at a time (a run of whole chunks)
_POOLED = 1 << 20  # buffers from this size up are pooled; smaller ones are cheap to allocate
_POOL_SIZE = 8  # owner arrays kept at most (a chunk being read, read ahead, and in use)
_LZ4_PIECE = 2 << 20  # lz4 output per call: large enough to be fast, small enough to be reused


class DecompressError(Exception):
    """Chunk data that does not decompress to the size its header gives."""


class BufferPool:
    """Reusable uint8 buffers. `take(n)` returns an (n,) view of a free owner array.

    An owner is free when its reference count is what it was when it was made: every view of
    it (numpy slices, memoryviews of those, slices of the memoryviews) holds a reference to it
    through its base, so a payload view anywhere in the program keeps its buffer out of reuse.
    """

    def __init__(self) -> None:
        self._owners: list[np.ndarray] = []
        self._base = 0  # the reference count of an owner nobody else refers to

    def _free(self, i: int) -> bool:
        # Always this one expression (list item + the call's temporary), as when `_base` was
        # measured; the owners are only ever indexed, never bound to a name, so that no loop
        # variable (or enumerate's reused tuple) holds a reference while counting.
        return sys.getrefcount(self._owners[i]) <= self._base

    def take(self, n: int) -> np.ndarray:
        if n < _POOLED:
            return np.empty(n, np.uint8)
        best, sizes = -1, [o.size for o in self._owners]
        for i in range(len(sizes)):
            if sizes[i] >= n and (best < 0 or sizes[i] < sizes[best]) and self._free(i):
                best = i
        if best < 0:
            if len(self._owners) >= _POOL_SIZE:
                idle = [i for i in range(len(self._owners)) if self._free(i)]
                if not idle:  # every buffer is in use (a consumer keeps payloads): no pooling
                    return np.empty(n, np.uint8)
                self._owners.pop(min(idle, key=lambda i: self._owners[i].size))
            self._owners.append(np.empty(n, np.uint8))
            best = len(self._owners) - 1
            self._base = sys.getrefcount(self._owners[best])
        return self._owners[best][:n]


def decompress_into(compression: str, data, out: np.ndarray,
                    zstd: zstandard.ZstdDecompressor) -> None:
    """Decompress `data` into all of `out`; `DecompressError` unless it gives exactly
    `len(out)` bytes. Both decompressors release the GIL while they work."""
    size = out.size
    try:
        if compression == "zstd":
            reader, n, view = zstd.stream_reader(data), 0, memoryview(out)
            while n < size:
                k = reader.readinto(view[n:])
                if not k:
                    break
                n += k
            extra = len(reader.read(1)) if n == size else 0
        elif compression == "lz4":
            dec, n, src, extra = lz4.frame.LZ4FrameDecompressor(), 0, data, 0
            while not dec.eof:
                piece = dec.decompress(src, max_length=_LZ4_PIECE)
                src = b""
                if n + len(piece) > size:
                    extra = n + len(piece) - size
                    break
                np.copyto(out[n:n + len(piece)], np.frombuffer(piece, np.uint8))  # GIL freed
                n += len(piece)
                if not piece:
                    break  # cut off: no more output without more input
        else:
            raise DecompressError(f"unsupported compression {compression!r}")
    except (zstandard.ZstdError, RuntimeError, ValueError) as exc:
        raise DecompressError(f"{compression} data does not decompress: {exc}") from None
    if n != size or extra:
        got = f"more than {size}" if extra else str(n)
        raise DecompressError(f"{compression} data gives {got} bytes, its header says {size}")


class FileMap:
    """Read-only maps of a file, a window of at least `WINDOW_BYTES` (a run of chunks) at a
    time. A payload view keeps its window mapped; a window that nothing refers to any more is
    unmapped by its deallocation (which releases the GIL), so resident memory stays at the
    windows in use, flat in log length. Each live window holds a file descriptor (mmap's own
    duplicate), so a consumer keeping payloads from all over a 2 GB log holds ~64."""

    def __init__(self, fd: int, size: int) -> None:
        self._fd, self._size = fd, size
        self._start = self._end = 0
        self._window: memoryview | None = None  # over the current mmap; slices keep it alive
        self._failed = False  # a file system without maps: stop asking

    @classmethod
    def open(cls, f: IO[bytes]) -> "FileMap | None":
        try:
            fd = f.fileno()
            return cls(fd, os.fstat(fd).st_size)
        except (OSError, ValueError, AttributeError):  # not a real file: plain reads
            return None

    def view(self, start: int, length: int) -> memoryview | None:
        """The bytes [start, start + length) in place, or None where they cannot be mapped
        (past the end of the file, or a file system without maps: the caller reads them)."""
        if self._window is None or not (self._start <= start and start + length <= self._end):
            if self._failed or start + length > self._size:
                return None
            lo = start - start % mmap.ALLOCATIONGRANULARITY
            hi = min(self._size, max(start + length, lo + WINDOW_BYTES))
            self._window = None  # let the previous window go before mapping the next
            try:
                self._window = memoryview(mmap.mmap(self._fd, hi - lo, access=mmap.ACCESS_READ,
                                                    offset=lo))
            except (OSError, ValueError, OverflowError):
                self._failed = True
                return None
            self._start, self._end = lo, hi
        return self._window[start - self._start:start - self._start + length]
