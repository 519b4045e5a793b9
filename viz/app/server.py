"""The viser app: one server, shared results, and a session per browser tab, wired together.

:class:`App` starts the viser server, the background :class:`viz.app.worker.Worker` and the
:class:`viz.app.results.SharedResults` every tab draws from. Each browser tab that connects gets its own
:class:`viz.app.session.Session` built in the tab's own GUI and scene (viser's per-client handles), so
two tabs never change each other's pair, checkpoint, stage, selection or camera; models, traces and gap
results are computed once for all of them. With a ``token`` a tab is served only when the URL carries it.
:meth:`App.local_session` builds a session in the server's own handles for tests and benchmarks that
drive the app without a browser. All drawing happens under one lock: callbacks come from viser's thread
pool and the worker's thread.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import ipaddress
import secrets
import sys
import threading
import time
import urllib.parse
from dataclasses import dataclass
from pathlib import Path

import viser

from viz.analysis.timeline import TimelineSettings
from viz.app.assets import CheckpointSource, Sources
from viz.app.cache import DEFAULT_MAX_BYTES, TraceCache, default_cache_dir
from viz.app.follow import POLL_SECONDS, RunFollower
from viz.app.jobs import Jobs
from viz.app.results import SharedResults
from viz.app.session import Session
from viz.app.worker import Worker, WorkerStatus

LOOPBACK = "127.0.0.1"
TOKEN_PARAMETER = "token"


@dataclass(frozen=True)
class AppOptions:
    host: str = LOOPBACK  # viser's own default is every interface
    port: int = 8080  # taken: viser tries the next ones
    token: str | None = None  # required in the URL when set ("" : make a random one)
    cache: Path | None = None  # default: ~/.cache/b23d/app
    cache_max_bytes: int = DEFAULT_MAX_BYTES  # traces on disk beyond this are removed, oldest first
    recordings: Path = Path("recordings")  # where "Write Rerun recording" puts .rrd files
    device: str = "auto"
    threads: int = 0  # torch threads in the worker, 0: torch's default
    background: bool = True  # fill in the demo-set metrics and the modality gap behind the current pair
    demo_pairs: int = 100  # the demo-set metrics run on at most this many pairs, spread over the split
    gap_pairs: int = 8  # pairs pooled for the modality gap
    gap_points: int = 1000  # features per modality in the t-SNE / MMD
    follow_seconds: float = POLL_SECONDS  # how often the --run folders are looked at
    timeline_pairs: int = TimelineSettings.pairs  # pairs of each Run-tab row (viz timeline --pairs)

    def __post_init__(self) -> None:
        if not 0 <= self.port <= 65535:
            raise ValueError(f"--port must be in 0..65535, got {self.port}")
        for name in ("threads", "demo_pairs"):
            if getattr(self, name) < 0:
                raise ValueError(f"--{name.replace('_', '-')} must be >= 0, got {getattr(self, name)}")
        if self.gap_pairs < 1 or self.gap_points < 2:
            raise ValueError(
                f"gap_pairs must be >= 1 and gap_points >= 2, got {self.gap_pairs}, {self.gap_points}"
            )
        if self.token is not None and not all(c.isalnum() or c in "-_" for c in self.token):
            raise ValueError("--token may hold letters, digits, '-' and '_' only (it goes into the URL)")


def host_warning(host: str, token: str | None) -> str | None:
    """The warning a non-loopback ``host`` deserves, or None (loopback: only this machine connects)."""
    if host == "localhost" or _is_loopback(host):
        return None
    if token:
        return f"--host {host}: the app is reachable from other machines; only URLs with the token are served"
    return (
        f"--host {host}: anyone who can reach this machine can drive the app and read its data; "
        "pass --token to require a token in the URL"
    )


def _is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class App:
    """The browser app for ``sources``; serving as soon as it is constructed. Call :meth:`close` to stop."""

    def __init__(self, sources: Sources, options: AppOptions = AppOptions()) -> None:
        self.sources = sources
        self.options = options
        self.token = (options.token or secrets.token_urlsafe(16)) if options.token is not None else None
        self.names = [c.name for c in sources.checkpoints]
        self.lock = threading.RLock()
        self.sessions: dict[int, Session] = {}  # by viser client id; -1: the local session
        self.refused: list[int] = []  # client ids turned away for a missing or wrong token
        self.cameras_seen: set[int] = set()  # clients whose camera has reported its state
        self.started = time.perf_counter()
        self.cache_warnings: list[str] = []

        def warn(text: str) -> None:
            self.cache_warnings.append(text)
            print(f"b23d app: warning: {text}", file=sys.stderr, flush=True)

        with contextlib.redirect_stdout(io.StringIO()):  # viser's banner: serve() prints the URL itself
            self.server = viser.ViserServer(host=options.host, port=options.port, verbose=False)
        cache = TraceCache(options.cache or default_cache_dir(), max_bytes=options.cache_max_bytes, warn=warn)
        self.jobs = Jobs(
            sources,
            cache,
            device=options.device,
            threads=options.threads,
            gap_pairs=options.gap_pairs,
            gap_points=options.gap_points,
        )
        self.worker = Worker(on_status=self._on_worker_status)
        self.results = SharedResults(
            self.jobs,
            self.worker,
            self.names,
            self.lock,
            demo_pairs=options.demo_pairs,
            background=options.background,
            timeline=TimelineSettings(split=sources.split or "val", pairs=options.timeline_pairs),
        )
        self.first_ready = self.results.first_ready  # set once the first pair is ready to draw
        self.server.on_client_connect(self._on_connect)
        self.server.on_client_disconnect(self._on_disconnect)
        self.results.load_pairs()
        self.follower = None
        if sources.runs:
            known = {c.path for c in sources.checkpoints}
            self.follower = RunFollower(
                sources.runs, self.runs_changed, known=known, interval=options.follow_seconds
            ).start()

    def runs_changed(self, ready: list[CheckpointSource], present: set[Path]) -> None:
        """The run folders now hold ``present``; ``ready`` are new checkpoints to list (after the others,
        so every index a tab holds stays valid). Checkpoints of a run that are no longer there are unlisted
        (kept where a tab shows one), not forgotten: a file that comes back is the same entry again."""
        with self.lock:
            if ready:
                listed = {c.path for c in self.sources.checkpoints}
                new = tuple(c for c in ready if c.path not in listed)
                sources = dataclasses.replace(self.sources, checkpoints=self.sources.checkpoints + new)
                self.sources = self.jobs.sources = sources
                self.names.extend(c.name for c in new)  # the list the results and the sessions share
            runs = {run.resolve() for run in self.sources.runs}
            gone = {
                i
                for i, c in enumerate(self.sources.checkpoints)
                if c.path.parent.parent.resolve() in runs and c.path not in present
            }
            if not ready and gone == self.results.gone:
                return
            self.results.gone = gone
            for session in list(self.sessions.values()):
                session.sources = self.sources
                session.checkpoints_changed()
            self.results.checkpoints_changed()

    @property
    def url(self) -> str:
        """The address to open; with a token it names the websocket too, since that is what carries it."""
        base = f"http://{self.server.get_host()}:{self.server.get_port()}"
        if self.token is None:
            return base
        socket = f"ws://{self.server.get_host()}:{self.server.get_port()}/?{TOKEN_PARAMETER}={self.token}"
        return f"{base}/?websocket={socket}"

    def local_session(self) -> Session:
        """A session in the server's own GUI and scene (every tab sees it too): for tests and benchmarks
        that drive the app from Python; it moves the cameras of every connected tab. Refused with a
        token: the server's handles reach tabs before any token is checked."""
        if self.token is not None:
            raise RuntimeError("App.local_session: not with a token (every tab, token or not, would see it)")
        with self.lock:
            if -1 not in self.sessions:
                clients = self.server.get_clients
                self.sessions[-1] = self._session(
                    self.server, lambda: [c for c in clients().values() if c.client_id in self.cameras_seen]
                )
            return self.sessions[-1]

    def wait_idle(self, timeout: float | None = None) -> bool:
        """Block until the worker has nothing left to do (and its results are drawn)."""
        return self.worker.wait_idle(timeout)

    def close(self) -> None:
        if self.follower is not None:
            self.follower.close()
        self.results.flush(timeout=30.0)  # traces computed but not yet written reach the cache
        self.worker.close(wait=True)
        with contextlib.redirect_stdout(io.StringIO()):
            self.server.stop()

    # ================================================================================ clients

    def _on_connect(self, client: viser.ClientHandle) -> None:
        if not self._token_ok(client):
            with self.lock:
                self.refused.append(client.client_id)
            client.gui.add_markdown(
                "**Access denied.** This app needs the address it printed at start, token included."
            )
            return
        # Before a tab's first camera message viser's camera handle has no state to move from (setting
        # its position raised, and the first view was never framed): cameras are moved once they report.
        client.camera.on_update(lambda _: self._camera_reported(client))
        session = self._session(client, lambda: [client] if client.client_id in self.cameras_seen else [])
        with self.lock:
            self.sessions[client.client_id] = session
            if client.client_id in self.cameras_seen:  # reported while the session was being built
                session.camera_reported(client, first=True)

    def _camera_reported(self, client: viser.ClientHandle) -> None:
        with self.lock:
            first = client.client_id not in self.cameras_seen
            self.cameras_seen.add(client.client_id)
            for key in (client.client_id, -1):  # its own session, and the local one that moves every tab
                if (session := self.sessions.get(key)) is not None:
                    session.camera_reported(client, first)

    def _on_disconnect(self, client: viser.ClientHandle) -> None:
        with self.lock:
            session = self.sessions.pop(client.client_id, None)
            if session is not None:
                session.close()
                self.results.listeners.remove(session)

    def _token_ok(self, client: viser.ClientHandle) -> bool:
        """Whether the client's websocket request carries the token (always, without a token).

        viser exposes no per-connection request; the websocket connection it keeps per client does. Fails
        closed: a connection that cannot be inspected is refused."""
        if self.token is None:
            return True
        connection = getattr(self.server._websock_server, "_live_connections", {}).get(client.client_id)
        request = getattr(connection, "request", None)
        if request is None:
            return False
        query = urllib.parse.parse_qs(urllib.parse.urlsplit(request.path).query)
        return any(secrets.compare_digest(value, self.token) for value in query.get(TOKEN_PARAMETER, []))

    def _session(self, host, cameras) -> Session:
        session = Session(
            host, cameras, self.sources, self.results, self.worker, self.lock, self.options.recordings
        )
        with self.lock:
            self.results.listeners.append(session)
            if self.results.pairs or self.results.pairs_error:
                session.pairs_loaded()
            session.gap_changed()
            session.run_changed()
        return session

    def _on_worker_status(self, status: WorkerStatus) -> None:
        with self.lock:
            for session in list(self.sessions.values()):
                session.worker_status(status)


def serve(sources: Sources, options: AppOptions = AppOptions()) -> int:
    """Run the app until Ctrl-C; prints the URL (and a warning on a non-loopback host)."""
    app = App(sources, options)
    warning = host_warning(options.host, app.token)
    if warning is not None:
        print(f"b23d app: warning: {warning}", file=sys.stderr, flush=True)
    print(f"b23d app: {app.url}  (Ctrl-C to stop)", flush=True)
    try:
        if app.first_ready.wait(timeout=600):
            print(
                f"b23d app: first pair ready {time.perf_counter() - app.started:.1f} s after start",
                flush=True,
            )
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        pass
    finally:
        app.close()
    return 0


__all__ = ["LOOPBACK", "App", "AppOptions", "host_warning", "serve"]
