"""Texture library: real textures and photographs shipped in scikit-image's wheel plus procedural patterns.

Every texture is stored as a square RGB mip pyramid so one vectorised lookup serves a whole image.
"Surface" textures tile by mirrored repetition (no seams), "picture" textures (photographs) are mapped
once onto posters, screens and box faces. Texture coordinates are in texels of
the finest level, with the pixel-centre convention of :mod:`b23d.geometry` (texel ``i`` is centred at
``i``). The library is fixed (fixed seeds): scenes differ in which textures they pick and how they tint them.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

TEXTURE_SIZE = 512
MIP_LEVELS = 5  # 512 ... 32 texels

# scikit-image images that ship inside the wheel (no download); checked by the tests.
SKIMAGE_SURFACES = ("brick", "grass", "gravel")
SKIMAGE_PICTURES = (
    "astronaut",
    "coffee",
    "chelsea",
    "rocket",
    "hubble_deep_field",
    "immunohistochemistry",
    "coins",
    "camera",
    "page",
    "text",
    "clock",
    "moon",
    "cell",
    "colorwheel",
    "logo",
    "retina",
    "stereo_motorcycle",
)


@dataclass(frozen=True)
class TextureInfo:
    name: str
    group: str  # "wall", "floor", "ceiling", "wood", "fabric", "stone", "picture"
    picture: bool  # mapped once onto a quad; otherwise tiled by mirrored repetition
    aspect: float  # width / height of the source image (pictures keep it on their quads)


class TextureLibrary:
    """Square RGB textures as mip pyramids, sampled bilinearly at a per-pixel level of detail.

    All levels share one atlas image (level 0 on the left, the smaller levels stacked on its right), each
    tile with a one-texel reflected border, so a single OpenCV ``remap`` does the bilinear filtering of a
    whole image and mirrored tiling stays exact across tile edges.
    """

    def __init__(self, images: list[np.ndarray], infos: list[TextureInfo]):
        if len(images) != len(infos) or not images:
            raise ValueError("TextureLibrary needs one TextureInfo per image and at least one image")
        self.infos = tuple(infos)
        self.size = TEXTURE_SIZE
        self._columns = int(np.ceil(np.sqrt(len(images))))
        levels = []
        tiles = [_square(image) for image in images]
        for _ in range(MIP_LEVELS):
            levels.append(self._grid(tiles))
            s = tiles[0].shape[0] // 2
            tiles = [cv2.resize(t, (s, s), interpolation=cv2.INTER_AREA) for t in tiles]
        # Level l's grid starts at column origin[0][l], row origin[1][l] of the atlas.
        x = [0] + [levels[0].shape[1]] * (MIP_LEVELS - 1)
        y = [0, 0] + list(np.cumsum([grid.shape[0] for grid in levels[1:-1]]))
        self._origin = (np.array(x, np.float32), np.array(y, np.float32))
        height = max(levels[0].shape[0], y[-1] + levels[-1].shape[0])
        self._atlas = np.zeros((height, levels[0].shape[1] + levels[1].shape[1], 3), np.uint8)
        for lvl, grid in enumerate(levels):
            self._atlas[y[lvl] : y[lvl] + grid.shape[0], x[lvl] : x[lvl] + grid.shape[1]] = grid
        self._stride = np.array([(self.size >> lvl) + 2 for lvl in range(MIP_LEVELS)], np.float32)
        self._scale = np.float32(0.5) ** np.arange(MIP_LEVELS, dtype=np.float32)

    def _grid(self, tiles: list[np.ndarray]) -> np.ndarray:
        s = tiles[0].shape[0] + 2
        rows = int(np.ceil(len(tiles) / self._columns))
        grid = np.zeros((rows * s, self._columns * s, 3), np.uint8)
        for k, tile in enumerate(tiles):
            r, c = divmod(k, self._columns)
            grid[r * s : (r + 1) * s, c * s : (c + 1) * s] = cv2.copyMakeBorder(
                tile, 1, 1, 1, 1, cv2.BORDER_REFLECT
            )
        return grid

    def __len__(self) -> int:
        return len(self.infos)

    def group(self, name: str) -> list[int]:
        """Texture ids in a group ("wall", "floor", ..., "picture")."""
        ids = [i for i, info in enumerate(self.infos) if info.group == name]
        if not ids:
            raise KeyError(f"no texture in group {name!r}")
        return ids

    def tile(self, texture: int, level: int = 0) -> np.ndarray:
        """(S_l, S_l, 3) uint8 view of one texture at one mip level."""
        s = int(self._stride[level])
        r, c = divmod(texture, self._columns)
        x, y = int(self._origin[0][level]) + c * s + 1, int(self._origin[1][level]) + r * s + 1
        return self._atlas[y : y + s - 2, x : x + s - 2]

    def sample(self, texture: np.ndarray, texcoords: np.ndarray, level: np.ndarray) -> np.ndarray:
        """Bilinear lookup at the nearest mip level.

        Args:
            texture: (N,) texture ids.
            texcoords: (2, N) (u, v) rows in finest-level texels.
            level: (N,) level of detail, log2 of texels per pixel (rounded, clipped to the pyramid).
        Returns:
            (N, 3) float32 RGB in [0, 255].
        """
        lod = np.clip(np.rint(level), 0, MIP_LEVELS - 1).astype(np.intp)  # (N,)
        row, col = (t.astype(np.float32) for t in np.divmod(texture.astype(np.int32), self._columns))  # (N,)
        scale, stride = self._scale[lod], self._stride[lod]  # (N,) each
        maps = []
        for axis, tile in ((0, col), (1, row)):
            # Mirrored repetition: fold the edge coordinate u + 0.5 into [0, S] with period 2S (level-0
            # texels). Pictures never leave [0, S - 1] (their quads span the tile exactly): no clamping.
            edge = texcoords[axis].astype(np.float32) + np.float32(0.5)
            edge -= np.floor(edge * np.float32(0.5 / self.size)) * np.float32(2 * self.size)
            edge = np.float32(self.size) - np.abs(edge - np.float32(self.size))
            # Into the level's grid: scale, skip the tile's border, offset to the tile's place in the atlas.
            maps.append(edge * scale + (tile * stride + self._origin[axis][lod] + np.float32(0.5)))
        return _remap_points(self._atlas, maps[0], maps[1])


def _remap_points(image: np.ndarray, map_x: np.ndarray, map_y: np.ndarray) -> np.ndarray:
    """cv2.remap for a flat list of points ((N,) maps -> (N, 3)); remap wants 2D maps under 32767 a side."""
    n = len(map_x)
    width = 1024
    rows = -(-n // width)
    pad = rows * width - n
    mx = np.pad(map_x.astype(np.float32, copy=False), (0, pad)).reshape(rows, width)
    my = np.pad(map_y.astype(np.float32, copy=False), (0, pad)).reshape(rows, width)
    sampled = cv2.remap(image, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return sampled.reshape(-1, 3)[:n].astype(np.float32)


def _square(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    if image.dtype == bool:
        image = image.astype(np.uint8) * 255
    elif image.dtype != np.uint8:
        image = np.clip(image * 255.0 if image.max() <= 1.0 else image, 0, 255).astype(np.uint8)
    if image.ndim == 2:
        image = np.repeat(image[:, :, None], 3, axis=2)
    if image.shape[2] == 4:  # composite RGBA onto white
        alpha = image[:, :, 3:].astype(np.float32) / 255.0
        image = (image[:, :, :3] * alpha + 255.0 * (1.0 - alpha)).astype(np.uint8)
    return cv2.resize(image, (TEXTURE_SIZE, TEXTURE_SIZE), interpolation=cv2.INTER_AREA)


@lru_cache(maxsize=1)
def texture_library() -> TextureLibrary:
    """The fixed library (built once per process, about a second)."""
    from skimage import data

    images: list[np.ndarray] = []
    infos: list[TextureInfo] = []

    def add(image: np.ndarray, name: str, group: str, picture: bool = False) -> None:
        images.append(image)
        infos.append(TextureInfo(name, group, picture, image.shape[1] / image.shape[0]))

    surface_groups = {"brick": "wall", "grass": "fabric", "gravel": "stone"}
    for name in SKIMAGE_SURFACES:
        add(getattr(data, name)(), name, surface_groups[name])
    for name in SKIMAGE_PICTURES:
        image = getattr(data, name)()
        add(image[0] if isinstance(image, tuple) else image, name, "picture", picture=True)

    rng = np.random.default_rng(20250)  # fixed: the library never changes between runs
    for i in range(4):
        add(_noise_texture(rng), f"noise-{i}", "wall")
        add(_stripes_texture(rng), f"stripes-{i}", "wall")
        add(_wood_texture(rng), f"wood-{i}", "wood")
    for i in range(3):
        add(_dots_texture(rng), f"wallpaper-{i}", "wall")
        add(_tiles_texture(rng), f"tiles-{i}", "floor")
        add(_terrazzo_texture(rng), f"terrazzo-{i}", "floor")
        add(_weave_texture(rng), f"weave-{i}", "fabric")
        add(_noise_texture(rng, octaves=6, contrast=0.8), f"plaster-{i}", "ceiling")
    for i in range(2):
        add(_checker_texture(rng), f"checker-{i}", "floor")
        add(_tiles_texture(rng, grout=0.02), f"ceiling-tiles-{i}", "ceiling")
    return TextureLibrary(images, infos)


# Procedural patterns: each returns (S, S, 3) uint8 and draws every random number from `rng`.


def _fractal(
    rng: np.random.Generator, octaves: int = 5, start: int = 4, persistence: float = 0.55
) -> np.ndarray:
    """(S, S) float32 fractal value noise in [0, 1]; ``persistence`` is the amplitude ratio per octave."""
    s = TEXTURE_SIZE
    total = np.zeros((s, s), np.float32)
    amplitude, norm = 1.0, 0.0
    for octave in range(octaves):
        cells = start << octave
        grid = rng.random((cells, cells), dtype=np.float32)
        total += amplitude * cv2.resize(grid, (s, s), interpolation=cv2.INTER_CUBIC)
        norm += amplitude
        amplitude *= persistence
    total /= norm
    return (total - total.min()) / max(float(total.max() - total.min()), 1e-6)


def _palette(rng: np.random.Generator, values: np.ndarray, colours: int = 3) -> np.ndarray:
    """Map (S, S) values in [0, 1] through a random colour ramp -> (S, S, 3) uint8.

    Stops are muted colours of increasing brightness: the model sees grayscale, so the ramp must carry
    luminance contrast, and real interiors are rarely saturated.
    """
    hue = rng.uniform(0, 180) + rng.uniform(-25, 25, colours)  # OpenCV hue range is [0, 180)
    saturation = rng.uniform(30, 150, colours)
    brightness = np.sort(rng.uniform(35, 110, colours)) + np.linspace(0, 130, colours)
    hsv = np.stack([np.mod(hue, 180), saturation, np.clip(brightness, 0, 255)], axis=-1)
    stops = cv2.cvtColor(hsv.astype(np.uint8)[None], cv2.COLOR_HSV2RGB)[0].astype(np.float32)
    positions = np.linspace(0.0, 1.0, colours)
    channels = [np.interp(values, positions, stops[:, c]) for c in range(3)]
    return np.clip(np.stack(channels, axis=-1), 0, 255).astype(np.uint8)


def _coords() -> tuple[np.ndarray, np.ndarray]:
    y, x = np.mgrid[0:TEXTURE_SIZE, 0:TEXTURE_SIZE].astype(np.float32)
    return x, y


def _noise_texture(rng: np.random.Generator, octaves: int = 7, contrast: float = 1.0) -> np.ndarray:
    # A high persistence keeps centimetre-scale detail: matchers need texture at close range too.
    value = 0.5 + contrast * (_fractal(rng, octaves, persistence=0.72) - 0.5)
    return _palette(rng, value, colours=4)


def _stripes_texture(rng: np.random.Generator) -> np.ndarray:
    x, y = _coords()
    angle = rng.choice([0.0, np.pi / 2, rng.uniform(0, np.pi)])
    period = rng.uniform(12, 48)
    phase = (x * np.cos(angle) + y * np.sin(angle)) / period + 0.4 * _fractal(rng)
    stripes = 0.5 + 0.5 * np.sign(np.sin(2 * np.pi * phase)) * (0.6 + 0.4 * np.sin(6 * np.pi * phase))
    return _palette(rng, 0.75 * stripes + 0.25 * _fractal(rng, 6, 16), colours=3)


def _wood_texture(rng: np.random.Generator) -> np.ndarray:
    x, y = _coords()
    warp = _fractal(rng, 4, 2)
    rings = np.mod(y / rng.uniform(10, 25) + 6.0 * warp + 0.02 * x, 1.0)
    grain = _fractal(rng, 6, 32)
    value = 0.65 * rings**1.5 + 0.35 * grain
    base = rng.uniform([110, 60, 25], [200, 140, 80]).astype(np.float32)
    shade = 0.45 + 0.75 * value[..., None]
    return np.clip(base * shade, 0, 255).astype(np.uint8)


def _dots_texture(rng: np.random.Generator) -> np.ndarray:
    x, y = _coords()
    pitch = rng.uniform(24, 64)
    jitter = 0.3 * _fractal(rng, 3, 4)
    cx, cy = np.mod(x / pitch + jitter, 1.0) - 0.5, np.mod(y / pitch + 0.5 * np.floor(x / pitch), 1.0) - 0.5
    dots = (np.hypot(cx, cy) < rng.uniform(0.15, 0.35)).astype(np.float32)
    value = 0.2 + 0.6 * dots + 0.2 * _fractal(rng, 6, 16)
    return _palette(rng, value, colours=3)


def _tiles_texture(rng: np.random.Generator, grout: float | None = None) -> np.ndarray:
    x, y = _coords()
    tiles = int(rng.integers(2, 6))
    pitch = TEXTURE_SIZE / tiles
    grout = rng.uniform(0.03, 0.07) if grout is None else grout
    fx, fy = np.mod(x / pitch, 1.0), np.mod(y / pitch, 1.0)
    joint = (np.minimum(fx, 1 - fx) < grout) | (np.minimum(fy, 1 - fy) < grout)
    # Each tile its own tone so neighbouring tiles are distinguishable.
    tone = rng.uniform(0.35, 0.9, size=(tiles, tiles)).astype(np.float32)
    value = tone[(y // pitch).astype(int), (x // pitch).astype(int)] * (0.7 + 0.3 * _fractal(rng, 6, 8))
    return _palette(rng, np.where(joint, 0.05, value), colours=3)


def _terrazzo_texture(rng: np.random.Generator) -> np.ndarray:
    image = _palette(rng, 0.4 + 0.2 * _fractal(rng, 6, 16), colours=2)
    for _ in range(int(rng.integers(250, 500))):
        centre = tuple(int(c) for c in rng.integers(0, TEXTURE_SIZE, 2))
        axes = tuple(int(a) for a in rng.integers(2, 9, 2))
        colour = tuple(int(c) for c in rng.integers(0, 256, 3))
        cv2.ellipse(image, centre, axes, float(rng.uniform(0, 180)), 0, 360, colour, -1, cv2.LINE_AA)
    return image


def _weave_texture(rng: np.random.Generator) -> np.ndarray:
    x, y = _coords()
    period = rng.uniform(6, 14)
    warp = np.sin(2 * np.pi * x / period) * np.sign(np.sin(np.pi * y / period))
    weft = np.sin(2 * np.pi * y / period) * np.sign(np.sin(np.pi * x / period))
    # Coarse blotches and a plaid keep fabric textured when seen from metres away.
    plaid = np.sign(np.sin(2 * np.pi * x / (period * 9))) + np.sign(np.sin(2 * np.pi * y / (period * 7)))
    value = 0.45 + 0.08 * (warp + weft) + 0.12 * plaid + 0.45 * (_fractal(rng, 5, 4) - 0.5)
    return _palette(rng, np.clip(value, 0, 1), colours=3)


def _checker_texture(rng: np.random.Generator) -> np.ndarray:
    x, y = _coords()
    cells = int(rng.choice([4, 8]))
    pitch = TEXTURE_SIZE / cells
    check = (np.floor(x / pitch) + np.floor(y / pitch)) % 2
    value = 0.2 + 0.55 * check + 0.25 * _fractal(rng, 6, 16)
    return _palette(rng, value, colours=2)
