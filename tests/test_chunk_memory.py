"""Chunk memory: pooled buffers are reused only when free, decompression fills them exactly."""

from __future__ import annotations

import lz4.frame
import numpy as np
import pytest
import zstandard

from readers._chunk_memory import BufferPool, DecompressError, decompress_into

MB = 1 << 20


def test_a_buffer_with_a_live_view_is_not_handed_out_again():
    """While any view of a buffer lives (even a slice of a memoryview of it), take() gives
    other memory; once the views are gone the buffer is reused."""
    pool = BufferPool()
    a = pool.take(2 * MB)
    held = memoryview(a).toreadonly()[10:20]
    del a
    b = pool.take(2 * MB)
    assert not np.shares_memory(b, np.frombuffer(held, np.uint8))
    b_addr = b.__array_interface__["data"][0]
    del b, held
    c = pool.take(2 * MB)
    d = pool.take(2 * MB)
    assert b_addr in {c.__array_interface__["data"][0], d.__array_interface__["data"][0]}


def test_small_requests_are_not_pooled():
    """Below the pooling size a fresh array is returned (cheap, and never shared)."""
    pool = BufferPool()
    assert pool.take(1000).size == 1000 and not pool._owners


def test_pool_stops_pooling_when_every_buffer_is_kept():
    """A consumer that keeps every payload gets fresh buffers, none of them shared."""
    pool = BufferPool()
    kept = [pool.take(MB + k) for k in range(20)]
    bases = {x.__array_interface__["data"][0] for x in kept}
    assert len(bases) == 20 and len(pool._owners) <= 8


@pytest.mark.parametrize("compression", ["zstd", "lz4"])
def test_decompress_into_fills_the_buffer_exactly(compression):
    """zstd and lz4 data decompress into the whole buffer, byte for byte."""
    raw = np.random.default_rng(0).integers(0, 4, 5 * MB + 123, dtype=np.uint8).tobytes()
    data = zstandard.ZstdCompressor().compress(raw) if compression == "zstd" else \
        lz4.frame.compress(raw)
    out = np.empty(len(raw), np.uint8)
    decompress_into(compression, memoryview(data), out, zstandard.ZstdDecompressor())
    assert out.tobytes() == raw


@pytest.mark.parametrize("compression", ["zstd", "lz4"])
@pytest.mark.parametrize("damage", ["short", "long", "cut"])
def test_decompress_into_refuses_a_wrong_size(compression, damage):
    """Output shorter or longer than the header says, or cut-off data: DecompressError."""
    raw = bytes(range(256)) * 4096
    data = zstandard.ZstdCompressor().compress(raw) if compression == "zstd" else \
        lz4.frame.compress(raw)
    size = {"short": len(raw) + 10, "long": len(raw) - 10, "cut": len(raw)}[damage]
    if damage == "cut":
        data = data[:len(data) // 2]
    with pytest.raises(DecompressError, match=compression):
        decompress_into(compression, data, np.empty(size, np.uint8), zstandard.ZstdDecompressor())
