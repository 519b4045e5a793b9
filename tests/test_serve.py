"""``python -m viz serve``: the Rerun server dies with its parent, says when a port is taken, and does not
spin while idle. Real processes throughout: the viz CLI in a child, the rerun binary as its child."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest

from viz.rerun.serve import ViewerError, rerun_executable, serve

REPO = Path(__file__).resolve().parents[1]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _port_free(port: int) -> bool:
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
        return True


@pytest.fixture(scope="module")
def recordings(tmp_path_factory) -> list[Path]:
    """Two tiny recordings of different applications, written by the Rerun SDK in a child process."""
    folder = tmp_path_factory.mktemp("rrd")
    script = """
import sys, rerun as rr
for name, point in (("first", [0, 0, 0]), ("second", [1, 0, 0])):
    stream = rr.RecordingStream(f"b23d-test-{name}")
    stream.save(f"{sys.argv[1]}/{name}.rrd")
    stream.log("points", rr.Points3D([point]))
    stream.flush()
    stream.disconnect()
"""
    subprocess.run([sys.executable, "-c", script, str(folder)], check=True, timeout=120)
    return [folder / "first.rrd", folder / "second.rrd"]


def _start_cli(recordings: list[Path], grpc_port: int, web_port: int) -> subprocess.Popen:
    command = [sys.executable, "-m", "viz", "serve", *map(str, recordings)]
    command += ["--port", str(grpc_port), "--web-port", str(web_port)]
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    return subprocess.Popen(
        command,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        # A shell without job control starts background jobs (`pytest &`, nohup) with SIGINT ignored, and
        # children inherit that: the command would then never see the SIGINT this test sends. As from a
        # terminal, the command starts with SIGINT at its default.
        preexec_fn=_default_sigint,
    )


def _default_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_DFL)


@pytest.mark.parametrize("parent_signal", [signal.SIGTERM, signal.SIGINT, signal.SIGKILL])
def test_the_rerun_server_dies_with_its_parent(recordings, parent_signal):
    grpc_port, web_port = _free_port(), _free_port()
    parent = _start_cli(recordings, grpc_port, web_port)
    started: list[psutil.Process] = []
    try:
        line = parent.stdout.readline()
        assert "Rerun web viewer" in line, parent.stderr.read()
        started = psutil.Process(parent.pid).children()
        assert len(started) == 1 and "rerun" in started[0].name()
        parent.send_signal(parent_signal)
        parent.wait(timeout=20)
        _, alive = psutil.wait_procs(started, timeout=10)
        assert not alive, f"rerun (pid {started[0].pid}) outlived its parent after {parent_signal.name}"
        assert _port_free(grpc_port) and _port_free(web_port)
    finally:  # whatever failed, leave no process of ours behind
        for process in [psutil.Process(parent.pid), *started] if parent.poll() is None else started:
            if process.is_running():
                process.kill()


def test_a_port_in_use_is_one_line_and_a_failure(recordings):
    grpc_port, web_port = _free_port(), _free_port()
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", grpc_port))
        taken.listen()
        parent = _start_cli(recordings, grpc_port, web_port)
        out, err = parent.communicate(timeout=60)
    assert parent.returncode == 1
    assert out == ""  # no URL printed
    assert err.strip().count("\n") == 0 and f"--port {grpc_port}" in err and "already in use" in err


def test_a_second_server_on_the_same_ports_is_refused(recordings):
    grpc_port, web_port = _free_port(), _free_port()
    with serve(recordings[:1], grpc_port=grpc_port, web_port=web_port, quiet=True) as first:
        with pytest.raises(ViewerError, match="already in use"):
            serve(recordings[1:], grpc_port=grpc_port, web_port=web_port, quiet=True)
        assert first.process.poll() is None


def _cpu_seconds(process: psutil.Process) -> float:
    times = process.cpu_times()
    return times.user + times.system


def test_an_idle_server_does_not_spin(recordings):
    grpc_port, web_port = _free_port(), _free_port()
    with serve(recordings, grpc_port=grpc_port, web_port=web_port, quiet=True) as server:
        process = psutil.Process(server.process.pid)
        time.sleep(2.0)  # the recordings are read
        start = _cpu_seconds(process)
        time.sleep(3.0)
        used = _cpu_seconds(process) - start
    # Given the files as arguments, rerun 0.41 used 0.3 to 1 core here (a busy loop); idle it is ~0.
    assert used < 0.3, f"the idle viewer used {used:.2f} CPU seconds in 3 s"


def test_the_server_serves_every_recording(recordings, tmp_path):
    grpc_port, web_port = _free_port(), _free_port()
    saved = tmp_path / "served.rrd"
    with serve(recordings, grpc_port=grpc_port, web_port=web_port, quiet=True):
        # A second rerun reads what the proxy holds and saves it (it streams until stopped).
        reader = subprocess.Popen(
            [
                rerun_executable(), "--bind", "127.0.0.1", "--port", str(_free_port()),
                "--save", str(saved), f"rerun+http://127.0.0.1:{grpc_port}/proxy",
            ],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )  # fmt: skip
        time.sleep(4.0)
        reader.terminate()
        reader.wait(timeout=10)
    printed = subprocess.run(
        [rerun_executable(), "rrd", "print", str(saved)], capture_output=True, text=True, timeout=60
    )
    assert "b23d-test-first" in printed.stdout and "b23d-test-second" in printed.stdout


@pytest.mark.parametrize(
    ("name", "content", "says"),
    [
        ("junk.rrd", b"not a recording at all", "not a Rerun recording"),
        ("photo.png", b"\x89PNG\r\n\x1a\n" + bytes(64), "not a Rerun recording"),
        ("empty.rrd", b"", "the recording is empty"),
    ],
)
def test_a_file_that_is_no_recording_is_one_line_before_rerun_starts(tmp_path, capsys, name, content, says):
    from viz.__main__ import main

    path = tmp_path / name
    path.write_bytes(content)
    assert main(["serve", str(path), "--port", "0", "--web-port", "1"]) == 1
    error = capsys.readouterr().err.strip()
    assert f"{path}: {says}" in error and "\n" not in error and "taken" not in error
