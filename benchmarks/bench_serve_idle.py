"""CPU use of an idle Rerun web viewer: recordings named on rerun's command line vs fed through stdin.

    .venv/bin/python benchmarks/bench_serve_idle.py                  # two generated tiny recordings
    .venv/bin/python benchmarks/bench_serve_idle.py --seconds 10 a.rrd b.rrd

Starts ``rerun --web-viewer`` on free loopback ports both ways, waits until the recordings are read,
then prints the share of one core each used over ``--seconds``. rerun 0.41 busy-polls finished file
loaders when given files (its gRPC proxy's ``LogReceiverSet`` never drops them), which is why
``viz serve`` feeds stdin. Target: stdin ~0 % of a core.
"""

from __future__ import annotations

import argparse
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _cpu_share(process: subprocess.Popen, settle: float, seconds: float) -> float:
    import psutil

    handle = psutil.Process(process.pid)
    time.sleep(settle)
    start = sum(handle.cpu_times()[:2])
    time.sleep(seconds)
    return (sum(handle.cpu_times()[:2]) - start) / seconds


def measure(recordings: list[Path], via_stdin: bool, settle: float, seconds: float) -> float:
    from viz.rerun.serve import rerun_executable

    command = [rerun_executable(), "--web-viewer", "--bind", "127.0.0.1"]
    command += ["--port", str(_free_port()), "--web-viewer-port", str(_free_port())]
    command += ["-"] if via_stdin else [str(p) for p in recordings]
    stdin = subprocess.PIPE if via_stdin else subprocess.DEVNULL
    process = subprocess.Popen(command, stdin=stdin, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        if via_stdin:
            for path in recordings:
                process.stdin.write(path.read_bytes())
            process.stdin.flush()
        return _cpu_share(process, settle, seconds)
    finally:
        process.kill()
        process.wait()


def _tiny_recordings(folder: Path) -> list[Path]:
    import rerun as rr

    paths = []
    for name in ("first", "second"):
        stream = rr.RecordingStream(f"bench-serve-{name}")
        stream.save(folder / f"{name}.rrd")
        stream.log("points", rr.Points3D([[0.0, 0.0, 0.0]]))
        stream.flush()
        stream.disconnect()
        paths.append(folder / f"{name}.rrd")
    return paths


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("recordings", nargs="*", type=Path, metavar="FILE.rrd")
    parser.add_argument("--seconds", type=float, default=5.0, help="measured idle time per mode")
    parser.add_argument("--settle", type=float, default=3.0, help="wait before measuring")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench_serve_") as work:
        recordings = args.recordings or _tiny_recordings(Path(work))
        for label, via_stdin in (("files as arguments", False), ("fed through stdin", True)):
            share = measure(recordings, via_stdin, args.settle, args.seconds)
            print(f"{label:>20}: {100 * share:5.1f} % of a core over {args.seconds:g} s idle", flush=True)
    sys.exit(0)


if __name__ == "__main__":
    main()
