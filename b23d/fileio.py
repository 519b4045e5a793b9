"""Atomic file writes: a reader (or a process killed mid-write) sees the old file or the whole new one.

Everything the project writes that someone may read back later (checkpoints, metadata, prepared and
generated data, traces, recordings) goes through here: write to a temporary file in the target's folder,
then ``os.replace`` it over the target, which is atomic on POSIX file systems.
"""

from __future__ import annotations

import contextlib
import os
import signal
import tempfile
import threading
from collections.abc import Callable, Iterator
from pathlib import Path


def _umask() -> int:
    """The process umask, read without changing it (os.umask would, briefly, for every thread)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except OSError:
        pass
    return 0o022


def atomic_write(
    path: str | os.PathLike[str], write: Callable[[Path], object], *, fsync: bool = False
) -> Path:
    """Call ``write(tmp_path)`` and move the result over ``path`` only once it returned.

    ``fsync`` also flushes the file to disk before the rename (worth it for checkpoints, which a
    power loss should not corrupt; not for thousands of generated images). ``write`` may replace the
    temporary file (e.g. by a hard link) rather than write into it.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp = Path(name)
    try:
        write(tmp)
        # mkstemp makes 0600, and some writers (safetensors) replace the file with their own 0600 one:
        # give the result the mode open() would, after the writer is done.
        os.chmod(tmp, 0o666 & ~_umask())
        if fsync:
            with open(tmp, "rb") as handle:
                os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    # rename() between two links of one inode does nothing and leaves the source name (a rerun that
    # hard-links the same file again): the target already is the content, so drop the temp name.
    if os.path.lexists(tmp):
        tmp.unlink()
    return path


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes, *, fsync: bool = False) -> Path:
    return atomic_write(path, lambda tmp: tmp.write_bytes(data), fsync=fsync)


def atomic_write_text(path: str | os.PathLike[str], text: str, *, fsync: bool = False) -> Path:
    return atomic_write(path, lambda tmp: tmp.write_text(text, encoding="utf-8"), fsync=fsync)


def leftover_temporaries(folder: str | os.PathLike[str], name_glob: str) -> list[Path]:
    """Temporary files :func:`atomic_write` left in ``folder`` for targets matching ``name_glob`` (a kill
    between its write and its rename): ``.<target>.<random>.tmp``."""
    return sorted(path for path in Path(folder).glob(f".{name_glob}.*.tmp") if path.is_file())


@contextlib.contextmanager
def terminate_as_interrupt() -> Iterator[None]:
    """Inside the block SIGTERM raises KeyboardInterrupt, as Ctrl-C does, so that the cleanup that runs
    for Ctrl-C (staging folders, temporary files) runs for ``kill`` too. A no-op off the main thread."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def interrupt(signum, frame):
        raise KeyboardInterrupt(f"signal {signum}")

    previous = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)
