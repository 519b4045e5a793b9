"""Smooth handheld camera trajectories: a walk around the scene's focus, looking into the room.

Each sequence first plans a closed loop round the focus table through free space (dynamic programming
over angle and radius on the scene's clearance map), then walks along it at ~2-4 cm per frame (a 30 Hz
handheld sensor), mostly one way, slowing down and turning back now and then, at a slowly varying height.
The camera looks at a point wandering near the focus, with a slow roll and a small high-frequency shake.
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
    step: tuple[float, float] = (0.022, 0.038)  # metres per frame at full walking pace (per sequence)
    radius_gap: tuple[float, float] = (0.45, 1.2)  # camera distance beyond the focus furniture's half-extent
    max_radius: float = 2.6
    height: tuple[float, float] = (1.1, 1.75)
    clearance: float = 0.4  # metres from walls and furniture footprints
    look_offset: float = 0.5  # at most how far (m) the looked-at point wanders from the focus, per axis
    min_view: float = 1.0  # least horizontal distance (m) from the camera to the looked-at point
    roll_deg: float = 4.0
    shake_deg: float = 0.4
    shake_m: float = 0.003


UP = np.array([0.0, 0.0, 1.0])  # world z
ROOM = TrajectoryStyle()
TABLETOP = TrajectoryStyle(radius_gap=(0.4, 0.9), height=(1.15, 1.6), look_offset=0.35, min_view=0.8)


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
    """(frames, 4, 4) float64 camera-to-world poses (OpenCV camera axes) inside ``scene``."""
    step = rng.uniform(*style.step) * (1.0 + 0.15 * smooth_noise(rng, frames, 20.0))  # (F,) metres per frame

    # 1. The loop to walk along.
    track = orbit_track(scene, rng, style)  # (K, 2) closed loop, points ~1 cm apart
    segment = np.linalg.norm(np.roll(track, -1, axis=0) - track, axis=1)
    arc = np.concatenate([[0.0], np.cumsum(segment)])  # (K + 1,) arc length, last = loop length
    closed = np.concatenate([track, track[:1]])

    # 2. Along it: mostly one way, slowing down and turning back now and then (every few metres).
    way = np.tanh(3.0 * smooth_noise(rng, frames, 150.0) + rng.choice([-1.0, 1.0]))
    s_along = rng.uniform(0, arc[-1]) + np.concatenate([[0.0], np.cumsum((step * way)[:-1])])
    s_along = np.mod(s_along, arc[-1])
    xy = np.stack([np.interp(s_along, arc, closed[:, c]) for c in range(2)], axis=1)  # (F, 2)
    height = style.height[0] + (style.height[1] - style.height[0]) * _unit(smooth_noise(rng, frames, 80.0))
    height = np.minimum(height, scene.size[2] - 0.4)
    positions = np.concatenate([xy, height[:, None]], axis=1)  # (F, 3)
    positions += style.shake_m * np.stack([smooth_noise(rng, frames, 3.0) for _ in range(3)], axis=1)

    # 3. Orientation: look at a point wandering around the focus, plus roll and shake.
    offset = np.stack(
        [
            style.look_offset * np.tanh(smooth_noise(rng, frames, 60.0)),
            style.look_offset * np.tanh(smooth_noise(rng, frames, 60.0)),
            0.25 * np.tanh(smooth_noise(rng, frames, 60.0)),
        ],
        axis=1,
    )
    # Near the focus the looked-at point wanders less, so the camera keeps facing into the scene.
    distance = np.linalg.norm(positions[:, :2] - scene.focus[:2], axis=1)
    offset[:, :2] *= np.minimum(1.0, 0.5 * distance / style.look_offset)[:, None]
    targets = scene.focus + offset  # (F, 3)
    # Look from at least `min_view` away horizontally: no staring down at the floor or into an object.
    ahead = targets[:, :2] - positions[:, :2]
    reach = np.linalg.norm(ahead, axis=1, keepdims=True)
    targets[:, :2] = positions[:, :2] + ahead / np.maximum(reach, 1e-6) * np.maximum(reach, style.min_view)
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


def orbit_track(scene: Scene, rng: np.random.Generator, style: TrajectoryStyle = ROOM) -> np.ndarray:
    """(K, 2) closed loop round the focus through free space, resampled every ~1 cm.

    Dynamic programming over (angle, radius) cells picks, for each of 180 directions from the focus, a
    radius that keeps clear of walls and furniture, stays near a wandering preferred radius and changes
    slowly; the loop is forced to close, then smoothed.
    """
    angles = np.linspace(0.0, 2 * np.pi, 180, endpoint=False) + rng.uniform(0, 2 * np.pi)
    r_min = scene.focus_radius + 0.25
    radii = np.arange(r_min, r_min + 4.0, 0.05)  # (J,)
    points = scene.focus[:2] + radii[None, :, None] * np.stack([np.cos(angles), np.sin(angles)], -1)[:, None]
    clearance = scene.free_space.lookup(points.reshape(-1, 2)).reshape(len(angles), len(radii))  # (A, J)
    lo, hi = scene.focus_radius + style.radius_gap[0], scene.focus_radius + style.radius_gap[1]
    preferred = lo + (hi - lo) * _unit(smooth_noise(rng, len(angles), 15.0))  # (A,)
    unary = 20.0 * np.clip(style.clearance + 0.15 - clearance, 0.0, None) / style.clearance
    unary += 1.5 * np.abs(radii[None] - preferred[:, None]) + 4.0 * (radii[None] > style.max_radius)
    start = int(np.argmin(unary[0]))
    shifts = range(-4, 5)  # radius change per 2 degrees: at most 20 cm
    total = np.full(len(radii), np.inf)
    total[start] = unary[0, start]
    back = np.zeros((len(angles), len(radii)), int)
    for i in range(1, len(angles) + 1):
        options = np.stack([_shift(total, k) + 0.3 * abs(k) for k in shifts])  # (9, J)
        best = np.argmin(options, axis=0)
        back[i % len(angles)] = np.arange(len(radii)) - np.array(list(shifts))[best]
        total = options[best, np.arange(len(radii))] + (unary[i % len(angles)] if i < len(angles) else 0.0)
    # Walk back from the start state at the loop's end.
    states = np.empty(len(angles), int)
    j = start
    for i in range(len(angles), 0, -1):
        j = back[i % len(angles), j]
        states[i - 1] = j
    loop = scene.focus[:2] + radii[states, None] * np.stack([np.cos(angles), np.sin(angles)], axis=1)
    return _smooth_loop(loop, spacing=0.01, sigma=0.15)


def _shift(values: np.ndarray, k: int) -> np.ndarray:
    """values[j - k], inf where out of range."""
    out = np.full_like(values, np.inf)
    if k >= 0:
        out[k:] = values[: len(values) - k]
    else:
        out[:k] = values[-k:]
    return out


def _smooth_loop(loop: np.ndarray, spacing: float, sigma: float) -> np.ndarray:
    """Resample a closed polyline every ``spacing`` metres and low-pass it (``sigma`` metres, wrapped)."""
    closed = np.concatenate([loop, loop[:1]])
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(closed, axis=0), axis=1))])
    count = max(int(arc[-1] / spacing), 8)
    s = np.linspace(0.0, arc[-1], count, endpoint=False)
    dense = np.stack([np.interp(s, arc, closed[:, c]) for c in range(2)], axis=1)
    return gaussian_filter1d(dense, sigma / (arc[-1] / count), axis=0, mode="wrap")
