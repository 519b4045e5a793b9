"""The viser app's speed: launch to a usable page, and stage change / patch click with cached traces.

    .venv/bin/python benchmarks/bench_app.py                    # the bundled assets/ (or a stand-in)
    .venv/bin/python benchmarks/bench_app.py --assets DIR --threads 1

1. Launch: ``python app.py`` as a subprocess, timed from the launch to the printed URL (the page
   answers) and to "first pair ready" (the first view's trace is computed and drawing-ready, before
   any tab connects), with an empty trace cache (the model runs) and again with the cache it filled (a
   second visit). Headless Chromium, when installed, is
   started beforehand (as a user's browser would be) and opens the page as soon as the URL is printed:
   time until its controls show and until its 3D view shows the pair.
2. Checkpoint switch: in a new app with an empty cache, each other checkpoint chosen in turn as soon as
   the first pair is drawn, while the background jobs run: time until its trace is on screen.
3. Latency, server-side, traces in memory: a stage change (every stage, in turn) and a patch click
   (random pixels) in one session, with one checkpoint on screen and with two side by side. Targets:
   < 100 ms each.

Without ``assets/manifest.json`` a stand-in is built first (not timed): two generated scenes at the
``synth-small`` preset's 320x240 and two randomly initialised ``synth-small`` checkpoints, exported
compact like the demo assets.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def build_stand_in(folder: Path) -> Path:
    """Demo-like assets: generated data at 320x240 and two random synth-small checkpoints."""
    import torch

    from b23d.checkpoint_format import export_compact
    from b23d.data.prepare import PrepareConfig, prepare_dataset
    from b23d.data.synth import SynthConfig, generate
    from b23d.model.b23dnet import build_model

    raw, prepared = folder / "raw", folder / "prepared"
    generate(SynthConfig(layout="7scenes", out=raw, scenes=2, frames=50, seed=5, width=320, height=240,
                         progress=False))  # fmt: skip
    prepare_dataset(PrepareConfig(dataset="7scenes", raw=raw, out=prepared, progress=False))
    entries = []
    for name, seed in (("untrained", 0), ("other-seed", 1)):
        torch.manual_seed(seed)
        model = build_model("synth-small")
        export_compact(
            folder / f"{name}.safetensors", config=model.config, model_state=model.state_dict(), step=0
        )
        entries.append({"name": name, "path": f"{name}.safetensors", "ablation": "full", "step": 0})
    manifest = {"data": str(prepared), "split": "test", "checkpoints": entries}
    (folder / "manifest.json").write_text(json.dumps(manifest), encoding="utf-8")
    return folder


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def time_launch(assets: Path, cache: Path, threads: int, page=None) -> dict[str, float]:
    """Seconds from launching app.py to its URL line and to "first pair drawn"; with a browser ``page``
    (already open, as a user's would be) also to the page's controls and to its drawn 3D view."""
    port = free_port()
    command = [sys.executable, str(REPO / "app.py"), "--assets", str(assets), "--port", str(port)]
    command += ["--cache", str(cache), "--threads", str(threads), "--no-background"]
    start = time.perf_counter()
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=REPO)
    times: dict[str, float] = {}
    url_seen, drawn = threading.Event(), threading.Event()

    def read() -> None:  # timestamps the app's lines as they come, while the browser waits
        for line in process.stdout:
            if line.startswith("b23d app: http"):
                times["url"] = time.perf_counter() - start
                times["address"] = line.split()[2]
                url_seen.set()
            if "first pair ready" in line:
                times["drawn"] = time.perf_counter() - start
                drawn.set()

    threading.Thread(target=read, daemon=True).start()
    try:
        if url_seen.wait(120) and page is not None:
            import numpy as np

            from tests.support.browser import decode

            page.goto(times["address"])
            page.get_by_text("Connected").wait_for(timeout=120_000)
            times["controls"] = time.perf_counter() - start
            canvas = page.locator("canvas").first
            while np.std(decode(canvas.screenshot())) <= 10:
                time.sleep(0.1)
            times["page"] = time.perf_counter() - start
        drawn.wait(600)
    finally:
        process.send_signal(signal.SIGINT)
        try:
            process.wait(timeout=20)
        except subprocess.TimeoutExpired:
            process.kill()
    return times


@contextlib.contextmanager
def open_browser():
    """A headless Chromium page, started before the app (not timed)."""
    from playwright.sync_api import sync_playwright

    from tests.support.browser import CHROMIUM, CHROMIUM_ARGS, VIEWPORT

    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS, headless=True)
        try:
            yield browser.new_page(viewport=VIEWPORT)
        finally:
            browser.close()


def latency(assets: Path, cache: Path, threads: int, repeats: int) -> None:
    import numpy as np

    from viz.app.assets import read_manifest
    from viz.app.server import App, AppOptions

    app = App(read_manifest(assets), AppOptions(port=0, cache=cache, threads=threads, background=False))
    try:
        view = app.local_session()
        app.wait_idle(600)
        for compare in (False, True):
            if compare:
                view.controls.compare.value = app.names[1]
                app.wait_idle(600)
            stage_ms, click_ms = [], []
            rng = np.random.default_rng(0)
            layout = view.shown[0].geometry.trace.layout
            for _ in range(repeats):
                for stage in (*range(1, 8), 0):
                    view.set_stage(stage)
                    stage_ms.append(1000 * view.timings["stage"])
                uv = rng.uniform([0, 0], [layout.width - 1, layout.height - 1])
                view.select_pixel(uv)
                click_ms.append(1000 * view.timings["click"])
            label = "two checkpoints side by side" if compare else "one checkpoint"
            for name, values in (("stage change", stage_ms), ("patch click", click_ms)):
                print(
                    f"{name:>12}, {label}: median {statistics.median(values):.1f} ms, "
                    f"p95 {np.percentile(values, 95):.1f} ms, max {max(values):.1f} ms ({len(values)} runs)"
                )
    finally:
        app.close()


def checkpoint_switch(assets: Path, cache: Path, threads: int) -> None:
    """Switch to each other checkpoint in turn, none of them cached, as soon as the first pair is drawn:
    the time until its trace is on screen, with the background jobs (demo-set metrics, modality gap)
    queued behind. Target: < 3 s while they run."""
    from viz.app.assets import read_manifest
    from viz.app.server import App, AppOptions

    app = App(read_manifest(assets), AppOptions(port=0, cache=cache, threads=threads, background=True))
    try:
        view = app.local_session()
        if not view.first_drawn.wait(600):
            raise SystemExit("bench_app: the first pair was not drawn within 600 s")
        others = [i for i in range(len(app.names)) if i != view.state.checkpoint]
        for index in others:
            status = app.worker.status
            behind = f"{status.label or 'nothing'} running, {status.queued} queued"
            start = time.perf_counter()
            view.controls.checkpoint.value = app.names[index]
            while True:
                shown = view.shown[0]
                if shown.checkpoint == index and shown.geometry is not None and not shown.kept:
                    break
                if time.perf_counter() - start > 600:
                    raise SystemExit(f"bench_app: checkpoint {app.names[index]} was not drawn in 600 s")
                time.sleep(0.005)
            seconds = time.perf_counter() - start
            print(f"checkpoint switch to {app.names[index]} ({behind}): {seconds:.2f} s (target < 3 s)")
    finally:
        app.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--assets", type=Path, default=REPO / "assets", help="folder with manifest.json")
    parser.add_argument("--threads", type=int, default=0, help="torch threads in the app (0: default)")
    parser.add_argument("--repeats", type=int, default=10, help="rounds of stage changes and clicks")
    parser.add_argument("--no-browser", action="store_true", help="skip the headless Chromium timing")
    args = parser.parse_args()

    with tempfile.TemporaryDirectory(prefix="bench_app_") as work:
        work = Path(work)
        assets = args.assets
        if not (assets / "manifest.json").is_file():
            start = time.perf_counter()
            assets = build_stand_in(work / "assets")
            seconds = time.perf_counter() - start
            print(f"{args.assets}/manifest.json not found: built a stand-in in {seconds:.0f} s (not timed)")
        cache = work / "cache"
        threads = args.threads or "torch's default"
        print(f"machine: {os.cpu_count()} cores, load {os.getloadavg()[0]:.1f}; threads {threads}")
        with contextlib.ExitStack() as stack:
            page = None
            if not args.no_browser and Path("/usr/bin/chromium").is_file():
                page = stack.enter_context(open_browser())
            for visit in ("first visit (empty cache)", "second visit (cached traces)"):
                t = time_launch(assets, cache, args.threads, page)
                parts = [f"URL printed {t.get('url', math.nan):.1f} s"]
                if page is not None:
                    parts.append(f"controls in Chromium {t.get('controls', math.nan):.1f} s")
                parts.append(f"first pair ready {t.get('drawn', math.nan):.1f} s")
                if page is not None:
                    parts.append(f"3D view drawn in Chromium {t.get('page', math.nan):.1f} s")
                print(f"launch, {visit}: " + ", ".join(parts) + " (target: drawn <= 5 s)")
        checkpoint_switch(assets, work / "switch-cache", args.threads)
        latency(assets, cache, args.threads, args.repeats)


if __name__ == "__main__":
    main()
