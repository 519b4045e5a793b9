"""Headless Chromium (Debian's package) for the browser test, the app benchmark and the screenshot scripts."""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",  # root in CI containers
    "--enable-unsafe-swiftshader",  # software WebGL: no GPU here
    "--use-angle=swiftshader",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]
VIEWPORT = {"width": 1400, "height": 900}


def decode(png: bytes) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(png, dtype=np.uint8), cv2.IMREAD_COLOR)


def changed(a: np.ndarray, b: np.ndarray) -> float:
    """Fraction of pixels whose colour moved by more than 30 levels in some channel."""
    return float(np.mean(np.abs(a.astype(int) - b.astype(int)).max(axis=-1) > 30))


def wait(condition, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(0.1)


def settled_shot(canvas, before: np.ndarray | None, timeout: float = 30.0) -> np.ndarray:
    """A canvas screenshot once it differs from ``before`` (if given) and has stopped changing."""
    deadline = time.monotonic() + timeout
    shot = decode(canvas.screenshot())
    while time.monotonic() < deadline:
        time.sleep(0.5)
        again = decode(canvas.screenshot())
        moved = before is None or changed(again, before) > 0.002
        if moved and changed(again, shot) < 0.0005:
            return again
        shot = again
    return shot


__all__ = ["CHROMIUM", "CHROMIUM_ARGS", "VIEWPORT", "changed", "decode", "settled_shot", "wait"]
