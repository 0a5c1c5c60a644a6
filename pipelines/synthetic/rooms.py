"""What goes into a room: a furnishing programme per room style, then clutter on supports.

With a mesh folder (`meshes.MeshLibrary`) some floor items and objects on supports are real
meshes; without one the random draws, and so the scenes, are those of the procedural rooms.
"""
from __future__ import annotations

import numpy as np

from . import furniture as make
from .furniture import Placed
from .meshes import MeshLibrary
from .placement import (Occupancy, WallFace, place_against_wall, place_chairs_around,
                        place_free, place_on_support, place_row_against_wall,
                        place_table_with_chairs)

ROOM_STYLES = ("living", "bedroom", "office", "dining", "storage", "empty")
_STYLE_WEIGHTS = np.array([0.24, 0.2, 0.2, 0.16, 0.14, 0.06])
MESH_SHARE = 0.35  # share of the objects on supports that are real meshes (small assets)


def choose_style(rng: np.random.Generator, corridor: bool) -> str:
    return "corridor" if corridor else ROOM_STYLES[rng.choice(len(ROOM_STYLES),
                                                              p=_STYLE_WEIGHTS)]


def _keep(items: list, placed) -> None:
    if isinstance(placed, list):
        items.extend(placed)
    elif placed is not None:
        items.append(placed)


def _living(occ: Occupancy, faces: list[WallFace], room: int, rng) -> list[Placed]:
    items: list[Placed] = []
    _keep(items, place_against_wall(occ, faces, make.sofa(rng), rng))
    _keep(items, place_free(occ, room, make.table(rng, low=True), rng, max_tilt=0.2))
    for _ in range(rng.integers(1, 3)):
        _keep(items, place_against_wall(occ, faces, make.shelf(rng), rng))
    _keep(items, place_against_wall(occ, faces, make.cabinet(rng, rng.uniform(0.45, 0.6)), rng))
    _keep(items, place_against_wall(occ, faces, make.lamp(rng, standing=True), rng))
    if rng.random() < 0.5:
        _keep(items, place_free(occ, room, make.chair(rng), rng, max_tilt=0.6))
    return items


def _bedroom(occ: Occupancy, faces: list[WallFace], room: int, rng) -> list[Placed]:
    items: list[Placed] = []
    _keep(items, place_against_wall(occ, faces, make.bed(rng), rng))
    nightstand = make.cabinet(rng, rng.uniform(0.45, 0.6))
    _keep(items, place_row_against_wall(occ, faces, nightstand, 2, rng, spacing=0.3))
    _keep(items, place_against_wall(occ, faces, make.cabinet(rng, rng.uniform(1.7, 2.1)), rng))
    desk = place_against_wall(occ, faces, make.table(rng), rng)
    _keep(items, desk)
    if desk:
        _keep(items, place_chairs_around(occ, desk, make.chair(rng), room, ends=False))
    return items


def _office(occ: Occupancy, faces: list[WallFace], room: int, rng) -> list[Placed]:
    """Identical desks with identical chairs, identical shelves: repeated objects."""
    items: list[Placed] = []
    desk, seat = make.table(rng), make.chair(rng)
    for placed in place_row_against_wall(occ, faces, desk, int(rng.integers(2, 5)), rng,
                                         spacing=rng.uniform(0.0, 0.4)):
        items.append(placed)
        front = placed.to_world([0.0, placed.item.size[1] / 2 + seat.size[1] / 2 + 0.08, 0])
        _keep(items, occ.try_place(seat, (front[0], front[1]), placed.yaw + np.pi, room))
    _keep(items, place_row_against_wall(occ, faces, make.shelf(rng), int(rng.integers(1, 4)), rng))
    _keep(items, place_against_wall(occ, faces, make.cabinet(rng), rng))
    return items


def _dining(occ: Occupancy, faces: list[WallFace], room: int, rng) -> list[Placed]:
    items: list[Placed] = []
    items += place_table_with_chairs(occ, room, make.table(rng), make.chair(rng),
                                     rng.random() < 0.5, rng)
    counter = make.cabinet(rng, rng.uniform(0.85, 0.95))
    _keep(items, place_row_against_wall(occ, faces, counter, int(rng.integers(2, 6)), rng))
    _keep(items, place_against_wall(occ, faces, make.shelf(rng), rng))
    return items


