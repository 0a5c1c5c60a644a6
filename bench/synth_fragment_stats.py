"""Sanity check of synthetic fragments against the real 3DMatch demo pair.

Prints, for each synthetic fragment and for the real pair (7-scenes-redkitchen cloud_bin_0
and cloud_bin_6, already at 2.5 cm): point count, bounding-box extent, points per cubic
metre of bounding box, mean nearest-neighbour spacing, and the pairs' overlaps.

    python bench/synth_fragment_stats.py                   # generates one default scene
    python bench/synth_fragment_stats.py OUT/synth-000-room  # an existing scene folder
"""
from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from pipelines.io_formats import read_overlap_log
from pipelines.synthetic import SynthConfig, generate_scene

DEMO = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "demo_pair"


def cloud_stats(points: np.ndarray) -> dict:
    extent = points.max(0) - points.min(0)
    spacing = cKDTree(points).query(points, k=2)[0][:, 1]
    return {"points": len(points), "extent": extent, "per_m3": len(points) / np.prod(extent),
            "spacing": spacing.mean(), "median_z": float(np.median(points[:, 2]))}


def row(name: str, stats: dict) -> str:
    extent = " x ".join(f"{v:.2f}" for v in stats["extent"])
    return (f"{name:<22} {stats['points']:>7d}   {extent:<18} {stats['per_m3']:>8.0f} "
            f"{100 * stats['spacing']:>8.2f} {stats['median_z']:>7.2f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scene", nargs="?", type=Path, help="scene folder (default: generate)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        scene = args.scene
        if scene is None:
            scene = Path(tmp) / "scene"
            generate_scene(scene, seed=args.seed, config=SynthConfig(), index=0)
        fragments = sorted((scene / "fragments").glob("cloud_bin_*.ply"),
                           key=lambda p: int(p.stem.split("_")[-1]))
        print(f"{'cloud':<22} {'points':>7}   {'extent (m)':<18} {'pts/m3':>8} "
              f"{'NN (cm)':>8} {'med z':>7}")
        synthetic = []
        for path in fragments:
            stats = cloud_stats(np.asarray(o3d.io.read_point_cloud(str(path)).points))
            synthetic.append(stats)
            print(row(f"synthetic {path.stem}", stats))
        overlaps = np.array(list(read_overlap_log(scene / "fragments" / "gt_overlap.log")
                                 .values()))
        print(f"synthetic mean: {np.mean([s['points'] for s in synthetic]):.0f} points, "
              f"extent {np.mean([s['extent'] for s in synthetic], axis=0).round(2)}, "
              f"{np.mean([s['per_m3'] for s in synthetic]):.0f} pts/m3, "
              f"NN {100 * np.mean([s['spacing'] for s in synthetic]):.2f} cm; pair overlaps "
              f"min/median/max {overlaps.min():.2f}/{np.median(overlaps):.2f}/"
              f"{overlaps.max():.2f}")
        if DEMO.is_dir():
            for name in ("ref", "src"):
                print(row(f"3DMatch demo {name}", cloud_stats(np.load(DEMO / f"{name}.npy"))))
        else:
            print(f"(real demo pair not found at {DEMO})")


if __name__ == "__main__":
    main()
