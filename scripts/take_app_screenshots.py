"""Retake docs/APP.md's screenshots from the real app in headless Chromium, on the bundled assets.

    .venv/bin/python scripts/take_app_screenshots.py                 # assets/ -> docs/img/app-*.jpg
    .venv/bin/python scripts/take_app_screenshots.py --assets DIR --out DIR --checkpoint trained
    .venv/bin/python scripts/take_app_screenshots.py --only app-atlas.jpg   # one shot only
    .venv/bin/python scripts/take_app_screenshots.py --run runs/synth-bench/full-s3 \
        --run runs/synth-bench/BL-s3   # the Run tab only -> docs/img/app-run.jpg

The app runs in this process (as the browser test drives it); its state is set through the same public
actions the controls call, and Chromium only renders the page, so every picture shows exactly the state
named in SHOTS. The trace cache is a fresh temporary folder: the model runs on the checkpoints shipped,
never on a stale trace. Needs ``bash setup.sh --dev`` (Playwright and Debian's chromium).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import cv2

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from tests.support.browser import CHROMIUM, CHROMIUM_ARGS, decode, settled_shot, wait  # noqa: E402
from viz.app.assets import DEFAULT_ASSETS, read_manifest  # noqa: E402
from viz.app.controls import NO_COMPARISON  # noqa: E402
from viz.app.server import App, AppOptions  # noqa: E402

VIEWPORT = {"width": 1600, "height": 1000}  # the size docs/img has always used
STAGE = {"variance": 2, "coarse": 4, "fine": 5}
# (file, stage, inspector tab, compare with the second checkpoint, click the patch at the principal point)
SHOTS = (
    ("app-variance.jpg", STAGE["variance"], "Image", False, False),
    ("app-fine-matches.jpg", STAGE["fine"], "Image", False, False),
    ("app-patch-click.jpg", STAGE["coarse"], "Scores", False, True),
    ("app-modality-gap.jpg", STAGE["variance"], "Gap", False, False),
    ("app-metrics.jpg", STAGE["fine"], "Metrics", False, False),
    ("app-compare.jpg", STAGE["fine"], "Image", True, False),  # last but one: the status line names B
    ("app-atlas.jpg", STAGE["coarse"], "Atlas", True, False),  # comparing: with the transition matrix
)


def _dismiss_notifications(page) -> None:
    """Close viser's notifications (headless Chromium gets "Software WebGL rendering detected")."""
    for button in page.locator(".mantine-Notification-closeButton").all():
        button.click()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--assets", type=Path, default=DEFAULT_ASSETS, help="folder with manifest.json")
    parser.add_argument("--out", type=Path, default=REPO / "docs" / "img")
    parser.add_argument("--checkpoint", default="trained", help="manifest name shown as checkpoint A")
    parser.add_argument("--compare", default="untrained", help="manifest name of checkpoint B")
    parser.add_argument("--pair", type=int, default=0, help="index of the pair in the split")
    parser.add_argument("--quality", type=int, default=85, help="JPEG quality")
    parser.add_argument("--only", nargs="+", metavar="FILE", help="only these shots, e.g. app-atlas.jpg")
    parser.add_argument("--run", action="append", type=Path, help="the Run tab of these runs, only")
    args = parser.parse_args(argv)
    if args.run:
        return _run_tab_shot(args)
    shots = [shot for shot in SHOTS if args.only is None or shot[0] in args.only]
    if not shots:
        parser.error(f"--only: none of {args.only} is a shot ({', '.join(shot[0] for shot in SHOTS)})")
    if not CHROMIUM.is_file():
        parser.error(f"{CHROMIUM} not found: `bash setup.sh --dev` installs Debian's chromium")
    sources = read_manifest(args.assets)
    names = [c.name for c in sources.checkpoints]
    for flag, name in (("--checkpoint", args.checkpoint), ("--compare", args.compare)):
        if name not in names:
            parser.error(f"{flag} {name!r} is not in {args.assets / 'manifest.json'} ({', '.join(names)})")
    args.out.mkdir(parents=True, exist_ok=True)

    from playwright.sync_api import sync_playwright

    with tempfile.TemporaryDirectory() as tmp:
        options = AppOptions(port=0, cache=Path(tmp) / "cache", recordings=Path(tmp) / "recordings")
        app = App(sources, options)
        try:
            with sync_playwright() as playwright:
                browser = playwright.chromium.launch(
                    executable_path=str(CHROMIUM), args=CHROMIUM_ARGS, headless=True
                )
                page = browser.new_page(viewport=VIEWPORT)
                page.goto(app.url)
                page.get_by_text("Connected").wait_for(timeout=60_000)
                wait(lambda: app.sessions, 60, "the page's session")
                view = next(iter(app.sessions.values()))  # the page's own view, driven from here
                controls = view.controls
                if not app.first_ready.wait(600):
                    raise SystemExit("take_app_screenshots: no pair was ready in 10 minutes")
                pairs = app.results.pairs
                if not 0 <= args.pair < len(pairs):
                    parser.error(f"--pair {args.pair}: the split has {len(pairs)} pairs")
                controls.checkpoint.value = args.checkpoint
                controls.pair.value = pairs[args.pair].label
                with app.lock:
                    for index in range(len(names)):  # the Metrics tab's demo-set table, every checkpoint
                        app.results.request_demo(index)
                # The background jobs (demo-set metrics, every checkpoint's modality gap, the atlas) fill
                # the Gap, Metrics and Atlas tabs; wait for them so those shots are complete.
                if not app.wait_idle(1800):
                    raise SystemExit("take_app_screenshots: the app's jobs did not finish in 30 minutes")
                for file, stage, tab, compare, click in shots:
                    controls.compare.value = args.compare if compare else NO_COMPARISON
                    app.wait_idle(600)
                    view.select_pixel(None)
                    view.set_stage(stage)
                    if click:
                        view.look_through()
                        principal = view.shown[0].geometry.trace.sample.intrinsics[:2, 2]
                        view.select_pixel(principal)
                    else:
                        view.reset_view()
                    page.get_by_role("tab", name=tab).click()
                    if tab == "Atlas":
                        view.panels.atlas.sort.value = "class (pipeline order)"
                    _dismiss_notifications(page)
                    settled_shot(page.locator("canvas").first, None)  # the 3D view has drawn
                    shot = decode(page.screenshot())
                    target = args.out / file
                    cv2.imwrite(str(target), shot, [cv2.IMWRITE_JPEG_QUALITY, args.quality])
                    print(f"wrote {target}")
                errors = [m for m in view.messages if m.startswith("error")]
                browser.close()
        finally:
            app.close()
    if errors:
        print("take_app_screenshots: the app reported: " + "; ".join(errors), file=sys.stderr)
        return 1
    return 0


