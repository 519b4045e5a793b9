"""Following training run folders (``app.py --run``): checkpoints written while the app is open appear, and
those a trainer prunes (``--keep-last``) disappear, without a restart.

A poll every ``interval`` seconds lists each run's ``checkpoints/step-<n>.pt`` (:mod:`b23d.run_folder`).
A file is taken only once its size and modification time are the same on two polls in a row: the trainer
writes a temporary file and renames it (complete at once), but a user's ``cp`` into the folder grows the
file while it copies, and a half-written checkpoint must never be read. Should one still change later
(copied over in place), the app files results by content digest, so the new bytes are simply run again.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from pathlib import Path

from viz.app.assets import CheckpointSource, run_checkpoint_sources

POLL_SECONDS = 5.0  # a new checkpoint is listed 5-10 s after it is complete


class RunFollower:
    """Polls ``runs``; ``on_change(ready, present)`` gets the checkpoints that became ready since the last
    poll and the paths of every checkpoint there now (the ones missing from it were deleted).

    ``known``: paths already listed (the checkpoints found at start), never reported as new.
    """

    def __init__(
        self,
        runs: tuple[Path, ...],
        on_change: Callable[[list[CheckpointSource], set[Path]], None],
        *,
        known: set[Path] = frozenset(),
        interval: float = POLL_SECONDS,
    ) -> None:
        self.runs, self.on_change, self.interval = runs, on_change, interval
        self.known = set(known)
        self._last_stat: dict[Path, tuple[int, int]] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="b23d-run-follower", daemon=True)

    def start(self) -> RunFollower:
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5.0)

    def poll(self) -> tuple[list[CheckpointSource], set[Path]]:
        """One look at the folders: (checkpoints ready and not known before, every checkpoint path now)."""
        ready, present, stats = [], set(), {}
        for run in self.runs:
            for source in run_checkpoint_sources(run):
                present.add(source.path)
                if source.path in self.known:
                    continue
                try:
                    stat = source.path.stat()
                except OSError:
                    continue  # gone between the listing and the stat
                stats[source.path] = (stat.st_size, stat.st_mtime_ns)
                if self._last_stat.get(source.path) == stats[source.path]:
                    ready.append(source)
                    self.known.add(source.path)
        self._last_stat = stats  # files still changing are compared again next time
        return ready, present

    def _loop(self) -> None:
        while not self._stop.wait(self.interval):
            try:
                ready, present = self.poll()
                self.on_change(ready, present)
            except Exception as error:  # noqa: BLE001 - a folder that cannot be read now may be readable later
                print(f"b23d app: warning: following the run folders: {error}", flush=True)


__all__ = ["POLL_SECONDS", "RunFollower"]
