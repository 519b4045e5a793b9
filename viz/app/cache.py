"""Traces and demo-set metrics on disk, so that a pair seen once opens instantly the next time.

An entry is keyed by the SHA-256 of the checkpoint bytes the model was loaded from (a renamed or copied
checkpoint hits the cache, a retrained or replaced one does not), the SHA-256 of the split's metadata
file, the prepared root, the split and the pair index. Callers pass the digest of the bytes they loaded
(:func:`viz.trace.checkpoints.load_model_snapshot`), never one computed from the path afterwards: a result is
filed under the content that produced it. Files are ``<folder>/traces/<key>.npz``
(:meth:`viz.trace.trace.Trace.save`: arrays only, read back without pickle) and
``<folder>/metrics/<key>.json``, written atomically; an unreadable file counts as a miss. Traces beyond
``max_bytes`` in all are removed, least recently used first. A folder that cannot be written (read-only, not a
folder) is replaced by an in-memory cache for the run, with one warning.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import threading
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path
from typing import Any

CACHE_VERSION = 3  # 2: keyed by the loaded bytes' digest; 3: traces keep the ground-truth patch pairs
DEFAULT_MAX_BYTES = 2 << 30  # of traces on disk
MEMORY_TRACES = 64  # traces the in-memory fallback keeps


def default_cache_dir() -> Path:
    """``$XDG_CACHE_HOME/b23d/app`` (``~/.cache/b23d/app``)."""
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "b23d" / "app"


def _warn_stderr(text: str) -> None:
    print(f"b23d app: warning: {text}", file=sys.stderr, flush=True)


class TraceCache:
    """Traces and metrics under ``folder``, keyed by checkpoint content and pair.

    Args:
        folder: the cache folder (created when missing).
        max_bytes: traces on disk beyond this many bytes are removed, least recently used first.
        warn: called with one line when the folder cannot be written and memory takes over.
    """

    def __init__(
        self,
        folder: str | Path,
        *,
        max_bytes: int = DEFAULT_MAX_BYTES,
        warn: Callable[[str], None] = _warn_stderr,
    ) -> None:
        self.folder = Path(folder)
        self.max_bytes = max_bytes
        self._warn = warn
        self._digests: dict[tuple, str] = {}
        self._lock = threading.Lock()
        self._memory: OrderedDict[str, Any] | None = None  # set once the folder proved unwritable
        try:
            for sub in ("traces", "metrics"):
                (self.folder / sub).mkdir(parents=True, exist_ok=True)
            probe = self.folder / f".write-test-{os.getpid()}"
            probe.write_bytes(b"")
            probe.unlink()
        except OSError as error:
            self._fall_back(error)

    @property
    def in_memory(self) -> bool:
        """True once the folder could not be written and entries live in memory only."""
        return self._memory is not None

    # ------------------------------------------------------------------------------------ keys

    def file_digest(self, path: str | Path) -> str:
        """SHA-256 of a file's bytes, remembered while its device, inode, size, modification and change
        times all stay. The change time (ctime) is what catches a copy over the file that keeps its size
        and restores its mtime (``cp`` + ``touch -r``): only the kernel sets it, on every write. What is
        still trusted: that a file whose every one of these fields is unchanged has unchanged bytes."""
        from b23d import checkpoint

        path = Path(path)
        stat = path.stat()  # FileNotFoundError names the path
        memo = (str(path.resolve()), stat.st_dev, stat.st_ino, stat.st_size, stat.st_mtime_ns)
        memo += (stat.st_ctime_ns,)
        with self._lock:
            if memo in self._digests:
                return self._digests[memo]
        digest = checkpoint.file_digest(path)
        with self._lock:
            self._digests[memo] = digest
        return digest

    def key(self, checkpoint_sha256: str, data: str | Path, split: str, pair: int) -> str:
        """The cache key of (checkpoint content, split metadata content, pair)."""
        from b23d.data.dataset import metadata_path
        from viz.trace.trace import FORMAT_VERSION

        fields = {
            "version": CACHE_VERSION,
            "trace_format": FORMAT_VERSION,
            "checkpoint": checkpoint_sha256,
            "metadata": self.file_digest(metadata_path(Path(data), split)),
            "data": str(Path(data).resolve()),
            "split": split,
            "pair": int(pair),
        }
        return hashlib.sha256(json.dumps(fields, sort_keys=True).encode()).hexdigest()

    def path(self, key: str) -> Path:
        return self.folder / "traces" / f"{key}.npz"

    # ---------------------------------------------------------------------------------- traces

    def load(self, key: str):
        """The cached :class:`viz.trace.trace.Trace`, or None (absent, unreadable or of another format)."""
        from viz.trace.trace import Trace

        if self._memory is not None:
            with self._lock:
                return self._memory.get(("trace", key))
        path = self.path(key)
        if not path.is_file():
            return None
        try:
            trace = Trace.load(path)
        except (OSError, ValueError):
            return None
        try:
            os.utime(path)  # most recently used: the last to be pruned
        except OSError:
            pass
        return trace

    def save(self, key: str, trace) -> None:
        """File ``trace`` (and its metrics) under ``key``; memory takes over if the folder fails."""
        if self._memory is None:
            try:
                trace.save(self.path(key))
                self._write_metrics(key, trace.sample.scene_name, trace.metrics)
                self._prune()
                return
            except OSError as error:
                self._fall_back(error)
        self._remember(("trace", key), trace)
        self._remember(("metrics", key), (trace.sample.scene_name, dict(trace.metrics)))

    # --------------------------------------------------------------------------------- metrics

    def load_metrics(self, key: str) -> tuple[str, dict[str, Any]] | None:
        """(scene name, metrics) of a pair run before, or None."""
        if self._memory is not None:
            with self._lock:
                return self._memory.get(("metrics", key))
        try:
            payload = json.loads((self.folder / "metrics" / f"{key}.json").read_text(encoding="utf-8"))
            return str(payload["scene"]), dict(payload["metrics"])
        except (OSError, ValueError, KeyError, TypeError):
            return None

    def save_metrics(self, key: str, scene: str, metrics: dict[str, Any]) -> None:
        if self._memory is None:
            try:
                self._write_metrics(key, scene, metrics)
                return
            except OSError as error:
                self._fall_back(error)
        self._remember(("metrics", key), (scene, dict(metrics)))

    # ------------------------------------------------------------------------------- internals

    def _write_metrics(self, key: str, scene: str, metrics: dict[str, Any]) -> None:
        from b23d.fileio import atomic_write

        text = json.dumps({"scene": scene, "metrics": metrics})
        atomic_write(
            self.folder / "metrics" / f"{key}.json", lambda tmp: tmp.write_text(text, encoding="utf-8")
        )

    def _fall_back(self, error: OSError) -> None:
        with self._lock:
            if self._memory is not None:
                return
            self._memory = OrderedDict()
        reason = error.strerror or type(error).__name__
        self._warn(f"cache folder {self.folder} cannot be written ({reason}); caching in memory for this run")

    def _remember(self, key: tuple[str, str], value: Any) -> None:
        with self._lock:
            assert self._memory is not None
            self._memory[key] = value
            self._memory.move_to_end(key)
            traces = [k for k in self._memory if k[0] == "trace"]
            for old in traces[: max(0, len(traces) - MEMORY_TRACES)]:
                del self._memory[old]

    def _prune(self) -> None:
        """Remove the least recently used traces until they fit in ``max_bytes``."""
        entries = []
        for path in (self.folder / "traces").glob("*.npz"):
            try:
                stat = path.stat()
            except OSError:
                continue
            entries.append((stat.st_mtime_ns, stat.st_size, path))
        total = sum(size for _, size, _ in entries)
        for _, size, path in sorted(entries):
            if total <= self.max_bytes:
                break
            try:
                path.unlink()
                total -= size
            except OSError:
                pass


__all__ = ["CACHE_VERSION", "DEFAULT_MAX_BYTES", "TraceCache", "default_cache_dir"]
