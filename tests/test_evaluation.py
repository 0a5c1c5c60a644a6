"""Trajectory ATE against hand-made trajectories; the 3DMatch pair protocol on a toy set."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
from click.testing import CliRunner

from cli import main
from conftest import require_shared
from pipelines.dataset_layout import discover_scenes, fragment_path
from pipelines.evaluation.motion_errors import rotation_error_degrees
from pipelines.evaluation.pairs import evaluate_pairs, transformation_rmse
from pipelines.evaluation.trajectory import evaluate_trajectory_files, rigid_alignment
from pipelines.io_formats import FragmentPairs, write_camera_poses_log, write_gt_info, \
    write_gt_log
from pipelines.reconstruction.config import load_config
from pipelines.reconstruction.motions import twist_motion
from pipelines.reconstruction.trajectory_files import read_tum, write_tum

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
DEMO_PAIR = SHARED / "data" / "demo_pair"


def rigid(rotvec, translation) -> np.ndarray:
    return twist_motion(np.concatenate([rotvec, translation]))


def test_rigid_alignment_recovers_a_known_motion():
    rng = np.random.default_rng(1)
    points = rng.normal(size=(20, 3))
    motion = rigid([0.3, -0.2, 0.9], [1.0, -2.0, 0.5])
    moved = points @ motion[:3, :3].T + motion[:3, 3]
    assert np.allclose(rigid_alignment(points, moved), motion, atol=1e-12)


def square_trajectory(offset: float) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Ground truth on a square's corners; estimate = moved copy with +-offset in z.

    The z offsets alternate in sign (z = offset * sign(x * y)), which no rigid motion can
    absorb, so after alignment every frame's error is exactly `offset`.
    """
    corners = [(1, 1), (-1, 1), (-1, -1), (1, -1)]
    motion = rigid([0.1, 0.4, -1.2], [3.0, 0.5, -1.0])
    ground_truth, estimated = [], []
    for k, (x, y) in enumerate(corners):
        pose = rigid([0, 0, 0.5 * k], [x, y, 0.0])
        ground_truth.append(pose)
        perturbed = pose.copy()
        perturbed[2, 3] = offset * np.sign(x * y)
        estimated.append(motion @ perturbed)
    return ground_truth, estimated


def test_ate_of_hand_made_trajectory(tmp_path):
    ground_truth, estimated = square_trajectory(0.05)
    write_camera_poses_log(tmp_path / "gt.log", np.array(ground_truth))
    write_tum(tmp_path / "est.txt", [k / 30.0 for k in range(4)], estimated)
    result = evaluate_trajectory_files(tmp_path / "est.txt", tmp_path / "gt.log")
    assert result.ate_rmse == pytest.approx(0.05, abs=1e-8)
    assert np.allclose(result.errors, 0.05, atol=1e-8)
    stamps, poses = read_tum(tmp_path / "est.txt")
    assert np.allclose(poses[2], estimated[2], atol=1e-8) and stamps[3] == pytest.approx(0.1)


def test_ate_cli_writes_plot_and_json(tmp_path):
    ground_truth, estimated = square_trajectory(0.02)
    write_camera_poses_log(tmp_path / "gt.log", np.array(ground_truth))
    write_camera_poses_log(tmp_path / "est.log", np.array(estimated))
    result = CliRunner().invoke(main, ["evaluate", "trajectory", str(tmp_path / "est.log"),
                                       str(tmp_path / "gt.log"), "--output",
                                       str(tmp_path / "ate.json")])
    assert result.exit_code == 0, result.output
    assert "ATE RMSE 0.0200 m over 4 frames" in result.output
    image = np.asarray(o3d.io.read_image(str(tmp_path / "est_ate.png")))
    assert image.shape[:2] == (500, 1200) and (image[..., :3] != 255).any()
    assert json.loads((tmp_path / "ate.json").read_text())["ate_rmse"] == pytest.approx(0.02)


def test_ate_cli_bad_file_is_one_line(tmp_path):
    (tmp_path / "est.txt").write_text("0.0 1 2 3\n")
    write_camera_poses_log(tmp_path / "gt.log", np.array(square_trajectory(0.0)[0]))
    result = CliRunner().invoke(main, ["evaluate", "trajectory", str(tmp_path / "est.txt"),
                                       str(tmp_path / "gt.log")])
    assert result.exit_code == 2
    assert result.output.strip().count("\n") == 0 and "est.txt:1" in result.output


