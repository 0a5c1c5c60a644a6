"""Multiway benchmark on unordered fragment sets (`bench/multiway.py --unordered`).

A fragment folder (3DMatch layout, `o3d-geotr reconstruct FOLDER`) has no odometry: every
pair goes to the back-end, so the back-end decides which fragments are placed and whether a
wrong edge survives. The sets, each fragment in its own frame and the files in a seeded
random order (so file order says nothing about overlap):

- synthetic, from held-out `o3d-geotr synth` scenes (--seed, --sequences, --frames): per
  scene a ">30%" set (the fragments that pairs above 30 % overlap connect) and a "10-30%"
  set (fragments no two of which overlap above 30 %, connected by pairs of 10-30 %), each
  fragment moved by a seeded random rotation and translation;
- real: fragments 0, 1, 4, 6, 7, 10 of 3DMatch's redkitchen from the pairs in --real
  (../shared/data/real_validation), in their own frames, their true poses chained from the
  pairs' gt.txt over a maximum-overlap spanning tree and checked on the other pairs; and
  "real redkitchen, moved": the same fragments each moved by a seeded random rotation and
  translation, as the synthetic ones (3DMatch's own frames differ by at most 22 degrees
  here; scans from several visits or a survey do not);
- "real redkitchen halves": each of the six cut in two across its widest direction, the
  twelve pieces (2.0-2.8 m by 1.4-2.4 m; a piece of one fragment meets the other piece only
  along the cut, and the pieces of the other fragments) each moved into a random frame:
  smaller real fragments with lower overlaps, where the back-ends differ; and "halves,
  shared band": the same cut with each piece keeping 60 % of its fragment, so the two
  pieces of a fragment share a fifth of its points.

Per set, each back-end and the truth (an oracle, not a back-end: the pipeline's global
registration answers every pair with its true relative pose, patched in this process only)
run the same pipeline. Figures, with fragment errors measured at each fragment's centroid
(so a fragment's arbitrary frame origin does not scale its rotation error):
- within tolerance: placed fragments within PLACED_METRES and PLACED_DEGREES of the truth
  under the alignment of estimated to true poses that places most of them (anchored on each
  placed fragment in turn, and refitted on the fragments it places);
- ATE: RMSE of the centroid errors of all placed fragments under that alignment;
- wrong edges kept: edges of the final pose graph whose relative pose is off the truth by
  more than the same tolerance, and of them those that the other edges contradict (right
  back-end answers that passed the weak-edge rule link its two fragments);
- right pair answers: the back-end's answers (before ICP and the weak-edge rule) within the
  same tolerance of the true relative pose, of all pairs of the set: how good the pairwise
  registrations are, whatever the global solve then makes of them;
- not placed: report.json's `fragments_not_placed`;
- named unconfirmed: report.json's `fragments_unconfirmed` (placed on edges no loop
  cross-checks), of them those placed off the tolerance, and all placed off it: whether the
  warning finds the wrong placements;
- seconds: of the stages the back-end drives (registration, optimisation, refinement), and
  of the whole reconstruction (with the scene and its preview).

    python bench/multiway.py --unordered --sequences 1 --markdown
"""
from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import shutil
import sys
import time
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Sequence
from unittest import mock

import numpy as np
import open3d as o3d
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from multiway import backend_unavailable, make_sequences  # noqa: E402
from pipelines import reconstruct  # noqa: E402
from pipelines.atomic import write_json_atomic  # noqa: E402
from pipelines.evaluation.motion_errors import rotation_error_degrees  # noqa: E402
from pipelines.evaluation.trajectory import rigid_alignment  # noqa: E402
from pipelines.io_formats import read_camera_poses_log, read_overlap_log  # noqa: E402
from pipelines.reconstruction import registration  # noqa: E402
from pipelines.reconstruction.config import load_config  # noqa: E402
from pipelines.reconstruction.geometry_files import read_pose_graph, write_point_cloud  # noqa: E402
from pipelines.reconstruction.icp import multiscale_icp  # noqa: E402
from pipelines.reconstruction.inputs import read_fragment  # noqa: E402
from pipelines.reconstruction.pipeline import REFINED_POSE_GRAPH_OPTIMIZED  # noqa: E402
from pipelines.reconstruction.refinement import REFINE_ITERATIONS, refinement_scales  # noqa: E402
from pipelines.synthetic import SynthConfig  # noqa: E402

TRUTH = "truth (oracle)"
TRUTH_NOTE = (f"{TRUTH}: every pair registered with its true relative pose (an oracle for "
              "comparison, not a back-end); the rest of the pipeline as for the back-ends")