def _run_tab_shot(args: argparse.Namespace) -> int:
    """app-run.jpg: the Run tab of ``args.run``, every row measured (read from the app's own timeline
    cache, ~/.cache/b23d/app/timeline, where ``python -m viz timeline --cache`` can fill it beforehand)."""
    from playwright.sync_api import sync_playwright

    from viz.app.assets import resolve_sources

    sources = resolve_sources(args.assets, runs=args.run)
    with tempfile.TemporaryDirectory() as tmp:
        app = App(sources, AppOptions(port=0, recordings=Path(tmp) / "recordings", background=False))
        try:
            with sync_playwright() as playwright:
                browser = playwright.chromium.launch(
                    executable_path=str(CHROMIUM), args=CHROMIUM_ARGS, headless=True
                )
                page = browser.new_page(viewport=VIEWPORT)
                page.goto(app.url)
                page.get_by_text("Connected").wait_for(timeout=60_000)
                wait(lambda: app.sessions, 60, "the page's session")
                if not app.wait_idle(3600):
                    raise SystemExit("take_app_screenshots: the Run tab's rows took over an hour")
                page.get_by_role("tab", name="Run").click()
                _dismiss_notifications(page)
                settled_shot(page.locator("canvas").first, None)
                target = args.out / "app-run.jpg"
                cv2.imwrite(str(target), decode(page.screenshot()), [cv2.IMWRITE_JPEG_QUALITY, args.quality])
                print(f"wrote {target}")
                browser.close()
        finally:
            app.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
