"""``python -m viz serve FILE.rrd [...]``: recordings in Rerun's browser viewer, on 127.0.0.1 only
(:mod:`viz.rerun.serve`); prints the URL, stops the viewer on Ctrl-C or SIGTERM."""

from __future__ import annotations

import argparse
import signal
import sys
from pathlib import Path

from viz.rerun.serve import LOOPBACK, serve


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recordings", nargs="+", type=Path, metavar="FILE.rrd")
    parser.add_argument("--port", type=int, default=9876, help="gRPC proxy port")
    parser.add_argument("--web-port", type=int, default=9090, help="web viewer (HTTP) port")
    parser.add_argument("--host", default=LOOPBACK, help="address to listen on (default: loopback only)")
    parser.add_argument("--webgl", action="store_true", help="add ?renderer=webgl (browsers without WebGPU)")


def main(args: argparse.Namespace) -> int:
    # SIGTERM ends the process like Ctrl-C does, through the `with` below that stops the server.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(128 + signal.SIGTERM))
    server = serve(
        args.recordings,
        host=args.host,
        grpc_port=args.port,
        web_port=args.web_port,
        renderer="webgl" if args.webgl else None,
        quiet=True,
    )
    with server:
        print(f"Rerun web viewer for {len(args.recordings)} recording(s): {server.url}", flush=True)
        print("Ctrl-C to stop.", flush=True)
        try:
            code = server.process.wait()
        except KeyboardInterrupt:
            return 0
    print(f"viz serve: error: the rerun viewer exited with code {code}", file=sys.stderr)
    return 1