PLACED_METRES, PLACED_DEGREES = 0.10, 5.0
MATCH_OVERLAP = SynthConfig.match_overlap        # the overlap bands of 3DMatch / 3DLoMatch
LOMATCH_OVERLAP = SynthConfig.lomatch_overlap
OFFSET_METRES = 3.0            # random frames: translation uniform in [-3, 3] m per axis
REAL_SCENE, REAL_FRAGMENTS = "7-scenes-redkitchen", (0, 1, 4, 6, 7, 10)
GT_CHECK_RADIUS = 0.0375       # metres: a point is aligned if a neighbour is this close
TRUTH_OVERLAP = 0.1            # share of a source aligned under the truth: the pair overlaps
TRUTH_FILE = "truth.json"      # in each set folder, beside cloud_bin_*.ply
REGISTRATION_STAGES = ("registration", "optimization", "refinement")   # what the back-end drives
# ATEs that differ by less are equal: the sets' poses are compared to 6 decimals and their
# truth's ICP spread is a millimetre or more
ATE_RESOLUTION = 1e-4
HALVES_SHARED = 0.6            # each piece of "halves, shared band" keeps 60 % of its fragment


@dataclass(frozen=True)
class TruthSet:
    """A fragment set on disk with its true fragment-to-world poses (index K: cloud_bin_K)."""

    name: str
    folder: Path
    poses: list[np.ndarray]
    centres: list[np.ndarray]     # each fragment's centroid in its own frame
    fingerprints: dict[str, int]  # digest of a fragment's points -> K
    about: dict[str, Any]

    def relative(self, s: int, t: int) -> np.ndarray:
        """True motion of fragment s into fragment t."""
        return np.linalg.inv(self.poses[t]) @ self.poses[s]


def points_digest(cloud: o3d.geometry.PointCloud) -> str:
    """Digest of a cloud's points: identifies a fragment among those the pipeline reads."""
    return hashlib.sha1(np.asarray(cloud.points).tobytes()).hexdigest()


def load_set(folder: Path) -> TruthSet:
    """Read a set written by `write_set`: its truth and its fragments as the pipeline reads them."""
    truth = json.loads((folder / TRUTH_FILE).read_text())
    clouds = set_clouds(folder, len(truth["poses"]))
    return TruthSet(truth["name"], folder, [np.array(p) for p in truth["poses"]],
                    [np.asarray(c.points).mean(axis=0) for c in clouds],
                    {points_digest(c): k for k, c in enumerate(clouds)}, truth["about"])


def random_motion(rng: np.random.Generator) -> np.ndarray:
    """A rigid motion: uniformly random rotation, translation uniform in +-OFFSET_METRES."""
    motion = np.identity(4)
    motion[:3, :3] = Rotation.from_quat(rng.normal(size=4)).as_matrix()
    motion[:3, 3] = rng.uniform(-OFFSET_METRES, OFFSET_METRES, size=3)
    return motion


def set_rng(seed: int, name: str) -> np.random.Generator:
    """The random stream of one set: a function of the seed and the set's folder name."""
    return np.random.default_rng([seed, zlib.crc32(name.encode())])


def overlap_of(overlaps: dict[tuple[int, int], float], a: int, b: int) -> float:
    """Overlap of fragments a and b, listed once in either order (an absent pair: 0)."""
    return overlaps.get((a, b), overlaps.get((b, a), 0.0))


def band_counts(members: Sequence[int], overlaps: dict[tuple[int, int], float]) -> list[int]:
    """Pairs of `members` with overlap > 30 %, 10-30 % and below."""
    values = [overlap_of(overlaps, a, b) for k, a in enumerate(members) for b in members[k + 1:]]
    return [sum(v > MATCH_OVERLAP for v in values),
            sum(LOMATCH_OVERLAP < v <= MATCH_OVERLAP for v in values),
            sum(v <= LOMATCH_OVERLAP for v in values)]


def write_set(folder: Path, name: str, clouds: Sequence[o3d.geometry.PointCloud],
              poses: Sequence[np.ndarray], origins: Sequence[str], about: dict[str, Any],
              rng: np.random.Generator, move: bool) -> None:
    """Write the fragments as cloud_bin_K.ply in a random order (each moved into a random
    frame if `move`) and their true poses; the truth file last, so it marks a whole set."""
    order = rng.permutation(len(clouds))
    true_poses = []
    for k, index in enumerate(order):
        cloud, pose = o3d.geometry.PointCloud(clouds[index]), np.asarray(poses[index])
        if move:
            motion = random_motion(rng)
            cloud.transform(motion)
            pose = pose @ np.linalg.inv(motion)
        write_point_cloud(folder / f"cloud_bin_{k}.ply", cloud)
        true_poses.append(pose.tolist())
    write_json_atomic(folder / TRUTH_FILE, {
        "name": name, "poses": true_poses,
        "about": {**about, "fragments": [origins[i] for i in order]}})


