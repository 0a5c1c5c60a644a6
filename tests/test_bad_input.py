"""Bad input gets a ValueError that names the problem and the fix."""
from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest
import torch

import o3d_geotr


@pytest.fixture(scope="module")
def pair(demo_pair):
    src, ref, _ = demo_pair
    return src[:4000], ref[:4000]


def test_empty_cloud(golden_model, pair):
    with pytest.raises(ValueError, match="source is empty"):
        o3d_geotr.registration_geotransformer(np.zeros((0, 3)), pair[1], model=golden_model)


def test_cloud_too_small_for_the_pyramid_says_what_is_needed(golden_model, pair):
    tiny = np.random.default_rng(0).uniform(0, 0.15, (200, 3))
    with pytest.raises(ValueError, match=r"target is too small .* superpoints at the coarsest 0.2 m voxel"
                                         r".* at least 4 are needed"):
        o3d_geotr.registration_geotransformer(pair[0], tiny, model=golden_model)


def test_nan_points_are_dropped_with_a_warning(golden_model, pair):
    src = pair[0].copy()
    src[::100] = np.nan
    with pytest.warns(UserWarning, match="dropped 40 points with NaN/inf"):
        corr = golden_model.match(src, pair[1])
    assert np.all(np.isfinite(src[corr.source_indices]))


def _with_nan_rows(points: np.ndarray) -> tuple[o3d.geometry.PointCloud, np.ndarray]:
    """An organised-scan-like legacy cloud: the points with a NaN row after every 10th, and
    the rows that hold the points."""
    rows = np.arange(len(points)) + np.arange(len(points)) // 10
    padded = np.full((rows[-1] + 1, 3), np.nan)
    padded[rows] = points
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(padded)), rows


def test_nan_points_leave_the_evaluation_to_the_finite_points(golden_model, pair):
    """Legacy clouds with NaN rows (organised Kinect PCDs) get the answer, fitness and RMSE of
    their finite points, and the correspondences index the caller's rows."""
    clean = [o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p)) for p in pair]
    (src, src_rows), (ref, ref_rows) = _with_nan_rows(pair[0]), _with_nan_rows(pair[1])
    expected = o3d_geotr.registration_geotransformer(*clean, model=golden_model)
    with pytest.warns(UserWarning, match="source: dropped 399 points with NaN/inf"):
        result = o3d_geotr.registration_geotransformer(src, ref, model=golden_model)
    np.testing.assert_array_equal(result.transformation, expected.transformation)
    assert len(expected.correspondence_set) > 20          # something to compare
    # Open3D sums the RMSE over its OpenMP threads, and a run of the whole suite has given
    # answers one bit apart: the same to 1e-12.
    assert result.fitness == expected.fitness
    assert result.inlier_rmse == pytest.approx(expected.inlier_rmse, rel=1e-12)
    pairs, clean_pairs = np.asarray(result.correspondence_set), np.asarray(expected.correspondence_set)
    np.testing.assert_array_equal(pairs, np.stack([src_rows[clean_pairs[:, 0]],
                                                   ref_rows[clean_pairs[:, 1]]], axis=1))


@pytest.mark.parametrize("backend", ["registration_fpfh_ransac", "registration_fgr"])
def test_classical_back_ends_drop_nan_points_with_a_warning(pair, backend):
    """On clouds with NaN rows Open3D's FPFH gives identity at fitness 0 without a word; the
    back-ends answer as on the finite points and say what they dropped."""
    from o3d_geotr import baselines
    register = getattr(baselines, backend)
    clean = [o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p)) for p in pair]
    expected = register(*clean)
    with pytest.warns(UserWarning, match="target: dropped 399 points with NaN/inf"):
        result = register(_with_nan_rows(pair[0])[0], _with_nan_rows(pair[1])[0])
    assert len(expected.correspondence_set) > 20          # something to compare
    np.testing.assert_array_equal(result.transformation, expected.transformation)
    assert result.fitness == expected.fitness


def test_all_but_few_points_non_finite(golden_model, pair):
    src = np.full((500, 3), np.inf)
    src[:5] = 0.0
    with pytest.raises(ValueError, match="only 5 of 500 points have finite coordinates"):
        golden_model.match(src, pair[1])


@pytest.mark.parametrize("bad,message", [
    (np.zeros((10, 2)), r"expected an \(N, 3\) array .* got shape \(10, 2\)"),
    (np.zeros(30), r"got shape \(30,\)"),
    (np.array([["a", "b", "c"]] * 20), "coordinates must be numbers"),
    ("cloud.ply", "expected open3d.geometry.PointCloud"),
])
def test_wrong_shapes_and_types(golden_model, pair, bad, message):
    with pytest.raises(ValueError, match=message):
        golden_model.match(bad, pair[1])


def test_empty_tensor_point_cloud(golden_model, pair):
    with pytest.raises(ValueError, match="no 'positions'"):
        golden_model.match(o3d.t.geometry.PointCloud(), pair[1])


def test_millimetres_without_scale_warns(golden_model, pair):
    sparse = (pair[0][::40] * 1000, pair[1][::40] * 1000)
    with pytest.warns(UserWarning, match="looks like millimetres.*scale=0.001"):
        golden_model.match(*sparse)


def test_checkpoint_for_another_config_names_mismatching_keys(golden_state_dict):
    with pytest.raises(ValueError, match=r"does not match the 'kitti' model config \(missing: "
                                         r"backbone.encoder5_1.*wrong shape: .*pass the config"):
        o3d_geotr.load_model(golden_state_dict("3dmatch"), config="kitti")


def test_unknown_config_and_unreadable_checkpoint(tmp_path):
    with pytest.raises(ValueError, match="unknown model config 'indoor'; choose one of 3dmatch"):
        o3d_geotr.load_model({}, config="indoor")
    with pytest.raises(ValueError, match="checkpoint file not found"):
        o3d_geotr.load_model(str(tmp_path / "missing.pth"))
    junk = tmp_path / "junk.pth"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="cannot read checkpoint"):
        o3d_geotr.load_model(str(junk))


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a GPU")
def test_cuda_without_gpu(golden_state_dict):
    with pytest.raises(ValueError, match="no CUDA GPU"):
        o3d_geotr.load_model(golden_state_dict("3dmatch"), device="cuda")
