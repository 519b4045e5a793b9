"""Atomic writes: all or nothing, the previous file survives a writer that dies, the usual file mode."""

import os
from pathlib import Path

import pytest

from b23d.fileio import atomic_write, atomic_write_bytes, atomic_write_text


def test_a_failed_write_leaves_nothing(tmp_path):
    with pytest.raises(TypeError):
        atomic_write_bytes(tmp_path / "x.bin", object())  # type: ignore[arg-type]
    assert list(tmp_path.iterdir()) == []
    atomic_write_bytes(tmp_path / "x.bin", b"ok")
    assert (tmp_path / "x.bin").read_bytes() == b"ok"


def test_the_previous_file_survives_a_writer_that_dies(tmp_path):
    target = tmp_path / "keep.txt"
    target.write_text("previous")

    def dies_halfway(tmp: Path) -> None:
        tmp.write_text("half")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        atomic_write(target, dies_halfway, fsync=True)
    assert target.read_text() == "previous"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep.txt"]


def test_files_get_the_umask_mode_and_parents_are_created(tmp_path):
    umask = os.umask(0o022)
    try:
        path = atomic_write_text(tmp_path / "a" / "b" / "f.txt", "x")
    finally:
        os.umask(umask)
    assert path.read_text() == "x"
    assert path.stat().st_mode & 0o777 == 0o644