def match_band(n: int, overlaps: dict[tuple[int, int], float]) -> list[int]:
    """The largest set of fragments that pairs above 30 % overlap connect."""
    edges = [{"source": a, "target": b, "kept": overlap_of(overlaps, a, b) > MATCH_OVERLAP}
             for a in range(n) for b in range(a + 1, n)]
    return registration.largest_component(n, edges)


def lomatch_band(n: int, overlaps: dict[tuple[int, int], float]) -> list[int]:
    """The largest set, grown greedily from each fragment, in which no two fragments overlap
    above 30 % and each joins by a pair of 10-30 % (the largest overlap in the band first)."""
    best: list[int] = []
    for start in range(n):
        chosen = [start]
        while True:
            links = {k: max(overlap_of(overlaps, k, c) for c in chosen) for k in range(n)
                     if k not in chosen}
            fits = [k for k, link in links.items() if LOMATCH_OVERLAP < link <= MATCH_OVERLAP]
            if not fits:
                break
            chosen.append(max(fits, key=lambda k: (links[k], -k)))
        if len(chosen) > len(best):
            best = sorted(chosen)
    return best


def make_synthetic_sets(work: Path, scenes: int, frames: int, seed: int) -> list[Path]:
    """Two band sets per held-out synthetic scene (generated or reused under work/)."""
    folders = []
    for scene in make_sequences(work, scenes, frames, seed, SynthConfig.frames_per_fragment):
        fragments = scene / "fragments"
        world = read_camera_poses_log(fragments / "fragment_poses.log")
        overlaps = read_overlap_log(fragments / "gt_overlap.log")
        info = json.loads((scene / "scene.json").read_text())
        for band, label, members in (("match", ">30%", match_band(len(world), overlaps)),
                                     ("lomatch", "10-30%", lomatch_band(len(world), overlaps))):
            folder = work / "sets" / f"{scene.name}_{band}"
            if len(members) >= 2 and not (folder / TRUTH_FILE).is_file():
                clouds = [read_fragment(fragments / f"cloud_bin_{i}.ply") for i in members]
                write_set(folder, f"synth {info['index']} {info['scene']['layout']} {label}",
                          clouds,
                          [world[i] for i in members],
                          [f"{scene.name}/cloud_bin_{i}" for i in members],
                          {"pairs_by_band": band_counts(members, overlaps)},
                          set_rng(seed, folder.name), move=True)
            folders.extend([folder] if len(members) >= 2 else [])
    return folders


def read_real_fragments(folder: Path) -> tuple[dict[int, np.ndarray],
                                               dict[tuple[int, int], np.ndarray],
                                               dict[tuple[int, int], float]]:
    """The REAL_FRAGMENTS' points by fragment id, the true motion (i, j): fragment j into
    fragment i of each pair among them (meta.json names source j and target i), and the
    benchmark's overlap of each pair. A fragment must be the same cloud in every pair."""
    points: dict[int, np.ndarray] = {}
    motions, overlaps = {}, {}
    for pair in sorted(folder.glob(f"{REAL_SCENE}_*-*")):
        meta = json.loads((pair / "meta.json").read_text())
        source, target = meta["source_fragment"], meta["target_fragment"]
        if not {source, target} <= set(REAL_FRAGMENTS):
            continue
        for fragment, role in ((source, "source"), (target, "target")):
            cloud = np.load(pair / f"{role}.npy")
            if not np.array_equal(points.setdefault(fragment, cloud), cloud):
                raise ValueError(f"{pair}: fragment {fragment} differs from its cloud in "
                                 "another pair")
        motions[(target, source)] = np.loadtxt(pair / "gt.txt")
        overlaps[(target, source)] = meta["benchmark_gt_overlap_log"]
    missing = set(REAL_FRAGMENTS) - set(points)
    if missing:
        raise ValueError(f"{folder} holds no pair with {REAL_SCENE} fragment(s) {sorted(missing)}")
    return points, motions, overlaps


def aligned_share(source: np.ndarray, target: np.ndarray,
                  motion: np.ndarray) -> tuple[float, float]:
    """Share of `source` points that `motion` puts within GT_CHECK_RADIUS of `target`, and
    the RMSE (metres) of those distances."""
    moved = source @ motion[:3, :3].T + motion[:3, 3]
    distances, _ = cKDTree(target).query(moved)
    near = distances < GT_CHECK_RADIUS
    return float(near.mean()), float(np.sqrt(np.mean(distances[near] ** 2)) if near.any() else 0)


