"""The Open3D drop-in API: types, conventions, indices, input kinds, determinism, CLI."""
from __future__ import annotations

import json

import numpy as np
import open3d as o3d
import pytest
import torch
from click.testing import CliRunner
from scipy.spatial.transform import Rotation

import o3d_geotr
from cli import main
from o3d_geotr.registration.orientations import motions_about_centroid
from o3d_geotr.registration.verification import even_sample

reg = o3d.pipelines.registration


def rigid(rotvec_deg, translation) -> np.ndarray:
    transform = np.eye(4)
    transform[:3, :3] = Rotation.from_rotvec(np.deg2rad(rotvec_deg)).as_matrix()
    transform[:3, 3] = translation
    return transform


def apply(transform: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points @ transform[:3, :3].T + transform[:3, 3]


@pytest.fixture(scope="module")
def moved_pair(golden_vectors):
    """The real crop of the demo's target, and a copy moved by a known rigid motion."""
    target = golden_vectors("crop")["ref_points"].astype(np.float64)
    motion = rigid([0, 0, 12], [0.15, -0.05, 0.02])     # source -> target
    source = apply(np.linalg.inv(motion), target)
    return source, target, motion


@pytest.fixture(scope="module")
def result(golden_model, moved_pair):
    source, target, _ = moved_pair
    return o3d_geotr.registration_geotransformer(source, target, model=golden_model, voxel_size=None)


def test_result_is_an_open3d_registration_result(result):
    assert isinstance(result, reg.RegistrationResult)
    assert np.asarray(result.transformation).shape == (4, 4)
    assert isinstance(result.correspondence_set, o3d.utility.Vector2iVector)


def test_transformation_maps_source_onto_target(result, moved_pair):
    _, _, motion = moved_pair
    estimate = np.asarray(result.transformation)
    angle = np.degrees(np.arccos(np.clip((np.trace(estimate[:3, :3].T @ motion[:3, :3]) - 1) / 2, -1, 1)))
    assert angle < 2.0 and np.linalg.norm(estimate[:3, 3] - motion[:3, 3]) < 0.05
    inverse = np.linalg.inv(motion)   # the other convention would land here
    assert np.linalg.norm(estimate[:3, 3] - inverse[:3, 3]) > 0.1


def test_fitness_and_rmse_are_open3ds_evaluation(result, moved_pair):
    source, target, _ = moved_pair
    clouds = [o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p)) for p in (source, target)]
    expected = reg.evaluate_registration(*clouds, 1.5 * 0.025, np.asarray(result.transformation))
    assert result.fitness == pytest.approx(expected.fitness)
    assert result.inlier_rmse == pytest.approx(expected.inlier_rmse)
    assert result.fitness > 0.9
    np.testing.assert_array_equal(np.asarray(result.correspondence_set), np.asarray(expected.correspondence_set))


def test_correspondence_indices_point_into_the_callers_clouds(golden_model, moved_pair):
    source, target, motion = moved_pair
    corr = golden_model.match(source, target, voxel_size=None)
    assert len(corr.scores) > 100
    for points, indices, cloud in ((corr.source_points, corr.source_indices, source),
                                   (corr.target_points, corr.target_indices, target)):
        assert indices.min() >= 0 and indices.max() < len(cloud)
        assert np.linalg.norm(cloud[indices] - points, axis=1).max() < 0.05   # fine points are voxel means
    # The golden weights are random: few correspondences are right (the crop's inlier ratio
    # is 4.4% in the reference), but those are right under the true motion.
    residual = np.linalg.norm(apply(motion, corr.source_points) - corr.target_points, axis=1)
    assert np.mean(residual < 0.1) > 0.03
    pairs = np.asarray(corr.as_vector2i())
    np.testing.assert_array_equal(pairs[:, 0], corr.source_indices)


def test_numpy_legacy_and_tensor_clouds_give_the_same_answer(golden_model, moved_pair):
    source, target, _ = moved_pair
    legacy = [o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p)) for p in (source, target)]
    tensor = [o3d.t.geometry.PointCloud(o3d.core.Tensor(p)) for p in (source, target)]
    answers = [golden_model.match(*pair, voxel_size=0.025).transformation
               for pair in ((source, target), legacy, tensor)]
    np.testing.assert_array_equal(answers[0], answers[1])
    np.testing.assert_array_equal(answers[0], answers[2])


def test_default_voxel_is_the_models_own(golden_model, moved_pair):
    """voxel_size="auto" (the default) voxelises at the loaded model's stage-0 voxel."""
    source, target, _ = moved_pair
    assert golden_model.input_voxel_size("auto") == golden_model.cfg.voxel_size == 0.025
    np.testing.assert_array_equal(golden_model.match(source, target).transformation,
                                  golden_model.match(source, target, voxel_size=0.025).transformation)
    for bad in (0.0, -1.0, "coarse"):
        with pytest.raises(ValueError, match="voxel_size must be positive"):
            golden_model.match(source, target, voxel_size=bad)