def test_ate_of_trajectories_too_short_to_align_says_so(tmp_path):
    ground_truth, estimated = square_trajectory(0.02)
    write_camera_poses_log(tmp_path / "gt.log", np.array(ground_truth))
    write_camera_poses_log(tmp_path / "est.log", np.array(estimated[:2]))
    with pytest.raises(ValueError, match="est.log holds 2 poses and .*gt.log 4; the ATE's rigid "
                                         "alignment needs at least 3 in each"):
        evaluate_trajectory_files(tmp_path / "est.log", tmp_path / "gt.log")


def test_transformation_rmse_by_hand():
    ground_truth = rigid([0.2, 0.1, -0.3], [1.0, 2.0, 3.0])
    information = np.diag([4.0, 4, 4, 1, 1, 1])
    near = ground_truth @ rigid([0, 0, 0], [0.09, 0.12, 0.0])      # |t| = 0.15
    assert transformation_rmse(near, ground_truth, information) == pytest.approx(0.15)
    far = ground_truth @ rigid([0, 0, 0], [0.12, 0.16, 0.0])       # |t| = 0.20
    assert transformation_rmse(far, ground_truth, information) == pytest.approx(0.2)
    turned = ground_truth @ rigid([0, 0, 0.2], [0, 0, 0])          # q_z = sin(0.1)
    assert transformation_rmse(turned, ground_truth, np.identity(6)) == \
        pytest.approx(np.sin(0.1))
    assert rotation_error_degrees(turned, ground_truth) == pytest.approx(np.degrees(0.2))


def test_rotation_error_is_exact_near_zero():
    """A float32-rounded rotation against itself is 0 degrees (the arccos of the cosine gave
    0.014 for this one), a 1e-5 rad turn 1e-5 rad, and a half turn 180 degrees."""
    from scipy.spatial.transform import Rotation
    pose = np.identity(4)
    pose[:3, :3] = Rotation.random(random_state=0).as_matrix().astype(np.float32)
    assert rotation_error_degrees(pose, pose) < 1e-4
    turned = pose.astype(np.float64)
    turned[:3, :3] = turned[:3, :3] @ Rotation.from_rotvec([0.0, 1e-5, 0.0]).as_matrix()
    assert rotation_error_degrees(turned, pose) == pytest.approx(np.degrees(1e-5), rel=1e-3)
    flipped = np.identity(4)
    flipped[:3, :3] = Rotation.from_rotvec([np.pi, 0.0, 0.0]).as_matrix()
    assert rotation_error_degrees(flipped, np.identity(4)) == pytest.approx(180.0)


@pytest.fixture(scope="module")
def toy_dataset(tmp_path_factory):
    """Scene of 5 fragments: 0, 1, 2, 4 rigid copies of a real 3DMatch fragment, 3 noise.

    gt.log pairs (0,1) (0,2) (0,3) (0,4) (1,3) (2,4). Copies of one cloud register; the
    noise cloud cannot. Non-consecutive pairs: (0,2) ok, (0,3) fails, (0,4) ok, (1,3)
    fails, (2,4) ok -> RR = 3/5 by hand; feature matching works on 4 of 6 pairs.
    """
    scene = tmp_path_factory.mktemp("toy") / "toy-scene"
    scene.mkdir()
    base = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.load(DEMO_PAIR / "ref.npy")))
    base = base.voxel_down_sample(0.05)
    rng = np.random.default_rng(0)
    lo, hi = base.get_min_bound(), base.get_max_bound()
    noise = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(
        rng.uniform(lo, hi, size=(len(base.points), 3))))
    motions = {0: np.identity(4), 1: rigid([0, 0, 0.2], [0.1, 0, 0]),
               2: rigid([0, 0, 0.5], [0.5, 0.2, 0.1]), 3: rigid([0.3, 0, 1.0], [2.0, -1.0, 0.5]),
               4: rigid([0.7, 0.7, 0], [-0.3, 0.4, 0.2])}
    for k, motion in motions.items():
        cloud = o3d.geometry.PointCloud(noise if k == 3 else base).transform(motion)
        o3d.io.write_point_cloud(str(scene / f"cloud_bin_{k}.ply"), cloud)
    pairs = [(0, 1), (0, 2), (0, 3), (0, 4), (1, 3), (2, 4)]
    write_gt_log(scene / "gt.log", FragmentPairs(5, {
        (i, j): motions[i] @ np.linalg.inv(motions[j]) for i, j in pairs}))
    write_gt_info(scene / "gt.info", FragmentPairs(5, {p: np.identity(6) for p in pairs}))
    return scene.parent