def check_real_motions(points: dict[int, np.ndarray],
                       motions: dict[tuple[int, int], np.ndarray]) -> dict[str, dict]:
    """Per pair: how well gt.txt aligns source into target (share, RMSE), against its inverse;
    a gt.txt that aligns worse than its inverse maps the other way, which stops the run."""
    checks = {}
    for (i, j), motion in motions.items():
        share, rmse = aligned_share(points[j], points[i], motion)
        inverse, _ = aligned_share(points[j], points[i], np.linalg.inv(motion))
        if share <= inverse:
            raise ValueError(f"gt.txt of {REAL_SCENE}_{i}-{j} aligns fragment {j} into {i} "
                             f"no better than its inverse ({share:.3f} <= {inverse:.3f})")
        checks[f"{i}-{j}"] = {"aligned_share": round(share, 3), "rmse_cm": round(100 * rmse, 2),
                              "inverse_aligned_share": round(inverse, 3)}
    return checks


def chain_real_poses(motions: dict[tuple[int, int], np.ndarray],
                     overlaps: dict[tuple[int, int], float]
                     ) -> tuple[dict[int, np.ndarray], list[tuple[int, int]]]:
    """Fragment-to-world poses (world: REAL_FRAGMENTS[0]'s frame) chained over the spanning
    tree that takes the pair of largest overlap reaching a new fragment first (Prim)."""
    poses = {REAL_FRAGMENTS[0]: np.identity(4)}
    tree = []
    while len(poses) < len(REAL_FRAGMENTS):
        i, j = max((pair for pair in motions if (pair[0] in poses) != (pair[1] in poses)),
                   key=lambda pair: overlaps[pair])
        if i in poses:
            poses[j] = poses[i] @ motions[(i, j)]
        else:
            poses[i] = poses[j] @ np.linalg.inv(motions[(i, j)])
        tree.append((i, j))
    return poses, tree


def pose_error(estimate: np.ndarray, truth: np.ndarray, centre: np.ndarray) -> tuple[float, float]:
    """How far `estimate` puts the point `centre` from where `truth` does (metres), and the
    angle between their rotations (degrees)."""
    moved = [m[:3, :3] @ centre + m[:3, 3] for m in (np.asarray(estimate), np.asarray(truth))]
    return float(np.linalg.norm(moved[0] - moved[1])), rotation_error_degrees(estimate, truth)


def truth_icp_spread(truth: TruthSet, config: dict) -> float:
    """Median distance (metres, at the source's centroid) by which the refinement's ICP moves
    the true relative pose of the set's pairs that overlap (`overlapping_pairs`): how far the fragments' own geometry disagrees with
    their truth. A real set's poses come from the sensor's tracking and its fragments are
    fused with them, so both carry centimetres of error; an ATE below this spread cannot tell
    a back-end from the truth."""
    voxel = load_config(None, config).registration.voxel_size
    clouds = set_clouds(truth.folder, len(truth.poses))
    moves = []
    for s, t in overlapping_pairs(truth, clouds):
        motion = truth.relative(s, t)
        refined, _, _ = multiscale_icp(clouds[s], clouds[t], refinement_scales(voxel),
                                       REFINE_ITERATIONS, motion)
        moves.append(pose_error(refined, motion, truth.centres[s])[0])
    return float(np.median(moves)) if moves else 0.0


def set_clouds(folder: Path, count: int) -> list[o3d.geometry.PointCloud]:
    """A set's fragments cloud_bin_0 .. cloud_bin_{count - 1}, as the pipeline reads them."""
    return [read_fragment(folder / f"cloud_bin_{k}.ply") for k in range(count)]


def overlapping_pairs(truth: TruthSet, clouds: Sequence[o3d.geometry.PointCloud]
                      ) -> list[tuple[int, int]]:
    """The pairs (s < t) whose truth puts at least TRUTH_OVERLAP of s within GT_CHECK_RADIUS
    of t."""
    return [(s, t) for s in range(len(clouds)) for t in range(s + 1, len(clouds))
            if o3d.pipelines.registration.evaluate_registration(
                clouds[s], clouds[t], GT_CHECK_RADIUS, truth.relative(s, t)).fitness
            >= TRUTH_OVERLAP]


