"""Point-to-plane edge information: what a pair constrains, and what the pose graph does
with it."""
from __future__ import annotations

import numpy as np
import open3d as o3d
from scipy.optimize import minimize
from scipy.spatial.transform import Rotation

from pipelines.reconstruction.config import load_config
from pipelines.reconstruction.fragments import optimize_fragment_pose_graph
from pipelines.reconstruction.information import (edge_information, point_to_plane_hessian,
                                                  pose_graph_information)
from pipelines.reconstruction.motions import twist_motion
from pipelines.reconstruction.optimization import optimize_pose_graph

reg = o3d.pipelines.registration


def _cloud(points: np.ndarray, normals: np.ndarray) -> o3d.geometry.PointCloud:
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    cloud.normals = o3d.utility.Vector3dVector(normals)
    return cloud


def _wall(rng, count: int = 1000) -> o3d.geometry.PointCloud:
    points = rng.uniform(-1, 1, (count, 3))
    points[:, 2] = 1.5
    return _cloud(points, np.tile([0.0, 0.0, 1.0], (count, 1)))


def _box_corner(rng, count: int = 300) -> o3d.geometry.PointCloud:
    """Three orthogonal faces: every motion changes some residual."""
    faces = []
    for axis in range(3):
        points = rng.uniform(0, 1, (count, 3))
        points[:, axis] = 0.0
        normals = np.zeros((count, 3))
        normals[:, axis] = 1.0
        faces.append((points, normals))
    return _cloud(np.concatenate([f[0] for f in faces]), np.concatenate([f[1] for f in faces]))


def test_hessian_matches_the_per_correspondence_formula():
    rng = np.random.default_rng(0)
    target = _box_corner(rng)
    source = o3d.geometry.PointCloud(target)
    motion = np.identity(4)
    motion[:3, 3] = [0.004, -0.003, 0.002]
    hessian, matched = point_to_plane_hessian(source, target, motion, 0.05)
    moved = np.asarray(source.points) + motion[:3, 3]
    points, normals = np.asarray(target.points), np.asarray(target.normals)
    expected = np.zeros((6, 6))
    for point in moved:  # nearest target point, by brute force
        j = np.argmin(np.linalg.norm(points - point, axis=1))
        row = np.concatenate([np.cross(points[j], normals[j]), normals[j]])
        expected += np.outer(row, row)
    assert matched == len(moved)
    np.testing.assert_allclose(hessian, expected, rtol=1e-9, atol=1e-9)


def test_a_wall_pins_only_its_normal_while_open3d_pins_every_translation():
    rng = np.random.default_rng(1)
    wall = _wall(rng)
    information, matched = edge_information(wall, wall, np.identity(4), 0.05)
    assert matched == 1000
    translation = information[3:, 3:]
    np.testing.assert_allclose(np.diag(translation), [1.0, 1.0, 1001.0])  # slides: regulariser only
    open3d = np.asarray(reg.get_information_matrix_from_point_clouds(wall, wall, 0.05,
                                                                    np.identity(4)))
    np.testing.assert_allclose(np.diag(open3d)[3:], [1000.0] * 3)


def test_no_correspondences_gives_the_regulariser_alone():
    rng = np.random.default_rng(2)
    wall = _wall(rng)
    far = np.identity(4)
    far[2, 3] = 5.0
    information, matched = edge_information(wall, wall, far, 0.05)
    assert matched == 0
    np.testing.assert_array_equal(information, np.identity(6))


def test_the_pose_graph_takes_a_slide_from_the_edge_that_sees_it():
    """Two edges between the same nodes: a big wall pair that says "no slide" and a small
    corner pair that says "slid 10 cm along the wall". With point-to-plane information the
    optimum slides: the wall knows nothing about it."""
    rng = np.random.default_rng(3)
    wall, corner = _wall(rng), _box_corner(rng)
    slid = np.identity(4)
    slid[0, 3] = 0.1

    def optimised_slide(wall_information: np.ndarray, corner_information: np.ndarray) -> float:
        graph = reg.PoseGraph()
        graph.nodes.append(reg.PoseGraphNode(np.identity(4)))
        graph.nodes.append(reg.PoseGraphNode(np.identity(4)))
        graph.edges.append(reg.PoseGraphEdge(0, 1, np.identity(4), wall_information,
                                             uncertain=False))
        graph.edges.append(reg.PoseGraphEdge(0, 1, slid, corner_information, uncertain=False))
        optimised = optimize_pose_graph(graph, 0.07, 5.0)
        source_to_target = np.linalg.inv(optimised.nodes[1].pose) @ optimised.nodes[0].pose
        return float(source_to_target[0, 3])

    plane = optimised_slide(edge_information(wall, wall, np.identity(4), 0.05)[0],
                            edge_information(corner, corner, np.identity(4), 0.05)[0])
    assert abs(plane - 0.1) < 0.005


def _disagreeing_edges() -> tuple[list[np.ndarray], list[np.ndarray], np.ndarray]:
    """Two edges node 1 -> node 0, metres from the origin, that disagree, with different
    Hessians (of a motion in the target's coordinates: X_t^-1 X_s = exp(e) T); and the pose
    of node 1 minimising sum e^T H e (node 0 at the identity)."""
    rng = np.random.default_rng(4)
    first = twist_motion([0.3, 0.1, 0.2, 1.0, 0.5, 0.2])
    second = twist_motion([0.02, -0.03, 0.01, 0.05, -0.04, 0.03]) @ first
    hessians = []
    for _ in range(2):
        a = rng.normal(size=(6, 6))
        hessians.append(a @ a.T + 0.1 * np.identity(6))

    def cost(x: np.ndarray) -> float:
        pose = twist_motion(x)
        total = 0.0
        for measured, hessian in zip((first, second), hessians):
            error = pose @ np.linalg.inv(measured)   # exp(e), e in the target's coordinates
            e = np.concatenate([Rotation.from_matrix(error[:3, :3]).as_rotvec(), error[:3, 3]])
            total += e @ hessian @ e
        return total
    start = np.concatenate([Rotation.from_matrix(first[:3, :3]).as_rotvec(), first[:3, 3]])
    best = minimize(cost, start, method="BFGS", options={"gtol": 1e-12}).x
    return [first, second], hessians, twist_motion(best)


