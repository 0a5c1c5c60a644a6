"""Floor plans (single room, L-shape, several rooms, corridor with rooms) and their shell.

A plan is a set of axis-aligned rectangles, each owned by a room. Rasterised on a 5 cm
grid, the boundaries between different owners (or between a room and the outside) become
wall segments: interior ones get door openings, exterior ones windows, closed doors or
nothing (the large bare walls real scans have). Floors, ceilings and walls are boxes.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .palette import CEILINGS, DOORS, FLOORS, WALLS, draw, pick_color
from .primitives import PLAIN, MeshBuilder

CELL = 0.05            # grid resolution of plans, placement and path planning (m)
WALL_THICKNESS = 0.1    # half of it is one grid cell: faces lie on grid lines
DOOR_HEIGHT = 2.05
LAYOUT_KINDS = ("room", "l_shape", "multi_room", "corridor")
OUTSIDE = -1


@dataclass(frozen=True)
class Rect:
    x0: float
    y0: float
    x1: float
    y1: float


@dataclass(frozen=True)
class Opening:
    """A hole or a closed door in a wall, along the wall from `start` to `end`, z0..z1."""

    kind: str  # "door" (open), "window", "closed_door"
    start: float
    end: float
    z0: float
    z1: float


@dataclass
class WallSegment:
    """Wall centred on the line `axis = coord` ('x': plane x = coord), from start to end.

    `room_low` owns the side of smaller coordinate, `room_high` the other (OUTSIDE = -1).
    """

    axis: str
    coord: float
    start: float
    end: float
    room_low: int
    room_high: int
    openings: list[Opening] = field(default_factory=list)

    @property
    def length(self) -> float:
        return self.end - self.start

    @property
    def exterior(self) -> bool:
        return OUTSIDE in (self.room_low, self.room_high)


@dataclass
class FloorPlan:
    kind: str
    height: float
    rects: list[tuple[Rect, int]]
    walls: list[WallSegment] = field(default_factory=list)


def _snap(value: float) -> float:
    return round(value / (2 * CELL)) * 2 * CELL


def _uniform(rng: np.random.Generator, low: float, high: float) -> float:
    return _snap(rng.uniform(low, high))


def plan_rectangles(kind: str, rng: np.random.Generator) -> list[tuple[Rect, int]]:
    """Rectangles with their room ids for a layout kind (sizes in metres, on a 10 cm grid)."""
    if kind == "room":
        return [(Rect(0, 0, _uniform(rng, 3.2, 6.5), _uniform(rng, 3.0, 5.5)), 0)]
    if kind == "l_shape":
        width, depth = _uniform(rng, 4.5, 7.0), _uniform(rng, 2.6, 4.0)
        wing_width, wing_depth = _uniform(rng, 2.4, width - 1.6), _uniform(rng, 2.0, 3.5)
        x0 = 0.0 if rng.random() < 0.5 else width - wing_width
        return [(Rect(0, 0, width, depth), 0), (Rect(x0, depth, x0 + wing_width,
                                                     depth + wing_depth), 0)]
    if kind == "multi_room":
        depth = _uniform(rng, 3.4, 5.5)
        widths = [_uniform(rng, 2.8, 4.5) for _ in range(int(rng.integers(2, 4)))]
        edges = np.concatenate([[0.0], np.cumsum(widths)])
        rects = [(Rect(edges[k], 0, edges[k + 1], depth), k) for k in range(len(widths))]
        if rng.random() < 0.5:  # a further room behind the first one
            rects.append((Rect(0, depth, edges[1], depth + _uniform(rng, 2.6, 3.6)),
                          len(widths)))
        return rects
    if kind == "corridor":
        length, width = _uniform(rng, 6.0, 10.0), _uniform(rng, 1.4, 2.2)
        rects = [(Rect(0, 0, length, width), 0)]
        x = _uniform(rng, 0.0, 1.0)
        while x < length - 2.6 and len(rects) < 3:
            room_width = min(_uniform(rng, 2.6, 4.0), _snap(length - x))
            rects.append((Rect(x, width, x + room_width, width + _uniform(rng, 2.6, 3.8)),
                          len(rects)))
            x += room_width + _uniform(rng, 0.0, 1.5)
        return rects
    raise ValueError(f"unknown layout kind {kind!r}; choose one of {LAYOUT_KINDS}")


@dataclass(frozen=True)
class PlanGrid:
    """Room id per 5 cm cell (OUTSIDE where no room); cell (i, j) has centre origin+(i+.5, j+.5)*CELL."""

    labels: np.ndarray
    origin: np.ndarray

    def centers(self) -> tuple[np.ndarray, np.ndarray]:
        nx, ny = self.labels.shape
        return (self.origin[0] + (np.arange(nx) + 0.5) * CELL,
                self.origin[1] + (np.arange(ny) + 0.5) * CELL)

    def to_cell(self, xy: np.ndarray) -> np.ndarray:
        return np.floor((np.asarray(xy) - self.origin) / CELL).astype(int)


def rasterise(rects: list[tuple[Rect, int]], margin_cells: int = 4) -> PlanGrid:
    x0 = min(r.x0 for r, _ in rects) - margin_cells * CELL
    y0 = min(r.y0 for r, _ in rects) - margin_cells * CELL
    x1 = max(r.x1 for r, _ in rects) + margin_cells * CELL
    y1 = max(r.y1 for r, _ in rects) + margin_cells * CELL
    labels = np.full((int(round((x1 - x0) / CELL)), int(round((y1 - y0) / CELL))), OUTSIDE)
    grid = PlanGrid(labels, np.array([x0, y0]))
    cx, cy = grid.centers()
    for rect, room in rects:
        inside_x = (cx > rect.x0) & (cx < rect.x1)
        inside_y = (cy > rect.y0) & (cy < rect.y1)
        labels[np.ix_(inside_x, inside_y)] = room
    return grid


def _runs(low: np.ndarray, high: np.ndarray) -> list[tuple[int, int, int, int]]:
    """Maximal runs [a, b) along a grid line where (low, high) is a constant, differing pair."""
    runs, start = [], None
    for k in range(len(low) + 1):
        key = (low[k], high[k]) if k < len(low) and low[k] != high[k] else None
        if start is not None and key != (low[start], high[start]):
            runs.append((start, k, int(low[start]), int(high[start])))
            start = None
        if start is None and key is not None:
            start = k
    return runs


def wall_segments(grid: PlanGrid) -> list[WallSegment]:
    """Every boundary between two owners, as maximal straight wall segments."""
    labels, (ox, oy) = grid.labels, grid.origin
    walls = []
    for i in range(labels.shape[0] - 1):  # planes x = const between columns i and i+1
        for a, b, low, high in _runs(labels[i], labels[i + 1]):
            walls.append(WallSegment("x", ox + (i + 1) * CELL, oy + a * CELL, oy + b * CELL,
                                     low, high))
    for j in range(labels.shape[1] - 1):  # planes y = const between rows j and j+1
        for a, b, low, high in _runs(labels[:, j], labels[:, j + 1]):
            walls.append(WallSegment("y", oy + (j + 1) * CELL, ox + a * CELL, ox + b * CELL,
                                     low, high))
    return walls


def _place_opening(wall: WallSegment, width: float, rng: np.random.Generator,
                   margin: float = 0.25) -> tuple[float, float] | None:
    """An interval of `width` on the wall that keeps `margin` to its ends and other openings."""
    for _ in range(20):
        start = wall.start + margin + rng.uniform(0, max(wall.length - width - 2 * margin, 0))
        end = start + width
        if end > wall.end - margin + 1e-9:
            return None
        if all(end + margin <= o.start or start >= o.end + margin for o in wall.openings):
            return start, end
    return None


def add_openings(plan: FloorPlan, rng: np.random.Generator) -> None:
    """Doors in interior walls (one per pair of rooms at least), windows and closed doors outside."""
    longest_per_pair: dict[tuple[int, int], WallSegment] = {}
    for wall in plan.walls:
        if not wall.exterior and wall.length >= 1.4:
            pair = (wall.room_low, wall.room_high)
            if pair not in longest_per_pair or wall.length > longest_per_pair[pair].length:
                longest_per_pair[pair] = wall
    for wall in longest_per_pair.values():
        span = _place_opening(wall, rng.uniform(0.9, 1.1), rng)
        if span:
            wall.openings.append(Opening("door", *span, 0.0, DOOR_HEIGHT))
    for wall in plan.walls:
        if not wall.exterior or wall.length < 1.6:
            continue
        style = rng.random()
        if style < 0.45:  # windows: one, or two on long walls
            for _ in range(1 + int(wall.length > 4.0 and rng.random() < 0.5)):
                span = _place_opening(wall, rng.uniform(0.8, min(2.0, wall.length - 0.8)), rng)
                if span:
                    sill = rng.uniform(0.75, 1.0)
                    top = min(rng.uniform(1.9, 2.2), plan.height - 0.2)
                    wall.openings.append(Opening("window", *span, sill, top))
        elif style < 0.65:
            span = _place_opening(wall, rng.uniform(0.85, 1.0), rng)
            if span:
                wall.openings.append(Opening("closed_door", *span, 0.0, DOOR_HEIGHT))
        # otherwise: a bare wall


def make_plan(kind: str, rng: np.random.Generator) -> tuple[FloorPlan, PlanGrid]:
    rects = plan_rectangles(kind, rng)
    plan = FloorPlan(kind, _snap(rng.uniform(2.4, 3.0)), rects)
    grid = rasterise(rects)
    plan.walls = wall_segments(grid)
    add_openings(plan, rng)
    return plan, grid


def _wall_box(builder: MeshBuilder, wall: WallSegment, a: float, b: float, z0: float,
              z1: float, colors: dict[int, tuple]) -> None:
    """One solid piece of a wall with each room's paint on the face it sees."""
    along, across = ("y", "x") if wall.axis == "x" else ("x", "y")
    low_color, low_material = colors[wall.room_low]
    high_color, high_material = colors[wall.room_high]
    side_color = high_color if wall.room_high != OUTSIDE else low_color
    face_colors = {f"-{across}": low_color, f"+{across}": high_color, f"-{along}": side_color,
                   f"+{along}": side_color, "-z": side_color, "+z": side_color}
    mid, length = (a + b) / 2, b - a
    center = [wall.coord, mid, (z0 + z1) / 2] if wall.axis == "x" else [mid, wall.coord,
                                                                        (z0 + z1) / 2]
    size = ([WALL_THICKNESS, length, z1 - z0] if wall.axis == "x"
            else [length, WALL_THICKNESS, z1 - z0])
    material = high_material if wall.room_high != OUTSIDE else low_material
    builder.box(center, size, side_color, material, face_colors=face_colors)


