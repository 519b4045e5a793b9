"""Retake docs/img/rerun-pair.jpg: one demo pair's recording in Rerun's web viewer, headless Chromium.

    .venv/bin/python scripts/take_rerun_screenshot.py                      # trained checkpoint, pair 3
    .venv/bin/python scripts/take_rerun_screenshot.py --checkpoint BL --pair 0 --out /tmp/shot.jpg

Records the pair with ``python -m viz record``'s code path on a checkpoint of assets/manifest.json,
serves it with :func:`viz.rerun.serve.serve` on loopback (software WebGL: ``renderer=webgl``), and saves the
page once the viewer's canvas has stopped changing. Needs ``bash setup.sh --dev`` (Playwright and
Debian's chromium).
"""

from __future__ import annotations

import argparse
import socket
import subprocess
import sys
import tempfile
from pathlib import Path

import cv2

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from tests.support.browser import CHROMIUM, CHROMIUM_ARGS, decode, settled_shot  # noqa: E402
from viz.app.assets import DEFAULT_ASSETS, read_manifest  # noqa: E402
from viz.rerun.serve import LOOPBACK, serve  # noqa: E402

VIEWPORT = {"width": 1600, "height": 1000}


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind((LOOPBACK, 0))
        return int(probe.getsockname()[1])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--assets", type=Path, default=DEFAULT_ASSETS, help="folder with manifest.json")
    parser.add_argument("--checkpoint", default="trained", help="manifest name of the checkpoint")
    parser.add_argument("--pair", type=int, default=3, help="index of the pair in the demo split")
    parser.add_argument("--out", type=Path, default=REPO / "docs" / "img" / "rerun-pair.jpg")
    parser.add_argument("--quality", type=int, default=85, help="JPEG quality")
    args = parser.parse_args(argv)
    if not CHROMIUM.is_file():
        parser.error(f"{CHROMIUM} not found: `bash setup.sh --dev` installs Debian's chromium")
    sources = read_manifest(args.assets)
    by_name = {c.name: c for c in sources.checkpoints}
    if args.checkpoint not in by_name:
        parser.error(f"--checkpoint {args.checkpoint!r} is not in the manifest ({', '.join(by_name)})")

    from playwright.sync_api import sync_playwright

    with tempfile.TemporaryDirectory() as tmp:
        recording = Path(tmp) / "pair.rrd"
        subprocess.run(
            [sys.executable, "-m", "viz", "record", "--checkpoint", str(by_name[args.checkpoint].path),
             "--data", str(sources.data), "--split", sources.split, "--pair", str(args.pair),
             "--out", str(recording), "--device", "cpu"],
            check=True, cwd=REPO,
        )  # fmt: skip
        with (
            serve(
                [recording], grpc_port=_free_port(), web_port=_free_port(), renderer="webgl", quiet=True
            ) as server,
            sync_playwright() as playwright,
        ):
            browser = playwright.chromium.launch(
                executable_path=str(CHROMIUM), args=CHROMIUM_ARGS, headless=True
            )
            page = browser.new_page(viewport=VIEWPORT)
            page.goto(server.url)
            canvas = page.locator("canvas").first
            canvas.wait_for(timeout=120_000)
            settled_shot(canvas, None, timeout=180.0)  # the recording has streamed in and drawn
            args.out.parent.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(args.out), decode(page.screenshot()), [cv2.IMWRITE_JPEG_QUALITY, args.quality])
            browser.close()
    print(f"wrote {args.out} ({args.checkpoint}, pair {args.pair})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