def make_real_sets(work: Path, real: Path, seed: int, draws: int = 1) -> list[Path]:
    """The real sets (built once under work/sets): the six real fragments in their own frames
    and each moved into a random frame, and the twelve halves of them (`fragment_halves`:
    cut in two, and with a shared band), each moved into a random frame; prints how their
    true poses were chained and how far the chain disagrees with the pairs outside the tree.
    `draws` > 1: the sets in random frames again, each further draw moved anew (a back-end
    that is not rotation invariant answers each draw differently)."""
    points, motions, overlaps = read_real_fragments(real)
    checks = check_real_motions(points, motions)
    poses, tree = chain_real_poses(motions, overlaps)
    disagreement = {}
    for (i, j), motion in motions.items():
        if (i, j) not in tree:
            metres, degrees = pose_error(np.linalg.inv(poses[i]) @ poses[j], motion,
                                         points[j].mean(axis=0))
            disagreement[f"{i}-{j}"] = {"metres": metres, "degrees": degrees}
    print(f"real set: true poses chained over pairs {', '.join(f'{i}-{j}' for i, j in tree)} "
          f"(world: fragment {REAL_FRAGMENTS[0]}); the {len(disagreement)} other pairs' gt.txt "
          f"agree within {max(d['metres'] for d in disagreement.values()):.1e} m and "
          f"{max(d['degrees'] for d in disagreement.values()):.1e} degrees", flush=True)
    about = {"pairs_by_band": band_counts(REAL_FRAGMENTS, overlaps),
             "chain": [f"{i}-{j}" for i, j in tree], "gt_checks": checks,
             "chain_disagreement": disagreement}
    whole = [(f"{REAL_SCENE}/cloud_bin_{i}", poses[i], points[i]) for i in REAL_FRAGMENTS]

    def halves(share: float) -> list[tuple[str, np.ndarray, np.ndarray]]:
        return [(f"{REAL_SCENE}/cloud_bin_{i}{side}", poses[i], piece) for i in REAL_FRAGMENTS
                for side, piece in zip("ab", fragment_halves(points[i], share))]

    kinds = [(", moved", "_moved", whole), (" halves", "_halves", halves(0.5)),
             (" halves, shared band", "_halves_shared", halves(HALVES_SHARED))]
    sets = [("real redkitchen", "real_redkitchen", whole, False)]
    for draw in range(1, draws + 1):
        name_end, folder_end = ("", "") if draw == 1 else (f" (draw {draw})", f"_draw{draw}")
        sets += [(f"real redkitchen{kind}{name_end}", f"real_redkitchen{folder_kind}{folder_end}",
                  pieces, True) for kind, folder_kind, pieces in kinds]
    folders = []
    for name, folder_name, pieces, move in sets:
        folder = work / "sets" / folder_name
        if not (folder / TRUTH_FILE).is_file():
            origins, piece_poses, piece_points = zip(*pieces)
            write_set(folder, name,
                      [o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p)) for p in piece_points],
                      piece_poses, origins,
                      about if pieces is whole else {**about, "pairs_by_band": truth_bands(
                          piece_points, piece_poses)},
                      set_rng(seed, folder.name), move=move)
        folders.append(folder)
    return folders


