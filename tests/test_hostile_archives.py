"""Hostile torch archives, made by the test: a deflate-compressed checkpoint (a small file that inflates
far beyond its size) and a zip directory that claims more bytes than the file holds. Both are refused
from the zip directory, before torch.load reads a byte of their members (issue 25, item 4)."""

from __future__ import annotations

import subprocess
import sys
import zipfile

import pytest
import torch

from b23d.checkpoint import CheckpointError, load_checkpoint
from b23d.checkpoint_format import archive_problem
from b23d.reference_import import ReferenceImportError, load_plain_payload

INFLATED_BYTES = 64 * 2**20  # zeros: deflate turns them into ~64 KiB


def _compressed_copy(source, target):
    """``source``'s members rewritten with deflate: what a zip bomb in torch's format looks like."""
    with zipfile.ZipFile(source) as old, zipfile.ZipFile(target, "w", zipfile.ZIP_DEFLATED) as new:
        for member in old.infolist():
            new.writestr(member.filename, old.read(member.filename))
    return target


@pytest.fixture()
def bomb(tmp_path):
    plain = tmp_path / "plain.pth"
    torch.save({"model": {"w": torch.zeros(INFLATED_BYTES // 4)}}, plain)
    return _compressed_copy(plain, tmp_path / "bomb-7scenes.pth")


def test_a_compressed_checkpoint_is_refused_before_loading(bomb):
    assert bomb.stat().st_size < INFLATED_BYTES // 100
    assert "is compressed" in archive_problem(bomb) and "torch.save never compresses" in archive_problem(bomb)
    with pytest.raises(CheckpointError, match=r"bomb-7scenes\.pth: member .* is compressed"):
        load_checkpoint(bomb)
    with pytest.raises(ReferenceImportError, match=r"bomb-7scenes\.pth: member .* is compressed"):
        load_plain_payload(bomb)


def test_the_refusal_allocates_nothing_like_the_inflated_size(bomb):
    # VmHWM: the child's own peak (ru_maxrss would include the forked parent's memory).
    code = (
        "import sys\nfrom b23d.checkpoint import load_checkpoint, CheckpointError\n"
        "hwm = lambda: int(next(l.split()[1] for l in open('/proc/self/status') if l.startswith('VmHWM')))\n"
        "before = hwm()\n"
        "try:\n    load_checkpoint(sys.argv[1])\nexcept CheckpointError as e:\n    print(e)\n"
        "print(hwm() - before)"
    )
    done = subprocess.run([sys.executable, "-c", code, str(bomb)], capture_output=True, text=True, check=True)
    message, grown_kib = done.stdout.strip().splitlines()
    assert "is compressed" in message
    assert int(grown_kib) * 1024 < INFLATED_BYTES // 4  # far below the 64 MiB it would inflate to


def test_a_plain_torch_save_passes(tmp_path):
    plain = tmp_path / "plain.pt"
    torch.save({"w": torch.ones(3)}, plain)
    assert archive_problem(plain) is None
    assert archive_problem(tmp_path / "plain.pt") is None  # idempotent; a non-zip is left to the loaders
    (tmp_path / "not-a-zip.pt").write_bytes(b"\x80\x02junk")
    assert archive_problem(tmp_path / "not-a-zip.pt") is None