def _storage(occ: Occupancy, faces: list[WallFace], room: int, rng) -> list[Placed]:
    items: list[Placed] = []
    rack = make.shelf(rng, rng.uniform(1.6, 2.0))
    for _ in range(2):
        _keep(items, place_row_against_wall(occ, faces, rack, int(rng.integers(2, 5)), rng))
    crate = make.crate(rng, (0.35, 0.6))
    for _ in range(int(rng.integers(3, 9))):
        _keep(items, place_free(occ, room, crate, rng))
    return items


def _corridor(occ: Occupancy, faces: list[WallFace], room: int, rng) -> list[Placed]:
    items: list[Placed] = []
    if rng.random() < 0.6:
        _keep(items, place_against_wall(occ, faces, make.cabinet(rng, rng.uniform(0.8, 1.1)), rng))
    if rng.random() < 0.5:
        _keep(items, place_against_wall(occ, faces, make.container(rng, small=False), rng))
    return items


_PROGRAMMES = {"living": _living, "bedroom": _bedroom, "office": _office, "dining": _dining,
               "storage": _storage, "corridor": _corridor, "empty": lambda *args: []}


def _floor_clutter(occ: Occupancy, room: int, rng, count: int) -> list[Placed]:
    items: list[Placed] = []
    for _ in range(count):
        item = make.crate(rng) if rng.random() < 0.5 else make.container(rng, small=False)
        _keep(items, place_free(occ, room, item, rng, max_tilt=np.pi / 4))
    return items


def _mesh_furniture(occ: Occupancy, room: int, rng, meshes: MeshLibrary,
                    count: int) -> list[Placed]:
    """Real furniture meshes (sofas, tables, chairs...) free-standing at free spots."""
    items: list[Placed] = []
    for _ in range(count):
        item = make.mesh_object(rng, meshes.pick(rng, floor=True))
        _keep(items, place_free(occ, room, item, rng, max_tilt=0.3))
    return items


def _small_object(parent: Placed, clearance: float, rng,
                  meshes: MeshLibrary | None) -> make.Furniture:
    """An object for a support of `parent` under `clearance`: a real mesh at MESH_SHARE
    when there are small ones, else books, a lamp, a box or a container."""
    if meshes is not None and meshes.small and rng.random() < MESH_SHARE:
        return make.mesh_object(rng, meshes.pick(rng, floor=False), clearance - 0.03)
    kind = parent.item.kind
    if kind == "shelf" and rng.random() < 0.6:
        return make.book_row(rng, rng.uniform(0.15, 0.5), min(clearance - 0.03, 0.3),
                             rng.uniform(0.14, 0.22))
    if kind in ("table", "cabinet", "coffee_table") and clearance > 0.55 and rng.random() < 0.2:
        return make.lamp(rng, standing=False)
    if rng.random() < 0.5:
        return make.crate(rng, (0.06, 0.3))
    return make.container(rng, small=True)


def fill_supports(floor_items: list[Placed], rng, clutter: float, ceiling: float,
                  meshes: MeshLibrary | None = None) -> list[Placed]:
    """Small objects on table tops, shelf boards, cabinets and stacked boxes."""
    objects: list[Placed] = []
    queue = list(floor_items)
    while queue:
        parent = queue.pop(0)
        for support in parent.item.supports:
            x0, y0, x1, y1 = support.rect
            expected = clutter * (x1 - x0) * (y1 - y0) / 0.06
            taken: list = []
            for _ in range(int(rng.poisson(expected))):
                item = _small_object(parent, support.clearance, rng, meshes)
                placed = place_on_support(parent, support, item, taken, rng, ceiling)
                if placed:
                    objects.append(placed)
                    if parent.item.kind == "box" and item.kind == "box":
                        queue.append(placed)  # boxes stack
    return objects


def furnish_room(occ: Occupancy, faces: list[WallFace], room: int, style: str,
                 rng: np.random.Generator, ceiling: float,
                 meshes: MeshLibrary | None = None) -> list[Placed]:
    """Floor furniture of the style, real furniture meshes, floor clutter, then objects on
    every support."""
    clutter = rng.uniform(0.1, 1.0)
    items = _PROGRAMMES[style](occ, [f for f in faces if f.room == room], room, rng)
    if style not in ("empty", "corridor"):
        if meshes is not None and meshes.floor:
            items += _mesh_furniture(occ, room, rng, meshes, int(rng.poisson(1 + clutter)))
        items += _floor_clutter(occ, room, rng, int(rng.poisson(3 * clutter)))
    return items + fill_supports(items, rng, clutter, ceiling, meshes)
