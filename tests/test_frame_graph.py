"""Frame-level pose graph: edges re-expressed between anchor frames, fragments that bend."""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
from scipy.spatial.transform import Rotation

from conftest import blank_depth
from pipelines.io_formats import read_camera_poses_log
from pipelines.reconstruction.config import load_config
from pipelines.reconstruction.frame_level import (BOUNDARY_ODOMETRY_SHARE, FRAME_PAIR_SPACING,
                                                  FRAME_PAIRS_PER_EDGE, FramePair, FramePairICP,
                                                  anchor_frame, frame_pair_candidates,
                                                  frame_pose_graph,
                                                  optimize_frame_pose_graph, reexpress_edge)
from pipelines.reconstruction.inputs import discover_rgbd_sequence
from pipelines.reconstruction.odometry import transform_deviation
from pipelines.reconstruction.information import point_to_plane_hessian, pose_graph_information
from pipelines.reconstruction.motions import twist_motion

reg = o3d.pipelines.registration
FRAMES = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "rgbd_frames"


def _pose(rng, translation_scale: float = 1.0, rotation_scale: float = 0.5) -> np.ndarray:
    rotation = rng.normal(0, rotation_scale, 3)
    return twist_motion(np.concatenate([rotation, rng.normal(0, translation_scale, 3)]))


def _cloud(points: np.ndarray, normals: np.ndarray | None = None) -> o3d.geometry.PointCloud:
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    if normals is not None:
        cloud.normals = o3d.utility.Vector3dVector(normals)
    return cloud


