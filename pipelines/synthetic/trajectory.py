"""Hand-held-like camera trajectories that loop through the free space of a scene.

The camera walks a smoothed closed loop (so that places are revisited: loop closures for
multiway registration) around a point of the free space, at walking-while-scanning speed
(0.2-0.4 m/s, varying), keeping clear of walls and furniture, at 0.5-1.9 m height. It looks
at objects and walls it can see, switching target every few seconds and turning smoothly,
with hand shake and a little roll on top. Poses are camera-to-world (Open3D camera frame:
x right, y down, z forward; world z up).
"""
from __future__ import annotations

import numpy as np
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components, dijkstra

from .layout import CELL, WALL_THICKNESS, PlanGrid
from .render import Renderer
from .scene import SyntheticScene

PLAN_CLEARANCE = 0.4   # the loop is planned through cells this far from any obstacle (m)
MIN_CLEARANCE = 0.25   # and smoothing may not bring it closer than this
HEIGHT_RANGE = (0.5, 1.9)
UP = np.array([0.0, 0.0, 1.0])


def obstacle_mask(scene: SyntheticScene) -> np.ndarray:
    """Plan cells the camera may not enter: outside, walls (not door holes), furniture."""
    grid = scene.grid
    blocked = grid.labels < 0
    cx, cy = grid.centers()
    half = WALL_THICKNESS / 2
    for wall in scene.plan.walls:
        across = cx if wall.axis == "x" else cy
        along = cy if wall.axis == "x" else cx
        band = np.abs(across - wall.coord) < half + CELL / 2
        span = (along > wall.start - half - CELL / 2) & (along < wall.end + half + CELL / 2)
        for opening in wall.openings:
            if opening.kind == "door":
                span &= ~((along > opening.start + CELL / 2) & (along < opening.end - CELL / 2))
        blocked |= np.outer(band, span) if wall.axis == "x" else np.outer(span, band)
    for x0, y0, x1, y1 in scene.footprints:
        blocked |= np.outer((cx > x0 - CELL / 2) & (cx < x1 + CELL / 2),
                            (cy > y0 - CELL / 2) & (cy < y1 + CELL / 2))
    return blocked


def _grid_graph(free: np.ndarray, clearance: np.ndarray, penalty: float = 0.3):
    """8-connected graph over free cells; with `penalty` the cost grows near obstacles."""
    index = -np.ones(free.shape, int)
    index[free] = np.arange(free.sum())
    nx, ny = free.shape
    rows, cols, weights = [], [], []
    for di, dj in ((1, 0), (0, 1), (1, 1), (1, -1)):
        a = (slice(max(0, -di), nx - max(0, di)), slice(max(0, -dj), ny - max(0, dj)))
        b = (slice(max(0, di), nx - max(0, -di)), slice(max(0, dj), ny - max(0, -dj)))
        both = free[a] & free[b]
        cost = np.hypot(di, dj) * CELL * (
            1 + penalty / np.minimum(clearance[a], clearance[b])[both])
        rows += [index[a][both], index[b][both]]
        cols += [index[b][both], index[a][both]]
        weights += [cost, cost]
    n = int(free.sum())
    return coo_matrix((np.concatenate(weights), (np.concatenate(rows), np.concatenate(cols))),
                      shape=(n, n)).tocsr()


def _tour(cells: np.ndarray, geodesic: np.ndarray, seed: int, reach: float,
          count: int) -> list[int]:
    """Up to `count` waypoints spread (farthest-point) over the cells within geodesic `reach`
    of `seed`, ordered by angle around their centroid."""
    region = np.nonzero(geodesic <= reach)[0]
    chosen = [seed]
    spread = np.linalg.norm(cells[region] - cells[seed], axis=1)
    while len(chosen) < count and spread.max() >= 0.3:
        chosen.append(int(region[np.argmax(spread)]))
        spread = np.minimum(spread, np.linalg.norm(cells[region] - cells[chosen[-1]], axis=1))
    angles = np.arctan2(*(cells[chosen] - cells[chosen].mean(0)).T[::-1])
    return [chosen[k] for k in np.argsort(angles)]


def _closed_path(graph, waypoints: list[int]) -> list[int]:
    """Cells of the shortest paths visiting the waypoints in order and back to the first."""
    _, predecessors = dijkstra(graph, indices=waypoints, return_predecessors=True)
    cells = []
    for k in range(len(waypoints)):
        cells += _path(predecessors[k], waypoints[(k + 1) % len(waypoints)])[:-1]
    return cells


def _path(predecessors: np.ndarray, target: int) -> list[int]:
    path = [target]
    while predecessors[path[-1]] >= 0:
        path.append(int(predecessors[path[-1]]))
    return path[::-1]


