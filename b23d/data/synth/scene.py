"""Procedural indoor room: walls, floor, ceiling, furniture from boxes and cylinders, posters, lights.

World frame: metres, z up, the floor at z = 0 and the room spanning [0, W] x [0, D] x [0, H]. The room's
geometry is one triangle soup (:class:`b23d.data.synth.mesh.SceneMesh`) built with
:class:`~b23d.data.synth.mesh.MeshBuilder`'s primitives; this module decides where things go (the floor
plan, the furniture, the free space the camera may use) and what they look like.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from b23d.data.synth.mesh import Material, MeshBuilder, SceneMesh, yaw_matrix
from b23d.data.synth.shading import Lighting
from b23d.data.synth.textures import TextureLibrary

CLEARANCE_CELL = 0.05  # metres per cell of the free-space map
CORRIDOR = 1.1  # metres kept free between the focus table and other furniture (chairs aside)


@dataclass(frozen=True)
class FreeSpace:
    """Horizontal clearance map: distance from each floor cell to the nearest wall or furniture."""

    clearance: np.ndarray  # (NX, NY) float32 metres; cell (i, j) centred at ((i + 0.5) c, (j + 0.5) c)
    cell: float

    def lookup(self, xy: np.ndarray) -> np.ndarray:
        """(N,) clearance at (N, 2) world positions (0 outside the room)."""
        ij = np.floor(np.asarray(xy) / self.cell).astype(int)
        inside = (
            (ij >= 0).all(1) & (ij[:, 0] < self.clearance.shape[0]) & (ij[:, 1] < self.clearance.shape[1])
        )
        out = np.zeros(len(ij), np.float32)
        out[inside] = self.clearance[ij[inside, 0], ij[inside, 1]]
        return out


@dataclass(frozen=True)
class Scene:
    mesh: SceneMesh
    lighting: Lighting
    size: np.ndarray  # (3,) room extent W, D, H in metres
    focus: np.ndarray  # (3,) point the camera keeps looking around (the main table's top)
    focus_radius: float  # horizontal half-extent of the focus furniture, metres
    free_space: FreeSpace


class _Layout:
    """Furniture placement on the floor plan: footprints as axis-aligned rectangles that must not overlap."""

    def __init__(self, size: np.ndarray):
        self.size = size
        self.footprints: list[tuple[float, float, float, float]] = []  # x0, y0, x1, y1

    def free(self, rect: tuple[float, float, float, float], margin: float, ignore: int | None = None) -> bool:
        """Inside the room and ``margin`` away from every footprint (but the one numbered ``ignore``)."""
        x0, y0, x1, y1 = rect
        if x0 < -1e-6 or y0 < -1e-6 or x1 > self.size[0] + 1e-6 or y1 > self.size[1] + 1e-6:
            return False
        return all(
            x0 >= b[2] + margin or x1 <= b[0] - margin or y0 >= b[3] + margin or y1 <= b[1] - margin
            for i, b in enumerate(self.footprints)
            if i != ignore
        )


class RoomGenerator:
    """Draws one room from ``rng``; ``style`` "room" (7-Scenes-like) or "tabletop" (RGB-D Scenes V2-like)."""

    def __init__(self, library: TextureLibrary, rng: np.random.Generator, style: str = "room"):
        if style not in ("room", "tabletop"):
            raise ValueError(f"unknown room style {style!r}")
        self.lib = library
        self.rng = rng
        self.style = style
        self.mesh = MeshBuilder(rng)

    # Materials -------------------------------------------------------------------------------------

    def material(self, group: str, density: tuple[float, float], tint: float = 0.25) -> Material:
        texture = int(self.rng.choice(self.lib.group(group)))
        if self.lib.infos[texture].name in ("brick", "grass", "gravel"):  # grey photos: colour them
            colour = self.rng.uniform(0.55, 1.1, 3)
        else:
            colour = 1.0 + self.rng.uniform(-tint, tint, 3)
        return Material(texture, float(self.rng.uniform(*density)), tuple(np.clip(colour, 0.3, 1.3)))

    def picture(self) -> tuple[Material, float]:
        texture = int(self.rng.choice(self.lib.group("picture")))
        return Material(texture, 1.0), self.lib.infos[texture].aspect

    # Room and furniture ----------------------------------------------------------------------------

    def build(self) -> Scene:
        rng = self.rng
        if self.style == "tabletop":
            size = np.array([rng.uniform(4.5, 6.0), rng.uniform(4.0, 5.5), rng.uniform(2.5, 3.0)])
        else:
            size = np.array([rng.uniform(4.5, 7.0), rng.uniform(4.0, 6.0), rng.uniform(2.5, 3.1)])
        self.size = size
        self.layout = _Layout(size)
        self._room(size)
        focus, focus_radius = self._focus_table(size)
        # Furniture along the walls, fewer in small rooms so the camera keeps room to move.
        fewest = 1 if self.style == "tabletop" else 2
        for _ in range(int(rng.integers(fewest, fewest + 1 + int(size[:2].sum() / 3.5)))):
            self._wall_furniture()
        for _ in range(int(rng.integers(1, 4))):
            self._floor_clutter(focus)
        self._posters(size, int(rng.integers(3, 7)))
        lighting = self._lighting(size)
        return Scene(self.mesh.build(), lighting, size, focus, focus_radius, self._free_space(size))

    def _room(self, size: np.ndarray) -> None:
        w, d, h = size
        floor = self.material("floor" if self.rng.random() < 0.75 else "wood", (300, 700))
        ceiling = self.material("ceiling", (150, 400))
        self.mesh.quad((0, d, 0), (w, 0, 0), (0, -d, 0), floor)  # seen from above
        self.mesh.quad((0, 0, h), (w, 0, 0), (0, d, 0), ceiling)  # seen from below
        walls = [  # (top-left, right) seen from inside the room: walls y = 0, x = W, y = D, x = 0
            ((w, 0, h), (-w, 0, 0)),
            ((w, d, h), (0, -d, 0)),
            ((0, d, h), (w, 0, 0)),
            ((0, 0, h), (0, d, 0)),
        ]
        shared = self.material("wall", (300, 900)) if self.rng.random() < 0.5 else None
        for corner, right in walls:
            self.mesh.quad(corner, right, (0, 0, -h), shared or self.material("wall", (300, 900)))
        # A skirting board breaks the wall/floor corner as real rooms do.
        skirting = self.material("wood", (800, 1500))
        for box in (
            (w / 2, 0.01, 0.05, w, 0.02, 0.1),
            (w / 2, d - 0.01, 0.05, w, 0.02, 0.1),
            (0.01, d / 2, 0.05, 0.02, d, 0.1),
            (w - 0.01, d / 2, 0.05, 0.02, d, 0.1),
        ):
            self.mesh.box(box[:3], box[3:], skirting)

    def _focus_table(self, size: np.ndarray) -> tuple[np.ndarray, float]:
        rng = self.rng
        tw, td = rng.uniform(0.8, 1.6), rng.uniform(0.6, 1.0)
        th = rng.uniform(0.65, 0.8)
        centre = size[:2] / 2 + rng.uniform(-0.4, 0.4, 2)
        self._table(centre, (tw, td), th)
        objects = int(rng.integers(5, 10)) if self.style == "tabletop" else int(rng.integers(3, 7))
        self._objects_on(
            (centre[0] - tw / 2, centre[1] - td / 2, centre[0] + tw / 2, centre[1] + td / 2), th, objects
        )
        return np.array([centre[0], centre[1], th]), float(np.hypot(tw, td) / 2)

    def _table(self, centre, top: tuple[float, float], height: float) -> None:
        tw, td = top
        wood = self.material("wood", (600, 1400))
        legs = self.material("wood", (600, 1400)) if self.rng.random() < 0.5 else wood
        thickness = self.rng.uniform(0.03, 0.06)
        cx, cy = centre
        self.mesh.box((cx, cy, height - thickness / 2), (tw, td, thickness), wood)
        leg = self.rng.uniform(0.04, 0.07)
        for sx in (-1, 1):
            for sy in (-1, 1):
                pos = (cx + sx * (tw / 2 - leg), cy + sy * (td / 2 - leg))
                if self.rng.random() < 0.3:
                    self.mesh.cylinder((*pos, 0.0), leg / 2, height - thickness, legs)
                else:
                    self.mesh.box((*pos, (height - thickness) / 2), (leg, leg, height - thickness), legs)
        self.layout.footprints.append((cx - tw / 2, cy - td / 2, cx + tw / 2, cy + td / 2))

    def _objects_on(self, rect, height: float, count: int) -> None:
        """Small boxes (picture fronts: packages, books), cylinders (mugs, cans, bowls) on a surface."""
        rng = self.rng
        x0, y0, x1, y1 = rect
        placed: list[tuple[float, float, float, float]] = []
        for _ in range(count * 6):
            if len(placed) >= count:
                break
            kind = rng.choice(["box", "cylinder", "bowl", "book"], p=[0.4, 0.3, 0.1, 0.2])
            if kind == "cylinder":
                r, h = rng.uniform(0.03, 0.07), rng.uniform(0.08, 0.3)
                half = (r, r)
            elif kind == "bowl":
                r, h = rng.uniform(0.07, 0.14), rng.uniform(0.05, 0.1)
                half = (r, r)
            elif kind == "book":
                bw, bd, h = rng.uniform(0.15, 0.3), rng.uniform(0.1, 0.22), rng.uniform(0.02, 0.08)
                half = (bw / 2, bd / 2)
            else:
                bw, bd, h = rng.uniform(0.08, 0.3), rng.uniform(0.05, 0.2), rng.uniform(0.1, 0.35)
                half = (bw / 2, bd / 2)
            if x1 - x0 < 2 * half[0] + 0.02 or y1 - y0 < 2 * half[1] + 0.02:
                continue
            cx = rng.uniform(x0 + half[0] + 0.01, x1 - half[0] - 0.01)
            cy = rng.uniform(y0 + half[1] + 0.01, y1 - half[1] - 0.01)
            rect_o = (cx - half[0], cy - half[1], cx + half[0], cy + half[1])
            if any(
                not (rect_o[0] >= p[2] or rect_o[2] <= p[0] or rect_o[1] >= p[3] or rect_o[3] <= p[1])
                for p in placed
            ):
                continue
            placed.append(rect_o)
            if kind in ("cylinder", "bowl"):
                body = self.material(rng.choice(["wall", "stone", "fabric"]), (1500, 4000), tint=0.4)
                self.mesh.cylinder((cx, cy, height), r, h, body)
            else:
                body = self.material(rng.choice(["wall", "wood", "fabric"]), (1000, 3000), tint=0.4)
                front, _ = self.picture()
                # Small yaw only: objects are inside their footprint (half-diagonal margin is not needed).
                self.mesh.box(
                    (cx, cy, height + h / 2),
                    (2 * half[0], 2 * half[1], h),
                    body,
                    yaw=float(rng.uniform(-0.15, 0.15)),
                    front=front,
                )

    def _against_wall(self, width: float, depth: float) -> tuple[np.ndarray, float] | None:
        """Centre (x, y) and yaw of a ``width`` x ``depth`` footprint with its back to a random wall."""
        w, d = self.size[:2]
        for _ in range(30):
            wall = int(self.rng.integers(4))
            along = (w if wall in (0, 2) else d) - width
            if along <= 0:
                continue
            t = self.rng.uniform(0, along) + width / 2
            # The object's front (its -y face) looks into the room: yaw turns -y to the room's side.
            centre, yaw, (hx, hy) = {
                0: ((t, depth / 2 + 0.02), np.pi, (width / 2, depth / 2)),
                1: ((w - depth / 2 - 0.02, t), -np.pi / 2, (depth / 2, width / 2)),
                2: ((w - t, d - depth / 2 - 0.02), 0.0, (width / 2, depth / 2)),
                3: ((depth / 2 + 0.02, d - t), np.pi / 2, (depth / 2, width / 2)),
            }[wall]
            rect = (centre[0] - hx, centre[1] - hy, centre[0] + hx, centre[1] + hy)
            if self.layout.free(rect, margin=0.05) and self._leaves_corridor(rect):
                self.layout.footprints.append(rect)
                return np.array(centre), yaw
        return None

    def _leaves_corridor(self, rect: tuple[float, float, float, float]) -> bool:
        """Keep a walkway round the focus table (the camera circles it)."""
        table = self.layout.footprints[0]
        gap_x = max(table[0] - rect[2], rect[0] - table[2], 0.0)
        gap_y = max(table[1] - rect[3], rect[1] - table[3], 0.0)
        return float(np.hypot(gap_x, gap_y)) >= CORRIDOR

    def _wall_furniture(self) -> None:
        kind = self.rng.choice(["shelf", "cabinet", "desk", "sofa"], p=[0.35, 0.3, 0.2, 0.15])
        rng = self.rng
        if kind == "shelf":
            width, depth, height = rng.uniform(0.6, 1.4), rng.uniform(0.3, 0.45), rng.uniform(1.0, 2.0)
        elif kind == "cabinet":
            width, depth, height = rng.uniform(0.5, 1.2), rng.uniform(0.4, 0.6), rng.uniform(0.6, 1.1)
        elif kind == "desk":
            width, depth, height = rng.uniform(1.0, 1.6), rng.uniform(0.6, 0.8), rng.uniform(0.7, 0.78)
        else:
            width, depth, height = rng.uniform(1.4, 2.2), rng.uniform(0.8, 0.95), rng.uniform(0.75, 0.95)
        placed = self._against_wall(width, depth)
        if placed is None:
            return
        centre, yaw = placed
        rot = yaw_matrix(yaw)

        def at(local):  # object frame -> world (x along the front, -y towards the room)
            return np.array([*centre, 0.0]) + rot @ np.asarray(local, np.float64)

        if kind == "shelf":
            wood = self.material("wood", (600, 1500))
            t = 0.025
            for sx in (-1, 1):
                self.mesh.box(
                    at((sx * (width / 2 - t / 2), 0, height / 2)), (t, depth, height), wood, yaw=yaw
                )
            self.mesh.box(
                at((0, depth / 2 - t / 2, height / 2)),
                (width - 2 * t, t, height),
                self.material("wall", (500, 1200)),
                yaw=yaw,
            )
            boards = int(rng.integers(3, 6))
            levels = np.linspace(0.05, height - t / 2, boards)
            for z in levels:  # boards stop at the back panel
                self.mesh.box(at((0, -t / 2, z)), (width - 2 * t, depth - t, t), wood, yaw=yaw)
            for z0, z1 in zip(levels[:-1], levels[1:], strict=True):
                self._books(at, yaw, width - 2 * t, depth - t, z0 + t / 2, z1 - z0 - t)
        elif kind == "cabinet":
            body = self.material("wood", (600, 1500))
            self.mesh.box(at((0, 0, height / 2)), (width, depth, height), body, yaw=yaw)
            doors = int(rng.integers(1, 4))
            door_w = width / doors
            door = self.material(rng.choice(["wood", "wall"]), (600, 1500))
            for i in range(doors):
                x = -width / 2 + door_w * (i + 0.5)
                self.mesh.box(
                    at((x, -depth / 2 - 0.01, height / 2)),
                    (door_w - 0.02, 0.02, height - 0.06),
                    door,
                    yaw=yaw,
                )
                self.mesh.box(
                    at((x + door_w * 0.3, -depth / 2 - 0.035, height * 0.7)),
                    (0.02, 0.03, 0.12),
                    self.material("stone", (2000, 4000)),
                    yaw=yaw,
                )
            self._objects_on_rotated(at, width, depth, height)
        elif kind == "desk":
            world_centre = at((0, 0, 0))[:2]
            self.layout.footprints.pop()  # _table registers the footprint itself
            self._table(world_centre, (width, depth) if abs(np.sin(yaw)) < 0.5 else (depth, width), height)
            screen, aspect = self.picture()
            sw = rng.uniform(0.45, 0.65)
            sh = sw / max(aspect, 0.8)
            frame = self.material("stone", (1500, 3000), tint=0.1)
            self.mesh.box(
                at((0, depth / 4, height + 0.12 + sh / 2)), (sw, 0.03, sh), frame, yaw=yaw, front=screen
            )
            self.mesh.box(at((0, depth / 4 + 0.03, height + 0.06)), (0.06, 0.06, 0.12), frame, yaw=yaw)
        else:
            fabric = self.material("fabric", (400, 1200), tint=0.4)
            self.mesh.box(at((0, 0, 0.22)), (width, depth, 0.44), fabric, yaw=yaw)
            self.mesh.box(
                at((0, depth / 2 - 0.1, (height + 0.44) / 2)), (width, 0.2, height - 0.44), fabric, yaw=yaw
            )
            for sx in (-1, 1):
                self.mesh.box(
                    at((sx * (width / 2 - 0.08), -0.1, 0.55)), (0.16, depth - 0.2, 0.22), fabric, yaw=yaw
                )

    def _books(self, at, yaw: float, width: float, depth: float, z: float, gap: float) -> None:
        """A row of books (and the odd box) on a shelf board, spines facing the room."""
        rng = self.rng
        x = -width / 2 + rng.uniform(0, 0.1)
        while x < width / 2 - 0.05:
            if rng.random() < 0.2:  # a gap in the row
                x += rng.uniform(0.05, 0.2)
                continue
            bw = rng.uniform(0.02, 0.06) if rng.random() < 0.8 else rng.uniform(0.1, 0.25)
            bh = min(gap - 0.01, rng.uniform(0.15, 0.32))
            bd = min(depth - 0.02, rng.uniform(0.15, 0.25))
            if bw > width / 2 - x or bh < 0.05:
                break
            cover = self.material(rng.choice(["wall", "fabric", "wood"]), (1500, 4000), tint=0.5)
            front = self.picture()[0] if bw > 0.08 else None
            front_y = -(depth + 0.025) / 2  # the shelf's front edge (boards are `depth` deep, off the back)
            self.mesh.box(
                at((x + bw / 2, front_y + bd / 2 + 0.01, z + bh / 2)),
                (bw, bd, bh),
                cover,
                yaw=yaw,
                front=front,
            )
            x += bw + rng.uniform(0.0, 0.01)

    def _objects_on_rotated(self, at, width: float, depth: float, height: float) -> None:
        a, b = at((-width / 2, -depth / 2, 0)), at((width / 2, depth / 2, 0))
        self._objects_on(
            (min(a[0], b[0]), min(a[1], b[1]), max(a[0], b[0]), max(a[1], b[1])),
            height,
            int(self.rng.integers(1, 4)),
        )

    def _floor_clutter(self, focus: np.ndarray) -> None:
        """A chair pushed up to the focus table, a bin or a carton on the floor."""
        rng = self.rng
        kind = rng.choice(["chair", "bin", "carton"], p=[0.5, 0.25, 0.25])
        table = self.layout.footprints[0]  # the focus table is placed first
        for _ in range(20):
            xy = rng.uniform([0.3, 0.3], self.size[:2] - 0.3)
            if kind == "chair":  # mid-side of the table, the seat's front edge just under the top
                axis, side = int(rng.integers(2)), int(rng.choice([-1, 1]))
                lo, hi = table[axis], table[axis + 2]
                other_lo, other_hi = table[1 - axis], table[3 - axis]
                slack = max((other_hi - other_lo) / 2 - 0.3, 0.0)
                xy = np.empty(2)
                xy[axis] = (hi + 0.12) if side > 0 else (lo - 0.12)
                xy[1 - axis] = (other_lo + other_hi) / 2 + rng.uniform(-slack, slack)
                facing = -side * np.eye(2)[axis]
            half = {"chair": 0.25, "bin": 0.18, "carton": 0.3}[kind]
            rect = (xy[0] - half, xy[1] - half, xy[0] + half, xy[1] + half)
            if kind == "chair":
                ok = self.layout.free(rect, margin=0.05, ignore=0)
            else:
                ok = self.layout.free(rect, margin=0.05) and self._leaves_corridor(rect)
            if not ok:
                continue
            self.layout.footprints.append(rect)
            if kind == "chair":
                wood = self.material(rng.choice(["wood", "fabric"]), (600, 1500))
                yaw = float(np.arctan2(facing[1], facing[0]) + np.pi / 2)  # its front (-y) faces the table
                rot = yaw_matrix(yaw)
                seat = rng.uniform(0.42, 0.48)
                self.mesh.box((*xy, seat), (0.42, 0.42, 0.04), wood, yaw=yaw)
                for sx in (-1, 1):
                    for sy in (-1, 1):
                        p = xy + (rot @ [sx * 0.18, sy * 0.18, 0])[:2]
                        self.mesh.box((*p, seat / 2), (0.035, 0.035, seat), wood, yaw=yaw)
                back = xy + (rot @ [0, 0.19, 0])[:2]
                self.mesh.box((*back, seat + 0.22), (0.42, 0.03, 0.4), wood, yaw=yaw)
            elif kind == "bin":
                self.mesh.cylinder(
                    (*xy, 0.0),
                    rng.uniform(0.12, 0.17),
                    rng.uniform(0.3, 0.5),
                    self.material(rng.choice(["wall", "stone"]), (800, 2000), tint=0.4),
                )
            else:
                size = rng.uniform([0.3, 0.3, 0.2], [0.55, 0.55, 0.5])
                front, _ = self.picture()
                self.mesh.box(
                    (*xy, size[2] / 2),
                    size,
                    self.material("wood", (600, 1500)),
                    yaw=float(rng.uniform(-0.3, 0.3)),
                    front=front,
                )
            return

    def _posters(self, size: np.ndarray, count: int) -> None:
        """Framed pictures on the walls, 5 mm proud of the wall, not overlapping each other."""
        rng = self.rng
        w, d, h = size
        taken: dict[int, list[tuple[float, float]]] = {0: [], 1: [], 2: [], 3: []}
        for _ in range(count * 5):
            if sum(len(v) for v in taken.values()) >= count:
                break
            wall = int(rng.integers(4))
            length = w if wall in (0, 2) else d
            material, aspect = self.picture()
            pw = rng.uniform(0.4, 1.2)
            ph = pw / aspect
            if ph > 1.2:
                pw, ph = pw * 1.2 / ph, 1.2
            t = rng.uniform(0.1, length - pw - 0.1) if length - pw > 0.2 else None
            if t is None or any(not (t >= b + 0.05 or t + pw <= a - 0.05) for a, b in taken[wall]):
                continue
            taken[wall].append((t, t + pw))
            top = rng.uniform(1.4 + ph / 2, h - 0.2) if h - 0.2 > 1.4 + ph / 2 else h - 0.2
            top = max(top, ph + 0.3)
            eps = 0.005
            corner, right = {  # as the walls in _room: seen from inside
                0: ((w - t, eps, top), (-pw, 0, 0)),
                1: ((w - eps, d - t, top), (0, -pw, 0)),
                2: ((t, d - eps, top), (pw, 0, 0)),
                3: ((eps, t, top), (0, pw, 0)),
            }[wall]
            self.mesh.quad(corner, right, (0, 0, -ph), material, picture_size=self.lib.size)

    def _lighting(self, size: np.ndarray) -> Lighting:
        rng = self.rng
        count = int(rng.integers(2, 4))
        positions = np.stack([rng.uniform(0.15 * size[:2], 0.85 * size[:2]) for _ in range(count)])
        positions = np.concatenate([positions, np.full((count, 1), size[2] - 0.25)], axis=1)
        intensities = rng.uniform(1.2, 2.5, count) * (size[2] / 2.7) ** 2
        sun = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(0.3, 1.0)])
        return Lighting(
            ambient=float(rng.uniform(0.18, 0.3)),
            light_positions=positions.astype(np.float32),
            light_intensities=intensities.astype(np.float32),
            sun_direction=(sun / np.linalg.norm(sun)).astype(np.float32),
            sun_intensity=float(rng.uniform(0.2, 0.4)),
        )

    def _free_space(self, size: np.ndarray) -> FreeSpace:
        shape = np.ceil(size[:2] / CLEARANCE_CELL).astype(int)
        free = np.zeros(shape + 2, bool)  # one blocked border cell = the walls
        free[1:-1, 1:-1] = True
        for x0, y0, x1, y1 in self.layout.footprints:
            i0, j0 = int(np.floor(x0 / CLEARANCE_CELL)) + 1, int(np.floor(y0 / CLEARANCE_CELL)) + 1
            i1, j1 = int(np.ceil(x1 / CLEARANCE_CELL)) + 1, int(np.ceil(y1 / CLEARANCE_CELL)) + 1
            free[i0:i1, j0:j1] = False
        clearance = ndimage.distance_transform_edt(free) * CLEARANCE_CELL
        return FreeSpace(clearance[1:-1, 1:-1].astype(np.float32), CLEARANCE_CELL)


def build_scene(library: TextureLibrary, rng: np.random.Generator, style: str = "room") -> Scene:
    """Draw one room from ``rng`` (same generator state -> same scene)."""
    return RoomGenerator(library, rng, style).build()
