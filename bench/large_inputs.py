"""Large inputs at the default settings: seconds and peak memory per call, beside FPFH + RANSAC.

    python bench/large_inputs.py [--quick] [--seed 0]

Pairs:
- indoor: the real 3DMatch pair 7-scenes-redkitchen 0-1 of ../shared/data/real_validation
  (2.5 cm voxels) brought to the full resolution 3DMatch publishes (~300 k points per
  fragment): every point becomes `copies` points spread uniformly over its 2.5 cm square in
  the tangent plane (normal from its neighbours) with 2 mm noise along the normal.
- outdoor: a synthetic street built from Open3D primitives (100 m of road between kerbs,
  building blocks of random width, depth and height with alleys between them, parked cars,
  poles and trees), scanned by a simulated 128-beam spinning LiDAR (elevations -25 to +3
  degrees, 0.1 degree azimuth steps, 50 m range, 2 cm range noise; Open3D ray casting) from
  two poses 8 m apart along the street, turned 10 degrees.

For each pair, each method runs once in a fresh process, so its peak RSS is that call's:
GeoTransformer exactly as `registration_geotransformer(source, target)` runs it (bundled
weights, every setting at its default; the model load is timed apart), and Open3D FPFH +
RANSAC (the tutorial's settings) at the model's voxel and at a voxel suited to the scene.
Printed: seconds, peak memory, rotation / translation error against the ground truth, what
the network saw, the notices, and the acceptance (GeoTransformer within 60 s, 10 x FPFH +
RANSAC at the model's voxel, 4 GB).

--quick: small versions of both pairs (the demo pair at 2 copies, a 16-beam scan), every call
in this process (peak memory is then this process's so far): a smoke test of a few seconds.
"""
from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import open3d as o3d

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
SHARED = ROOT.parent / "shared"
INDOOR_PAIR = SHARED / "data" / "real_validation" / "7-scenes-redkitchen_0-1"
DEMO_PAIR = SHARED / "data" / "demo_pair"

FRAGMENT_VOXEL = 0.025         # the real fragments' voxel
NORMAL_NOISE = 0.002           # metres, along the normal of each densified point
STREET_LENGTH = 100.0
LIDAR_ELEVATIONS = (-25.0, 3.0)   # degrees
LIDAR_HEIGHT = 1.8
LIDAR_RANGE = 50.0
RANGE_NOISE = 0.02
SCAN_OFFSET = np.array([8.0, 0.0, 0.0])   # target pose relative to the source pose, metres
SCAN_YAW_DEG = 10.0
# Acceptance for GeoTransformer's default call.
MAX_SECONDS, MAX_RATIO, MAX_GB = 60.0, 10.0, 4.0


@dataclass
class Pair:
    name: str
    source: np.ndarray
    target: np.ndarray
    gt: np.ndarray              # source -> target
    suited_voxel: float         # FPFH + RANSAC voxel suited to the scene
    how: str


