"""Low-level MCAP access: the one place that reads records off disk.

`McapSource(path)` opens a log, validates CRCs and yields (schema, channel, message) in log-time
order. Its `health` reports what could not be read.

NOTE (initial version): uses the stock seeking reader only. The recovery path (walking records
when the summary is missing, skipping chunks that fail their CRC, salvaging a cut-off last chunk)
is to be built here behind the same interface.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Iterator

from mcap.reader import make_reader
from mcap.records import Channel, Message, Schema

from workbench.errors import NotMcapError

__all__ = ["LogHealth", "McapSource"]

MAGIC = b"\x89MCAP0\r\n"


@dataclass
class LogHealth:
    """What reading a log found wrong. Empty lists and False mean healthy."""

    truncated: bool = False
    summary_ok: bool = True
    crc_failures: list[str] = field(default_factory=list)  # human-readable, one per bad chunk
    lost_byte_ranges: list[tuple[int, int]] = field(default_factory=list)
    messages_lost: int = 0  # known from indexes/statistics where available, else a lower bound
    time_backwards: dict[str, int] = field(default_factory=dict)  # topic -> count

    @property
    def ok(self) -> bool:
        return not (self.truncated or self.crc_failures or self.lost_byte_ranges
                    or not self.summary_ok)


class McapSource:
    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        with open(self.path, "rb") as f:
            head = f.read(8)
        if head != MAGIC:
            raise NotMcapError(f"{self.path} is not an MCAP file: expected magic {MAGIC!r}, "
                               f"found {head!r}")
        self.health = LogHealth()

    def iter_messages(
        self, topics: Iterable[str] | None = None, start_ns: int | None = None,
        end_ns: int | None = None,
    ) -> Iterator[tuple[Schema | None, Channel, Message]]:
        with open(self.path, "rb") as f:
            reader = make_reader(f, validate_crcs=True)
            yield from reader.iter_messages(
                topics=list(topics) if topics is not None else None,
                start_time=start_ns, end_time=end_ns, log_time_order=True,
            )
