"""Refinement: loop closures found from the optimised poses, registered by ICP."""
from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest
from conftest import require_shared
from scipy.spatial.transform import Rotation

from pipelines.reconstruction import load_config
from pipelines.reconstruction.icp import icp_diverged, multiscale_icp, truncated_cost
from pipelines.reconstruction.information import adjoint
from pipelines.reconstruction.motions import deviation
from pipelines.reconstruction.pair_cache import PairCache
from pipelines.reconstruction.pipeline import optimize_global_pose_graph
from pipelines.reconstruction.refinement import (REFINE_ITERATIONS, discover_loop_closures,
                                                 refine_pose_graph, refinement_scales)
from pipelines.reconstruction.registration import pair_verdict, verification_clouds

reg = o3d.pipelines.registration


def _room_corner(rng, offset: float) -> o3d.geometry.PointCloud:
    """Floor and two walls of a 2 m corner, shifted by `offset` along x, coloured."""
    faces = []
    for axis in range(3):
        points = rng.uniform(0, 2, (4000, 3))
        points[:, axis] = 0.0
        faces.append(points)
    points = np.concatenate(faces) + [offset, 0.0, 0.0]
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    cloud.colors = o3d.utility.Vector3dVector(rng.uniform(0, 1, points.shape))
    return cloud


def _graph(poses: list[np.ndarray], edges: list[tuple[int, int]]) -> reg.PoseGraph:
    graph = reg.PoseGraph()
    for pose in poses:
        graph.nodes.append(reg.PoseGraphNode(pose))
    for s, t in edges:
        graph.edges.append(reg.PoseGraphEdge(
            s, t, np.linalg.inv(poses[t]) @ poses[s], np.identity(6), uncertain=t != s + 1))
    return graph


def test_overlapping_pairs_without_an_edge_are_discovered():
    rng = np.random.default_rng(0)
    # fragment 2 is fragment 0's corner moved 1 m along x: it shares about a third of its
    # points (half the floor, half of one wall); fragment 1 lies 10 m away
    clouds = [_room_corner(rng, 0.0), _room_corner(rng, 10.0), _room_corner(rng, 1.0)]
    poses = [np.identity(4)] * 3
    chain = _graph(poses, [(0, 1), (1, 2)])
    loose = load_config(None, {"voxel_size": 0.05, "min_overlap_ratio": 0.2})
    assert discover_loop_closures(clouds, chain, loose) == [(0, 2)]
    assert discover_loop_closures(clouds, _graph(poses, [(0, 1), (1, 2), (0, 2)]), loose) == []
    strict = load_config(None, {"voxel_size": 0.05, "min_overlap_ratio": 0.5})
    assert discover_loop_closures(clouds, chain, strict) == []


def test_discovered_pairs_become_uncertain_icp_edges(tmp_path):
    rng = np.random.default_rng(1)
    clouds = [_room_corner(rng, 0.0), _room_corner(rng, 10.0), _room_corner(rng, 0.0)]
    paths = []
    for i, cloud in enumerate(clouds):
        paths.append(tmp_path / f"fragment_{i:03d}.ply")
        o3d.io.write_point_cloud(str(paths[-1]), cloud)
    # the optimised poses put fragment 2 2 cm off fragment 0; ICP must close the gap
    off = np.identity(4)
    off[:3, 3] = [0.02, -0.01, 0.01]
    optimized = _graph([np.identity(4), np.identity(4), off], [(0, 1), (1, 2)])
    config = load_config(None, {"voxel_size": 0.05, "icp_method": "point_to_plane"})
    refined, _ = refine_pose_graph(paths, clouds, optimized, config,
                                   PairCache(tmp_path / "cache"), [(0, 2)])
    assert [(e.source_node_id, e.target_node_id, e.uncertain) for e in refined.edges] == [
        (0, 1, False), (1, 2, False), (0, 2, True)]
    np.testing.assert_allclose(np.asarray(refined.edges[2].transformation), np.identity(4),
                               atol=2e-3)


def _evaluation(fitness: float, inlier_rmse: float) -> reg.RegistrationResult:
    result = reg.RegistrationResult()
    result.fitness, result.inlier_rmse = fitness, inlier_rmse
    return result


def test_icp_guard_weighs_inlier_share_and_residual_together():
    distance = 1.4 * 0.05 / 4   # the finest refinement scale
    # the demo's edge 0-1 (docs/design.md, "ICP divergence guard"): from a 27 mm-off start ICP
    # reached 2 mm, trading 0.15 % of fitness for a 20 % lower RMSE -- that is convergence
    start, converged = _evaluation(0.8800, 0.00662), _evaluation(0.8785, 0.00527)
    assert truncated_cost(converged, distance) < truncated_cost(start, distance)
    # losing a fifth of the inliers is worse, even at a lower residual
    assert truncated_cost(_evaluation(0.70, 0.004), distance) > truncated_cost(start, distance)
    assert truncated_cost(_evaluation(0.0, 0.0), distance) == pytest.approx(distance ** 2)


