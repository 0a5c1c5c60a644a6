"""Degenerate motion directions: point-to-plane information and the projection onto the
well-constrained directions."""
from __future__ import annotations

import numpy as np
import open3d as o3d
from scipy.spatial.transform import Rotation

from pipelines.reconstruction.degeneracy import (down_weight_weak_directions, is_degenerate,
                                                 keep_initial_in_weak_directions,
                                                 point_to_plane_information, weak_directions)


def _cloud(points: np.ndarray, normals: np.ndarray) -> o3d.geometry.PointCloud:
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    cloud.normals = o3d.utility.Vector3dVector(normals)
    return cloud


def _plane(rng, normal_axis: int, offset: float) -> tuple[np.ndarray, np.ndarray]:
    points = rng.uniform(-1, 1, (2000, 3))
    points[:, normal_axis] = offset
    normals = np.zeros_like(points)
    normals[:, normal_axis] = 1.0
    return points, normals


def _motion(rng) -> np.ndarray:
    motion = np.identity(4)
    motion[:3, :3] = Rotation.from_rotvec(rng.normal(0, 0.05, 3)).as_matrix()
    motion[:3, 3] = rng.normal(0, 0.05, 3)
    return motion


def test_a_plane_leaves_three_directions_weak_and_a_corner_none():
    rng = np.random.default_rng(0)
    wall = _cloud(*_plane(rng, 2, 1.5))
    information = point_to_plane_information(wall, wall, np.identity(4), 0.05)
    weak = weak_directions(information, 0.005)
    assert weak.shape == (6, 3)
    # the weak span: translations along x and y, rotation about z (the wall's normal)
    expected = np.zeros((6, 3))
    expected[[3, 4, 2], [0, 1, 2]] = 1.0
    np.testing.assert_allclose(weak @ weak.T, expected @ expected.T, atol=1e-9)
    corner = _cloud(*map(np.vstack, zip(*(_plane(rng, axis, 1.0) for axis in range(3)))))
    information = point_to_plane_information(corner, corner, np.identity(4), 0.05)
    assert weak_directions(information, 0.005).shape == (6, 0)


def test_no_correspondences_give_zero_information():
    rng = np.random.default_rng(1)
    wall = _cloud(*_plane(rng, 2, 1.5))
    far = np.identity(4)
    far[2, 3] = 10.0
    assert not point_to_plane_information(wall, wall, far, 0.05).any()


def test_projection_keeps_the_estimate_or_the_initial_motion():
    rng = np.random.default_rng(2)
    for _ in range(5):
        estimate, initial = _motion(rng), _motion(rng)
        none, every = np.zeros((6, 0)), np.identity(6)
        np.testing.assert_allclose(keep_initial_in_weak_directions(estimate, initial, none),
                                   estimate, atol=1e-12)
        np.testing.assert_allclose(keep_initial_in_weak_directions(estimate, initial, every),
                                   initial, atol=1e-12)
    # one weak direction, x translation: only x changes, to the initial's
    estimate, initial = np.identity(4), np.identity(4)
    estimate[:3, 3], initial[:3, 3] = [0.3, 0.2, 0.1], [0.0, -0.5, 0.7]
    x = np.zeros((6, 1))
    x[3] = 1.0
    np.testing.assert_allclose(keep_initial_in_weak_directions(estimate, initial, x)[:3, 3],
                               [0.0, 0.2, 0.1], atol=1e-12)


def test_a_single_weak_direction_is_not_degenerate():
    """Two perpendicular walls (a corridor-like edge) leave only the slide along their common
    line weak; colour usually pins that down, so the view does not count as degenerate."""
    rng = np.random.default_rng(3)
    edge = _cloud(*map(np.vstack, zip(*(_plane(rng, axis, 1.0) for axis in (0, 2)))))
    information = point_to_plane_information(edge, edge, np.identity(4), 0.05)
    weak = weak_directions(information, 0.005)
    assert weak.shape == (6, 1) and not is_degenerate(weak)
    assert is_degenerate(weak_directions(point_to_plane_information(
        _cloud(*_plane(rng, 2, 1.5)), _cloud(*_plane(rng, 2, 1.5)), np.identity(4), 0.05), 0.005))


def test_down_weighting_keeps_the_share_along_weak_directions_and_the_rest():
    """Random PSD information and a random weak span: v^T I' v = share v^T I v inside the
    span, I' = I on its complement, I' stays symmetric PSD, and no weak direction: no change."""
    rng = np.random.default_rng(4)
    for k in (1, 2, 3):
        root = rng.normal(size=(6, 6))
        information = root @ root.T
        weak = np.linalg.qr(rng.normal(size=(6, k)))[0]
        strong = np.linalg.qr(np.hstack([weak, rng.normal(size=(6, 6 - k))]))[0][:, k:]
        result = down_weight_weak_directions(information, weak, share=0.01)
        np.testing.assert_allclose(weak.T @ result @ weak, 0.01 * weak.T @ information @ weak,
                                   rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(strong.T @ result @ strong,
                                   strong.T @ information @ strong, rtol=1e-10)
        np.testing.assert_allclose(result, result.T, atol=1e-12)
        assert np.linalg.eigvalsh(result).min() > -1e-10
    np.testing.assert_array_equal(down_weight_weak_directions(information, weak[:, :0], 0.01),
                                  information)
