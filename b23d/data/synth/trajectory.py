"""Smooth handheld camera trajectories: a walk around the scene's focus, looking into the room.

The path is built as a function of arc length: the camera circles the focus table back and forth at a
slowly varying radius and height, is pushed out of furniture and walls by the free-space map, and is
resampled at a constant ~2-4 cm per frame (a 30 Hz handheld sensor). It looks at a wandering point near the
focus, with a slow roll and a small high-frequency shake.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter1d
from scipy.spatial.transform import Rotation

from b23d.data.synth.scene import Scene
from b23d.geometry import make_transform


@dataclass(frozen=True)
class TrajectoryStyle:
    step: tuple[float, float] = (0.02, 0.035)  # metres per frame (drawn per sequence)
    radius_gap: tuple[float, float] = (0.6, 1.6)  # camera distance beyond the focus furniture's half-extent
    max_radius: float = 2.6
    height: tuple[float, float] = (1.1, 1.75)
    clearance: float = 0.5  # metres from walls and furniture footprints
    look_offset: float = 0.8  # how far (m) the looked-at point wanders from the focus horizontally
    roll_deg: float = 4.0
    shake_deg: float = 0.4
    shake_m: float = 0.003


UP = np.array([0.0, 0.0, 1.0])  # world z
ROOM = TrajectoryStyle()
TABLETOP = TrajectoryStyle(radius_gap=(0.45, 1.1), height=(1.15, 1.6), look_offset=0.35)


def smooth_noise(rng: np.random.Generator, n: int, correlation: float) -> np.ndarray:
    """(n,) zero-mean, unit-variance Gaussian process with a Gaussian kernel of ``correlation`` samples."""
    sigma = max(correlation, 1e-3)
    pad = int(4 * sigma) + 1
    white = rng.standard_normal(n + 2 * pad)
    smooth = gaussian_filter1d(white, sigma, mode="nearest")[pad : pad + n]
    # Filtered white noise has variance 1 / (2 sqrt(pi) sigma); dividing by it keeps short runs honest.
    return smooth * np.sqrt(2.0 * np.sqrt(np.pi) * sigma) if sigma > 0.5 else white[pad : pad + n]


def look_at(position: np.ndarray, target: np.ndarray, up: np.ndarray = UP) -> np.ndarray:
    """(3, 3) camera-to-world rotation, OpenCV axes (x right, y down, z towards ``target``)."""
    forward = target - position
    forward = forward / np.linalg.norm(forward)
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    return np.stack([right, np.cross(forward, right), forward], axis=1)


def handheld_trajectory(
    scene: Scene, rng: np.random.Generator, frames: int, style: TrajectoryStyle = ROOM
) -> np.ndarray:
    """(frames, 4, 4) float64 camera-to-world poses inside ``scene``."""
    step = rng.uniform(*style.step)
    length = frames * step
    ds = step / 4  # dense sampling along the arc
    n = int(np.ceil(1.5 * length / ds)) + 16
    per_metre = 1.0 / ds

    # 1. Orbit parameters as smooth functions of arc length.
    r_lo = scene.focus_radius + style.radius_gap[0]
    r_hi = min(scene.focus_radius + style.radius_gap[1], max(style.max_radius, r_lo + 0.2))
    radius = r_lo + (r_hi - r_lo) * _unit(smooth_noise(rng, n, 1.5 * per_metre))
    height = style.height[0] + (style.height[1] - style.height[0]) * _unit(
        smooth_noise(rng, n, 1.5 * per_metre)
    )
    height = np.minimum(height, scene.size[2] - 0.4)
    # Walking direction: mostly one way, turning back now and then (every few metres).
    direction = np.tanh(1.5 * smooth_noise(rng, n, 3.0 * per_metre) + rng.choice([-0.6, 0.6]))
    theta = rng.uniform(0, 2 * np.pi) + np.cumsum(direction / radius) * ds
    xy = scene.focus[:2] + radius[:, None] * np.stack([np.cos(theta), np.sin(theta)], axis=1)  # (n, 2)

    # 2. Keep clear of walls and furniture, then smooth the kinks the push leaves.
    for _ in range(3):
        xy = _push_clear(scene, xy, style.clearance)
        xy = gaussian_filter1d(xy, 0.25 * per_metre, axis=0, mode="nearest")
    xy = _push_clear(scene, xy, style.clearance)
    path = np.concatenate([xy, height[:, None]], axis=1)  # (n, 3)

    # 3. Constant speed: resample by arc length, with a gentle speed variation.
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    speed = 1.0 + 0.15 * smooth_noise(rng, frames, 20.0)
    s = np.concatenate([[0.0], np.cumsum(step * speed[:-1])])
    s = s * min(1.0, arc[-1] / max(s[-1], 1e-9))  # the push can shorten the path
    positions = np.stack([np.interp(s, arc, path[:, c]) for c in range(3)], axis=1)  # (F, 3)
    positions += style.shake_m * np.stack([smooth_noise(rng, frames, 3.0) for _ in range(3)], axis=1)

    # 4. Orientation: look at a point wandering around the focus, plus roll and shake.
    offset = np.stack(
        [
            style.look_offset * smooth_noise(rng, frames, 60.0),
            style.look_offset * smooth_noise(rng, frames, 60.0),
            0.25 * smooth_noise(rng, frames, 60.0) + 0.1,
        ],
        axis=1,
    )
    targets = scene.focus + offset  # (F, 3)
    roll = np.radians(style.roll_deg) * smooth_noise(rng, frames, 40.0)
    shake = np.radians(style.shake_deg) * np.stack([smooth_noise(rng, frames, 4.0) for _ in range(3)], axis=1)
    poses = np.empty((frames, 4, 4))
    for f in range(frames):
        base = look_at(positions[f], targets[f])
        jitter = Rotation.from_rotvec(shake[f] + [0.0, 0.0, roll[f]]).as_matrix()  # camera-frame rotation
        poses[f] = make_transform(base @ jitter, positions[f])
    return poses


def _unit(signal: np.ndarray) -> np.ndarray:
    """Squash a unit-variance signal into (0, 1)."""
    return 0.5 + 0.5 * np.tanh(0.8 * signal)


def _push_clear(scene: Scene, xy: np.ndarray, margin: float, iterations: int = 40) -> np.ndarray:
    """Move points with clearance below ``margin`` uphill on the clearance map."""
    xy = xy.copy()
    free = scene.free_space
    for _ in range(iterations):
        clearance = free.lookup(xy)
        bad = clearance < margin
        if not bad.any():
            break
        grad = free.gradient(xy[bad])
        norm = np.linalg.norm(grad, axis=1, keepdims=True)
        # Flat spots (gradient 0) step towards the room centre instead.
        centre = scene.size[:2] / 2 - xy[bad]
        grad = np.where(
            norm > 1e-6, grad / np.maximum(norm, 1e-6), centre / np.linalg.norm(centre, axis=1, keepdims=True)
        )
        xy[bad] += grad * np.minimum(margin - clearance[bad, None] + free.cell, 0.1)
    return xy
