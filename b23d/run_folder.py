"""A training run's folder: what is a checkpoint in it, which one is the newest, pruning, and metrics.jsonl.

``b23d train --out RUN`` writes ``RUN/checkpoints/step-<number>.pt``, ``RUN/metrics.jsonl`` (one JSON
record a step) and ``RUN/config.json``. Only files named ``step-<number>.pt`` are checkpoints; anything
else in ``checkpoints/`` is left alone (and listed by :func:`stray_checkpoint_names`). The trainer
(:mod:`b23d.train`) keeps the folder truthful across restarts with these functions; tools that read a
run (scripts/make_demo_assets.py, a viewer watching training) find its checkpoints with them.

Imports only :mod:`b23d.fileio`.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

from b23d.fileio import atomic_write_text

CHECKPOINT_GLOB = "step-*.pt"
CHECKPOINT_NAME = re.compile(r"step-(\d+)\.pt")


def checkpoint_files(run_dir: Path) -> list[tuple[int, Path]]:
    """``(step, path)`` of every ``step-<number>.pt`` in ``run_dir/checkpoints``, by step."""
    found = []
    for path in Path(run_dir, "checkpoints").glob(CHECKPOINT_GLOB):
        match = CHECKPOINT_NAME.fullmatch(path.name)
        if match and path.is_file():
            found.append((int(match[1]), path))
    return sorted(found)


def stray_checkpoint_names(run_dir: Path) -> list[Path]:
    """Files in ``checkpoints/`` that look like checkpoints but are not named ``step-<number>.pt``."""
    return sorted(
        path
        for path in Path(run_dir, "checkpoints").glob(CHECKPOINT_GLOB)
        if not (CHECKPOINT_NAME.fullmatch(path.name) and path.is_file())
    )


def latest_checkpoint(run_dir: Path) -> Path | None:
    """The newest ``step-<number>.pt`` in ``run_dir/checkpoints`` (by step number), or None."""
    files = checkpoint_files(run_dir)
    return files[-1][1] if files else None


def prune_checkpoints(run_dir: Path, keep_last: int | None, keep_every: int | None = None) -> list[Path]:
    """Delete all but the newest ``keep_last`` checkpoints, sparing every step that is a multiple of
    ``keep_every``; returns what was deleted. ``keep_last=None`` keeps everything."""
    if keep_last is None:
        return []
    files = checkpoint_files(run_dir)
    doomed = [
        path
        for step, path in files[: max(len(files) - keep_last, 0)]
        if not (keep_every and step % keep_every == 0)
    ]
    for path in doomed:
        path.unlink(missing_ok=True)
    return doomed


def truncate_metrics(path: Path, step: int) -> int:
    """Keep the records of ``metrics.jsonl`` up to ``step`` (and drop a line cut by a kill); returns
    how many records were dropped."""
    if not path.is_file():
        return 0
    kept, dropped = [], 0
    for line in path.read_text(encoding="utf-8").splitlines():
        try:
            record = json.loads(line)
            keep = isinstance(record, dict) and int(record.get("step", 0)) <= step
        except (json.JSONDecodeError, TypeError, ValueError):
            keep = False
        if keep:
            kept.append(line)
        else:
            dropped += 1
    if dropped:
        atomic_write_text(path, "".join(f"{line}\n" for line in kept))
    return dropped


__all__ = [
    "CHECKPOINT_GLOB",
    "CHECKPOINT_NAME",
    "checkpoint_files",
    "latest_checkpoint",
    "prune_checkpoints",
    "stray_checkpoint_names",
    "truncate_metrics",
]