# -- the indoor pair ------------------------------------------------------------------------
def densify(points: np.ndarray, copies: int, rng: np.random.Generator) -> np.ndarray:
    """Each point of a 2.5 cm-voxel fragment -> `copies` points uniform over its voxel-wide
    tangent square, with NORMAL_NOISE along the normal (full-resolution density)."""
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * FRAGMENT_VOXEL, max_nn=30))
    normals = np.asarray(cloud.normals)
    helper = np.where(np.abs(normals[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    u = np.cross(normals, helper)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    v = np.cross(normals, u)
    a, b = (rng.uniform(-0.5, 0.5, (copies, len(points), 1)) * FRAGMENT_VOXEL for _ in range(2))
    w = rng.normal(0.0, NORMAL_NOISE, (copies, len(points), 1))
    return (points + a * u + b * v + w * normals).reshape(-1, 3)


def indoor_pair(quick: bool, seed: int) -> Pair:
    """The real fragment pair at full resolution (the demo pair at 2 copies for --quick)."""
    rng = np.random.default_rng(seed)
    if quick:
        source, target = np.load(DEMO_PAIR / "src.npy"), np.load(DEMO_PAIR / "ref.npy")
        gt, copies = np.load(DEMO_PAIR / "gt.npy"), 2
    else:
        source, target = np.load(INDOOR_PAIR / "source.npy"), np.load(INDOOR_PAIR / "target.npy")
        gt, copies = np.loadtxt(INDOOR_PAIR / "gt.txt"), 16
    return Pair("indoor", densify(source, copies, rng), densify(target, copies, rng), gt, 0.05,
                f"real 3DMatch fragments, each point -> {copies} over its 2.5 cm tangent square")


# -- the outdoor pair -----------------------------------------------------------------------
def _box(size, corner) -> o3d.geometry.TriangleMesh:
    return o3d.geometry.TriangleMesh.create_box(*size).translate(corner)


def _side_of_street(side: float, rng: np.random.Generator) -> list[o3d.geometry.TriangleMesh]:
    """Kerb, building blocks with alleys, parked cars, poles and trees on one side (y sign)."""
    half = STREET_LENGTH / 2
    parts = [_box((STREET_LENGTH, 3.0, 0.15), (-half, 8.0 if side > 0 else -11.0, 0.0))]
    x = -half
    while x < half:
        width, depth, height = rng.uniform(8, 20), rng.uniform(8, 15), rng.uniform(6, 25)
        setback = rng.uniform(0, 2)
        y0 = 11.0 + setback if side > 0 else -11.0 - setback - depth
        parts.append(_box((min(width, half - x), depth, height), (x, y0, 0.0)))
        x += width + rng.uniform(0, 4)          # an alley, or none
    for cx in rng.uniform(-half + 3, half - 3, 8):
        parts.append(_box((4.5, 1.8, 1.5), (cx, 5.6 if side > 0 else -7.4, 0.0)))
    for cx in np.arange(-half + 5, half, 15.0) + rng.uniform(-2, 2):
        pole = o3d.geometry.TriangleMesh.create_cylinder(0.15, 6.0).translate((cx, 9.0 * side, 3.0))
        trunk = o3d.geometry.TriangleMesh.create_cylinder(0.25, 3.0).translate((cx + 7, 9.5 * side, 1.5))
        crown = o3d.geometry.TriangleMesh.create_sphere(rng.uniform(1.5, 2.5)).translate(
            (cx + 7, 9.5 * side, 4.5))
        parts += [pole, trunk, crown]
    return parts


def street_scene(seed: int) -> o3d.t.geometry.RaycastingScene:
    """The street (road along x, buildings on both sides) as a ray-casting scene."""
    rng = np.random.default_rng(seed)
    parts = [_box((STREET_LENGTH + 20, 40.0, 0.1), (-STREET_LENGTH / 2 - 10, -20.0, -0.1))]
    parts += _side_of_street(1.0, rng) + _side_of_street(-1.0, rng)
    scene = o3d.t.geometry.RaycastingScene()
    for part in parts:
        scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(part))
    return scene


def lidar_scan(scene, pose: np.ndarray, beams: int, azimuths: int,
               rng: np.random.Generator) -> np.ndarray:
    """A spinning-LiDAR scan from `pose` (sensor -> world), in the sensor's frame."""
    elevation, azimuth = np.meshgrid(np.deg2rad(np.linspace(*LIDAR_ELEVATIONS, beams)),
                                     np.linspace(0, 2 * np.pi, azimuths, endpoint=False), indexing="ij")
    local = np.stack([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth),
                      np.sin(elevation)], -1).reshape(-1, 3)
    directions = local @ pose[:3, :3].T
    origins = np.broadcast_to(pose[:3, 3], directions.shape)
    hits = scene.cast_rays(o3d.core.Tensor(np.hstack([origins, directions]).astype(np.float32)))
    distance = hits["t_hit"].numpy().astype(np.float64)
    keep = np.isfinite(distance) & (distance < LIDAR_RANGE)
    distance = distance[keep] + rng.normal(0.0, RANGE_NOISE, keep.sum())
    return local[keep] * distance[:, None]


def sensor_pose(position: np.ndarray, yaw_deg: float) -> np.ndarray:
    pose = np.identity(4)
    pose[:3, :3] = o3d.geometry.get_rotation_matrix_from_xyz((0.0, 0.0, np.deg2rad(yaw_deg)))
    pose[:3, 3] = position
    return pose


def outdoor_pair(quick: bool, seed: int) -> Pair:
    """Two LiDAR scans of the street (16 beams x 512 for --quick, else 128 x 3600)."""
    rng = np.random.default_rng(seed)
    scene = street_scene(seed)
    beams, azimuths = (16, 512) if quick else (128, 3600)
    source_pose = sensor_pose(np.array([-4.0, -2.0, LIDAR_HEIGHT]), 0.0)
    target_pose = sensor_pose(source_pose[:3, 3] + SCAN_OFFSET, SCAN_YAW_DEG)
    source = lidar_scan(scene, source_pose, beams, azimuths, rng)
    target = lidar_scan(scene, target_pose, beams, azimuths, rng)
    return Pair("outdoor", source, target, np.linalg.inv(target_pose) @ source_pose, 0.25,
                f"synthetic street, {beams}-beam LiDAR x {azimuths} azimuths, 8 m apart")


# -- measuring ------------------------------------------------------------------------------
def motion_errors(estimate: np.ndarray, gt: np.ndarray) -> tuple[float, float]:
    """(rotation error in degrees, translation error in metres)."""
    delta = np.linalg.inv(gt) @ estimate
    angle = np.degrees(np.arccos(np.clip((np.trace(delta[:3, :3]) - 1) / 2, -1.0, 1.0)))
    return float(angle), float(np.linalg.norm(estimate[:3, 3] - gt[:3, 3]))


def run_method(method: str, voxel: float | None, source: np.ndarray, target: np.ndarray) -> dict:
    """One call of `method` on the pair: seconds, transform, and for GeoTransformer what the
    network saw and the notices."""
    if method == "geotransformer":
        import o3d_geotr
        start = time.perf_counter()
        model = o3d_geotr.load_model()
        info = {"load_s": time.perf_counter() - start}
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            start = time.perf_counter()
            result, corr = model.register_with_details(source, target)
            info["seconds"] = time.perf_counter() - start
        info.update(notices=[str(w.message) for w in caught], network=corr.counts,
                    stages={k: round(v, 2) for k, v in corr.timings.items()},
                    network_voxel=corr.network_voxel_size, threads=corr.threads,
                    model_voxel=model.cfg.voxel_size)
    else:
        from o3d_geotr.baselines import registration_fpfh_ransac
        clouds = [o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p)) for p in (source, target)]
        start = time.perf_counter()
        result = registration_fpfh_ransac(*clouds, voxel_size=voxel)
        info = {"seconds": time.perf_counter() - start}
    info["transformation"] = np.asarray(result.transformation).tolist()
    return info