pytestmark_pairs = pytest.mark.skipif(not DEMO_PAIR.is_dir(), reason="../shared/data absent")


@pytestmark_pairs
def test_pairs_protocol_reproduces_hand_computed_recall(toy_dataset):
    config = load_config(None, {"voxel_size": 0.05})
    result = evaluate_pairs(toy_dataset, ["fpfh-ransac"], config)
    row = result["table"]["fpfh-ransac"]["toy-scene"]
    assert row["pairs"] == 6 and row["recall_pairs"] == 5
    assert row["registration_recall"] == pytest.approx(3 / 5)
    assert row["feature_matching_recall"] == pytest.approx(4 / 6)
    assert row["rre_degrees"] < 2 and row["rte_metres"] < 0.05
    assert result["table"]["fpfh-ransac"]["mean"]["registration_recall"] == pytest.approx(0.6)
    noise_pairs = [p for p in result["pairs"] if 3 in (p["source"], p["target"])]
    assert all(p["rmse"] >= 0.2 and p["inlier_ratio"] < 0.05 for p in noise_pairs)


@pytestmark_pairs
def test_pairs_cli_prints_one_table_for_several_backends(toy_dataset, tmp_path):
    result = CliRunner().invoke(main, ["evaluate", "pairs", str(toy_dataset), "--backend",
                                       "fpfh-ransac", "--backend", "fgr", "--output",
                                       str(tmp_path / "pairs.json")])
    assert result.exit_code == 0, result.output
    rows = [line.split() for line in result.output.splitlines()[2:]]
    assert [(r[0], r[1]) for r in rows] == [("fpfh-ransac", "toy-scene"), ("fpfh-ransac", "mean"),
                                            ("fgr", "toy-scene"), ("fgr", "mean")]
    assert float(rows[0][5]) == pytest.approx(0.6)
    saved = json.loads((tmp_path / "pairs.json").read_text())
    assert len(saved["pairs"]) == 12


def test_pairs_cli_bad_dataset(tmp_path):
    result = CliRunner().invoke(main, ["evaluate", "pairs", str(tmp_path), "--backend",
                                       "fpfh-ransac"])
    assert result.exit_code == 2 and "gt.log" in result.output


def test_split_layout_finds_gt_and_clouds(tmp_path):
    """Synthetic layout: OUT/3DMatch/<scene>/gt.* apart from OUT/<scene>/fragments/*.ply."""
    benchmark = tmp_path / "3DMatch" / "room"
    benchmark.mkdir(parents=True)
    (benchmark / "gt.log").write_text("")
    fragments = tmp_path / "room" / "fragments"
    fragments.mkdir(parents=True)
    (fragments / "cloud_bin_3.ply").write_text("")
    (fragments / "gt.log").write_text("")
    assert discover_scenes(tmp_path / "3DMatch") == [benchmark]
    assert discover_scenes(tmp_path) == [fragments]
    assert fragment_path(benchmark, 3, tmp_path) == fragments / "cloud_bin_3.ply"
    with pytest.raises(ValueError, match="cloud_bin_4.ply.*--fragments"):
        fragment_path(benchmark, 4, tmp_path)


def test_pairs_geotransformer_without_weights_fails_before_registering(toy_dataset, without_bundled_weights):
    with pytest.raises(ValueError, match="weights"):
        evaluate_pairs(toy_dataset, ["fpfh-ransac", "geotransformer"], load_config())


