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


def test_relinking_the_same_file_leaves_no_temp_name(tmp_path):
    """rename() between two links of one inode does nothing; the temp name must not stay behind."""
    source = tmp_path / "source.png"
    source.write_bytes(b"image")
    target = tmp_path / "out" / "color.png"

    def link(tmp: Path) -> None:
        tmp.unlink()
        os.link(source, tmp)

    atomic_write(target, link)
    atomic_write(target, link)  # a rerun: the target already is a link to the source
    assert sorted(p.name for p in target.parent.iterdir()) == ["color.png"]
    assert target.read_bytes() == b"image"


def test_a_writer_that_replaces_the_file_still_gets_the_umask_mode(tmp_path):
    def replace_with_private_file(tmp: Path) -> None:
        tmp.unlink()
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT, 0o600)  # what safetensors' writer does
        os.write(fd, b"x")
        os.close(fd)

    umask = os.umask(0o022)
    try:
        path = atomic_write(tmp_path / "f.bin", replace_with_private_file)
    finally:
        os.umask(umask)
    assert path.stat().st_mode & 0o777 == 0o644
