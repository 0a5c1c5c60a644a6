"""Cycle consistency: a wrong pairwise edge that its loops contradict is rejected; correct
edges, edges in no loop and an ambiguous single bad loop are kept."""
import numpy as np
from scipy.spatial.transform import Rotation

from pipelines.reconstruction.consistency import CYCLE_TOLERANCE, contradicted_edges


def _edges(n_fragments: int, seed: int = 0) -> list[dict]:
    """Every pair s < t of fragments in random poses, with its true s -> t transformation."""
    rng = np.random.default_rng(seed)
    poses = []
    for _ in range(n_fragments):
        pose = np.identity(4)
        pose[:3, :3] = Rotation.from_rotvec(rng.normal(0, 0.5, 3)).as_matrix()
        pose[:3, 3] = rng.normal(0, 1, 3)
        poses.append(pose)
    return [{"source": s, "target": t, "kept": True,
             "transformation": np.linalg.inv(poses[t]) @ poses[s]}
            for s in range(n_fragments) for t in range(s + 1, n_fragments)]


def _shifted(edge: dict, metres: float) -> dict:
    moved = np.identity(4)
    moved[:3, 3] = [metres, 0.0, 0.0]
    return {**edge, "transformation": moved @ edge["transformation"]}


def test_a_wrong_edge_among_correct_ones_is_rejected():
    edges = _edges(5)
    edges[0] = _shifted(edges[0], 1.5)                      # 0 -> 1 matched the wrong place
    rejected = contradicted_edges(edges)
    assert list(rejected) == [0]
    assert rejected[0].startswith("contradicted by 3 of the 3 loops it closes")


def test_small_errors_pass_and_correct_sets_keep_everything():
    edges = _edges(5)
    assert contradicted_edges(edges) == {}
    noisy = [_shifted(e, 0.3 * CYCLE_TOLERANCE) for e in edges]   # each a little off
    assert contradicted_edges(noisy) == {}


def test_one_bad_loop_cannot_name_its_wrong_edge_and_unlooped_edges_stay():
    edges = [e for e in _edges(4) if (e["source"], e["target"]) in ((0, 1), (1, 2), (0, 2),
                                                                     (2, 3))]
    edges[0] = _shifted(edges[0], 1.5)
    assert contradicted_edges(edges) == {}
    assert contradicted_edges([e for e in edges if e["kept"]][:1]) == {}
