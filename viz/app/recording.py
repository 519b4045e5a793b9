"""The Rerun box of a view: writes a pair's recording in the background and says which pair it wrote."""

from __future__ import annotations

import threading
from pathlib import Path
from typing import TYPE_CHECKING, Any

from viz.app.worker import one_line

if TYPE_CHECKING:
    from concurrent.futures import Future

    from viz.app.jobs import Jobs
    from viz.app.worker import Worker


class RecordingBox:
    """``text``: the box's markdown handle; recordings go into ``folder`` (the app's ``--recordings``)."""

    def __init__(self, text: Any, worker: Worker, jobs: Jobs, folder: Path, lock: threading.RLock) -> None:
        self.text, self.worker, self.jobs, self.folder, self.lock = text, worker, jobs, folder, lock
        self.path: Path | None = None  # the latest recording written

    def write(self, trace, what: str) -> None:
        """Write ``trace``'s recording; ``what`` ("pair 2, trained") names it in every line the box says,
        since the pair on screen may change while it is written."""
        self.text.content = f"Writing the recording of {what}..."
        folder = self.folder
        future = self.worker.submit(
            "Rerun recording", lambda progress: self.jobs.record(trace, folder, progress), key=None
        )
        future.add_done_callback(lambda future: self._written(future, what))

    def clear(self) -> None:
        """Another pair or checkpoint is on screen: what the box said was of the one before."""
        self.text.content = ""

    def _written(self, future: Future, what: str) -> None:
        with self.lock:
            try:
                path = future.result()
            except Exception as error:  # noqa: BLE001 - said in the box
                self.text.content = f"Could not write the recording of {what}: {one_line(error)}"
                return
            self.path = path
            self.text.content = (
                f"Wrote `{path}` ({what}). Open it with `rerun {path}` (native viewer) or "
                f"`python -m viz serve {path}` (browser viewer on 127.0.0.1); scrub the `stage` timeline."
            )


__all__ = ["RecordingBox"]