def fragment_halves(points: np.ndarray, share: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """A fragment's points cut across its widest direction (the first principal axis) into
    two pieces, each holding the `share` of the points nearest its end: 0.5 cuts it in two,
    above 0.5 the pieces share a band of the points (2 x share - 1 of them)."""
    centred = points - points.mean(axis=0)
    along = centred @ np.linalg.svd(centred, full_matrices=False)[2][0]
    return (points[along <= np.quantile(along, share)],
            points[along >= np.quantile(along, 1.0 - share)])


def truth_bands(points: Sequence[np.ndarray], poses: Sequence[np.ndarray]) -> list[int]:
    """Pairs of pieces per overlap band (`band_counts`), the overlap of a pair being the
    larger share of either piece's points that its truth puts within GT_CHECK_RADIUS of the
    other (the pieces are cut from fragments, so the benchmark's overlap log does not have
    them)."""
    overlaps = {}
    for a, b in ((a, b) for a in range(len(points)) for b in range(a + 1, len(points))):
        motion = np.linalg.inv(poses[b]) @ poses[a]           # a -> b
        overlaps[(a, b)] = max(aligned_share(points[a], points[b], motion)[0],
                               aligned_share(points[b], points[a], np.linalg.inv(motion))[0])
    return band_counts(list(range(len(points))), overlaps)


class TruthRegistration:
    """Stands in for `register_global_with_confidence`: the true motion of whichever two
    fragments of the set it is given (recognised by their points), with no confidence of its
    own (as the classical back-ends), counting its calls."""

    def __init__(self, truth: TruthSet):
        self.truth, self.calls = truth, 0

    def __call__(self, backend: str, source: o3d.geometry.PointCloud,
                 target: o3d.geometry.PointCloud, config: Any
                 ) -> tuple[o3d.pipelines.registration.RegistrationResult, dict]:
        """The result the back-end would return if it were always right."""
        try:
            s, t = (self.truth.fingerprints[points_digest(c)] for c in (source, target))
        except KeyError:
            raise RuntimeError(f"the truth back-end got a cloud that is none of the fragments "
                               f"of {self.truth.folder}") from None
        self.calls += 1
        result = o3d.pipelines.registration.RegistrationResult()
        result.transformation, result.fitness = self.truth.relative(s, t), 1.0
        return result, {}


@contextlib.contextmanager
def registration_by(backend: str, truth: TruthSet) -> Iterator[TruthRegistration | None]:
    """For TRUTH, the pipeline's global registration patched to answer with the truth (this
    process, this block only); nothing changed for a real back-end."""
    if backend != TRUTH:
        yield None
        return
    oracle = TruthRegistration(truth)
    with mock.patch.object(registration, "register_global_with_confidence", oracle):
        yield oracle


def best_alignment(estimated: Sequence[np.ndarray], truth: TruthSet,
                   fragments: Sequence[int]) -> tuple[list[tuple[float, float]], int]:
    """Per placed fragment its (metres, degrees) error under the alignment of estimated to
    true poses that places most fragments within tolerance (then: lowest ATE), and that
    number. Candidates: each fragment as the anchor, and the Umeyama fit of the centroids
    each anchor places (3 or more)."""
    true = [truth.poses[f] for f in fragments]
    centres = [truth.centres[f] for f in fragments]

    def errors(alignment: np.ndarray) -> list[tuple[float, float]]:
        return [pose_error(alignment @ e, g, c) for e, g, c in zip(estimated, true, centres)]

    def within(alignment: np.ndarray) -> list[bool]:
        return [m <= PLACED_METRES and d <= PLACED_DEGREES for m, d in errors(alignment)]

    def score(alignment: np.ndarray) -> tuple[int, float]:
        return sum(within(alignment)), -float(np.mean([m ** 2 for m, _ in errors(alignment)]))

    def centroids(poses: Sequence[np.ndarray], keep: Sequence[bool]) -> np.ndarray:
        return np.array([p[:3, :3] @ c + p[:3, 3] for p, c, k in zip(poses, centres, keep) if k])

    anchors = [g @ np.linalg.inv(e) for e, g in zip(estimated, true)]
    candidates = anchors + [rigid_alignment(centroids(estimated, within(a)),
                                            centroids(true, within(a)))
                            for a in anchors if sum(within(a)) >= 3]
    best = max(candidates, key=score)
    return errors(best), sum(within(best))


def is_right(transformation: np.ndarray, truth: TruthSet, s: int, t: int) -> bool:
    """Whether an s -> t motion is within tolerance of the truth (at s's centroid)."""
    metres, degrees = pose_error(np.asarray(transformation), truth.relative(s, t), truth.centres[s])
    return metres <= PLACED_METRES and degrees <= PLACED_DEGREES


def right_edges_connect(candidates: Sequence[dict], truth: TruthSet, s: int, t: int) -> bool:
    """Whether the right back-end answers that passed the weak-edge rule, other than s-t's
    own, link s and t: then they contradict any wrong s-t edge."""
    right = [(e["source"], e["target"]) for e in candidates
             if (e["source"], e["target"]) != (s, t)
             and is_right(np.asarray(e["transformation"]), truth, e["source"], e["target"])]
    if not right:
        return False
    rows, cols = zip(*right)
    size = max(len(truth.poses), s + 1, t + 1)
    _, labels = connected_components(coo_matrix((np.ones(len(right)), (rows, cols)), (size, size)),
                                     directed=False)
    return bool(labels[s] == labels[t])


def evaluate_run(out: Path, report: dict, truth: TruthSet) -> dict[str, Any]:
    """The figures of one finished reconstruction of a set against its truth."""
    registered = report["stages"]["registration"]
    fragments = registered["fragments_in_graph"]
    candidates = [e for e in registered["edges"] if e["kept"] or e["contradicted"]]
    graph = read_pose_graph(out / REFINED_POSE_GRAPH_OPTIMIZED)
    errors, within = best_alignment([np.asarray(n.pose) for n in graph.nodes], truth, fragments)
    wrong = []
    for edge in graph.edges:
        s, t = fragments[edge.source_node_id], fragments[edge.target_node_id]
        metres, degrees = pose_error(np.asarray(edge.transformation), truth.relative(s, t),
                                     truth.centres[s])
        if metres > PLACED_METRES or degrees > PLACED_DEGREES:
            wrong.append({"source": s, "target": t, "cm": round(100 * metres, 1),
                          "degrees": round(degrees, 2),
                          "contradicted": right_edges_connect(candidates, truth, s, t)})
    off = {f for f, (m, d) in zip(fragments, errors) if m > PLACED_METRES or d > PLACED_DEGREES}
    named = {Path(entry["fragment"]).name for entry in registered["fragments_unconfirmed"]}
    unconfirmed = {f for f in fragments if f"cloud_bin_{f}.ply" in named}
    answers = registered["edges"]
    right_answers = sum(is_right(np.asarray(e["transformation"]), truth, e["source"], e["target"])
                        for e in answers)
    return {"fragments": len(truth.poses), "placed": len(fragments),
            "within_tolerance": within, "right_answers": right_answers, "pairs": len(answers),
            "ate_rmse": float(np.sqrt(np.mean([m ** 2 for m, _ in errors]))),
            "fragment_errors": [{"fragment": f, "cm": round(100 * m, 2), "degrees": round(d, 3)}
                                for f, (m, d) in zip(fragments, errors)],
            "poses": {str(f): np.asarray(n.pose).round(6).tolist()
                      for f, n in zip(fragments, graph.nodes)},
            "edges": len(graph.edges), "wrong_edges_kept": len(wrong), "wrong_edges": wrong,
            "contradicted_wrong_edges_kept": sum(w["contradicted"] for w in wrong),
            "unconfirmed": len(unconfirmed), "unconfirmed_off": len(unconfirmed & off),
            "off": len(off), "not_placed": len(registered["fragments_not_placed"]),
            "fragments_not_placed": registered["fragments_not_placed"]}


def run_on_set(truth: TruthSet, backend: str, config: dict, work: Path) -> dict[str, Any]:
    """Reconstruct the set with `backend` (TRUTH: the oracle, always afresh, so that it
    answers every pair itself) and evaluate it; a run that stops with an error is a row with
    that error."""
    out = work / "runs" / truth.folder.name / ("truth" if backend == TRUTH else backend)
    if backend == TRUTH:
        shutil.rmtree(out, ignore_errors=True)
    settings = {**config, "global_registration": "fpfh-ransac" if backend == TRUTH else backend}
    start = time.perf_counter()
    with registration_by(backend, truth) as oracle:
        try:
            report = reconstruct(truth.folder, out, settings, progress=True)
        except ValueError as error:
            return {"fragments": len(truth.poses),
                    "failed": str(error).replace(str(truth.folder), truth.folder.name),
                    "seconds": time.perf_counter() - start}
    seconds = time.perf_counter() - start
    if oracle is not None and oracle.calls == 0:
        raise RuntimeError("the truth back-end was never asked: the pipeline no longer calls "
                           "registration.register_global_with_confidence; update registration_by")
    stages = report["stages"]
    return {**evaluate_run(out, report, truth), "seconds": seconds,
            "registration_seconds": sum(stages[s]["seconds"] for s in REGISTRATION_STAGES)}


def markdown(results: dict[str, dict]) -> str:
    """One row per set and back-end."""
    lines = ["| set | fragments | pairs >30 / 10-30 / <10 % | back-end | placed within "
             f"{100 * PLACED_METRES:.0f} cm, {PLACED_DEGREES:.0f} deg | ATE (m) | wrong edges "
             "kept / of them contradicted / edges | right pair answers | not placed | seconds "
             "(registration / all) | named unconfirmed (of them off; placed off) |",
             "|" + "---|" * 11]
    for name, entry in results.items():
        bands = " / ".join(map(str, entry["about"]["pairs_by_band"]))
        for backend, row in entry["rows"].items():
            head = f"| {name} | {row['fragments']} | {bands} | {backend} |"
            if "unavailable" in row or "failed" in row:
                reason = (f"unavailable: {row['unavailable']}" if "unavailable" in row
                          else f"failed: {row['failed'].split(';')[0]}")
                lines.append(f"{head} {reason} |" + " |" * 6)
                continue
            lines.append(f"{head} {row['within_tolerance']} of {row['fragments']} | "
                         f"{row['ate_rmse']:.3f} | {row['wrong_edges_kept']} / "
                         f"{row['contradicted_wrong_edges_kept']} / {row['edges']} | "
                         f"{row['right_answers']} of {row['pairs']} | {row['not_placed']} | "
                         f"{row['registration_seconds']:.1f} / {row['seconds']:.1f} | "
                         f"{row['unconfirmed']} ({row['unconfirmed_off']}; {row['off']}) |")
    return "\n".join(lines)


def common_ate(rows: Sequence[dict], truth: TruthSet) -> tuple[int, list[float]]:
    """The fragments that all of `rows` place, and each run's ATE (m) over just those, under
    its alignment to the truth fitted on just those (`best_alignment`)."""
    common = sorted(set.intersection(*(set(row["poses"]) for row in rows)), key=int)
    if not common:
        return 0, [float("nan")] * len(rows)
    ates = []
    for row in rows:
        errors, _ = best_alignment([np.array(row["poses"][f]) for f in common], truth,
                                   [int(f) for f in common])
        ates.append(float(np.sqrt(np.mean([m ** 2 for m, _ in errors]))))
    return len(common), ates


def ate_verdict(ours: float, theirs: float, oracle: float, spread: float | None) -> str:
    """Whether an ATE `ours` is no higher than `theirs` (to ATE_RESOLUTION), or no higher
    than the truth oracle's over the same fragments (`oracle`: perfect pair answers end
    there, so a lower ATE is the pose graph's luck, not a better back-end's), or higher by
    less than ICP moves the set's own truth (`truth_icp_spread`): a difference nothing
    measured here can rank."""
    if ours <= theirs + ATE_RESOLUTION:
        return "no higher"
    if ours <= oracle + ATE_RESOLUTION:
        return f"higher by {ours - theirs:.4f}, but no higher than the truth's"
    if spread is not None and ours - theirs <= spread:
        return f"higher by {ours - theirs:.4f}, less than the truth's ICP spread"
    return "HIGHER"


def verdicts(results: dict[str, dict]) -> list[str]:
    """Per set: does geotransformer place at least as many fragments within tolerance as
    each classical back-end that has a result, and at what ATE over the fragments both place,
    beside the truth oracle's over the same fragments (`common_ate`: where the oracle's own
    ATE differs from a back-end's as much as two back-ends differ, refinement and pose-graph
    optimisation decide those millimetres, not the back-end), and is that ATE no higher
    (`ate_verdict`, against the set's `truth_icp_spread`)?"""
    lines = []
    for name, entry in results.items():
        rows = entry["rows"]
        learned = rows.get("geotransformer", {}).get("within_tolerance")
        if learned is None:
            lines.append(f"{name}: geotransformer has no result")
            continue
        others = {b: r.get("within_tolerance", "failed" if "failed" in r else "unavailable")
                  for b, r in rows.items() if b not in ("geotransformer", TRUTH)}
        verdict = ("at least as many as" if all(learned >= n for n in others.values()
                                                if isinstance(n, int)) else "FEWER than")
        spread = entry.get("truth_icp_spread")
        shared = [f"{backend} {ours:.4f} against {theirs:.4f} over the {both} both place "
                  f"(the truth {oracle:.4f}): {ate_verdict(ours, theirs, oracle, spread)}"
                  for backend, (both, (ours, theirs, oracle)) in entry.get("common_ate", {}).items()]
        lines.append(f"{name}: geotransformer places {learned} within tolerance, {verdict} "
                     f"{', '.join(f'{b} {n}' for b, n in others.items())} "
                     f"(truth: {rows[TRUTH].get('within_tolerance', 'failed')})"
                     + (f"; the truth's ICP spread {spread:.4f} m" if spread is not None else "")
                     + (f"; ATE (m): {'; '.join(shared)}" if shared else ""))
    return lines


def benchmark_unordered(args: argparse.Namespace, config: dict) -> None:
    """Build the sets, run every back-end and the truth on each, print and write the results."""
    work = args.work / "unordered"
    folders = make_synthetic_sets(work, args.sequences, args.frames or 500, args.seed)
    if args.real.is_dir():
        folders = make_real_sets(work, args.real, args.seed, args.real_draws) + folders
    else:
        print(f"real set left out: {args.real} is not a folder", flush=True)
    results: dict[str, dict] = {}
    for folder in folders:
        truth = load_set(folder)
        rows: dict[str, dict] = {}
        for backend in [TRUTH, *args.backends]:
            reason = None if backend == TRUTH else backend_unavailable(backend, config)
            rows[backend] = ({"fragments": len(truth.poses), "unavailable": reason} if reason
                             else run_on_set(truth, backend, config, work))
            print(f"{truth.name} {backend}: {rows[backend].get('within_tolerance', '-')} of "
                  f"{len(truth.poses)} within tolerance", flush=True)
        results[truth.name] = {"folder": str(folder), "about": truth.about, "rows": rows,
                               "truth_icp_spread": truth_icp_spread(truth, config),
                               "common_ate": {
                                   backend: common_ate([rows["geotransformer"], row, rows[TRUTH]], truth)
                                   for backend, row in rows.items()
                                   if backend not in ("geotransformer", TRUTH) and all(
                                       "poses" in r for r in (row, rows[TRUTH], rows.get("geotransformer", {})))}}
    output = {"truth": TRUTH_NOTE, "tolerance": {"metres": PLACED_METRES,
                                                 "degrees": PLACED_DEGREES}, "sets": results}
    print(markdown(results) if args.markdown else json.dumps(output, indent=1))
    print(TRUTH_NOTE)
    print("\n".join(verdicts(results)))
    if args.output:
        args.output.write_text(json.dumps(output, indent=1) + "\n")
