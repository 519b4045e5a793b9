"""Traces on disk, so that a pair seen once opens instantly the next time, in this run or the next.

A trace is keyed by the SHA-256 of the checkpoint file's *bytes* (a renamed or copied checkpoint hits
the cache, a retrained one at the same path does not), the SHA-256 of the split's metadata file, the
prepared root, the split and the pair index. Files are ``<folder>/traces/<key>.npz``
(:meth:`viz.trace.Trace.save`: arrays only, read back without pickle), written atomically; an unreadable
file counts as a miss and is recomputed.
"""

from __future__ import annotations

import hashlib
import json
import os
import threading
from pathlib import Path

CACHE_VERSION = 1


def default_cache_dir() -> Path:
    """``$XDG_CACHE_HOME/b23d/app`` (``~/.cache/b23d/app``)."""
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "b23d" / "app"


class TraceCache:
    """Traces under ``folder``, keyed by checkpoint content hash and pair."""

    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder)
        self._digests: dict[tuple[str, int, int], str] = {}
        self._lock = threading.Lock()

    def file_digest(self, path: str | Path) -> str:
        """SHA-256 of a file's bytes, remembered while its size and modification time stay the same."""
        from viz.checkpoints import file_sha256

        path = Path(path)
        stat = path.stat()  # FileNotFoundError names the path
        memo = (str(path.resolve()), stat.st_size, stat.st_mtime_ns)
        with self._lock:
            if memo in self._digests:
                return self._digests[memo]
        digest = file_sha256(path)
        with self._lock:
            self._digests[memo] = digest
        return digest

    def key(self, checkpoint: str | Path, data: str | Path, split: str, pair: int) -> str:
        """The cache key of (checkpoint content, split metadata content, pair)."""
        from b23d.data.dataset import metadata_path
        from viz.trace import FORMAT_VERSION

        fields = {
            "version": CACHE_VERSION,
            "trace_format": FORMAT_VERSION,
            "checkpoint": self.file_digest(checkpoint),
            "metadata": self.file_digest(metadata_path(Path(data), split)),
            "data": str(Path(data).resolve()),
            "split": split,
            "pair": int(pair),
        }
        return hashlib.sha256(json.dumps(fields, sort_keys=True).encode()).hexdigest()

    def path(self, key: str) -> Path:
        return self.folder / "traces" / f"{key}.npz"

    def load(self, key: str):
        """The cached :class:`viz.trace.Trace`, or None (absent, unreadable or of another format)."""
        from viz.trace import Trace

        path = self.path(key)
        if not path.is_file():
            return None
        try:
            return Trace.load(path)
        except (OSError, ValueError):
            return None

    def save(self, key: str, trace) -> Path:
        """Write ``trace`` under ``key`` atomically."""
        return trace.save(self.path(key))


__all__ = ["CACHE_VERSION", "TraceCache", "default_cache_dir"]
