"""What reading an MCAP log found wrong with it: `LogHealth`, filled in by `McapSource`."""

from __future__ import annotations

from dataclasses import dataclass, field

__all__ = ["ChunkInfo", "LogHealth"]


@dataclass(frozen=True)
class ChunkInfo:
    """One chunk record as the summary (or the scan) describes it. Offsets are file bytes."""

    offset: int
    length: int  # whole record, opcode and length field included
    compression: str  # "", "lz4" or "zstd"
    compressed_size: int
    uncompressed_size: int
    start_ns: int
    end_ns: int
    message_count: int | None = None  # known after a scan; the summary does not say


@dataclass
class LogHealth:
    """What reading a log found wrong. Empty lists, zeros and False mean healthy.

    `checked` says whether every byte was read (`McapSource.check()` or the recovery path);
    otherwise only the footer, the summary and the chunk headers were looked at, and damage inside
    a chunk shows up when (if) iteration reaches it.
    """

    truncated: bool = False  # the file ends before its footer and closing magic
    summary_ok: bool = True  # False: footer or summary present but unreadable or failing its CRC
    has_summary: bool = True  # False: no usable summary (absent by design, cut off, or broken)
    crc_failures: list[str] = field(default_factory=list)  # one per skipped chunk, with its range
    lost_byte_ranges: list[tuple[int, int]] = field(default_factory=list)  # [start, end) bytes
    messages_lost: int = 0  # counted from message indexes where they survive ...
    messages_lost_exact: bool = True  # ... else a lower bound, and this is False
    salvaged_messages: int = 0  # messages recovered from a cut-off (incomplete) chunk
    data_crc_ok: bool | None = None  # the DataEnd CRC over the data section; None: not checked
    time_backwards: dict[str, int] = field(default_factory=dict)  # topic -> count, in file order
    problems: list[str] = field(default_factory=list)  # every finding, one sentence each
    checked: bool = False

    @property
    def ok(self) -> bool:
        return not (self.truncated or self.crc_failures or self.lost_byte_ranges
                    or not self.summary_ok or self.data_crc_ok is False or self.messages_lost)

    def describe(self) -> list[str]:
        """Human-readable lines for `workbench info`."""
        if self.ok and not self.problems and not self.time_backwards:
            return ["healthy" + ("" if self.checked else " (structure only; not fully read)")]
        lines = list(self.problems)
        if self.messages_lost_exact:
            if self.messages_lost:
                lines.append(f"messages lost: {self.messages_lost}")
        elif self.messages_lost:
            lines.append(f"messages lost: at least {self.messages_lost}")
        else:  # the lost part held no index that could be counted (e.g. a cut-off summary)
            lines.append("messages lost: unknown (no index left to count them)")
        for topic, n in sorted(self.time_backwards.items()):
            lines.append(f"time goes backwards {n} time(s) on {topic}")
        return lines

    def problem(self, text: str) -> None:
        self.problems.append(text)
