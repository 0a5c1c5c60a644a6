"""Collision-free placement of furniture: against walls, free-standing, in rows, on supports.

Floor items are kept apart by their (rotated, axis-aligned) footprints on the plan's 5 cm
grid, rasterised conservatively, so no two items and no item and wall interpenetrate. Small
objects on a support (table top, shelf board) are kept apart inside the support rectangle
and below its free height.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from .furniture import Furniture, Placed, Support
from .layout import CELL, WALL_THICKNESS, FloorPlan, PlanGrid

Rect2 = tuple[float, float, float, float]


@dataclass(frozen=True)
class WallFace:
    """The room-side face of a wall: plane `axis = coord`, inward normal `sign`, span start..end."""

    room: int
    axis: str
    coord: float
    sign: int
    start: float
    end: float
    windows: tuple[tuple[float, float, float], ...]  # (start, end, sill height)

    @property
    def length(self) -> float:
        return self.end - self.start

    def pose(self, along: float, depth: float, gap: float) -> tuple[tuple[float, float], float]:
        """Floor position and yaw of an item of `depth` with its back `gap` from this face."""
        across = self.coord + self.sign * (depth / 2 + gap)
        normal = (self.sign, 0.0) if self.axis == "x" else (0.0, self.sign)
        position = (across, along) if self.axis == "x" else (along, across)
        return position, float(np.arctan2(-normal[0], normal[1]))


def wall_faces(plan: FloorPlan) -> list[WallFace]:
    half = WALL_THICKNESS / 2
    faces = []
    for wall in plan.walls:
        windows = tuple((o.start, o.end, o.z0) for o in wall.openings if o.kind == "window")
        for room, sign in ((wall.room_low, -1), (wall.room_high, 1)):
            if room >= 0:
                faces.append(WallFace(room, wall.axis, wall.coord + sign * half, sign,
                                      wall.start, wall.end, windows))
    return faces


@dataclass
class Occupancy:
    """Which plan cells are still free for furniture, per room."""

    grid: PlanGrid
    blocked: np.ndarray = field(init=False)
    footprints: list[Rect2] = field(default_factory=list)

    def __post_init__(self) -> None:
        labels = self.grid.labels
        self.blocked = np.ones(labels.shape, bool)
        # A cell is usable when it lies wholly inside the room, clear of the wall's half.
        for room in np.unique(labels[labels >= 0]):
            distance = ndimage.distance_transform_edt(labels == room) * CELL
            self.blocked[(labels == room) & (distance >= WALL_THICKNESS / 2 + CELL - 1e-6)] = False

    def _cells(self, rect: Rect2) -> tuple[slice, slice]:
        (ox, oy), (nx, ny) = self.grid.origin, self.grid.labels.shape
        i0, j0 = int(np.floor((rect[0] - ox) / CELL)), int(np.floor((rect[1] - oy) / CELL))
        i1, j1 = int(np.ceil((rect[2] - ox) / CELL)), int(np.ceil((rect[3] - oy) / CELL))
        return slice(max(i0, 0), min(i1, nx)), slice(max(j0, 0), min(j1, ny))

    def is_free(self, rect: Rect2, room: int) -> bool:
        cells = self._cells(rect)
        inside = (self.grid.labels[cells] == room)
        return bool(inside.size and inside.all() and not self.blocked[cells].any())

    def reserve(self, rect: Rect2) -> None:
        """Keep furniture out of `rect` (door approaches) without making it an obstacle."""
        self.blocked[self._cells(rect)] = True

    def occupy(self, placed: Placed, margin: float = 0.02) -> None:
        x0, y0, x1, y1 = placed.footprint()
        self.blocked[self._cells((x0 - margin, y0 - margin, x1 + margin, y1 + margin))] = True
        self.footprints.append((x0, y0, x1, y1))

    def try_place(self, item: Furniture, position: tuple[float, float], yaw: float,
                  room: int) -> Placed | None:
        placed = Placed(item, (position[0], position[1], 0.0), yaw)
        if self.is_free(placed.footprint(), room):
            self.occupy(placed)
            return placed
        return None

    def room_cells(self, room: int) -> np.ndarray:
        """Centres (N, 2) of the free cells of a room."""
        i, j = np.nonzero((self.grid.labels == room) & ~self.blocked)
        cx, cy = self.grid.centers()
        return np.stack([cx[i], cy[j]], 1)


def reserve_doors(occupancy: Occupancy, plan: FloorPlan, depth: float = 0.9) -> None:
    """Keep the approach of every door (open or closed) free on both sides."""
    for wall in plan.walls:
        for opening in wall.openings:
            if opening.kind == "window":
                continue
            a, b = opening.start - 0.1, opening.end + 0.1
            c0, c1 = wall.coord - depth, wall.coord + depth
            occupancy.reserve((c0, a, c1, b) if wall.axis == "x" else (a, c0, b, c1))


def _blocks_window(face: WallFace, along: float, width: float, height: float) -> bool:
    return any(height > sill - 0.02 and along + width / 2 > s and along - width / 2 < e
               for s, e, sill in face.windows)


def place_against_wall(occupancy: Occupancy, faces: list[WallFace], item: Furniture,
                       rng: np.random.Generator, tries: int = 30,
                       gap: float = 0.02) -> Placed | None:
    """The item with its back to a random wall face of the room (longer faces more likely)."""
    w, d, h = item.size
    usable = [f for f in faces if f.length >= w + 0.1]
    if not usable:
        return None
    weights = np.array([f.length for f in usable])
    for _ in range(tries):
        face = usable[rng.choice(len(usable), p=weights / weights.sum())]
        along = rng.uniform(face.start + w / 2, face.end - w / 2)
        if _blocks_window(face, along, w, h):
            continue
        position, yaw = face.pose(along, d, gap)
        placed = occupancy.try_place(item, position, yaw, face.room)
        if placed:
            return placed
    return None


def place_row_against_wall(occupancy: Occupancy, faces: list[WallFace], item: Furniture,
                           count: int, rng: np.random.Generator, spacing: float = 0.0,
                           tries: int = 20) -> list[Placed]:
    """Up to `count` identical items side by side along one wall (repeated objects)."""
    w, d, h = item.size
    usable = [f for f in faces if f.length >= w + 0.1]
    for _ in range(tries if usable else 0):
        face = usable[rng.integers(len(usable))]
        fit = min(count, int((face.length - 0.1) // (w + spacing)))
        if fit < 1:
            continue
        first = rng.uniform(face.start + w / 2, face.end - w / 2 - (fit - 1) * (w + spacing))
        row = []
        for k in range(fit):
            along = first + k * (w + spacing)
            if _blocks_window(face, along, w, h):
                break
            position, yaw = face.pose(along, d, 0.02)
            placed = occupancy.try_place(item, position, yaw, face.room)
            if placed is None:
                break
            row.append(placed)
        if row:
            return row
    return []


def place_free(occupancy: Occupancy, room: int, item: Furniture, rng: np.random.Generator,
               max_tilt: float = 0.0, tries: int = 30) -> Placed | None:
    """Free-standing item at a random free spot, aligned with the room up to `max_tilt` rad."""
    cells = occupancy.room_cells(room)
    if not len(cells):
        return None
    for _ in range(tries):
        x, y = cells[rng.integers(len(cells))]
        yaw = rng.integers(4) * np.pi / 2 + rng.uniform(-max_tilt, max_tilt)
        placed = occupancy.try_place(item, (x, y), float(yaw), room)
        if placed:
            return placed
    return None


def chair_seats(table: Placed, chair: Furniture, ends: bool) -> list[Placed]:
    """Identical chairs facing the table along its long sides (and its ends), pulled out."""
    w, d, _ = table.item.size
    cd = chair.size[1] + 0.2  # pulled out a little: clear of the table's cells on the grid
    per_side = max(1, int(w // 0.65))
    seats = []
    for k in range(per_side):
        x = -w / 2 + (k + 0.5) * w / per_side
        seats += [((x, d / 2 + cd / 2), np.pi), ((x, -d / 2 - cd / 2), 0.0)]
    if ends:
        seats += [((w / 2 + cd / 2, 0.0), np.pi / 2), ((-w / 2 - cd / 2, 0.0), -np.pi / 2)]
    return [Placed(chair, tuple(table.to_world([x, y, 0.0])), table.yaw + turn)
            for (x, y), turn in seats]


def place_chairs_around(occupancy: Occupancy, table: Placed, chair: Furniture,
                        room: int, ends: bool) -> list[Placed]:
    """The chairs of `chair_seats` that fit beside an already placed table."""
    return [placed for seat in chair_seats(table, chair, ends)
            if (placed := occupancy.try_place(chair, seat.position[:2], seat.yaw, room))]


def place_table_with_chairs(occupancy: Occupancy, room: int, table: Furniture,
                            chair: Furniture, ends: bool, rng: np.random.Generator,
                            tries: int = 25) -> list[Placed]:
    """A free-standing table where most of its chairs fit too (dining sets)."""
    cells = occupancy.room_cells(room)
    best: list[Placed] = []
    for _ in range(tries if len(cells) else 0):
        x, y = cells[rng.integers(len(cells))]
        yaw = float(rng.integers(4) * np.pi / 2 + rng.uniform(-0.15, 0.15))
        candidate = Placed(table, (x, y, 0.0), yaw)
        if not occupancy.is_free(candidate.footprint(), room):
            continue
        seats = chair_seats(candidate, chair, ends)
        fitting = [seat for seat in seats if occupancy.is_free(seat.footprint(), room)]
        if len(fitting) + 1 > len(best):
            best = [candidate] + fitting
        if len(fitting) == len(seats):
            break
    for placed in best:
        occupancy.occupy(placed)
    return best


def place_on_support(parent: Placed, support: Support, item: Furniture,
                     others: list[Rect2], rng: np.random.Generator, ceiling: float,
                     tries: int = 15) -> Placed | None:
    """`item` on a support of `parent`, clear of the rectangles in `others` (support-local)."""
    w, d, h = item.size
    x0, y0, x1, y1 = support.rect
    clearance = min(support.clearance, ceiling - parent.position[2] - support.z - 0.05)
    if h > clearance - 0.02 or w > x1 - x0 or d > y1 - y0:
        return None
    for _ in range(tries):
        u = rng.uniform(x0 + w / 2, x1 - w / 2)
        v = rng.uniform(y0 + d / 2, y1 - d / 2)
        rect = (u - w / 2, v - d / 2, u + w / 2, v + d / 2)
        if all(rect[2] <= o[0] or rect[0] >= o[2] or rect[3] <= o[1] or rect[1] >= o[3]
               for o in others):
            others.append(rect)
            position = parent.to_world([u, v, support.z])
            return Placed(item, tuple(position), parent.yaw)
    return None
