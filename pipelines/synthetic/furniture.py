"""Furniture and small objects composed of boxes, frusta and real meshes, in a local frame.

Local frame: x to the right, y to the front (an item against a wall has its back, -y, at
the wall), z up from the floor; the footprint is the rectangle |x| <= w/2, |y| <= d/2 and no
part leaves the box [-w/2, w/2] x [-d/2, d/2] x [0, h], so footprints alone keep items apart.
`supports` are the tops and shelf boards other objects can stand on.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .meshes import MeshAsset
from .palette import FABRICS, FURNITURE, OBJECTS, WOODS, draw, hsv, pick_color
from .primitives import FABRIC, PLAIN, MeshBuilder, yaw_matrix


@dataclass(frozen=True)
class Part:
    """'box': centre + size (x, y, z); 'frustum': base centre + (r_bottom, r_top, height);
    'mesh': base centre + size (x, y, z) that the unit box of `asset` is scaled to."""

    shape: str
    center: tuple[float, float, float]
    size: tuple[float, float, float]
    color: np.ndarray
    material: int = PLAIN
    asset: MeshAsset | None = None


@dataclass(frozen=True)
class Support:
    """A horizontal surface at height z over the local rectangle, with free height above."""

    z: float
    rect: tuple[float, float, float, float]
    clearance: float


@dataclass(frozen=True)
class Furniture:
    kind: str
    size: tuple[float, float, float]
    parts: tuple[Part, ...]
    supports: tuple[Support, ...] = ()


@dataclass(frozen=True)
class Placed:
    """A furniture item at floor (or support) position `position` with heading `yaw`."""

    item: Furniture
    position: tuple[float, float, float]
    yaw: float

    def to_world(self, local: np.ndarray) -> np.ndarray:
        return np.asarray(local, float) @ yaw_matrix(self.yaw).T + self.position

    def footprint(self) -> tuple[float, float, float, float]:
        """World axis-aligned bounds (x0, y0, x1, y1) of the rotated footprint."""
        w, d, _ = self.item.size
        corners = self.to_world([[sx * w / 2, sy * d / 2, 0] for sx in (-1, 1) for sy in (-1, 1)])
        return (*corners[:, :2].min(0), *corners[:, :2].max(0))

    def center(self) -> np.ndarray:
        """World centre of the item's bounding box (a point worth looking at)."""
        return self.to_world([0.0, 0.0, self.item.size[2] / 2])

    def add_to(self, builder: MeshBuilder) -> None:
        for part in self.item.parts:
            if part.shape == "box":
                builder.box(self.to_world(part.center), part.size, part.color, part.material,
                            yaw=self.yaw)
            elif part.shape == "mesh":
                asset = part.asset
                colors = part.color if asset.colors is None else asset.colors
                builder.mesh(self.to_world(asset.vertices * part.size + part.center),
                             asset.triangles, colors, part.material)
            else:
                builder.frustum(self.to_world(part.center), *part.size, part.color,
                                part.material)


def _legs(w: float, d: float, h: float, thickness: float, inset: float, color,
          material: int, round_legs: bool) -> list[Part]:
    """Four legs up to height h, reaching 5 mm into what they carry (no coplanar faces)."""
    x, y = w / 2 - inset - thickness / 2, d / 2 - inset - thickness / 2
    h += 0.005
    if round_legs:
        return [Part("frustum", (sx * x, sy * y, 0), (thickness / 2, thickness / 2, h), color,
                     material) for sx in (-1, 1) for sy in (-1, 1)]
    return [Part("box", (sx * x, sy * y, h / 2), (thickness, thickness, h), color, material)
            for sx in (-1, 1) for sy in (-1, 1)]