def test_reexpressed_edge_is_the_pair_seen_from_the_anchor_cameras():
    """The re-expressed edge equals the edge computed from scratch with both clouds in
    their anchor cameras' coordinates: transformation and (Open3D-convention) information."""
    rng = np.random.default_rng(0)
    target_points = rng.uniform(-1, 1, (500, 3))
    normals = rng.normal(size=(500, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    transformation = _pose(rng, 0.1)
    source_points = (target_points - transformation[:3, 3]) @ transformation[:3, :3]
    source_points += rng.normal(0, 0.002, source_points.shape)
    source_frame, target_frame = _pose(rng), _pose(rng)
    hessian, matched = point_to_plane_hessian(_cloud(source_points), _cloud(target_points, normals),
                                              transformation, 0.02)
    moved, information = reexpress_edge(transformation, hessian, source_frame, target_frame)

    def in_camera(points: np.ndarray, frame: np.ndarray) -> np.ndarray:
        return (points - frame[:3, 3]) @ frame[:3, :3]
    direct, matched_direct = point_to_plane_hessian(
        _cloud(in_camera(source_points, source_frame)),
        _cloud(in_camera(target_points, target_frame), normals @ target_frame[:3, :3]),
        moved, 0.02)
    expected = pose_graph_information(direct, moved)
    assert matched == matched_direct == 500
    np.testing.assert_allclose(information, expected, rtol=1e-9,
                               atol=1e-9 * np.abs(expected).max())
    np.testing.assert_allclose(moved, np.linalg.inv(target_frame) @ transformation @ source_frame)


def _chain(poses: list[np.ndarray], information: np.ndarray) -> reg.PoseGraph:
    """A fragment graph: nodes `poses`, consecutive edges that agree with them."""
    graph = reg.PoseGraph()
    for pose in poses:
        graph.nodes.append(reg.PoseGraphNode(pose))
    for i in range(len(poses) - 1):
        graph.edges.append(reg.PoseGraphEdge(i, i + 1, np.linalg.inv(poses[i + 1]) @ poses[i],
                                             information, uncertain=False))
    return graph


def _frame_poses(graph: reg.PoseGraph) -> list[np.ndarray]:
    return [np.asarray(node.pose) for node in graph.nodes]


def test_stiff_fragments_reproduce_the_fragment_level_optimum():
    rng = np.random.default_rng(1)
    inner = [_chain([np.identity(4)] + [_pose(rng, 0.3) for _ in range(4)],
                    np.diag(rng.uniform(1e3, 1e4, 6))) for _ in range(3)]
    fragments = reg.PoseGraph()
    placements = [np.identity(4), _pose(rng), _pose(rng)]
    for pose in placements:
        fragments.nodes.append(reg.PoseGraphNode(pose))
    converted = reg.PoseGraph(fragments)    # the fragment-level problem, Open3D's convention
    for s, t in [(0, 1), (1, 2), (0, 2)]:   # the loop disagrees with the chain by a few cm
        measured = _pose(np.random.default_rng(s + 3 * t), 0.03, 0.02) @ np.linalg.inv(
            placements[t]) @ placements[s]
        spd = rng.normal(size=(6, 6))
        hessian = spd @ spd.T + np.identity(6)
        fragments.edges.append(reg.PoseGraphEdge(s, t, measured, hessian, uncertain=False))
        converted.edges.append(reg.PoseGraphEdge(s, t, measured,
                                                 pose_graph_information(hessian, measured),
                                                 uncertain=False))
    optimum = optimize_frame_pose_graph(converted)
    anchors = [(4, 0), (2, 3), (1, 4)]
    # started 1-2 cm away, so the frame-level fit has to find the optimum itself
    start = reg.PoseGraph(fragments)
    for k, node in enumerate(start.nodes):
        if k:
            node.pose = _pose(np.random.default_rng(10 + k), 0.01, 0.01) @ optimum.nodes[k].pose
    frames = optimize_frame_pose_graph(frame_pose_graph(inner, start, anchors, stiffness=1e4))
    expected = [np.asarray(f.pose) @ np.asarray(n.pose)
                for f, graph in zip(optimum.nodes, inner) for n in graph.nodes]
    np.testing.assert_allclose(np.stack(_frame_poses(frames)), np.stack(expected), atol=5e-4)
    # soft fragments give up their shape to the disagreeing edges: a different solution
    soft = optimize_frame_pose_graph(frame_pose_graph(inner, start, anchors, stiffness=1e-3))
    assert np.abs(np.stack(_frame_poses(soft)) - np.stack(expected)).max() > 1e-3


def _line(n: int, start: int) -> list[np.ndarray]:
    poses = []
    for i in range(start, start + n):
        pose = np.identity(4)
        pose[0, 3] = 0.1 * i
        poses.append(pose)
    return poses


def test_a_fragment_bends_where_its_odometry_erred():
    truth = _line(20, 0)
    information = np.identity(6) * 1e4
    first = _chain([np.linalg.inv(truth[0]) @ p for p in truth[:10]], information)
    kinked = [np.linalg.inv(truth[10]) @ p for p in truth[10:]]
    for pose in kinked[5:]:                 # odometry slid 5 cm sideways at step 4 -> 5,
        pose[1, 3] += 0.05
    second = _chain(kinked, information)
    second.edges[4].information = information @ np.diag([1, 1, 1, 1, 0.01, 1])  # weakly held
    fragments = reg.PoseGraph()
    fragments.nodes.append(reg.PoseGraphNode(truth[0]))
    fragments.nodes.append(reg.PoseGraphNode(truth[10]))
    # fragment edges, true where their anchor frames are: odometry (fragment 0's end and
    # fragment 1's start overlap) and a loop closure (fragment 1's end sees fragment 0's start)
    for s, t, a, b in [(0, 1, 9, 0), (1, 0, 9, 0)]:
        inner = ([first, second][s].nodes[a].pose, [first, second][t].nodes[b].pose)
        true_frames = np.linalg.inv(truth[10 * t + b]) @ truth[10 * s + a]
        measured = inner[1] @ true_frames @ np.linalg.inv(inner[0])
        fragments.edges.append(reg.PoseGraphEdge(s, t, measured, information, uncertain=False))
    graph = frame_pose_graph([first, second], fragments, [(9, 0), (9, 0)])
    rigid_error = np.linalg.norm(np.asarray(graph.nodes[19].pose)[:3, 3] - truth[19][:3, 3])
    bent = optimize_frame_pose_graph(graph)
    errors = [np.linalg.norm(np.asarray(node.pose)[:3, 3] - pose[:3, 3])
              for node, pose in zip(bent.nodes, truth)]
    assert rigid_error > 0.049
    assert max(errors[:15]) < 0.02 and errors[19] < 0.01


def _three_points_ahead():
    """PrimeSense intrinsics, three points 1.5-2 m ahead of the identity camera, and a
    camera looking the other way."""
    intrinsic = o3d.camera.PinholeCameraIntrinsic(
        o3d.camera.PinholeCameraIntrinsicParameters.PrimeSenseDefault)
    ahead = np.array([[0.0, 0.0, 2.0], [0.1, 0.0, 2.0], [0.0, 0.1, 1.5]])
    looking_back = np.identity(4)
    looking_back[:3, :3] = Rotation.from_euler("y", 180, degrees=True).as_matrix()
    return intrinsic, ahead, looking_back


def test_anchor_is_the_camera_that_sees_most_of_the_overlap():
    intrinsic, ahead, looking_back = _three_points_ahead()
    too_close = np.identity(4)
    too_close[2, 3] = 1.9                   # points 0.1 m ahead: below depth_min
    cameras = [looking_back, too_close, np.identity(4), looking_back]
    assert anchor_frame(ahead, cameras, intrinsic, 0.3, 3.0) == 2
    assert anchor_frame(ahead, cameras[:2] + cameras[3:], intrinsic, 0.3, 3.0) == 1


def test_odometry_between_fragments_is_a_weak_link_from_last_to_first_frame():
    information = np.identity(6) * 1e4
    fragments = [_chain(_line(3, 3 * k), information) for k in range(3)]
    placements = reg.PoseGraph()
    for k in range(3):
        placements.nodes.append(reg.PoseGraphNode(np.identity(4)))
    step = np.linalg.inv(_line(1, 3)[0]) @ _line(1, 2)[0]
    graph = frame_pose_graph(fragments, placements, [], [(0, step, information),
                                                         (1, step, information)])
    links = [(e.source_node_id, e.target_node_id, np.asarray(e.information))
             for e in graph.edges][-2:]
    assert [(s, t) for s, t, _ in links] == [(2, 3), (5, 6)]
    for _, _, weak in links:
        np.testing.assert_allclose(weak, BOUNDARY_ODOMETRY_SHARE
                                   * pose_graph_information(information, step))


def test_every_frame_edge_has_open3d_convention_information():
    """The fragments' own edges and the links between fragments carry target-side
    Hessians (RGB-D odometry, ICP); in the frame graph they are converted, like the
    re-expressed fragment edges, to Open3D's source-side residual."""
    rng = np.random.default_rng(7)
    poses = [np.identity(4)] + [_pose(rng, 1.0) for _ in range(2)]
    factor = rng.normal(size=(6, 6))
    information = factor @ factor.T + np.identity(6)
    fragments = [_chain(poses, information), _chain(poses, information)]
    placements = reg.PoseGraph()
    for _ in range(2):
        placements.nodes.append(reg.PoseGraphNode(np.identity(4)))
    step = _pose(rng, 0.5)
    graph = frame_pose_graph(fragments, placements, [], [(0, step, information)])
    for edge in graph.edges[:-1]:
        expected = pose_graph_information(information, np.asarray(edge.transformation))
        np.testing.assert_allclose(np.asarray(edge.information), expected, rtol=1e-12)
        assert not np.allclose(expected, information, rtol=0.1)
    np.testing.assert_allclose(np.asarray(graph.edges[-1].information),
                               BOUNDARY_ODOMETRY_SHARE * pose_graph_information(information,
                                                                                step))


def test_frame_pairs_replace_the_anchor_edge_of_the_fragment_edge_they_check():
    """Fragment edge 0 is checked by a frame pair: its anchor edge goes, the pair's edge
    (Open3D-convention information) comes; fragment edge 1 keeps its anchor edge."""
    rng = np.random.default_rng(3)
    poses = [np.identity(4), _pose(rng, 0.2), _pose(rng, 0.2)]
    fragments = [_chain(poses, np.identity(6) * 1e3), _chain(poses, np.identity(6) * 1e3)]
    placements = reg.PoseGraph()
    for _ in range(2):
        placements.nodes.append(reg.PoseGraphNode(np.identity(4)))
    for _ in range(2):
        placements.edges.append(reg.PoseGraphEdge(0, 1, _pose(rng, 0.5), np.identity(6) * 10,
                                                  uncertain=False))
    factor = rng.normal(size=(6, 6))
    pair = FramePair(0, 1, 5, _pose(rng, 0.3), factor @ factor.T)
    graph = frame_pose_graph(fragments, placements, [(2, 0), (1, 1)], frame_pairs=[pair])
    between = [e for e in graph.edges if e.source_node_id < 3 <= e.target_node_id]
    assert [(e.source_node_id, e.target_node_id) for e in between] == [(1, 5), (1, 4)]
    np.testing.assert_allclose(np.asarray(between[0].information),
                               pose_graph_information(pair.hessian, pair.transformation))
    assert len(graph.edges) == 4 + 2


def test_frame_pairs_are_the_frames_that_see_the_overlap_spaced_apart():
    intrinsic, ahead, looking_back = _three_points_ahead()
    seeing = range(5, 26)
    source = [np.identity(4) if i in seeing else looking_back for i in range(30)]
    target = [looking_back, np.identity(4), looking_back]
    pairs = frame_pair_candidates(ahead, np.identity(4), source, target, intrinsic, 0.3, 3.0,
                                  range(500, 530), range(0, 3))
    assert pairs == [(5, 1), (5 + FRAME_PAIR_SPACING, 1), (5 + 2 * FRAME_PAIR_SPACING, 1)]
    many = frame_pair_candidates(ahead, np.identity(4), [np.identity(4)] * 100, target,
                                 intrinsic, 0.3, 3.0, range(500, 600), range(0, 3))
    assert [a for a, _ in many] == [FRAME_PAIR_SPACING * i for i in range(FRAME_PAIRS_PER_EDGE)]


def test_frame_pairs_near_in_time_give_their_place_to_frames_further_away():
    """Consecutive fragments (target frames 70-99, source 100-129): the source frames that
    see the overlap first are within FRAME_PAIR_SPACING of the target's last frame, which
    alone sees it; they are passed over, not chosen and then dropped."""
    intrinsic, ahead, looking_back = _three_points_ahead()
    source = [np.identity(4) if i <= 20 else looking_back for i in range(30)]
    target = [looking_back] * 29 + [np.identity(4)]
    pairs = frame_pair_candidates(ahead, np.identity(4), source, target, intrinsic, 0.3, 3.0,
                                  range(100, 130), range(70, 100))
    first = FRAME_PAIR_SPACING - 1          # frame 100 + first is FRAME_PAIR_SPACING after 99
    assert pairs == [(first, 29), (first + FRAME_PAIR_SPACING, 29)]


@pytest.mark.skipif(not FRAMES.is_dir(), reason="../shared/data/rgbd_frames absent")
def test_frame_pair_icp_keeps_small_corrections_only():
    """Real frames 0 and 2 from their logged relative pose 3 mm off: ICP returns to it
    (within 3 mm at 1 m) and the pair is kept; from 4 cm off it returns too, but moved more
    than the rule allows; from 1.5 m off the frames do not overlap."""
    config = load_config(None, {})
    register = FramePairICP(discover_rgbd_sequence(FRAMES, config),
                            config.odometry.odometry_degenerate_eigenvalue)
    poses = read_camera_poses_log(FRAMES / "odometry.log")
    logged = np.linalg.inv(poses[2]) @ poses[0]
    verdicts = []
    for offset in (0.003, 0.04, 1.5):
        init = logged.copy()
        init[:3, 3] += [offset, 0.0, 0.0]
        verdict, transformation, hessian = register(0, 2, init)
        verdicts.append(verdict)
        if offset < 1.0:
            assert transform_deviation(transformation, logged) < 0.003
    assert verdicts == ["kept", "moved", "overlap"]
    assert np.linalg.eigvalsh(register(0, 2, logged)[2]).min() > 0


@pytest.mark.skipif(not FRAMES.is_dir(), reason="../shared/data/rgbd_frames absent")
def test_frame_pair_icp_passes_over_a_frame_without_depth(tmp_path):
    """A sensor dropout (frame 2's depth all zero): the pair gets the verdict "no depth"
    and no information, instead of Open3D's point-to-plane ICP aborting on an empty cloud."""
    frames = Path(shutil.copytree(FRAMES, tmp_path / "frames"))
    blank_depth(frames / "depth" / "00002.png")
    config = load_config(None, {})
    register = FramePairICP(discover_rgbd_sequence(frames, config),
                            config.odometry.odometry_degenerate_eigenvalue)
    poses = read_camera_poses_log(frames / "odometry.log")
    verdict, _, hessian = register(0, 2, np.linalg.inv(poses[2]) @ poses[0])
    assert verdict == "no depth" and not hessian.any()