def build_wall(builder: MeshBuilder, wall: WallSegment, height: float,
               colors: dict[int, tuple], door_rgb: np.ndarray) -> None:
    """Solid pieces around the wall's openings; closed doors become a panel on each side."""
    half = WALL_THICKNESS / 2
    # Walls reach into the walls they meet, but stop 2 mm short of their far face: an end
    # face coplanar with another wall's face would z-fight (speckle) in the images.
    reach = half - 0.002
    holes = sorted((o for o in wall.openings if o.kind != "closed_door"), key=lambda o: o.start)
    cursor = wall.start - reach
    for hole in holes:
        _wall_box(builder, wall, cursor, hole.start, 0.0, height, colors)
        if hole.z0 > 0:
            _wall_box(builder, wall, hole.start, hole.end, 0.0, hole.z0, colors)
        _wall_box(builder, wall, hole.start, hole.end, hole.z1, height, colors)
        cursor = hole.end
    _wall_box(builder, wall, cursor, wall.end + reach, 0.0, height, colors)
    for door in (o for o in wall.openings if o.kind == "closed_door"):
        inside_sign = 1 if wall.room_high != OUTSIDE else -1
        mid, offset = (door.start + door.end) / 2, wall.coord + inside_sign * (half + 0.016)
        center = [offset, mid, door.z1 / 2] if wall.axis == "x" else [mid, offset, door.z1 / 2]
        size = ([0.03, door.end - door.start, door.z1] if wall.axis == "x"
                else [door.end - door.start, 0.03, door.z1])
        builder.box(center, size, door_rgb, PLAIN)


def build_shell(builder: MeshBuilder, plan: FloorPlan, rng: np.random.Generator) -> dict:
    """Floors, ceilings and walls of the plan; returns each room's (wall, floor) styles."""
    rooms = sorted({room for _, room in plan.rects})
    wall_colors = {room: draw(rng, WALLS) for room in rooms}
    wall_colors[OUTSIDE] = ((0.6, 0.6, 0.6), PLAIN)
    floors = {room: draw(rng, FLOORS) for room in rooms}
    ceiling, door_rgb = pick_color(rng, CEILINGS), pick_color(rng, DOORS)
    for rect, room in plan.rects:
        center = [(rect.x0 + rect.x1) / 2, (rect.y0 + rect.y1) / 2]
        size = [rect.x1 - rect.x0, rect.y1 - rect.y0]
        color, material = floors[room]
        builder.box(center + [-0.025], size + [0.05], color, material)
        builder.box(center + [plan.height + 0.025], size + [0.05], ceiling, PLAIN)
    for wall in plan.walls:
        build_wall(builder, wall, plan.height, wall_colors, door_rgb)
    return {"walls": wall_colors, "floors": floors}
