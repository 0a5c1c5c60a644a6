"""The sparse pose-graph solver reaches Open3D's optimum (its dense solver, run to convergence)."""
from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest

from pipelines.reconstruction.motions import twist_motion
from pipelines.reconstruction.sparse_optimization import (edge_residuals,
                                                          optimize_pose_graph_sparse)
from pipelines.synthetic.pose_graphs import noisy_pose_graph, random_motion, random_trajectory

reg = o3d.pipelines.registration


def _random_graph(nodes: int, loops: int, seed: int) -> reg.PoseGraph:
    """A trajectory chain plus `loops` random long edges, 1 cm / 10 mrad noise on every edge,
    nodes started 2 cm / 20 mrad off."""
    rng = np.random.default_rng(seed)
    truth = random_trajectory(rng, nodes, 0.05)
    pairs = [(i, i + 1) for i in range(nodes - 1)]
    pairs += [tuple(sorted(rng.choice(nodes, 2, replace=False))) for _ in range(loops)]
    return noisy_pose_graph(rng, truth, pairs, edge_noise=0.01, node_noise=0.02,
                            min_information=10.0)


def _open3d_converged(graph: reg.PoseGraph) -> reg.PoseGraph:
    """Open3D's dense Levenberg-Marquardt with its stopping thresholds at 1e-14."""
    result = reg.PoseGraph(graph)
    criteria = reg.GlobalOptimizationConvergenceCriteria()
    criteria.max_iteration = 1000
    criteria.min_relative_increment = criteria.min_relative_residual_increment = 1e-14
    criteria.min_right_term = criteria.min_residual = 1e-14
    option = reg.GlobalOptimizationOption(max_correspondence_distance=1.0,
                                          edge_prune_threshold=0.0,
                                          preference_loop_closure=1.0, reference_node=0)
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        reg.global_optimization(result, reg.GlobalOptimizationLevenbergMarquardt(), criteria,
                                option)
    return result


@pytest.mark.parametrize("nodes, loops, seed", [(2, 0, 0), (40, 8, 1), (150, 30, 2)])
def test_sparse_solver_reaches_open3d_optimum(nodes, loops, seed):
    """Same node poses as Open3D's solver within 1e-7 (rotation entries / metres; both
    round to 1e-9), node 0 unmoved."""
    graph = _random_graph(nodes, loops, seed)
    expected = _open3d_converged(graph)
    result = optimize_pose_graph_sparse(graph)
    for got, want in zip(result.nodes, expected.nodes):
        np.testing.assert_allclose(np.asarray(got.pose), np.asarray(want.pose), atol=1e-7)
    np.testing.assert_array_equal(np.asarray(result.nodes[0].pose), np.identity(4))
    assert len(result.edges) == len(graph.edges)


def test_reference_node_stays_where_it_was():
    graph = _random_graph(30, 5, 3)
    result = optimize_pose_graph_sparse(graph, reference_node=7)
    np.testing.assert_allclose(np.asarray(result.nodes[7].pose),
                               np.asarray(graph.nodes[7].pose), atol=1e-9)
    relative = [np.linalg.inv(np.asarray(result.nodes[7].pose)) @ np.asarray(node.pose)
                for node in result.nodes]
    anchored = optimize_pose_graph_sparse(graph)
    relative_anchored = [np.linalg.inv(np.asarray(anchored.nodes[7].pose)) @ np.asarray(n.pose)
                         for n in anchored.nodes]
    np.testing.assert_allclose(relative, relative_anchored, atol=1e-7)


def test_jacobian_is_the_derivative_of_the_residual():
    """Analytic Jacobian of the residual against central differences of left motions of
    the source (and, negated, of the target) pose."""
    rng = np.random.default_rng(4)
    poses = np.array([random_motion(rng, 0.5), random_motion(rng, 0.5)])
    inverse = np.linalg.inv(random_motion(rng, 0.1) @ np.linalg.inv(poses[1]) @ poses[0])[None]
    sources, targets = np.array([0]), np.array([1])
    _, jacobian = edge_residuals(poses, sources, targets, inverse)
    step = 1e-6
    for node, sign in ((0, 1.0), (1, -1.0)):
        numeric = np.zeros((6, 6))
        for k in range(6):
            twist = np.zeros(6)
            twist[k] = step
            moved = []
            for delta in (twist, -twist):
                shifted = poses.copy()
                shifted[node] = twist_motion(delta) @ poses[node]
                moved.append(edge_residuals(shifted, sources, targets, inverse)[0][0])
            numeric[:, k] = (moved[0] - moved[1]) / (2 * step)
        np.testing.assert_allclose(sign * jacobian[0], numeric, atol=1e-6)


def test_uncertain_edges_are_refused():
    graph = _random_graph(5, 0, 5)
    graph.edges.append(reg.PoseGraphEdge(0, 3, np.identity(4), np.identity(6), uncertain=True))
    with pytest.raises(ValueError, match="certain edges only"):
        optimize_pose_graph_sparse(graph)


def test_a_node_without_edges_stays_and_the_rest_is_solved():
    graph = _random_graph(20, 4, 6)
    expected = _open3d_converged(graph)
    lonely = np.identity(4)
    lonely[:3, 3] = [5.0, 0.0, 0.0]
    graph.nodes.append(reg.PoseGraphNode(lonely))
    result = optimize_pose_graph_sparse(graph)
    np.testing.assert_allclose(np.asarray(result.nodes[-1].pose), lonely)
    for got, want in zip(result.nodes, expected.nodes):
        np.testing.assert_allclose(np.asarray(got.pose), np.asarray(want.pose), atol=1e-7)


def test_reference_node_must_exist():
    with pytest.raises(ValueError, match="reference_node 30 is not a node"):
        optimize_pose_graph_sparse(_random_graph(30, 0, 7), reference_node=30)