def table(rng: np.random.Generator, low: bool = False) -> Furniture:
    """Dining/work table or (low) coffee table: a top on four legs."""
    w, d = (rng.uniform(0.8, 1.3), rng.uniform(0.45, 0.7)) if low else \
        (rng.uniform(0.9, 1.8), rng.uniform(0.6, 1.0))
    h = rng.uniform(0.38, 0.48) if low else rng.uniform(0.7, 0.78)
    color, material = draw(rng, FURNITURE)
    top = 0.03 + 0.02 * rng.random()
    parts = [Part("box", (0, 0, h - top / 2), (w, d, top), color, material)]
    parts += _legs(w, d, h - top, rng.uniform(0.04, 0.07), rng.uniform(0.02, 0.08),
                   color if rng.random() < 0.6 else hsv(rng, (0, 1), (0, 0.1), (0.1, 0.3)),
                   material, rng.random() < 0.4)
    inset = 0.04
    return Furniture("coffee_table" if low else "table", (w, d, h), tuple(parts),
                     (Support(h, (-w / 2 + inset, -d / 2 + inset, w / 2 - inset, d / 2 - inset),
                              0.6),))


def chair(rng: np.random.Generator) -> Furniture:
    """Seat, four legs and a backrest at the back (-y)."""
    w, d = rng.uniform(0.42, 0.52), rng.uniform(0.42, 0.52)
    seat, h = rng.uniform(0.43, 0.48), rng.uniform(0.8, 1.0)
    color, material = draw(rng, FURNITURE)
    cushion = pick_color(rng, FABRICS) if rng.random() < 0.5 else color
    t = 0.04
    parts = [Part("box", (0, 0, seat - t / 2), (w, d, t), cushion,
                  FABRIC if cushion is not color else material)]
    parts += _legs(w, d, seat - t, 0.035, 0.01, color, material, rng.random() < 0.3)
    parts.append(Part("box", (0, -d / 2 + 0.02, (seat + h) / 2), (w, 0.04, h - seat), color,
                      material))
    return Furniture("chair", (w, d, h), tuple(parts))


def shelf(rng: np.random.Generator, height: float | None = None) -> Furniture:
    """Bookcase: sides, top, bottom, back panel and boards; every board is a support."""
    w, d = rng.uniform(0.6, 1.2), rng.uniform(0.28, 0.4)
    h = height if height is not None else rng.uniform(1.0, 2.0)
    color, material = draw(rng, FURNITURE)
    t = 0.02
    boards = int(np.clip(round(h / rng.uniform(0.3, 0.4)), 2, 6))
    levels = np.linspace(0.05, h - t, boards + 1)
    parts = [Part("box", (sx * (w / 2 - t / 2), 0, h / 2), (t, d, h), color, material)
             for sx in (-1, 1)]
    parts.append(Part("box", (0, -d / 2 + t / 4, h / 2), (w - 2 * t, t / 2, h), color, material))
    parts.append(Part("box", (0, 0, 0.025), (w - 2 * t, d, 0.05), color, material))
    supports = []
    for z in levels[1:]:
        parts.append(Part("box", (0, 0, z + t / 2), (w - 2 * t, d - t / 2, t), color, material))
    for below, above in zip(levels[:-1], levels[1:]):
        surface = below if below == levels[0] else below + t
        supports.append(Support(surface, (-w / 2 + t, -d / 2 + t, w / 2 - t, d / 2),
                                above - surface))
    supports.append(Support(h, (-w / 2, -d / 2, w / 2, d / 2), 0.4))
    return Furniture("shelf", (w, d, h), tuple(parts), tuple(supports))


def cabinet(rng: np.random.Generator, height: float | None = None) -> Furniture:
    """Body with front doors/drawers (slightly raised panels) and handles; a top support."""
    w, d = rng.uniform(0.4, 1.2), rng.uniform(0.4, 0.6)
    h = height if height is not None else (rng.uniform(1.6, 2.1) if rng.random() < 0.25
                                           else rng.uniform(0.45, 1.0))
    color, material = draw(rng, FURNITURE)
    front = color * rng.uniform(0.8, 1.1)
    front = np.clip(front, 0, 1)
    handle = hsv(rng, (0, 1), (0, 0.1), (0.15, 0.9))
    body_d = d - 0.02
    parts = [Part("box", (0, -0.01, h / 2), (w, body_d, h), color, material)]
    doors = max(1, int(round(w / 0.5)))
    rows = 1 if h > 1.2 or rng.random() < 0.5 else int(rng.integers(2, 4))
    door_w, door_h = w / doors, (h - 0.08) / rows
    for i in range(doors):
        for k in range(rows):
            cx, cz = -w / 2 + (i + 0.5) * door_w, 0.06 + (k + 0.5) * door_h
            parts.append(Part("box", (cx, d / 2 - 0.0125, cz), (door_w - 0.01, 0.015, door_h - 0.01),
                              front, material))
            hx = cx + (0.3 * door_w if rows == 1 else 0)
            parts.append(Part("box", (hx, d / 2 - 0.0025, cz + (0.25 * door_h if rows == 1 else 0)),
                              (0.02 if rows == 1 else 0.12, 0.005, 0.12 if rows == 1 else 0.02),
                              handle))
    return Furniture("cabinet", (w, d, h), tuple(parts),
                     (Support(h, (-w / 2, -d / 2, w / 2, d / 2 - 0.02), 0.6),))


