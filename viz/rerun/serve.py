"""Open recordings in Rerun's browser viewer, listening on 127.0.0.1 only.

``rr.serve_grpc`` / ``rr.serve_web_viewer`` bind every interface and take no host, so this runs the
``rerun`` executable from the rerun-sdk wheel instead::

    rerun --serve-web --bind 127.0.0.1 --port 9876 --web-viewer-port 9090 -

which serves the viewer's web app (bundled in the wheel, works offline) and a gRPC proxy holding the
recordings, both on loopback, without opening a browser (``--web-viewer`` would). ``python -m viz serve
FILE.rrd [...]`` (:mod:`viz.cli.serve`) starts it, prints the URL and stops it on Ctrl-C. Without a
browser: ``rerun FILE.rrd`` opens the native viewer (see docs/VIEWER.md).

Three things keep the server from outliving or confusing its owner:

- **It dies with its parent.** The child asks the kernel (``prctl(PR_SET_PDEATHSIG, SIGKILL)``, Linux)
  to be killed when the thread that started it ends, however that happens (SIGTERM, SIGINT, SIGKILL).
  Elsewhere the recordings' pipe below closes with the parent, which ends the server's input.
- **It does not spin while idle.** Given files on its command line, rerun 0.41's gRPC proxy keeps
  polling the finished file loaders in a busy loop (``re_grpc_server::spawn_from_rx_set``: the
  disconnected receivers are never dropped from its ``LogReceiverSet``, so ``recv`` returns at once,
  forever), a third to a whole core. The recordings are therefore written to its standard input
  (``-``), a stream rerun reads as one source that stays open, and blocks on, while we hold the pipe.
- **A port already in use is an error**, checked before starting and again by making sure that the
  process listening on both ports is our child (a second server would otherwise print the URL of the
  first one's recordings).
"""

from __future__ import annotations

import contextlib
import errno
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import quote

LOOPBACK = "127.0.0.1"
PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


class ViewerError(OSError):
    """The viewer could not be started (port in use, rerun exited); the CLI prints it as one line."""


@dataclass
class ViewerServer:
    """A running ``rerun --web-viewer`` process; a context manager that stops it on exit."""

    process: subprocess.Popen
    host: str
    grpc_port: int
    web_port: int
    url: str  # open this in a browser

    def close(self, timeout: float = 5.0) -> None:
        if self.process.stdin is not None:
            with contextlib.suppress(OSError):
                self.process.stdin.close()
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()

    def __enter__(self) -> ViewerServer:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


def rerun_executable() -> str:
    """The viewer binary of the rerun-sdk wheel (``$RERUN_CLI_PATH`` when set), else ``rerun`` on PATH.

    The wheel's ``rerun`` console script is a Python wrapper that runs this binary as a child process;
    starting the binary itself means that stopping our process stops the server.
    """
    if "RERUN_CLI_PATH" in os.environ:
        return os.environ["RERUN_CLI_PATH"]
    with contextlib.suppress(ImportError):
        import rerun_cli

        binary = Path(rerun_cli.__file__).parent / "rerun"
        if binary.is_file():
            return str(binary)
    found = shutil.which("rerun")
    if found is None:
        raise FileNotFoundError(
            "the `rerun` executable was not found; install rerun-sdk (pip install rerun-sdk)"
        )
    return found


def viewer_url(host: str, grpc_port: int, web_port: int, renderer: str | None = None) -> str:
    """The web viewer's address with the gRPC proxy to read from (``renderer="webgl"`` without WebGPU)."""
    proxy = quote(f"rerun+http://{host}:{grpc_port}/proxy", safe="")
    return f"http://{host}:{web_port}/?url={proxy}" + (f"&renderer={renderer}" if renderer else "")


def _die_with_parent(parent: int):
    """A ``preexec_fn``: in the child, ask Linux to SIGKILL it when its parent ends."""

    def arrange() -> None:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
        if os.getppid() != parent:  # the parent died before prctl took effect
            os._exit(1)

    return arrange if sys.platform.startswith("linux") else None