def peak_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2 ** 20


def in_subprocess(method: str, voxel: float | None, folder: Path) -> dict:
    """`run_method` in a fresh process on the pair saved in `folder`, with its peak RSS."""
    out = subprocess.run([sys.executable, __file__, "--worker", method, "--voxel", str(voxel),
                          "--pair-folder", str(folder)], capture_output=True, text=True)
    if out.returncode != 0:
        sys.exit(f"{method} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def worker(method: str, voxel: float | None, folder: Path) -> None:
    source, target = np.load(folder / "source.npy"), np.load(folder / "target.npy")
    info = run_method(method, voxel, source, target)
    print(json.dumps({**info, "peak_gb": peak_gb()}))


def measure_pair(pair: Pair, quick: bool) -> list[tuple[str, dict]]:
    """(label, result) of each method on the pair: GeoTransformer first (it tells the model's
    voxel), then FPFH + RANSAC at that voxel and at the scene's."""
    with tempfile.TemporaryDirectory() as folder:
        np.save(Path(folder) / "source.npy", pair.source)
        np.save(Path(folder) / "target.npy", pair.target)

        def run(method: str, voxel: float | None) -> dict:
            if quick:
                return {**run_method(method, voxel, pair.source, pair.target), "peak_gb": peak_gb()}
            return in_subprocess(method, voxel, Path(folder))

        geo = run("geotransformer", None)
        rows = [("GeoTransformer (defaults)", geo)]
        for voxel, why in ((geo["model_voxel"], "model voxel"), (pair.suited_voxel, "suited voxel")):
            if why == "model voxel" or voxel != geo["model_voxel"]:
                rows.append((f"FPFH + RANSAC {voxel * 100:g} cm ({why})", run("fpfh-ransac", voxel)))
    return rows


def extent(points: np.ndarray) -> float:
    return float(np.linalg.norm(points.max(axis=0) - points.min(axis=0)))


def report(pair: Pair, rows: list[tuple[str, dict]]) -> None:
    """The pair's table, what the network saw, the notices and the acceptance verdict."""
    print(f"\n{pair.name}: {pair.how}; {len(pair.source)} + {len(pair.target)} points, "
          f"extent {extent(pair.source):.1f} m / {extent(pair.target):.1f} m")
    print("| method | seconds | peak memory GB | rotation error deg | translation error m |")
    print("|---|---|---|---|---|")
    for label, info in rows:
        rre, rte = motion_errors(np.array(info["transformation"]), pair.gt)
        print(f"| {label} | {info['seconds']:.2f} | {info['peak_gb']:.2f} | {rre:.2f} | {rte:.3f} |")
    geo, fpfh = rows[0][1], rows[1][1]
    ratio = geo["seconds"] / fpfh["seconds"]
    print(f"GeoTransformer: model load {geo['load_s']:.2f} s (not in the call), stages "
          f"{json.dumps(geo['stages'])}, threads {geo['threads']}; the network saw "
          f"{json.dumps(geo['network'])} at a {geo['network_voxel']:.3g} m voxel")
    for notice in geo["notices"]:
        print(f"notice: {notice}")
    verdict = geo["seconds"] <= MAX_SECONDS and ratio <= MAX_RATIO and geo["peak_gb"] <= MAX_GB
    print(f"ratio GeoTransformer / FPFH + RANSAC (model voxel) = {ratio:.2f}; acceptance "
          f"(<= {MAX_SECONDS:g} s, <= {MAX_RATIO:g} x, <= {MAX_GB:g} GB): "
          f"{'met' if verdict else 'NOT met'}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="small pairs, in this process")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--worker", choices=["geotransformer", "fpfh-ransac"], help=argparse.SUPPRESS)
    parser.add_argument("--voxel", default="None", help=argparse.SUPPRESS)
    parser.add_argument("--pair-folder", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        worker(args.worker, None if args.voxel == "None" else float(args.voxel), args.pair_folder)
        return
    needed = DEMO_PAIR if args.quick else INDOOR_PAIR
    if not needed.is_dir():
        sys.exit(f"needs the real pair in {needed}")
    print(f"load average {' '.join(Path('/proc/loadavg').read_text().split()[:3])} at the start")
    for build in (indoor_pair, outdoor_pair):
        pair = build(args.quick, args.seed)
        report(pair, measure_pair(pair, args.quick))
    print(f"load average {' '.join(Path('/proc/loadavg').read_text().split()[:3])} at the end")


if __name__ == "__main__":
    main()