def bed(rng: np.random.Generator) -> Furniture:
    """Frame, mattress, headboard at the back (-y), pillows."""
    w, d = (rng.uniform(0.9, 1.1) if rng.random() < 0.4 else rng.uniform(1.4, 1.8)), \
        rng.uniform(1.95, 2.1)
    frame_h, mattress = rng.uniform(0.2, 0.35), rng.uniform(0.15, 0.25)
    head_h = rng.uniform(0.8, 1.1)
    wood, material = pick_color(rng, WOODS), draw(rng, FURNITURE)[1]
    sheet = pick_color(rng, FABRICS)
    parts = [Part("box", (0, 0.02, frame_h / 2), (w, d - 0.04, frame_h), wood, material),
             Part("box", (0, 0.04, frame_h + mattress / 2), (w - 0.04, d - 0.1, mattress), sheet,
                  FABRIC),
             Part("box", (0, -d / 2 + 0.03, head_h / 2), (w, 0.06, head_h), wood, material)]
    pillow = np.clip(sheet * 1.2 + 0.15, 0, 1)
    pillows = 1 if w < 1.2 else 2
    for k in range(pillows):
        pw = (w - 0.2) / pillows
        parts.append(Part("box", (-w / 2 + 0.1 + (k + 0.5) * pw, -d / 2 + 0.3,
                                  frame_h + mattress + 0.06), (pw - 0.05, 0.35, 0.12), pillow,
                          FABRIC))
    return Furniture("bed", (w, d, head_h), tuple(parts))


def sofa(rng: np.random.Generator) -> Furniture:
    """Base, seat cushions, back at -y and two armrests."""
    w, d = rng.uniform(1.4, 2.4), rng.uniform(0.8, 0.95)
    base_h, seat_h, h, arm = rng.uniform(0.2, 0.3), rng.uniform(0.4, 0.47), \
        rng.uniform(0.75, 0.95), rng.uniform(0.12, 0.22)
    color = pick_color(rng, FABRICS)
    cushion = np.clip(color * rng.uniform(0.85, 1.15), 0, 1)
    back_d = rng.uniform(0.18, 0.25)
    parts = [Part("box", (0, 0, base_h / 2), (w, d, base_h), color, FABRIC),
             Part("box", (0, -d / 2 + back_d / 2, h / 2), (w, back_d, h), color, FABRIC)]
    arm_h = rng.uniform(0.55, 0.65)
    parts += [Part("box", (sx * (w / 2 - arm / 2), back_d / 2, arm_h / 2),
                   (arm, d - back_d, arm_h), color, FABRIC) for sx in (-1, 1)]
    seats = int(np.clip(round((w - 2 * arm) / 0.6), 1, 3))
    seat_w = (w - 2 * arm) / seats
    for k in range(seats):
        parts.append(Part("box", (-w / 2 + arm + (k + 0.5) * seat_w, back_d / 2,
                                  (base_h + seat_h) / 2),
                          (seat_w - 0.01, d - back_d - 0.01, seat_h - base_h), cushion, FABRIC))
    return Furniture("sofa", (w, d, h), tuple(parts))