def test_rotated_pair_errors_compose_the_motion_with_the_estimate():
    """An oracle that returns the true transform of each rotated copy scores 0 on every trial;
    one that ignores the rotation is right only on the identity trial."""
    from pipelines.evaluation.rotations import motions_about_centroid, rotated_pair_errors
    rng = np.random.default_rng(0)
    source = rng.uniform(-1, 1, (50, 3))
    truth = np.eye(4)
    truth[:3, 3] = (0.3, -0.2, 0.1)
    target = source + truth[:3, 3]
    motions = motions_about_centroid(source, 5, seed=3)
    assert len(motions) == 6 and np.array_equal(motions[0], np.eye(4))
    for motion in motions[1:]:
        np.testing.assert_allclose(motion[:3, :3] @ motion[:3, :3].T, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(source.mean(0) @ motion[:3, :3].T + motion[:3, 3],
                                   source.mean(0), atol=1e-12)
    information = np.eye(6) * len(source)
    oracle = iter(truth @ np.linalg.inv(m) for m in motions)
    np.testing.assert_allclose(rotated_pair_errors(lambda s, t: next(oracle), source, target,
                                                   truth, information, motions), 0, atol=1e-9)
    naive = rotated_pair_errors(lambda s, t: truth, source, target, truth, information, motions)
    assert naive[0] < 1e-12 and (naive[1:] > 0.1).all()


def test_ate_cli_and_plot_on_a_real_sequence(tmp_path):
    """The TUM fr3/cabinet keyframe path (58 real camera poses) against a copy moved rigidly
    and jittered by 1 cm: the ATE is the jitter, and the plot is drawn."""
    from scipy.spatial.transform import Rotation
    rows = np.loadtxt(require_shared("assets", "tum_fr3_cabinet_keyframes", "truth_cam_poses.txt"))
    truth = []
    for row in rows:
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = Rotation.from_quat(row[4:8]).as_matrix(), row[1:4]
        truth.append(pose)
    jitter = np.random.default_rng(0).normal(size=(len(truth), 3))
    jitter *= 0.01 / np.linalg.norm(jitter, axis=1, keepdims=True)
    offset = rigid([0.1, -0.2, 0.3], [1.0, 0.5, -2.0])
    estimated = []
    for pose, shift in zip(truth, jitter):
        moved = offset @ pose
        moved[:3, 3] += offset[:3, :3] @ shift
        estimated.append(moved)
    write_camera_poses_log(tmp_path / "gt.log", np.array(truth))
    write_tum(tmp_path / "est.txt", [k / 30.0 for k in range(len(truth))], estimated)
    result = CliRunner().invoke(main, ["evaluate", "trajectory", str(tmp_path / "est.txt"),
                                       str(tmp_path / "gt.log"), "--output", str(tmp_path / "ate.json")])
    assert result.exit_code == 0, result.output
    summary = json.loads((tmp_path / "ate.json").read_text())
    assert summary["frames"] == 58 and 0.008 < summary["ate_rmse"] < 0.0102
    image = np.asarray(o3d.io.read_image(str(tmp_path / "est_ate.png")))
    assert image.shape[:2] == (500, 1200) and (image[..., :3] != 255).any()


def test_ate_equals_evo_ape_with_alignment(tmp_path):
    """`evaluate trajectory` gives evo's numbers (`evo_ape tum GT EST --align`: RMSE, mean,
    median, max of the translation error after a rigid Umeyama alignment)."""
    pytest.importorskip("evo")
    from evo.core import metrics, sync
    from evo.tools import file_interface
    rng = np.random.default_rng(3)
    truth = [twist_motion(rng.normal(size=6) * [0.3, 0.3, 0.3, 1, 1, 1]) for _ in range(40)]
    noisy = [rigid([0.2, 0.1, -0.1], [0.5, 0.0, 1.0]) @ pose @ twist_motion(rng.normal(size=6) * 0.01)
             for pose in truth]
    stamps = [k / 30.0 for k in range(len(truth))]
    write_tum(tmp_path / "gt.txt", stamps, truth)
    write_tum(tmp_path / "est.txt", stamps, noisy)
    ours = evaluate_trajectory_files(tmp_path / "est.txt", tmp_path / "gt.txt").summary
    reference, estimate = sync.associate_trajectories(
        file_interface.read_tum_trajectory_file(str(tmp_path / "gt.txt")),
        file_interface.read_tum_trajectory_file(str(tmp_path / "est.txt")), max_diff=0.02)
    estimate.align(reference, correct_scale=False)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((reference, estimate))
    theirs = ape.get_all_statistics()
    for key, evo_key in (("ate_rmse", "rmse"), ("mean", "mean"), ("median", "median"), ("max", "max")):
        assert ours[key] == pytest.approx(theirs[evo_key], rel=1e-6, abs=1e-9), key