def check_port_free(host: str, port: int, flag: str) -> None:
    """Raise :class:`ViewerError` when ``host:port`` cannot be bound (as rerun binds: SO_REUSEADDR)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind((host, port))
        except OSError as error:
            reason = "already in use" if error.errno == errno.EADDRINUSE else (error.strerror or str(error))
            raise ViewerError(
                f"{flag} {port}: {host}:{port} is {reason} (another viewer?); pick another"
            ) from None


def serve(
    paths: list[str | Path],
    *,
    host: str = LOOPBACK,
    grpc_port: int = 9876,
    web_port: int = 9090,
    renderer: str | None = None,
    timeout: float = 30.0,
    quiet: bool = False,
) -> ViewerServer:
    """Start the web viewer on ``host`` serving ``paths`` (.rrd files); returns once both ports listen.

    Raises FileNotFoundError naming a missing recording, :class:`ViewerError` when a port is taken, the
    viewer exits or does not come up within ``timeout`` seconds. Call it from a thread that outlives
    the server (the main thread): on Linux the server is killed when the starting thread ends.
    """
    files = [Path(p) for p in paths]
    if not files:
        raise ValueError("serve: no recordings given")
    for path in files:
        if not path.is_file():
            raise FileNotFoundError(f"{path}: recording not found")
        check_recording(path)
    if grpc_port == web_port:
        raise ViewerError(f"--port and --web-port are both {grpc_port}; they must differ")
    check_port_free(host, grpc_port, "--port")
    check_port_free(host, web_port, "--web-port")
    command = [
        rerun_executable(),
        "--serve-web",  # not --web-viewer: that also opens a browser, a zombie on a headless machine
        "--bind",
        host,
        "--port",
        str(grpc_port),
        "--web-viewer-port",
        str(web_port),
        "-",  # the recordings come through stdin (see the module docstring)
    ]
    output = subprocess.DEVNULL if quiet else None
    process = subprocess.Popen(
        command,
        stdin=subprocess.PIPE,
        stdout=output,
        stderr=output,
        preexec_fn=_die_with_parent(os.getpid()),  # only prctl runs between fork and exec
    )
    server = ViewerServer(process, host, grpc_port, web_port, viewer_url(host, grpc_port, web_port, renderer))
    feeder = threading.Thread(target=_feed, args=(process, files), name="rerun-feed", daemon=True)
    feeder.start()
    deadline = time.monotonic() + timeout
    try:
        while not all(_listening(host, port) for port in (grpc_port, web_port)):
            if process.poll() is not None:  # the ports were free a moment ago: rerun itself gave up
                raise ViewerError(
                    f"rerun exited with code {process.returncode} before serving "
                    f"{', '.join(str(p) for p in files)} (ports {grpc_port} / {web_port} were free)"
                )
            if time.monotonic() > deadline:
                raise ViewerError(
                    f"the rerun viewer did not listen on {host}:{grpc_port} / {web_port} in {timeout:.0f} s"
                )
            time.sleep(0.1)
        theirs = [port for port in (grpc_port, web_port) if not _listens_on(process.pid, port)]
        if theirs:
            raise ViewerError(f"port {theirs[0]} on {host} is served by another process; pick another")
    except BaseException:
        server.close()
        raise
    return server


RRD_MAGIC = (b"RRF0", b"RRF1", b"RRF2")  # the first four bytes of a Rerun recording, by format version


def check_recording(path: Path) -> None:
    """ValueError naming ``path`` unless it starts like a Rerun recording (and is not empty): rerun
    would otherwise exit on it, or serve an empty viewer without a word."""
    with open(path, "rb") as handle:
        head = handle.read(4)
    if not head:
        raise ValueError(f"{path}: the recording is empty (0 bytes)")
    if head not in RRD_MAGIC:
        raise ValueError(
            f"{path}: not a Rerun recording (.rrd files start with RRF2, this one with {head!r})"
        )


def _feed(process: subprocess.Popen, files: list[Path]) -> None:
    """Write the recordings, one after another, into the viewer's stdin, and keep the pipe open."""
    try:
        for path in files:
            with open(path, "rb") as handle:
                shutil.copyfileobj(handle, process.stdin, 1 << 20)
        process.stdin.flush()
    except (OSError, ValueError):  # the viewer went away (or was closed) while reading
        pass


def _listens_on(pid: int, port: int) -> bool:
    import psutil

    try:
        connections = psutil.Process(pid).net_connections(kind="inet")
    except psutil.Error:
        return False
    return any(c.status == psutil.CONN_LISTEN and c.laddr.port == port for c in connections)


def _listening(host: str, port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.settimeout(0.2)
        return probe.connect_ex((host, port)) == 0


__all__ = [
    "LOOPBACK",
    "RRD_MAGIC",
    "check_recording",
    "ViewerError",
    "ViewerServer",
    "check_port_free",
    "rerun_executable",
    "serve",
    "viewer_url",
]