def lamp(rng: np.random.Generator, standing: bool) -> Furniture:
    """Floor lamp (standing) or table lamp: a base, a pole and a conical shade."""
    if standing:
        h, shade_r, base_r, pole_r, shade_h = rng.uniform(1.4, 1.8), rng.uniform(0.15, 0.25), \
            0.14, 0.015, 0.3
    else:
        h, shade_r, base_r, pole_r, shade_h = rng.uniform(0.3, 0.5), rng.uniform(0.08, 0.14), \
            0.07, 0.01, 0.17
    metal = hsv(rng, (0, 1), (0, 0.3), (0.1, 0.9))
    shade = hsv(rng, (0, 1), (0.0, 0.45), (0.6, 0.98))
    parts = (Part("frustum", (0, 0, 0), (base_r, base_r * 0.85, 0.03), metal),
             Part("frustum", (0, 0, 0.03), (pole_r, pole_r, h - shade_h), metal),
             Part("frustum", (0, 0, h - shade_h), (shade_r, shade_r * 0.62, shade_h), shade,
                  FABRIC))
    size = 2 * max(shade_r, base_r)
    return Furniture("floor_lamp" if standing else "table_lamp", (size, size, h), parts)


def crate(rng: np.random.Generator, scale: tuple[float, float] = (0.25, 0.6)) -> Furniture:
    """A box (cardboard, storage box); stackable through its top support."""
    w, d, h = rng.uniform(*scale, 3)
    color = pick_color(rng, OBJECTS)
    return Furniture("box", (w, d, h), (Part("box", (0, 0, h / 2), (w, d, h), color),),
                     (Support(h, (-w / 2, -d / 2, w / 2, d / 2), 0.6),))


def container(rng: np.random.Generator, small: bool) -> Furniture:
    """Upright cylinder: cup, can, vase (small) or bin, barrel, plant pot with plant (floor)."""
    if small:
        r, h = rng.uniform(0.03, 0.1), rng.uniform(0.08, 0.35)
        return Furniture("cylinder", (2 * r, 2 * r, h),
                         (Part("frustum", (0, 0, 0), (r, r * rng.uniform(0.7, 1.1), h),
                               pick_color(rng, OBJECTS)),))
    r, h = rng.uniform(0.12, 0.3), rng.uniform(0.3, 0.9)
    pot = Part("frustum", (0, 0, 0), (r * 0.8, r, h * 0.45), pick_color(rng, OBJECTS))
    if rng.random() < 0.5:
        plant = Part("frustum", (0, 0, h * 0.45), (r, 0.02, h * rng.uniform(0.8, 1.6)),
                     hsv(rng, (0.22, 0.4), (0.4, 0.8), (0.2, 0.55)), FABRIC)
        height = h * 0.45 + plant.size[2]
        return Furniture("plant", (2 * r, 2 * r, height), (pot, plant))
    return Furniture("cylinder", (2 * r, 2 * r, h),
                     (Part("frustum", (0, 0, 0), (r, r * rng.uniform(0.8, 1.05), h),
                           pick_color(rng, OBJECTS)),))


def book_row(rng: np.random.Generator, length: float, max_height: float,
             depth: float) -> Furniture:
    """Books standing side by side along x."""
    parts, x = [], -length / 2
    height = 0.0
    while x < length / 2 - 0.02:
        t = min(rng.uniform(0.015, 0.05), length / 2 - x)
        hb = rng.uniform(0.6, 1.0) * max_height
        db = depth * rng.uniform(0.7, 1.0)
        parts.append(Part("box", (x + t / 2, -depth / 2 + db / 2, hb / 2), (t, db, hb),
                          pick_color(rng, OBJECTS)))
        height, x = max(height, hb), x + t
    return Furniture("books", (length, depth, height), tuple(parts))


def mesh_object(rng: np.random.Generator, asset: MeshAsset,
                max_height: float = np.inf) -> Furniture:
    """A real mesh at a size of its category (at most `max_height` tall), in a palette
    colour of its category unless it has colours of its own."""
    size = tuple(float(v) for v in asset.draw_size(rng, max_height))
    color, material = draw(rng, asset.rule.styles)
    return Furniture(f"mesh:{asset.name}", size,
                     (Part("mesh", (0.0, 0.0, 0.0), size, color, material, asset),))
