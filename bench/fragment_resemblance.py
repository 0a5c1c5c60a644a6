"""How much training fragments look like real 3DMatch fragments: one table.

    python bench/fragment_resemblance.py --real ../shared/data/real_validation \
        --set synthetic-icl=/work/runs/synth_cmp_icl --set synthetic-kinect=/work/runs/synth_cmp_kinect \
        --set tum=/work/runs/real_train/tum-fr1-rpy [--markdown]

Per set of fragments (all at 2.5 cm voxels; --voxel 0.05 voxelises them first and doubles
the radii), medians over fragments of:
- density: neighbours within 5 cm per point (a 2.5 cm grid on a plane gives about 12);
- thickness (mm): on planar neighbourhoods (10 cm radius, the two largest spreads > 10x the
  smallest), the standard deviation of the points along the local normal: sensor noise and
  misalignment of fused frames that the TSDF did not average away;
- normal noise (degrees): on the same neighbourhoods, the angle between the normal from a
  5 cm radius and the normal from the 10 cm radius;
- planar share: the fraction of points whose neighbourhood is planar (box rooms: high).
`--real` takes the unique fragments of a real_validation folder; each `--set NAME=FOLDER`
takes every cloud_bin_*.ply under FOLDER.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

DENSITY_RADIUS, PLANE_RADIUS, SMALL_RADIUS = 0.05, 0.10, 0.05
PLANARITY = 10.0          # the middle eigenvalue over the smallest
MAX_FRAGMENTS = 12
FRAGMENT_VOXEL = 0.025
CENTRES_PER_FRAGMENT = 2000


def _normal_and_spread(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    values, vectors = np.linalg.eigh(np.cov((points - points.mean(0)).T))
    return vectors[:, 0], values


def fragment_statistics(points: np.ndarray, seed: int = 0, scale: float = 1.0) -> dict[str, float]:
    """density, thickness_mm, normal_noise_deg, planar_share of one fragment (metres), with
    the radii times `scale` (2 for clouds voxelised at 5 cm)."""
    tree = cKDTree(points)
    rng = np.random.default_rng(seed)
    centres = rng.choice(len(points), min(CENTRES_PER_FRAGMENT, len(points)), replace=False)
    density = np.mean([len(n) - 1 for n in tree.query_ball_point(points[centres], DENSITY_RADIUS * scale)])
    thickness, angles, planar = [], [], 0
    for near, small in zip(tree.query_ball_point(points[centres], PLANE_RADIUS * scale),
                           tree.query_ball_point(points[centres], SMALL_RADIUS * scale)):
        if len(near) < 10 or len(small) < 5:
            continue
        normal, spread = _normal_and_spread(points[near])
        if spread[1] < PLANARITY * max(spread[0], 1e-12):
            continue
        planar += 1
        thickness.append(np.sqrt(spread[0]))
        small_normal, _ = _normal_and_spread(points[small])
        angles.append(np.degrees(np.arccos(min(abs(float(normal @ small_normal)), 1.0))))
    return {"density": float(density), "thickness_mm": 1000 * float(np.median(thickness)) if thickness else float("nan"),
            "normal_noise_deg": float(np.median(angles)) if angles else float("nan"),
            "planar_share": planar / len(centres)}


def real_fragments(folder: Path) -> list[np.ndarray]:
    """The distinct clouds of a real_validation folder (by point count and first point)."""
    seen, clouds = set(), []
    for pair in sorted(folder.iterdir()):
        for name in ("source.npy", "target.npy"):
            if (pair / name).is_file():
                points = np.load(pair / name)
                key = (len(points), tuple(points[0].round(6)))
                if key not in seen:
                    seen.add(key)
                    clouds.append(points)
    return clouds


def folder_fragments(folder: Path) -> list[np.ndarray]:
    paths = sorted(folder.rglob("cloud_bin_*.ply"))
    step = max(1, len(paths) // MAX_FRAGMENTS)
    return [np.asarray(o3d.io.read_point_cloud(str(p)).points) for p in paths[::step][:MAX_FRAGMENTS]]


def set_statistics(clouds: list[np.ndarray], voxel: float | None = None) -> dict[str, float]:
    """Medians over fragments of `fragment_statistics` (after voxelising at `voxel`, the
    radii scaled with it), and the fragment count."""
    if voxel is not None:
        from o3d_geotr.inputs import voxel_downsample
        clouds = [voxel_downsample(c, voxel) for c in clouds]
    scale = 1.0 if voxel is None else voxel / FRAGMENT_VOXEL
    rows = [fragment_statistics(c, k, scale) for k, c in enumerate(clouds) if len(c) >= 100]
    keys = ("density", "thickness_mm", "normal_noise_deg", "planar_share")
    return {"fragments": len(rows), **{k: float(np.nanmedian([r[k] for r in rows])) for k in keys}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--real", type=Path, default=None, help="real_validation folder")
    parser.add_argument("--set", dest="sets", action="append", default=[], metavar="NAME=FOLDER")
    parser.add_argument("--voxel", type=float, default=None,
                        help="voxelise first (e.g. 0.05: what the bundled 5 cm model sees); radii scale with it")
    parser.add_argument("--markdown", action="store_true")
    args = parser.parse_args()
    sets = {}
    if args.real is not None:
        sets["real 3DMatch (validation)"] = real_fragments(args.real)
    for spec in args.sets:
        name, _, folder = spec.partition("=")
        if not folder or not Path(folder).is_dir():
            parser.error(f"--set takes NAME=FOLDER with an existing folder, got {spec!r}")
        sets[name] = folder_fragments(Path(folder))
    if not sets:
        parser.error("give --real and/or --set NAME=FOLDER")
    header = ["set", "fragments", "density", "thickness_mm", "normal_noise_deg", "planar_share"]
    rows = [[name] + [f"{v:.0f}" if k == "fragments" else f"{v:.2f}" for k, v in set_statistics(c, args.voxel).items()]
            for name, c in sets.items()]
    if args.markdown:
        print("| " + " | ".join(header) + " |\n|" + "---|" * len(header))
        print("\n".join("| " + " | ".join(r) + " |" for r in rows))
    else:
        print("".join(f"{h:>28}" if i == 0 else f"{h:>18}" for i, h in enumerate(header)))
        for r in rows:
            print("".join(f"{c:>28}" if i == 0 else f"{c:>18}" for i, c in enumerate(r)))


if __name__ == "__main__":
    main()
