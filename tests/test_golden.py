"""Equality with the reference implementation on a real 3DMatch pair (../shared/reference/golden).

How rows are compared:
- Grid-subsampled stages come in the reference's hash-map row order; our pyramid sorts by voxel
  key. Point sets are compared by pairing rows by coordinates.
- Among neighbours at *exactly equal* float32 distance, which one the reference keeps at the
  neighbour limit (and which is "nearest" for upsampling) depends on its nanoflann tree walk
  and std::sort; GroupNorm then spreads any such difference to every feature. The network
  tests therefore run on the reference's stage points with neighbour tables in the reference's
  tie order: the golden tables for the crop, `nanoflann_oracle` (shown to reproduce the golden
  tables bit for bit) for the demo. Our own tables are tested to differ from the reference's
  only at such exact ties.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from nanoflann_oracle import reference_radius_neighbors
from o3d_geotr.ops.pyramid import PointPyramid, build_pyramid

LIMITS = [38, 36, 36, 38]
RADIUS, VOXEL, STAGES = 0.0625, 0.025, 4
FEATURE_RTOL = 1e-4
PAIRS = ["crop", "demo"]


def reference_order_pyramid(g: dict, tables: str) -> PointPyramid:
    points = [g[f"points_{i}"] for i in range(STAGES)]
    lengths = [g[f"lengths_{i}"] for i in range(STAGES)]
    if tables == "golden":
        return PointPyramid(points, lengths, [g[f"neighbors_{i}"] for i in range(STAGES)],
                            [g[f"subsampling_{i}"] for i in range(STAGES - 1)],
                            [g[f"upsampling_{i}"] for i in range(STAGES - 1)])
    r = [RADIUS * 2 ** i for i in range(STAGES)]
    nb = [reference_radius_neighbors(points[i], points[i], lengths[i], lengths[i], r[i], LIMITS[i])
          for i in range(STAGES)]
    sub = [reference_radius_neighbors(points[i + 1], points[i], lengths[i + 1], lengths[i], r[i], LIMITS[i])
           for i in range(STAGES - 1)]
    up = [reference_radius_neighbors(points[i], points[i + 1], lengths[i], lengths[i + 1], 2 * r[i],
                                     LIMITS[i + 1]) for i in range(STAGES - 1)]
    return PointPyramid(points, lengths, nb, sub, up)


def input_pyramid(g: dict) -> PointPyramid:
    points = np.concatenate([g["ref_points"], g["src_points"]])
    lengths = np.array([len(g["ref_points"]), len(g["src_points"])])
    return build_pyramid(points, lengths, STAGES, VOXEL, RADIUS, LIMITS)


@pytest.fixture(scope="module")
def outputs(golden_model, golden_vectors):
    """Model outputs on the reference-ordered pyramid of each golden pair."""
    cache = {}

    def get(name: str) -> dict:
        if name not in cache:
            g = golden_vectors(name)
            pyramid = reference_order_pyramid(g, "golden" if name == "crop" else "oracle")
            with torch.no_grad():
                cache[name] = golden_model.model(pyramid)
        return cache[name]
    return get


def row_relative_error(ours: np.ndarray, golden: np.ndarray) -> float:
    return float((np.linalg.norm(ours - golden, axis=1) / np.linalg.norm(golden, axis=1)).max())


def test_oracle_reproduces_reference_neighbour_tables(golden_vectors):
    g = golden_vectors("crop")
    pyramid = reference_order_pyramid(g, "oracle")
    for i in range(STAGES):
        np.testing.assert_array_equal(pyramid.neighbors[i], g[f"neighbors_{i}"])
    for i in range(STAGES - 1):
        np.testing.assert_array_equal(pyramid.subsampling[i], g[f"subsampling_{i}"])
        np.testing.assert_array_equal(pyramid.upsampling[i], g[f"upsampling_{i}"])


@pytest.mark.parametrize("name", PAIRS)
def test_pyramid_point_sets_equal(golden_vectors, name):
    g = golden_vectors(name)
    pyramid = input_pyramid(g)
    for i in range(STAGES):
        np.testing.assert_array_equal(pyramid.lengths[i], g[f"lengths_{i}"])
        ours, golden = pyramid.points[i], g[f"points_{i}"]
        distance, rows = cKDTree(ours).query(golden)
        assert distance.max() < 1e-6, f"stage {i}: a golden point has no twin"
        if i > 0:  # stage 0 is the input itself, which holds duplicate points
            assert len(np.unique(rows)) == len(golden), f"stage {i}: rows do not pair one to one"


def test_own_neighbour_tables_differ_only_at_exact_ties(golden_vectors):
    g = golden_vectors("crop")
    pyramid = input_pyramid(g)
    checked = {"neighbors": range(STAGES), "subsampling": range(STAGES - 1)}
    for kind, stages in checked.items():
        for i in stages:
            q_stage = i if kind == "neighbors" else i + 1
            q_rows = cKDTree(pyramid.points[q_stage]).query(g[f"points_{q_stage}"])[1]
            s_rows = cKDTree(pyramid.points[i]).query(g[f"points_{i}"])[1]
            pad = len(s_rows)
            golden = g[f"{kind}_{i}"]
            golden = np.where(golden < pad, s_rows[np.minimum(golden, pad - 1)], pad)
            ours = getattr(pyramid, kind)[i][q_rows]
            assert ours.shape == golden.shape
            queries, supports = g[f"points_{q_stage}"], pyramid.points[i]
            for row in np.nonzero((np.sort(ours, 1) != np.sort(golden, 1)).any(1))[0]:
                differing = set(ours[row]) ^ set(golden[row])
                d = [np.float32(np.sum((supports[j] - queries[row]) ** 2)) for j in differing]
                kept = ours[row][ours[row] < pad]
                cut = np.float32(np.sum((supports[kept[-1]] - queries[row]) ** 2))
                assert np.allclose(d, cut, rtol=1e-6), f"{kind}_{i} row {row} differs beyond a tie"


def test_pyramid_without_open3d_differs_only_at_exact_ties(golden_vectors, monkeypatch):
    """Where Open3D is not installed (an accelerator image) the neighbour searches run on
    scipy's KD-tree: the same points, and the same neighbour tables up to the order of
    neighbours at exactly the same float32 distance."""
    from o3d_geotr.ops import pyramid as pyramid_module
    g = golden_vectors("crop")
    with_open3d = input_pyramid(g)
    monkeypatch.setattr(pyramid_module, "o3d", None)
    without = input_pyramid(g)
    for i in range(STAGES):
        np.testing.assert_array_equal(without.points[i], with_open3d.points[i])
    tables = [("neighbors", i, i, i) for i in range(STAGES)] + \
        [("subsampling", i, i + 1, i) for i in range(STAGES - 1)] + \
        [("upsampling", i, i, i + 1) for i in range(STAGES - 1)]
    for kind, i, q_stage, s_stage in tables:
        ours, theirs = getattr(without, kind)[i], getattr(with_open3d, kind)[i]
        assert ours.shape == theirs.shape, kind
        queries, supports = with_open3d.points[q_stage], with_open3d.points[s_stage]
        pad = len(supports)
        np.testing.assert_array_equal(ours < pad, theirs < pad)
        rows, slots = np.nonzero(ours != theirs)
        ours_d = np.sum((supports[ours[rows, slots]] - queries[rows]) ** 2, axis=1, dtype=np.float32)
        theirs_d = np.sum((supports[theirs[rows, slots]] - queries[rows]) ** 2, axis=1, dtype=np.float32)
        np.testing.assert_allclose(ours_d, theirs_d, rtol=1e-6, err_msg=f"{kind}_{i} beyond a tie")


@pytest.mark.parametrize("name", PAIRS)
def test_backbone_transformer_and_fine_features(outputs, golden_vectors, name):
    g, out = golden_vectors(name), outputs(name)
    for side in ("ref", "src"):
        assert row_relative_error(out[f"{side}_feats_c_backbone"].numpy(),
                                  g[f"{side}_feats_c_backbone"]) <= FEATURE_RTOL
        assert row_relative_error(out[f"{side}_feats_c"].numpy(), g[f"{side}_feats_c"]) <= FEATURE_RTOL
        fine = out[side].feats_f.numpy()[g[f"{side}_feats_f_idx"]]
        assert row_relative_error(fine, g[f"{side}_feats_f_sub"]) <= FEATURE_RTOL
        np.testing.assert_array_equal(out[side].node_masks.numpy(), g[f"{side}_node_masks"])


@pytest.mark.parametrize("name", PAIRS)
def test_superpoint_correspondences_equal_as_a_set(outputs, golden_vectors, name):
    """On the demo the top-256 boundary is a near-tie (relative gap 6.5e-7 between ranks 256
    and 257): pairs whose golden score is within 1e-5 relative of the 256th may swap."""
    g, out = golden_vectors(name), outputs(name)
    ours = set(zip(out["ref_node_corr_indices"].tolist(), out["src_node_corr_indices"].tolist()))
    golden_pairs = list(zip(g["ref_node_corr_indices"].tolist(), g["src_node_corr_indices"].tolist()))
    golden = set(golden_pairs)
    assert len(ours) == len(golden) == 256
    boundary = g["node_corr_scores"][-1]
    may_swap = {p for p, s in zip(golden_pairs, g["node_corr_scores"]) if s <= boundary * (1 + 1e-5)}
    assert golden - ours <= may_swap
    score_of = dict(zip(zip(out["ref_node_corr_indices"].tolist(), out["src_node_corr_indices"].tolist()),
                        out["node_corr_scores"].tolist()))
    for pair, score in zip(golden_pairs, g["node_corr_scores"]):
        if pair in score_of:
            assert score_of[pair] == pytest.approx(score, rel=1e-4)


@pytest.mark.parametrize("name", PAIRS)
def test_fine_stage_from_golden_superpoint_correspondences(golden_model, outputs, golden_vectors, name):
    g, enc = golden_vectors(name), outputs(name)
    with torch.no_grad():
        fine = golden_model.model.match_points(
            enc, torch.from_numpy(g["ref_node_corr_indices"]), torch.from_numpy(g["src_node_corr_indices"]),
            torch.from_numpy(g["node_corr_scores"]))
    ours = fine["matching_scores"][:16].numpy()
    golden = g["matching_scores_first16"]
    for b in range(16):
        # Patch members at equal distance may be listed in another order: line up by index.
        cols = {}
        for side in ("ref", "src"):
            mine = fine[f"{side}_node_corr_knn_indices"][b].tolist()
            theirs = g[f"{side}_node_corr_knn_indices_first16"][b]
            assert sorted(mine) == sorted(theirs.tolist())
            cols[side] = [mine.index(i) for i in theirs] + [len(mine)]   # + dustbin
        lined_up = ours[b][np.ix_(cols["ref"], cols["src"])]
        masked = golden[b] == -1e12
        np.testing.assert_array_equal(lined_up == -1e12, masked)
        np.testing.assert_allclose(lined_up[~masked], golden[b][~masked], rtol=1e-4, atol=2e-4)
    for key in ("ref_corr_points", "src_corr_points"):
        assert fine[key].shape == g[key].shape
    ours_pairs = np.concatenate([fine["ref_corr_points"].numpy(), fine["src_corr_points"].numpy()], 1)
    golden_pairs = np.concatenate([g["ref_corr_points"], g["src_corr_points"]], 1)
    distance, rows = cKDTree(ours_pairs).query(golden_pairs)
    assert distance.max() < 1e-6 and len(np.unique(rows)) == len(golden_pairs)
    np.testing.assert_allclose(fine["corr_scores"].numpy()[rows], g["corr_scores"], rtol=1e-3, atol=1e-6)


@pytest.mark.parametrize("name,tolerance", [("crop", 1e-4), ("demo", 1e-3)])
def test_end_to_end_transform(outputs, golden_vectors, name, tolerance):
    g = golden_vectors(name)
    np.testing.assert_allclose(outputs(name)["estimated_transform"].numpy(), g["estimated_transform"],
                               atol=tolerance)


def test_production_path_on_crop_matches(golden_model, golden_vectors):
    """Input points -> our own pyramid (index tie-break) -> RegistrationResult, source = src."""
    import o3d_geotr
    g = golden_vectors("crop")
    result = o3d_geotr.registration_geotransformer(g["src_points"], g["ref_points"],
                                                   model=golden_model, voxel_size=None)
    np.testing.assert_allclose(np.asarray(result.transformation), g["estimated_transform"], atol=1e-4)