def _smooth_closed(points: np.ndarray, sigma: float, step: float = 0.02) -> np.ndarray:
    """Resample a closed polyline every `step` m and smooth it with a periodic Gaussian."""
    closed = np.vstack([points, points[:1]])
    arc = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(closed, axis=0), axis=1))])
    samples = np.arange(0, arc[-1], step)
    resampled = np.stack([np.interp(samples, arc, closed[:, k]) for k in range(2)], 1)
    if sigma <= 0:
        return resampled
    return ndimage.gaussian_filter1d(resampled, sigma / step, axis=0, mode="wrap")


def plan_loop(scene: SyntheticScene, loop_length: float, rng: np.random.Generator) -> np.ndarray:
    """A smooth closed 2D loop (N, 2) of about `loop_length` metres through free space."""
    grid: PlanGrid = scene.grid
    clearance = ndimage.distance_transform_edt(~obstacle_mask(scene)) * CELL - CELL / 2
    free = clearance >= PLAN_CLEARANCE
    if not free.any():
        free = clearance >= clearance.max() * 0.8
    _, labels = connected_components(_grid_graph(free, clearance), directed=False)
    largest = labels == np.bincount(labels).argmax()
    keep = np.zeros_like(free)
    keep[free] = largest
    free = keep
    graph = _grid_graph(free, clearance)
    cx, cy = grid.centers()
    i, j = np.nonzero(free)
    cells = np.stack([cx[i], cy[j]], 1)
    seed = int(rng.integers(len(cells)))
    geodesic = dijkstra(_grid_graph(free, clearance, penalty=0.0), indices=seed)
    count = int(rng.integers(4, 7))
    low, high = 0.0, float(geodesic[np.isfinite(geodesic)].max())
    best, best_error = [seed], np.inf
    for _ in range(8):  # bisect the reach of the tour so that its length meets the target
        reach = (low + high) / 2
        polyline = _closed_path(graph, _tour(cells, geodesic, seed, reach, count))
        length = np.linalg.norm(cells[polyline] - np.roll(cells[polyline], 1, axis=0),
                                axis=1).sum()
        if abs(length - loop_length) < best_error:
            best, best_error = polyline, abs(length - loop_length)
        low, high = (reach, high) if length < loop_length else (low, reach)
    polyline = best
    points = cells[polyline]
    perimeter = np.linalg.norm(points - np.roll(points, 1, axis=0), axis=1).sum()
    widest = min(0.4, perimeter / 30)
    for sigma in (widest, widest / 2, widest / 4, 0.0):
        loop = _smooth_closed(points, sigma)
        ij = ((loop - grid.origin) / CELL - 0.5).T
        if ndimage.map_coordinates(clearance, ij, order=1, mode="nearest").min() >= MIN_CLEARANCE:
            break
    return loop


def _smooth_noise(rng: np.random.Generator, count: int, sigma_frames: float, scale: float,
                  dims: int = 3) -> np.ndarray:
    """Band-limited noise (count, dims) with standard deviation `scale`."""
    white = rng.normal(size=(count + 8 * int(sigma_frames) + 8, dims))
    smooth = ndimage.gaussian_filter1d(white, sigma_frames, axis=0)
    smooth = smooth[4 * int(sigma_frames) + 4:][:count]
    return smooth / max(smooth.std(), 1e-9) * scale


def _rotation_from_vector(rotvec: np.ndarray) -> np.ndarray:
    angle = np.linalg.norm(rotvec)
    if angle < 1e-12:
        return np.eye(3)
    k = rotvec / angle
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * kx + (1 - np.cos(angle)) * kx @ kx


def points_of_interest(scene: SyntheticScene) -> np.ndarray:
    """Centres of furniture and objects, and points on walls at eye level."""
    points = [placed.center() for placed in scene.items]
    for wall in scene.plan.walls:
        for t in np.arange(wall.start + 0.5, wall.end - 0.4, 1.0):
            points.append([wall.coord, t, 1.2] if wall.axis == "x" else [t, wall.coord, 1.2])
    return np.array(points, float)