def _two_node_graph(measured: list[np.ndarray], informations: list[np.ndarray]
                    ) -> reg.PoseGraph:
    graph = reg.PoseGraph()
    graph.nodes.append(reg.PoseGraphNode(np.identity(4)))
    graph.nodes.append(reg.PoseGraphNode(measured[0]))
    for transformation, information in zip(measured, informations):
        graph.edges.append(reg.PoseGraphEdge(1, 0, transformation, information, uncertain=False))
    return graph


def test_open3d_weighs_pose_graph_information_as_the_hessian_says():
    """With `pose_graph_information` Open3D's optimum is the minimum of sum e^T H e; with
    the raw Hessians (as Open3D's reconstruction system) it is 9 mm off."""
    measured, hessians, expected = _disagreeing_edges()

    def open3d_optimum(informations: list[np.ndarray]) -> np.ndarray:
        return np.asarray(optimize_pose_graph(_two_node_graph(measured, informations),
                                              0.07, 5.0).nodes[1].pose)
    converted = open3d_optimum([pose_graph_information(h, t)
                                for h, t in zip(hessians, measured)])
    np.testing.assert_allclose(converted, expected, atol=1e-3)  # Open3D linearises
    raw = open3d_optimum(hessians)
    assert np.abs(raw - expected).max() > 0.01   # 19e-3 (8.6 mm in translation)


def test_fragment_optimisation_weighs_stored_hessians_in_open3d_convention():
    """The "fragments" stage stores target-side Hessians on its edges (as Open3D's
    reconstruction system) and optimises with them converted: the optimum is the Hessians'
    one, and the result's edges keep the stored Hessians."""
    measured, hessians, expected = _disagreeing_edges()
    config = load_config(None, {"depth_diff_max": 0.07, "preference_loop_closure_odometry": 0.1,
                                "edge_prune_threshold": 0.25})
    graph = _two_node_graph(measured, hessians)
    optimized = optimize_fragment_pose_graph(graph, config)
    np.testing.assert_allclose(np.asarray(optimized.nodes[1].pose), expected, atol=1e-3)
    for edge, hessian in zip(optimized.edges, hessians):
        np.testing.assert_array_equal(np.asarray(edge.information), hessian)
    np.testing.assert_array_equal(np.asarray(graph.nodes[1].pose), measured[0])  # unchanged


def test_pair_verdict_tells_a_sliding_plane_from_a_pinned_corner():
    """One plane constrains only 3 of 6 motion directions (weakest: 0); three walls of a
    corner pin all 6. Both align perfectly (no residual)."""
    from pipelines.reconstruction.registration import pair_verdict, verification_clouds
    plane = np.c_[np.random.default_rng(0).uniform(0, 2, (4000, 2)), np.zeros(4000)]
    corner = np.concatenate([plane, plane[:, [0, 2, 1]], plane[:, [2, 0, 1]]])
    weakest = {}
    for name, points in (("plane", plane), ("corner", corner)):
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
        source, target = verification_clouds([cloud, cloud], 0.05)
        _, overlap, verdict = pair_verdict(source, target, np.identity(4), 0.05)
        assert overlap == 1.0 and verdict["inlier_rmse"] == 0.0
        weakest[name] = verdict["weakest_direction"]
    assert weakest["plane"] < 1e-6 < 0.01 < weakest["corner"]


def test_the_weak_edge_rule_calls_a_sliding_answer_a_guess():
    """The verdict of a plane on a plane fails `min_weakest_direction` (it could slide: a
    guess, not an edge); the corner's passes; an ambiguous answer is a guess too, and 0
    turns the sliding rule off."""
    from pipelines.reconstruction.config import load_config
    from pipelines.reconstruction.registration import (pair_verdict, verification_clouds,
                                                       weak_edge_verdict)
    plane = np.c_[np.random.default_rng(0).uniform(0, 2, (4000, 2)), np.zeros(4000)]
    corner = np.concatenate([plane, plane[:, [0, 2, 1]], plane[:, [2, 0, 1]]])
    shift = np.identity(4)
    shift[:3, 3] = [0.5, 0.0, 0.0]
    config = load_config(None, {"voxel_size": 0.05})
    verdicts = {}
    for name, points in (("plane", plane), ("corner", corner)):
        moved = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points - shift[:3, 3]))
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
        source, target = verification_clouds([moved, cloud], 0.05)
        _, overlap, verdict = pair_verdict(source, target, shift, 0.05)    # aligns them exactly
        verdicts[name] = {"transformation": shift, "overlap": overlap, **verdict}
    kept, reason, guess = weak_edge_verdict(verdicts["plane"], config)
    assert not kept and guess == "sliding" and reason.startswith("sliding")
    assert weak_edge_verdict(verdicts["plane"], config.replace(min_weakest_direction=0.0))[0]
    assert weak_edge_verdict(verdicts["corner"], config) == (True, "overlap 1.000", "")
    kept, reason, guess = weak_edge_verdict({**verdicts["corner"], "ambiguity": 0.9}, config)
    assert not kept and guess == "ambiguous" and reason.startswith("ambiguous")
    assert not weak_edge_verdict({**verdicts["corner"], "overlap": 0.01}, config).guess