def test_icp_that_ends_near_its_start_has_converged_whatever_its_last_digits():
    """A synthetic room's fragment pair: from a back-end answer 2.9 mm off the truth, coloured
    ICP moved 4 mm (within a 1.25 cm voxel) to 1.6 mm off, at a truncated cost 6e-5 higher
    than the start's, as ICP from the truth itself reached. Kept, the start would have made
    the edge depend on which back-end answered. A result a few voxels away at a higher cost has
    slid off: that is divergence."""
    voxel = 0.0125
    assert not icp_diverged(1.6170e-4, 1.6171e-4, 0.004, voxel)
    assert icp_diverged(1.6170e-4, 1.6171e-4, 0.05, voxel)
    assert not icp_diverged(1.6170e-4, 1.2e-4, 0.05, voxel)      # lower cost: converged


def test_multiscale_icp_converges_or_stays_at_the_start_when_lost():
    rng = np.random.default_rng(2)
    corner = _room_corner(rng, 0.0)
    moved = np.identity(4)
    moved[:3, 3] = [0.03, -0.02, 0.01]
    scales = [0.05, 0.025, 0.0125]
    transformation, _, kept = multiscale_icp(corner, corner, scales, [50, 30, 14], moved,
                                             "point_to_plane")
    assert not kept
    np.testing.assert_allclose(transformation, np.identity(4), atol=2e-3)
    far = np.identity(4)
    far[:3, 3] = [10.0, 0.0, 0.0]   # no correspondence within reach: ICP is lost
    transformation, _, _ = multiscale_icp(corner, corner, scales, [50, 30, 14], far,
                                          "point_to_plane")
    np.testing.assert_allclose(transformation, far)


def test_edges_refine_from_their_own_motion_when_asked(tmp_path):
    """Two views of a plain floor with a right edge (identity) and a placement 36 cm off along
    it: ICP from the placement slides nowhere and ends off the truth; from the edge's own
    motion it stays on it."""
    rng = np.random.default_rng(2)
    floors = [np.c_[rng.uniform(0, 3, (6000, 2)), np.zeros(6000)] for _ in range(2)]
    clouds = [o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points)) for points in floors]
    paths = []
    for i, cloud in enumerate(clouds):
        paths.append(tmp_path / f"fragment_{i:03d}.ply")
        o3d.io.write_point_cloud(str(paths[-1]), cloud)
    off = np.identity(4)
    off[:3, 3] = [0.3, 0.2, 0.0]
    optimized = reg.PoseGraph()
    for pose in (np.identity(4), off):
        optimized.nodes.append(reg.PoseGraphNode(pose))
    optimized.edges.append(reg.PoseGraphEdge(0, 1, np.identity(4), np.identity(6), uncertain=True))
    config = load_config(None, {"voxel_size": 0.05, "icp_method": "point_to_plane"})
    cache = PairCache(tmp_path / "cache")
    from_poses, _ = refine_pose_graph(paths, clouds, optimized, config, cache)
    from_edges, _ = refine_pose_graph(paths, clouds, optimized, config, cache, from_edges=True)
    np.testing.assert_allclose(np.asarray(from_edges.edges[0].transformation), np.identity(4),
                               atol=2e-3)
    assert np.linalg.norm(np.asarray(from_poses.edges[0].transformation)[:3, 3]) > 0.05


def _real_fragments_0_1_4(tmp_path):
    """Real 3DMatch redkitchen fragments 0, 1, 4 (../shared's validation pairs 0-1 and 0-4),
    written as PLY files, and their true poses (fragment 0's frame)."""
    folders = [require_shared("data", "real_validation", f"7-scenes-redkitchen_0-{k}")
               for k in (1, 4)]
    points = [np.load(folders[0] / "target.npy")] + [np.load(f / "source.npy") for f in folders]
    poses = [np.identity(4)] + [np.loadtxt(f / "gt.txt") for f in folders]
    clouds, paths = [], []
    for i, array in enumerate(points):
        clouds.append(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(array)))
        paths.append(tmp_path / f"cloud_bin_{i}.ply")
        o3d.io.write_point_cloud(str(paths[-1]), clouds[-1])
    return clouds, paths, poses


