"""A PLY file's header, read and checked against the file's size before any reader allocates for it.

Open3D's PLY reader believes the header: a 242-byte file claiming 50 million vertices made it allocate
3.25 GB, and a truncated binary file came back "read" with its missing vertices zero-filled. So
:func:`check_ply` parses the header itself (ASCII up to ``end_header``, at most :data:`MAX_HEADER_BYTES`)
and refuses a file whose elements cannot fit in its bytes: in a binary file every fixed-size element
takes exactly its properties' bytes (a list property at least its count's), in an ASCII file every value
at least one character and one separator. What it returns lets the caller check the read against the
header's vertex count afterwards.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

MAX_HEADER_BYTES = 1 << 16
# PLY's scalar types and their sizes in bytes (both the classic and the sized spellings).
TYPE_SIZES = {
    "char": 1, "uchar": 1, "int8": 1, "uint8": 1,
    "short": 2, "ushort": 2, "int16": 2, "uint16": 2,
    "int": 4, "uint": 4, "int32": 4, "uint32": 4, "float": 4, "float32": 4,
    "double": 8, "float64": 8,
}  # fmt: skip
FORMATS = ("ascii", "binary_little_endian", "binary_big_endian")


@dataclass(frozen=True)
class PlyElement:
    name: str
    count: int
    fixed_bytes: int  # bytes of its scalar properties, plus each list's count (its least size)
    values: int  # properties (a list counted once: at least its count)
    has_lists: bool


@dataclass(frozen=True)
class PlyHeader:
    format: str
    elements: tuple[PlyElement, ...]
    header_bytes: int

    @property
    def vertex_count(self) -> int:
        return next((e.count for e in self.elements if e.name == "vertex"), 0)


def read_ply_header(path: Path) -> PlyHeader:
    """Parse ``path``'s header; ValueError naming the file when it is not a PLY header."""
    with open(path, "rb") as handle:
        head = handle.read(MAX_HEADER_BYTES)
    end = head.find(b"end_header")
    if not head.startswith(b"ply") or end < 0:
        what = (
            "no 'end_header' in its first 64 KiB"
            if head.startswith(b"ply")
            else "it does not start with 'ply'"
        )
        raise ValueError(f"{path}: not a PLY file ({what})")
    newline = head.find(b"\n", end)
    header_bytes = len(head) if newline < 0 else newline + 1
    lines = head[:end].decode("ascii", errors="replace").splitlines()
    fmt, elements, current = None, [], None
    for number, line in enumerate(lines[1:], start=2):
        words = line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        try:
            if words[0] == "format":
                fmt = words[1]
            elif words[0] == "element":
                current = [words[1], int(words[2]), 0, 0, False]
                if current[1] < 0:
                    raise ValueError("a negative count")
                elements.append(current)
            elif words[0] == "property" and current is not None:
                if words[1] == "list":
                    current[2] += TYPE_SIZES[words[2]]
                    current[4] = True
                    TYPE_SIZES[words[3]]  # noqa: B018 -- the item type must be known too
                else:
                    current[2] += TYPE_SIZES[words[1]]
                current[3] += 1
        except (IndexError, KeyError, ValueError) as error:
            raise ValueError(f"{path}: bad PLY header line {number} {line.strip()!r} ({error})") from None
    if fmt not in FORMATS:
        raise ValueError(f"{path}: unknown PLY format {fmt!r} (expected one of {', '.join(FORMATS)})")
    return PlyHeader(fmt, tuple(PlyElement(*e) for e in elements), header_bytes)


def check_ply(path: Path) -> PlyHeader:
    """The header of ``path``, after checking that the file can hold what it claims (ValueError if not)."""
    header = read_ply_header(path)
    available = Path(path).stat().st_size - header.header_bytes
    if header.format == "ascii":
        least = sum(e.count * 2 * max(e.values, 1) for e in header.elements)  # "v v v\n": 2 bytes a value
    else:
        least = sum(e.count * e.fixed_bytes for e in header.elements)
    if least > available:
        vertices = header.vertex_count
        raise ValueError(
            f"{path}: the PLY header claims {vertices} vertices ({least} bytes at least) but the file holds "
            f"{max(available, 0)} bytes after its header: truncated, or not what its header says"
        )
    return header


__all__ = ["PlyElement", "PlyHeader", "check_ply", "read_ply_header"]