def test_two_calls_give_the_same_bits(golden_model, moved_pair):
    source, target, _ = moved_pair
    first = golden_model.match(source, target, max_points=3000, seed=3)
    second = golden_model.match(source, target, max_points=3000, seed=3)
    np.testing.assert_array_equal(first.transformation, second.transformation)
    np.testing.assert_array_equal(first.scores, second.scores)


def test_millimetre_input_with_scale_gives_the_same_motion_in_millimetres(golden_model, moved_pair):
    source, target, _ = moved_pair
    metres = golden_model.match(source, target, voxel_size=None).transformation
    millimetres = golden_model.match(source * 1000, target * 1000, voxel_size=None, scale=0.001).transformation
    np.testing.assert_allclose(millimetres[:3, :3], metres[:3, :3], atol=1e-5)
    np.testing.assert_allclose(millimetres[:3, 3], metres[:3, 3] * 1000, atol=1e-2)


@pytest.mark.parametrize("estimation", ["svd", "ransac"])
def test_other_estimations_on_the_same_correspondences(golden_model, moved_pair, estimation):
    source, target, motion = moved_pair
    corr = golden_model.match(source, target, voxel_size=None, estimation=estimation)
    rotation = corr.transformation[:3, :3]
    np.testing.assert_allclose(rotation @ rotation.T, np.eye(3), atol=1e-6)
    if estimation == "ransac":
        assert np.linalg.norm(corr.transformation[:3, 3] - motion[:3, 3]) < 0.1


def _singles(model, source, target, motions):
    """One pass on each rotated copy of the source, estimates mapped back to the source."""
    singles = [model.match(apply(motion, source), target, voxel_size=None, max_points=None,
                           orientations=1) for motion in motions]
    return singles, [single.transformation @ motion for single, motion in zip(singles, motions)]


def _brute_force_share(transform: np.ndarray, source: np.ndarray, target: np.ndarray,
                       radius: float, count: int) -> float:
    """Share of the evenly spread source sample within `radius` of a target point, from all
    pairwise distances."""
    sample = even_sample(torch.from_numpy(source), count).double().numpy()
    moved = apply(transform, sample)
    distances = np.linalg.norm(moved[:, None, :] - target[None, :, :], axis=2).min(axis=1)
    return float(np.mean(distances < radius))


def test_orientation_ensemble_keeps_the_pass_that_puts_most_of_the_source_on_the_target(
        golden_model, moved_pair):
    """orientations=3 equals the straightforward path: three single passes on rotated copies
    of the source, estimates mapped back, the one that puts most of the source within one
    voxel of the target wins."""
    source, target, _ = moved_pair
    source = source.astype(np.float32)
    ensemble = golden_model.match(source, target, voxel_size=None, max_points=None,
                                  orientations=3, seed=4)
    motions = motions_about_centroid(source, 2, seed=4)
    singles, estimates = _singles(golden_model, source, target, motions)
    shares = [_brute_force_share(t, source, target, golden_model.cfg.voxel_size,
                                 golden_model.cfg.lgr.verify_points) for t in estimates]
    best = int(np.argmax(shares))
    np.testing.assert_allclose(ensemble.transformation, estimates[best], atol=1e-9)
    np.testing.assert_allclose(ensemble.source_points,
                               apply(np.linalg.inv(motions[best]), singles[best].source_points), atol=1e-9)
    np.testing.assert_array_equal(ensemble.scores, singles[best].scores)
    one = golden_model.match(source, target, voxel_size=None, max_points=None)
    np.testing.assert_array_equal(one.transformation, singles[0].transformation)
    for bad in (0, 2.5, "3"):
        with pytest.raises(ValueError, match="orientations must be a whole number"):
            golden_model.match(source, target, orientations=bad)


def test_orientation_passes_stop_at_an_answer_that_puts_enough_source_on_the_target(
        golden_model, moved_pair, monkeypatch):
    """With `orientation_stop` the passes stop at the first answer that puts that share of
    the source within one voxel of the target: below the first pass's share, one pass runs
    and its answer is the one-pass answer; above every pass's, all run as without it."""
    source, target, _ = moved_pair
    source = source.astype(np.float32)
    motions = motions_about_centroid(source, 2, seed=4)
    _, estimates = _singles(golden_model, source, target, motions)
    first = _brute_force_share(estimates[0], source, target, golden_model.cfg.voxel_size,
                               golden_model.cfg.lgr.verify_points)
    assert first > 0.1
    full = golden_model.match(source, target, voxel_size=None, max_points=None, orientations=3, seed=4)
    for stop, passes in ((first / 2, 1), (1.01, 3)):
        monkeypatch.setattr(golden_model, "cfg", golden_model.cfg.replace(orientation_stop=stop))
        lines = []
        corr = golden_model.match(source, target, voxel_size=None, max_points=None,
                                  orientations=3, seed=4, progress=lines.append)
        assert sum(line.startswith("network pass") for line in lines) == passes
        assert corr.counts["passes"] == passes
        expected = estimates[0] if passes == 1 else full.transformation
        np.testing.assert_allclose(corr.transformation, expected, atol=1e-9)


