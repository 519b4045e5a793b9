"""Open recordings in Rerun's browser viewer, listening on 127.0.0.1 only.

``rr.serve_grpc`` / ``rr.serve_web_viewer`` bind every interface and take no host, so this runs the
``rerun`` executable from the rerun-sdk wheel instead::

    rerun --web-viewer --bind 127.0.0.1 --port 9876 --web-viewer-port 9090 FILE.rrd ...

which serves the viewer's web app (bundled in the wheel, works offline) and a gRPC proxy holding the
recordings, both on loopback. ``python -m viz serve FILE.rrd [...]`` starts it, prints the URL and
stops it on Ctrl-C. Without a browser: ``rerun FILE.rrd`` opens the native viewer (see docs/VIEWER.md).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import shutil
import socket
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import quote

LOOPBACK = "127.0.0.1"


@dataclass
class ViewerServer:
    """A running ``rerun --web-viewer`` process; a context manager that stops it on exit."""

    process: subprocess.Popen
    host: str
    grpc_port: int
    web_port: int
    url: str  # open this in a browser

    def close(self, timeout: float = 5.0) -> None:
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

    Raises FileNotFoundError naming a missing recording, RuntimeError when the viewer exits or does
    not come up within ``timeout`` seconds.
    """
    files = [Path(p) for p in paths]
    if not files:
        raise ValueError("serve: no recordings given")
    for path in files:
        if not path.is_file():
            raise FileNotFoundError(f"{path}: recording not found")
    command = [
        rerun_executable(),
        "--web-viewer",
        "--bind",
        host,
        "--port",
        str(grpc_port),
        "--web-viewer-port",
        str(web_port),
        *map(str, files),
    ]
    output = subprocess.DEVNULL if quiet else None
    process = subprocess.Popen(command, stdout=output, stderr=output)
    server = ViewerServer(process, host, grpc_port, web_port, viewer_url(host, grpc_port, web_port, renderer))
    deadline = time.monotonic() + timeout
    while not all(_listening(host, port) for port in (grpc_port, web_port)):
        if process.poll() is not None:
            raise RuntimeError(
                f"rerun exited with code {process.returncode} (is port {grpc_port} or {web_port} taken?)"
            )
        if time.monotonic() > deadline:
            server.close()
            raise RuntimeError(
                f"the rerun viewer did not listen on {host}:{grpc_port} / {web_port} in {timeout:.0f} s"
            )
        time.sleep(0.1)
    return server


def _listening(host: str, port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.settimeout(0.2)
        return probe.connect_ex((host, port)) == 0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recordings", nargs="+", type=Path, metavar="FILE.rrd")
    parser.add_argument("--port", type=int, default=9876, help="gRPC proxy port")
    parser.add_argument("--web-port", type=int, default=9090, help="web viewer (HTTP) port")
    parser.add_argument("--host", default=LOOPBACK, help="address to listen on (default: loopback only)")
    parser.add_argument("--webgl", action="store_true", help="add ?renderer=webgl (browsers without WebGPU)")


def main(args: argparse.Namespace) -> int:
    server = serve(
        args.recordings,
        host=args.host,
        grpc_port=args.port,
        web_port=args.web_port,
        renderer="webgl" if args.webgl else None,
        quiet=True,
    )
    with server:
        print(f"Rerun web viewer for {len(args.recordings)} recording(s): {server.url}")
        print("Ctrl-C to stop.")
        try:
            server.process.wait()
        except KeyboardInterrupt:
            pass
    return 0


__all__ = ["LOOPBACK", "ViewerServer", "rerun_executable", "serve", "viewer_url"]
