"""Hostile point-cloud files, made by the test: a truncated binary PLY, a header that claims more than
the file holds, non-finite ASCII values. Each ends in one line naming the file, before any large
allocation, or is read with its bad points counted (issue 25, items 2 and 3)."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from b23d.data.ply_header import check_ply, read_ply_header
from b23d.data.user_pair import read_cloud
from tests.support.user_files import write_ply

POINTS = np.random.default_rng(0).uniform(-1, 1, (2000, 3))


def _binary_ply(tmp_path):
    return write_ply(tmp_path / "scan.ply", POINTS)


def test_a_truncated_binary_ply_is_refused(tmp_path):
    path = _binary_ply(tmp_path)
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * 0.6)])
    with pytest.raises(
        ValueError, match=r"scan\.ply: the PLY header claims 2000 vertices .* truncated"
    ) as error:
        read_cloud(path)
    assert "\n" not in str(error.value)


def test_a_header_claiming_fifty_million_vertices_is_refused_before_allocating(tmp_path):
    path = tmp_path / "bomb.ply"
    header = b"ply\nformat binary_little_endian 1.0\nelement vertex 50000000\n"
    header += b"property float x\nproperty float y\nproperty float z\nend_header\n"
    path.write_bytes(header + bytes(242 - len(header)))
    assert path.stat().st_size == 242
    # In a child process, so that its peak memory is its own (VmHWM of its own address space: ru_maxrss
    # would include the forked parent's): the refusal comes before Open3D allocates.
    code = (
        "import sys; from pathlib import Path; from b23d.data.user_pair import read_cloud\n"
        "try:\n    read_cloud(Path(sys.argv[1]))\nexcept ValueError as e:\n    print(e)\n"
        "print(next(l.split()[1] for l in open('/proc/self/status') if l.startswith('VmHWM')))"
    )
    done = subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True, text=True, check=True)
    message, peak_kib = done.stdout.strip().splitlines()
    assert "bomb.ply: the PLY header claims 50000000 vertices (600000000 bytes at least)" in message
    assert int(peak_kib) < 1_000_000  # < 1 GB (the claim is 0.6 GB as float32, 1.2 GB as float64)


def test_an_ascii_ply_with_nan_words_counts_every_bad_point(tmp_path):
    path = write_ply(tmp_path / "scan.ply", POINTS)
    ascii_path = tmp_path / "ascii.ply"
    import open3d as o3d

    o3d.io.write_point_cloud(str(ascii_path), o3d.io.read_point_cloud(str(path)), write_ascii=True)
    lines = ascii_path.read_text().splitlines()
    body = lines.index("end_header") + 1
    for row in range(body + 100, body + 1500):
        lines[row] = "nan nan nan"
    ascii_path.write_text("\n".join(lines) + "\n")
    finite, dropped = read_cloud(ascii_path)
    assert dropped == 1400 and len(finite) == 600


def test_an_ascii_ply_shorter_than_its_header_is_refused(tmp_path):
    path = tmp_path / "short.ply"
    path.write_text("ply\nformat ascii 1.0\nelement vertex 1000\nproperty float x\nproperty float y\n"
                    "property float z\nend_header\n0 0 0\n1 1 1\n")  # fmt: skip
    with pytest.raises(ValueError, match=r"short\.ply: the PLY header claims 1000 vertices"):
        read_cloud(path)


@pytest.mark.parametrize(
    ("header", "message"),
    [
        (b"ply\nformat ascii 1.0\nelement vertex 3\n", "no 'end_header'"),
        (b"ply\nformat exotic 1.0\nelement vertex 1\nend_header\n", "unknown PLY format 'exotic'"),
        (b"ply\nformat ascii 1.0\nelement vertex -4\nend_header\n", "bad PLY header line 3"),
        (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty quad x\nend_header\n", "bad PLY header line 4"),
    ],
)
def test_malformed_headers_are_one_line(tmp_path, header, message):
    path = tmp_path / "bad.ply"
    path.write_bytes(header + b"0\n")
    with pytest.raises(ValueError, match=message):
        read_ply_header(path)


def test_a_valid_binary_ply_passes_the_check_and_reads_whole(tmp_path):
    path = _binary_ply(tmp_path)
    header = check_ply(path)
    assert header.vertex_count == 2000 and header.format == "binary_little_endian"
    finite, dropped = read_cloud(path)
    assert dropped == 0
    np.testing.assert_allclose(finite, POINTS, atol=1e-6)
