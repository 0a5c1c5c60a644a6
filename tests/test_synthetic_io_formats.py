"""pipelines.io_formats: round trips, Open3D agreement, the real benchmark files, bad input."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import open3d as o3d
import pytest

from pipelines.atomic import atomic_path, atomic_write_text
from pipelines.io_formats import (FragmentPairs, read_camera_poses_log,
                                  read_gt_info, read_gt_log, read_overlap_log,
                                  read_trajectory_log, write_camera_intrinsic_json,
                                  write_camera_poses_log, write_gt_info, write_gt_log,
                                  write_overlap_log, write_trajectory_log)

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"
BENCHMARK = SHARED / "3dmatch_benchmark"
needs_benchmark = pytest.mark.skipif(not BENCHMARK.is_dir(), reason="../shared data absent")
needs_frames = pytest.mark.skipif(not (SHARED / "rgbd_frames").is_dir(),
                                  reason="../shared data absent")


def _random_rigid(rng: np.random.Generator) -> np.ndarray:
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = q, rng.normal(size=3)
    return pose


def test_trajectory_log_round_trip_and_open3d_reads_it(tmp_path):
    rng = np.random.default_rng(0)
    poses = np.stack([_random_rigid(rng) for _ in range(4)])
    path = tmp_path / "trajectory.log"
    write_camera_poses_log(path, poses)
    np.testing.assert_allclose(read_camera_poses_log(path), poses, atol=1e-11)
    assert [meta for meta, _ in read_trajectory_log(path)] == [(i, i, i + 1) for i in range(4)]
    trajectory = o3d.io.read_pinhole_camera_trajectory(str(path))
    extrinsics = np.stack([p.extrinsic for p in trajectory.parameters])
    np.testing.assert_allclose(extrinsics, np.linalg.inv(poses), atol=1e-9)
    # and what Open3D writes, the project reads
    written = tmp_path / "open3d.log"
    assert o3d.io.write_pinhole_camera_trajectory(str(written), trajectory)
    np.testing.assert_allclose(read_camera_poses_log(written), poses, atol=1e-6)


def test_pair_files_round_trip(tmp_path):
    rng = np.random.default_rng(1)
    transforms = FragmentPairs(5, {(0, 3): _random_rigid(rng), (1, 2): _random_rigid(rng)})
    infos = FragmentPairs(5, {pair: (lambda a: a @ a.T)(rng.normal(size=(6, 6)))
                              for pair in transforms.matrices})
    overlaps = {(0, 1): 0.81234, (0, 3): 0.25, (1, 2): 0.0}
    write_gt_log(tmp_path / "gt.log", transforms)
    write_gt_info(tmp_path / "gt.info", infos)
    write_overlap_log(tmp_path / "gt_overlap.log", overlaps)
    back = read_gt_log(tmp_path / "gt.log")
    assert back.num_fragments == 5 and list(back.matrices) == [(0, 3), (1, 2)]
    for pair, matrix in transforms.matrices.items():
        np.testing.assert_allclose(back.matrices[pair], matrix, rtol=1e-11, atol=1e-12)
    info_back = read_gt_info(tmp_path / "gt.info")
    for pair, matrix in infos.matrices.items():
        np.testing.assert_allclose(info_back.matrices[pair], matrix, rtol=1e-11)
    assert read_overlap_log(tmp_path / "gt_overlap.log") == {(0, 1): 0.8123, (0, 3): 0.25,
                                                              (1, 2): 0.0}


def test_intrinsic_json_is_read_by_open3d(tmp_path):
    path = tmp_path / "camera_intrinsic.json"
    write_camera_intrinsic_json(path, 320, 240, 262.5, 262.0, 159.5, 119.5)
    intrinsic = o3d.io.read_pinhole_camera_intrinsic(str(path))
    assert (intrinsic.width, intrinsic.height) == (320, 240)
    np.testing.assert_allclose(intrinsic.intrinsic_matrix,
                               [[262.5, 0, 159.5], [0, 262.0, 119.5], [0, 0, 1]])


@needs_benchmark
@pytest.mark.parametrize("split", ["3DMatch", "3DLoMatch"])
def test_reads_the_real_3dmatch_benchmark_files(split):
    scenes = sorted((BENCHMARK / split).iterdir())
    assert len(scenes) == 8
    for scene in scenes:
        transforms = read_gt_log(scene / "gt.log")
        infos = read_gt_info(scene / "gt.info")
        overlaps = read_overlap_log(scene / "gt_overlap.log")
        n = transforms.num_fragments
        assert infos.num_fragments == n and list(infos.matrices) == list(transforms.matrices)
        assert set(overlaps) == {(i, j) for i in range(n) for j in range(i + 1, n)}
        for (i, j), matrix in transforms.matrices.items():
            assert 0 <= i < j < n
            np.testing.assert_allclose(matrix[:3, :3] @ matrix[:3, :3].T, np.eye(3), atol=1e-3)
            np.testing.assert_allclose(matrix[3], [0, 0, 0, 1])
        for info in infos.matrices.values():
            np.testing.assert_allclose(info, info.T, rtol=1e-5, atol=1e-3)
            assert info[0, 0] > 0 and np.allclose(info[:3, :3], info[0, 0] * np.eye(3))
        if split == "3DLoMatch":
            assert all(0.1 < overlaps[pair] < 0.3 for pair in transforms.matrices)
    first = read_gt_log(BENCHMARK / "3DMatch" / "7-scenes-redkitchen" / "gt.log")
    assert first.num_fragments == 60 and len(first.matrices) == 506
    np.testing.assert_allclose(first.matrices[(0, 1)][0], [9.96926560e-01, 6.68735757e-02,
                                                           -4.06664421e-02, -1.15576939e-01])


@needs_benchmark
def test_demo_pair_ground_truth_matches_gt_log():
    demo = SHARED / "demo_pair" / "gt.npy"
    transforms = read_gt_log(BENCHMARK / "3DMatch" / "7-scenes-redkitchen" / "gt.log")
    np.testing.assert_allclose(transforms.matrices[(0, 6)], np.load(demo), atol=1e-6)


@needs_frames
def test_reads_real_odometry_log_like_open3d():
    path = SHARED / "rgbd_frames" / "odometry.log"
    poses = read_camera_poses_log(path)
    assert poses.shape == (5, 4, 4)
    assert [meta for meta, _ in read_trajectory_log(path)][:2] == [(0, 0, 1), (1, 1, 2)]
    trajectory = o3d.io.read_pinhole_camera_trajectory(str(path))
    np.testing.assert_allclose(np.stack([p.extrinsic for p in trajectory.parameters]),
                               np.linalg.inv(poses), atol=1e-9)


@pytest.mark.parametrize("text, message", [
    ("0 1 5\n1 0 0 0\n0 1 0 0\n0 0 1 0\n", "not a multiple"),
    ("0 x 5\n1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n", ":1: expected a meta line"),
    ("0 1 5\n1 0 0 0\n0 1 0\n0 0 1 0\n0 0 0 1\n", ":3: expected 4 numbers"),
    ("0 1 5\n1 0 0 0\n0 1 0 0\n0 0 1 zero\n0 0 0 1\n", ":4: not a number"),
])
def test_malformed_log_names_file_and_line(tmp_path, text, message):
    path = tmp_path / "bad.log"
    path.write_text(text)
    with pytest.raises(ValueError, match=message):
        read_gt_log(path)


def test_bad_overlap_line_and_missing_file(tmp_path):
    path = tmp_path / "gt_overlap.log"
    path.write_text("0,1,0.5\n0,2\n")
    with pytest.raises(ValueError, match=r"gt_overlap.log:2: expected 'i,j,overlap'"):
        read_overlap_log(path)
    with pytest.raises(ValueError, match="file not found"):
        read_gt_log(tmp_path / "missing.log")


def test_gt_log_meta_lines_must_agree(tmp_path):
    path = tmp_path / "gt.log"
    write_trajectory_log(path, [((0, 1, 5), np.eye(4)), ((0, 2, 6), np.eye(4))])
    with pytest.raises(ValueError, match="same n"):
        read_gt_log(path)
    with pytest.raises(ValueError, match="outside 0..1"):
        write_gt_log(path, FragmentPairs(2, {(0, 2): np.eye(4)}))


def test_atomic_path_keeps_the_old_file_on_error(tmp_path):
    path = tmp_path / "gt.log"
    path.write_text("old")
    with pytest.raises(RuntimeError):
        with atomic_path(path) as tmp:
            tmp.write_text("half-written")
            raise RuntimeError("crash")
    assert path.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["gt.log"]


def test_atomic_writes_get_the_usual_file_mode(tmp_path):
    import os
    atomic_write_text(tmp_path / "out.txt", "x")
    mask = os.umask(0)
    os.umask(mask)
    assert (tmp_path / "out.txt").stat().st_mode & 0o777 == 0o666 & ~mask
