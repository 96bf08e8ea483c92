"""`atomic_path`: outputs appear whole or not at all, and never replace a file they may not."""

from __future__ import annotations

import errno
import os

import pytest

from readers.writer import atomic_path
from workbench.errors import OutputExistsError


def _leftovers(d):
    return sorted(p.name for p in d.iterdir() if p.name.endswith(".tmp"))


def test_output_appears_on_success_and_no_temp_file_is_left(tmp_path):
    out = tmp_path / "log.motion.mcap"
    with atomic_path(out) as tmp:
        assert not out.exists()  # written beside it, published at the end
        tmp.write_bytes(b"payload")
    assert out.read_bytes() == b"payload"
    assert _leftovers(tmp_path) == []


def test_output_created_by_another_writer_meanwhile_is_not_replaced(tmp_path):
    """The exists-check at the start is stale by the end: a second process writing the same
    output in between keeps its file, and this one gets a clear error."""
    out = tmp_path / "log.motion.mcap"
    with pytest.raises(OutputExistsError, match="created by someone else"):
        with atomic_path(out) as tmp:
            tmp.write_bytes(b"mine")
            out.write_bytes(b"theirs")  # another worker finished first
    assert out.read_bytes() == b"theirs"
    assert _leftovers(tmp_path) == []


def test_overwrite_replaces_an_output_that_appeared_meanwhile(tmp_path):
    out = tmp_path / "log.motion.mcap"
    with atomic_path(out, overwrite=True) as tmp:
        tmp.write_bytes(b"mine")
        out.write_bytes(b"theirs")
    assert out.read_bytes() == b"mine"
    assert _leftovers(tmp_path) == []


@pytest.mark.parametrize("appears", [False, True])
def test_without_hard_links_the_check_is_repeated_before_the_rename(tmp_path, monkeypatch, appears):
    """Filesystems without hard links (EPERM from link(2), as on some FUSE / SMB mounts)."""
    def no_links(src, dst, *a, **k):
        raise OSError(errno.EPERM, "Operation not permitted")

    out = tmp_path / "out.rrd"
    monkeypatch.setattr(os, "link", no_links)
    if appears:
        with pytest.raises(OutputExistsError):
            with atomic_path(out) as tmp:
                tmp.write_bytes(b"mine")
                out.write_bytes(b"theirs")
        assert out.read_bytes() == b"theirs"
    else:
        with atomic_path(out) as tmp:
            tmp.write_bytes(b"mine")
        assert out.read_bytes() == b"mine"
    assert _leftovers(tmp_path) == []


def test_a_failed_body_leaves_nothing(tmp_path):
    out = tmp_path / "out.mcap"
    with pytest.raises(RuntimeError):
        with atomic_path(out) as tmp:
            tmp.write_bytes(b"partial")
            raise RuntimeError("boom")
    assert not out.exists()
    assert _leftovers(tmp_path) == []


def test_an_interrupt_while_the_temp_file_is_set_up_leaves_nothing(tmp_path, monkeypatch):
    """Ctrl-C (or SIGTERM, which takes its path) between creating the temp file and entering the
    `with` block removes the file: nothing else would."""
    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(os, "chmod", interrupted)
    with pytest.raises(KeyboardInterrupt):
        with atomic_path(tmp_path / "out.mcap"):
            pass
    assert os.listdir(tmp_path) == []