def test_refinement_from_the_placement_ends_where_it_ends_whatever_the_start(tmp_path):
    """Fragment folders' last pass (pipeline `refine_from_placement`): two placements of the
    same three real fragments, each fragment up to 1.5 cm per axis and a degree from the
    truth, as two back-ends' answers are (4-6 cm apart by `deviation`), each with edges 0-1
    and 0-4 only. The pass finds the pair 1-4 they overlap on, and after ICP from each
    placement and the optimisation the two end within a millimetre of each other (0.02-0.05
    mm on this data)."""
    clouds, paths, truth = _real_fragments_0_1_4(tmp_path)
    config = load_config(None, {"icp_method": "point_to_plane"})
    centres = [np.asarray(c.get_center()) for c in clouds]
    rng = np.random.default_rng(4)
    ends, starts = [], []
    for start in range(2):
        poses = [truth[0]] + [_nudged(pose, rng) for pose in truth[1:]]
        placed = _graph(poses, [(1, 0), (2, 0)])
        added = discover_loop_closures(clouds, placed, config)
        assert added == [(1, 2)]
        refined, _ = refine_pose_graph(paths, clouds, placed, config,
                                       PairCache(tmp_path / f"cache{start}"), added)
        ended = optimize_global_pose_graph(refined, config, fragment_folder=True)
        starts.append(poses)
        ends.append([np.linalg.inv(np.asarray(ended.nodes[0].pose)) @ np.asarray(n.pose)
                     for n in ended.nodes])
    for k in (1, 2):
        assert deviation(starts[0][k], starts[1][k], centres[k]) > 0.01
        assert deviation(ends[0][k], ends[1][k], centres[k]) < 0.001


def _nudged(pose: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """`pose` moved by up to 1.5 cm along each axis and turned by about a degree."""
    axis = rng.normal(size=3)
    nudge = np.identity(4)
    nudge[:3, :3] = Rotation.from_rotvec(np.radians(1.0) * axis / np.linalg.norm(axis)).as_matrix()
    nudge[:3, 3] = rng.uniform(-0.015, 0.015, 3)
    return nudge @ pose


def test_a_fragment_folders_solve_does_not_depend_on_the_fragments_frames(tmp_path):
    """Three real fragments with ICP edges that disagree by centimetres (refined from the
    truth), solved once in their own frames and once with each fragment moved by a random
    rotation and up to 3 m (edges and their information carried into the new frames
    exactly): a fragment folder's solve weighs the information where Open3D measures the
    residual, and ends at the same relative poses (within 0.1 mm, the node poses' rounding);
    weighed as stored, as an RGB-D sequence's graph is, the frames move the result by about a
    centimetre (0.9-1.6 cm here)."""
    clouds, _, truth = _real_fragments_0_1_4(tmp_path)
    config = load_config(None, {"icp_method": "point_to_plane"})
    voxel = config.registration.voxel_size
    verification = verification_clouds(clouds, voxel)
    rng = np.random.default_rng(7)
    moves = [_moved_anywhere(rng) for _ in clouds]
    own, moved = reg.PoseGraph(), reg.PoseGraph()
    for pose, move in zip(truth, moves):
        own.nodes.append(reg.PoseGraphNode(pose))
        moved.nodes.append(reg.PoseGraphNode(pose @ np.linalg.inv(move)))
    for s, t in ((1, 0), (2, 0), (2, 1)):
        start = np.linalg.inv(truth[t]) @ truth[s]
        edge, _, _ = multiscale_icp(clouds[s], clouds[t], refinement_scales(voxel),
                                    REFINE_ITERATIONS, start, "point_to_plane")
        hessian = pair_verdict(verification[s], verification[t], edge, voxel)[0]
        back = np.linalg.inv(adjoint(moves[t]))
        own.edges.append(reg.PoseGraphEdge(s, t, edge, hessian, uncertain=True))
        moved.edges.append(reg.PoseGraphEdge(s, t, moves[t] @ edge @ np.linalg.inv(moves[s]),
                                             back.T @ hessian @ back, uncertain=True))
    centres = [np.asarray(c.get_center()) for c in clouds]
    for fragment_folder, agree in ((True, lambda gap: gap < 1e-4), (False, lambda gap: gap > 5e-3)):
        a = optimize_global_pose_graph(own, config, fragment_folder)
        b = optimize_global_pose_graph(moved, config, fragment_folder)
        gaps = []
        for s, t in ((1, 0), (2, 0), (2, 1)):
            in_own = np.linalg.inv(np.asarray(a.nodes[t].pose)) @ np.asarray(a.nodes[s].pose)
            in_moved = np.linalg.inv(np.asarray(b.nodes[t].pose)) @ np.asarray(b.nodes[s].pose)
            gaps.append(deviation(in_own, np.linalg.inv(moves[t]) @ in_moved @ moves[s],
                                  centres[s]))
        assert agree(max(gaps)), (fragment_folder, gaps)


def _moved_anywhere(rng: np.random.Generator) -> np.ndarray:
    """A uniformly random rotation and a translation of up to 3 m per axis."""
    move = np.identity(4)
    move[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    move[:3, 3] = rng.uniform(-3.0, 3.0, 3)
    return move
