"""A complete procedural indoor scene: floor plan, shell, furniture, objects, one mesh."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .furniture import Placed
from .layout import LAYOUT_KINDS, FloorPlan, PlanGrid, build_shell, make_plan
from .meshes import MeshLibrary
from .palette import hsv
from .placement import Occupancy, reserve_doors, wall_faces
from .primitives import PLAIN, MeshBuilder, TriangleSoup
from .rooms import choose_style, furnish_room


@dataclass(frozen=True)
class SyntheticScene:
    kind: str
    plan: FloorPlan
    grid: PlanGrid
    items: list[Placed]
    footprints: list[tuple[float, float, float, float]]
    styles: dict[int, str]
    mesh: TriangleSoup
    light: np.ndarray  # unit direction towards the main light (world, z up)

    def summary(self) -> dict:
        """What the scene contains, for `scene.json` (JSON-friendly)."""
        counts: dict[str, int] = {}
        for placed in self.items:
            counts[placed.item.kind] = counts.get(placed.item.kind, 0) + 1
        return {
            "layout": self.kind,
            "ceiling_height": round(float(self.plan.height), 3),
            "rooms": [{"room": room, "style": style} for room, style in self.styles.items()],
            "rectangles": [[round(float(v), 3) for v in (r.x0, r.y0, r.x1, r.y1)] + [room]
                           for r, room in self.plan.rects],
            "openings": sorted(o.kind for w in self.plan.walls for o in w.openings),
            "objects": dict(sorted(counts.items())),
            "triangles": int(len(self.mesh.triangles)),
        }


def layout_kind_for(index: int, seed: int) -> str:
    """Layout kinds cycle over the scenes of a dataset, so every kind appears."""
    return LAYOUT_KINDS[(index + seed) % len(LAYOUT_KINDS)]


def build_scene(rng: np.random.Generator, kind: str,
                meshes: MeshLibrary | None = None) -> SyntheticScene:
    """Plan, walls with openings, furniture per room, objects on supports, ceiling lights;
    with `meshes`, real meshes among the furniture and objects."""
    plan, grid = make_plan(kind, rng)
    builder = MeshBuilder()
    build_shell(builder, plan, rng)
    occupancy = Occupancy(grid)
    reserve_doors(occupancy, plan)
    faces = wall_faces(plan)
    styles, items = {}, []
    for room in sorted({room for _, room in plan.rects}):
        styles[room] = choose_style(rng, corridor=(kind == "corridor" and room == 0))
        items += furnish_room(occupancy, faces, room, styles[room], rng, plan.height, meshes)
    for placed in items:
        placed.add_to(builder)
    fixture = hsv(rng, (0, 1), (0, 0.1), (0.85, 1.0))
    for rect, _ in plan.rects:
        center = [(rect.x0 + rect.x1) / 2, (rect.y0 + rect.y1) / 2, plan.height - 0.06]
        builder.frustum(center, 0.18, 0.22, 0.06, fixture, PLAIN, segments=20)
    azimuth, elevation = rng.uniform(0, 2 * np.pi), rng.uniform(0.6, 1.3)
    light = np.array([np.cos(azimuth) * np.cos(elevation), np.sin(azimuth) * np.cos(elevation),
                      np.sin(elevation)])
    return SyntheticScene(kind, plan, grid, items, list(occupancy.footprints), styles,
                          builder.build(), light)
