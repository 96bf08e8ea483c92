"""Where a chunk's bytes live while its messages are read: reused buffers.

Why: a multi-megabyte buffer fresh from the allocator is new memory, and every 4 KiB page of it
costs a page fault and a zeroing on first touch: ~1 ms per 4 MB measured on the dev VM, as much
as decompressing it. It hits hardest in a reading thread, whose allocator arena gives freed
memory back to the kernel eagerly. So:

- `BufferPool` hands out chunk buffers (read or decompressed into) and takes each back once
  nothing refers to it any more (no payload view of it lives: views hold a reference to the
  buffer's owner array, so its reference count says when it is free). In steady state no chunk
  touches fresh memory.
- `decompress_into` decompresses zstd / lz4 straight into such a buffer.

No maps of the file: an earlier version read uncompressed chunks through a read-only `mmap`
(no copy out of the page cache), but touching a mapped page past the end of a file that another
process has truncated kills the process with SIGBUS, and payload views live on in the caller
long after the read. Chunks are now read (`pread`) into these buffers: a cut-off file gives a
short read and a typed error. On the dev VM the read costs ~0.3 ms more CPU per 4 MB than the
map, but no wall time (`bench/bench_readers.py`, side by side): the decode then reads a buffer
just written instead of the page cache, and the read runs in the read-ahead thread.
"""

from __future__ import annotations

import sys

import lz4.frame
import numpy as np
import zstandard

__all__: list[str] = []  # private to readers._mcap_indexed

_POOLED = 1 << 20  # buffers from this size up are pooled; smaller ones are cheap to allocate
_POOL_SIZE = 8  # owner arrays kept at most (a chunk being read, read ahead, and in use)
_LZ4_PIECE = 2 << 20  # lz4 output per call: large enough to be fast, small enough to be reused
_INPUT_PIECE = 1 << 20  # compressed bytes pulled at a time from a source with `read`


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
    `len(out)` bytes. `data` is a buffer, or a source with `read(n)` (pieces of the compressed
    bytes, pulled as needed: each is decompressed while still in cache). Both decompressors
    release the GIL while they work."""
    size = out.size
    try:
        if compression == "zstd":
            reader = zstd.stream_reader(data, read_size=_INPUT_PIECE)
            n, view = 0, memoryview(out)
            while n < size:
                k = reader.readinto(view[n:])
                if not k:
                    break
                n += k
            extra = len(reader.read(1)) if n == size else 0
        elif compression == "lz4":
            dec, n, extra = lz4.frame.LZ4FrameDecompressor(), 0, 0
            if hasattr(data, "read"):
                pull = data.read
            else:
                whole = iter((data,))
                pull = lambda _: next(whole, b"")  # noqa: E731
            while not dec.eof:
                src = pull(_INPUT_PIECE) if dec.needs_input else b""
                if dec.needs_input and not len(src):
                    break  # cut off: no more input
                piece = dec.decompress(src, max_length=_LZ4_PIECE)
                if n + len(piece) > size:
                    extra = n + len(piece) - size
                    break
                np.copyto(out[n:n + len(piece)], np.frombuffer(piece, np.uint8))  # GIL freed
                n += len(piece)
                if not piece and not len(src):
                    break  # no progress either way
        else:
            raise DecompressError(f"unsupported compression {compression!r}")
    except (zstandard.ZstdError, RuntimeError, ValueError) as exc:
        raise DecompressError(f"{compression} data does not decompress: {exc}") from None
    if n != size or extra:
        got = f"more than {size}" if extra else str(n)
        raise DecompressError(f"{compression} data gives {got} bytes, its header says {size}")