def _gaze_targets(positions: np.ndarray, heading: np.ndarray, targets: np.ndarray,
                  renderer: Renderer, fps: float, rng: np.random.Generator) -> np.ndarray:
    """A visible target per frame, held for 1.5-3.5 s, preferring what is ahead."""
    count = len(positions)
    chosen = np.empty((count, 3))
    frame, previous = 0, None
    while frame < count:
        hold = int(rng.uniform(1.5, 3.5) * fps)
        eye = positions[frame]
        offsets = targets - eye
        distance = np.linalg.norm(offsets, axis=1)
        # the camera must not pass close to its target while looking at it
        window = positions[frame:frame + hold:5]
        nearest = np.linalg.norm(window[:, None] - targets[None], axis=2).min(0)
        directions = offsets / np.maximum(distance, 1e-9)[:, None]
        visible = renderer.first_hit(np.broadcast_to(eye, targets.shape), directions)
        horizontal = directions[:, :2] / np.maximum(np.linalg.norm(directions[:, :2], axis=1),
                                                    1e-9)[:, None]
        ahead = horizontal @ heading[frame]
        ok = (visible >= 0.9 * distance - 0.05) & (nearest > 1.0) & (distance < 5.0) & \
            (ahead > -0.3)
        if previous is not None:  # no turns of more than ~100 degrees at once
            ok &= directions @ previous > -0.17
        if ok.any():
            weights = np.exp(1.5 * ahead[ok])
            pick = np.nonzero(ok)[0][rng.choice(ok.sum(), p=weights / weights.sum())]
            target = targets[pick]
        else:
            target = eye + np.append(heading[frame] * 2.0, -eye[2] + 1.0)
        chosen[frame:frame + hold] = target
        previous = (target - eye) / max(np.linalg.norm(target - eye), 1e-9)
        frame += hold
    return chosen


def make_trajectory(scene: SyntheticScene, renderer: Renderer, frames: int, fps: float,
                    rng: np.random.Generator) -> np.ndarray:
    """Camera-to-world poses (frames, 4, 4) of a hand-held scan of the scene."""
    t = np.arange(frames) / fps
    speed_mean = rng.uniform(0.2, 0.4)
    phase = rng.uniform(0, 2 * np.pi, 4)
    period = rng.uniform(4.0, 9.0)
    speed = speed_mean * (1 + 0.5 * np.sin(2 * np.pi * t / period + phase[0]))
    walked = np.concatenate([[0], np.cumsum(speed[:-1] / fps)])
    total = walked[-1] + 1e-6
    loop = plan_loop(scene, float(np.clip(0.8 * total, 4.0, 25.0)), rng)
    closed = np.vstack([loop, loop[:1]])
    arc = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(closed, axis=0), axis=1))])
    s = (walked + rng.uniform(0, arc[-1])) % arc[-1]
    xy = np.stack([np.interp(s, arc, closed[:, k]) for k in range(2)], 1)
    base = rng.uniform(1.0, 1.6)
    height = base + 0.2 * np.sin(2 * np.pi * t / rng.uniform(6, 15) + phase[1]) \
        + 0.08 * np.sin(2 * np.pi * t / rng.uniform(2, 4) + phase[2])
    positions = np.column_stack([xy, np.clip(height, *HEIGHT_RANGE)])
    positions += _smooth_noise(rng, frames, 5, 0.003)
    ahead = np.gradient(np.vstack([xy, xy[-1:] + (xy[-1:] - xy[-2:-1])]), axis=0)[:-1]
    heading = ahead / np.maximum(np.linalg.norm(ahead, axis=1), 1e-9)[:, None]
    targets = _gaze_targets(positions, heading, points_of_interest(scene), renderer, fps, rng)
    # Turn smoothly: low-pass the heading and pitch angles (not the vectors, whose average
    # would swing fast when the targets lie far apart).
    offsets = targets - positions
    yaw = np.unwrap(np.arctan2(offsets[:, 1], offsets[:, 0]))
    pitch = np.arctan2(offsets[:, 2], np.linalg.norm(offsets[:, :2], axis=1))
    yaw = ndimage.gaussian_filter1d(yaw, 0.7 * fps, mode="nearest")
    pitch = np.clip(ndimage.gaussian_filter1d(pitch, 0.7 * fps, mode="nearest"),
                    np.radians(-55), np.radians(25))
    gaze = np.column_stack([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw),
                            np.sin(pitch)])
    roll = np.radians(3.0) * np.sin(2 * np.pi * t / rng.uniform(5, 10) + phase[3])
    shake = _smooth_noise(rng, frames, 3, np.radians(0.4))
    poses = np.tile(np.eye(4), (frames, 1, 1))
    for k in range(frames):
        forward = gaze[k]
        right = np.cross(forward, UP)
        right /= np.linalg.norm(right)
        down = np.cross(forward, right)
        c, s_ = np.cos(roll[k]), np.sin(roll[k])
        rotation = np.column_stack([c * right + s_ * down, -s_ * right + c * down, forward])
        poses[k, :3, :3] = rotation @ _rotation_from_vector(shake[k])
        poses[k, :3, 3] = positions[k]
    return poses