def test_information_matrix_follows_open3d(result, moved_pair):
    source, target, _ = moved_pair
    info = o3d_geotr.get_information_matrix(source, target, np.asarray(result.transformation), 0.0375)
    clouds = [o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p)) for p in (source, target)]
    expected = reg.get_information_matrix_from_point_clouds(*clouds, 0.0375, np.asarray(result.transformation))
    np.testing.assert_allclose(info, np.asarray(expected))


def test_default_model_without_bundled_weights_says_what_to_pass(moved_pair, without_bundled_weights):
    with pytest.raises(ValueError, match="pass weights=PATH"):
        o3d_geotr.registration_geotransformer(*moved_pair[:2])


def test_register_command_writes_json_and_aligned_cloud(tmp_path, golden_state_dict, moved_pair):
    source, target, motion = moved_pair
    np.save(tmp_path / "source.npy", source)
    o3d.io.write_point_cloud(str(tmp_path / "target.ply"), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(target)))
    checkpoint = tmp_path / "golden.pth"
    torch.save({"model": {k: torch.from_numpy(v) for k, v in golden_state_dict("3dmatch").items()}}, checkpoint)
    run = CliRunner().invoke(main, ["register", str(tmp_path / "source.npy"), str(tmp_path / "target.ply"),
                                    "--model", str(checkpoint), "--output", str(tmp_path / "r.json"),
                                    "--aligned", str(tmp_path / "aligned.ply")])
    assert run.exit_code == 0, run.output
    assert "fitness" in run.output
    written = json.loads((tmp_path / "r.json").read_text())
    assert np.linalg.norm(np.array(written["transformation"])[:3, 3] - motion[:3, 3]) < 0.05
    aligned = np.asarray(o3d.io.read_point_cloud(str(tmp_path / "aligned.ply")).points)
    assert len(aligned) == len(source)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["aligned.ply", "golden.pth", "r.json",
                                                          "source.npy", "target.ply"]


@pytest.mark.parametrize("content,name,message", [
    (None, "missing.ply", "no such file"),
    (b"not a ply", "broken.ply", "read no points"),
    (b"{}", "cloud.json", "unsupported format '.json'"),
    (b"junk", "cloud.npy", "not a readable .npy"),
    ("cut", "cut.ply", "cut.ply is cut short: its header announces 100 vertex(s)"),
])
def test_register_command_bad_files_exit_2_with_one_line(tmp_path, content, name, message):
    good = tmp_path / "good.npy"
    np.save(good, np.random.default_rng(0).uniform(0, 1, (100, 3)))
    bad = tmp_path / name
    if content == "cut":     # the first 300 bytes of a binary PLY file
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.load(good)))
        o3d.io.write_point_cloud(str(bad), cloud)
        bad.write_bytes(bad.read_bytes()[:300])
    elif content is not None:
        bad.write_bytes(content)
    run = CliRunner().invoke(main, ["register", str(good), str(bad), "--backend", "fpfh-ransac"])
    assert run.exit_code == 2
    assert message in run.output and len(run.output.strip().splitlines()) == 1


@pytest.mark.parametrize("config,scale_up,voxel", [("kitti", 30.0, 0.3), ("modelnet", 1.0, 0.05),
                                                   ("3dmatch-lite", 1.0, 0.025)])
def test_every_config_registers_end_to_end(golden_state_dict, golden_vectors, config, scale_up, voxel):
    """Five- and three-stage pyramids, the stage-0 fine level (ModelNet) and the lite model run,
    with neighbour limits calibrated on the pair (no released limits for kitti / modelnet)."""
    from o3d_geotr.model import GeoTransformer
    g = golden_vectors("crop")
    weights = (golden_state_dict(config) if config != "3dmatch-lite"
               else GeoTransformer(o3d_geotr.get_config(config)).state_dict())
    model = o3d_geotr.load_model(weights, config=config)
    corr = model.match(g["src_points"] * scale_up, g["ref_points"] * scale_up, voxel_size=voxel)
    assert np.all(np.isfinite(corr.transformation)) and len(corr.scores) > 0
    assert len(model.neighbor_limits) == model.cfg.num_stages
    assert min(corr.counts["source_superpoints"], corr.counts["target_superpoints"]) >= 4


def test_malloc_tuning_applies_once_and_can_be_switched_off(monkeypatch):
    from o3d_geotr import allocator
    monkeypatch.setattr(allocator, "_tuned", None)
    monkeypatch.setenv("O3D_GEOTR_MALLOC_TUNING", "0")
    assert allocator.tune_malloc() is False
    monkeypatch.setattr(allocator, "_tuned", None)
    monkeypatch.delenv("O3D_GEOTR_MALLOC_TUNING")
    assert allocator.tune_malloc() is True       # glibc (this project's platforms)
    monkeypatch.setenv("O3D_GEOTR_MALLOC_TUNING", "0")
    assert allocator.tune_malloc() is True       # decided once per process
