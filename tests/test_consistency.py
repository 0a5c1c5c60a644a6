"""Consensus of pairwise edges (fragment folders): edges the placement most edges agree on
contradicts are rejected, an edge that only an unconfirmed rival contradicts is rejected with
it, and correct or merely noisy edge sets keep everything."""
import warnings

import numpy as np
from scipy.spatial.transform import Rotation

from pipelines.reconstruction.consistency import (CYCLE_TOLERANCE, GUESS_CONFIRMATION,
                                                  confirmed_guesses,
                                                  contradicted_edges, edges_off_placement,
                                                  loop_placed_fragments, unconfirmed_fragments)
from pipelines.reconstruction.motions import deviation, deviations


def _poses(n_fragments: int, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    poses = []
    for _ in range(n_fragments):
        pose = np.identity(4)
        pose[:3, :3] = Rotation.from_rotvec(rng.normal(0, 0.5, 3)).as_matrix()
        pose[:3, 3] = rng.normal(0, 1, 3)
        poses.append(pose)
    return poses


def _edges(n_fragments: int, seed: int = 0) -> list[dict]:
    """Every pair s < t of fragments in random poses, with its true s -> t transformation."""
    poses = _poses(n_fragments, seed)
    return [{"source": s, "target": t, "kept": True, "overlap": 0.5,
             "transformation": np.linalg.inv(poses[t]) @ poses[s]}
            for s in range(n_fragments) for t in range(s + 1, n_fragments)]


def _shifted(edge: dict, metres: float) -> dict:
    moved = np.identity(4)
    moved[:3, 3] = [metres, 0.0, 0.0]
    return {**edge, "transformation": moved @ edge["transformation"]}


def _centres(n: int) -> list[np.ndarray]:
    return [np.zeros(3)] * n


def test_wrong_edges_among_correct_ones_are_rejected():
    edges = _edges(6)
    edges[0] = _shifted(edges[0], 1.5)                      # 0 -> 1 matched the wrong place
    edges[7] = _shifted(edges[7], -2.0)                     # and 1 -> 4 too
    rejected = contradicted_edges(edges, _centres(6))
    assert sorted(rejected) == [0, 7]
    assert all(reason.startswith("contradicted: off the placement that 13 other edges agree on")
               and not undecided for reason, undecided in rejected.values())


def test_correct_and_noisy_sets_keep_everything():
    edges = _edges(6)
    assert contradicted_edges(edges, _centres(6)) == {}
    noisy = [_shifted(e, (-1) ** k * 0.4 * CYCLE_TOLERANCE) for k, e in enumerate(edges)]
    assert contradicted_edges(noisy, _centres(6)) == {}


def test_an_unconfirmed_edge_that_a_rival_contradicts_goes_with_it():
    """One bad triangle cannot say which edge is wrong: its three edges go, the edge that no
    other edge contradicts (2-3) stays."""
    edges = [e for e in _edges(4) if (e["source"], e["target"]) in ((0, 1), (0, 2), (1, 2), (2, 3))]
    edges[0] = _shifted(edges[0], 1.5)
    rejected = contradicted_edges(edges, _centres(4))
    assert sorted(rejected) == [0, 1, 2]
    assert sum(reason.startswith("contradicted") and not undecided
               for reason, undecided in rejected.values()) == 1
    assert sum(reason.startswith("ambiguous") and undecided
               for reason, undecided in rejected.values()) == 2


def test_rejected_edges_are_not_counted_and_results_are_deterministic():
    edges = _edges(5)
    edges[3] = _shifted(edges[3], 1.0)
    dropped = [{**e, "kept": False} if k == 5 else e for k, e in enumerate(edges)]
    first = contradicted_edges(dropped, _centres(5))
    assert first == contradicted_edges(dropped, _centres(5))
    assert 5 not in first and list(first) == [3]


def test_deviation_is_measured_at_the_fragment_not_its_frame_origin():
    """A 2 degree error of a fragment 10 m from its frame origin moves its points by ~4 cm
    at its centroid, not 35 cm."""
    turn = np.identity(4)
    turn[:3, :3] = Rotation.from_euler("z", 2, degrees=True).as_matrix()
    centre = np.array([10.0, 0.0, 0.0])
    about_centre = np.identity(4)
    about_centre[:3, 3] = centre - turn[:3, :3] @ centre
    about_centre[:3, :3] = turn[:3, :3]
    assert deviation(about_centre, np.identity(4), centre) < 0.05
    assert deviation(turn, np.identity(4), centre) > 0.3


def test_a_third_of_wrong_edges_among_noisy_right_ones_are_all_found():
    """30 fragments, every pair registered, each answer a few centimetres off and 100 of the
    435 answers 1-3 m off: exactly those 100 are rejected. (An answer off by less than twice
    the tolerance may pass on a long path of the consensus tree.)"""
    rng = np.random.default_rng(0)
    edges = [_shifted(e, rng.uniform(-0.08, 0.08)) for e in _edges(30, 1)]
    wrong = set(rng.choice(len(edges), 100, replace=False).tolist())
    edges = [_shifted(e, rng.uniform(1.0, 3.0)) if k in wrong else e for k, e in enumerate(edges)]
    assert set(contradicted_edges(edges, _centres(30))) == wrong


def test_refined_edges_off_the_placement_are_dropped_only_where_loops_remain():
    """The placement is the truth and the edge 0-1 slid 0.6 m off it. With every pair of
    four fragments linked, 0-1 is dropped (0 and 1 keep their loops); in a triangle 0-1-2
    with a tail 2-3, dropping it would leave 0 and 1 each on one edge, so it stays."""
    poses = _poses(4)
    slid = [(e["source"], e["target"], _shifted(e, 0.6)["transformation"]
             if (e["source"], e["target"]) == (0, 1) else e["transformation"]) for e in _edges(4)]
    found = edges_off_placement(slid, poses, _centres(4))
    assert [k for k, _ in found] == [0] and found[0][1] > 0.5
    triangle_and_tail = [edge for edge in slid if edge[:2] in ((0, 1), (0, 2), (1, 2), (2, 3))]
    assert edges_off_placement(triangle_and_tail, poses, _centres(4)) == []


def test_batched_deviations_equal_the_one_at_a_time_ones():
    """The consensus scores hypotheses with `deviations` (all edges at once); it must equal
    `deviation` on random motions within 1e-9 m."""
    rng = np.random.default_rng(3)
    first, second = _poses(40, 1), _poses(40, 2)
    centres = rng.normal(0, 3, (40, 3))
    batched = deviations(np.array(first), np.array(second), centres)
    assert np.allclose(batched, [deviation(a, b, c) for a, b, c in zip(first, second, centres)],
                       rtol=0, atol=1e-9)
    centres.flags.writeable = False             # as Open3D's and the pair cache's arrays
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert np.array_equal(deviations(np.array(first), np.array(second), centres), batched)


def test_fragments_on_edges_no_loop_confirms_are_named():
    """A triangle 0-1-2 with fragment 3 on 2-3 alone and 4 on a chain 3-4: 3 and 4 rest on
    bridges only (3 on two of them), the triangle's fragments do not; a rejected edge does
    not count, nor does a kept guess, and a fragment without kept edges is no concern here."""
    edges = [{"source": s, "target": t, "kept": True} for s, t in ((0, 1), (1, 2), (0, 2), (2, 3), (3, 4))]
    edges.append({"source": 1, "target": 4, "kept": False})
    assert unconfirmed_fragments(6, edges) == {3: [(2, 3), (3, 4)], 4: [(3, 4)]}
    edges[-1]["kept"] = True                       # 1-4 closes the loop 1-2-3-4
    assert unconfirmed_fragments(6, edges) == {}
    edges[-1]["guess"] = "ambiguous"               # a kept guess: no cross-check
    assert unconfirmed_fragments(6, edges) == {3: [(2, 3), (3, 4)], 4: [(3, 4)]}


def test_guesses_that_agree_with_the_placement_are_confirmed():
    """Kept chain 0-1-2-3 and 4-5 apart; guesses: 0-2 right (confirmed), 1-3 a metre off (not),
    2-4 right but between fragments no kept edge connects (nothing to agree with), and a kept
    edge flagged as a guess is not counted again."""
    every = {(e["source"], e["target"]): e for e in _edges(6)}
    chain = [every[p] for p in ((0, 1), (1, 2), (2, 3), (4, 5))]
    guesses = [{**every[(0, 2)], "kept": False, "guess": "ambiguous"},
               {**_shifted(every[(1, 3)], 1.0), "kept": False, "guess": "ambiguous"},
               {**every[(2, 4)], "kept": False, "guess": "sliding"}]
    edges = chain + guesses + [{**every[(0, 3)], "guess": "ambiguous"}]
    confirmed = confirmed_guesses(edges, _centres(6))
    assert list(confirmed) == [4]
    assert confirmed[4].startswith("a guess, but it agrees with the placement that 5 kept edges")
    assert confirmed_guesses([{**e, "guess": ""} for e in edges], _centres(6)) == {}


def test_a_guess_is_confirmed_only_nearer_the_placement_than_any_rival():
    """A guess 0.2 m off the placement of the kept chain agrees within the consensus's path
    tolerance but is as near a rival (more than 0.25 m from it) as to the placement: not
    confirmed; 0.05 m off, it is."""
    every = {(e["source"], e["target"]): e for e in _edges(4)}
    chain = [every[p] for p in ((0, 1), (1, 2), (2, 3))]
    for metres, confirmed in ((0.2, []), (0.05, [3])):
        guess = {**_shifted(every[(0, 2)], metres), "kept": False, "guess": "ambiguous"}
        assert metres < CYCLE_TOLERANCE * np.sqrt(2)
        assert list(confirmed_guesses(chain + [guess], _centres(4))) == confirmed
    assert GUESS_CONFIRMATION == 0.125


def _open(edge: dict, **flags) -> dict:
    return {**edge, "kept": False, **flags}


def test_a_loop_of_an_undecided_answer_and_a_guess_places_a_fragment():
    """Kept triangle 0-1-2. Fragment 3: an undecided answer 0-3 and a guess 1-3 agree, so 3
    joins through the loop they close (a sliding guess 2-3 does not vote). Fragment 4:
    two guesses 0-4 and 1-4 wrong alike (the same metre's shift) agree with each other, but
    guesses alone do not place it. Fragment 5 then joins on 3-5 (undecided) and 2-5 (a
    guess), through fragment 3 that joined first; its kept edge 5-6 to fragment 6 outside
    is opened."""
    every = {(e["source"], e["target"]): e for e in _edges(7)}
    triangle = [every[p] for p in ((0, 1), (0, 2), (1, 2))]
    edges = triangle + [
        _open(every[(0, 3)], undecided=True), _open(every[(1, 3)], guess="ambiguous"),
        _open(_shifted(every[(2, 3)], 2.0), guess="sliding"),
        _open(_shifted(every[(0, 4)], 1.0), guess="ambiguous"),
        _open(_shifted(every[(1, 4)], 1.0), guess="ambiguous"),
        _open(every[(3, 5)], undecided=True), _open(every[(2, 5)], guess="ambiguous"),
        every[(5, 6)]]
    placed = loop_placed_fragments(edges, _centres(7))
    assert sorted(placed.kept) == [3, 4, 8, 9]
    assert placed.kept[3].startswith("open, but 2 answers through fragments 0, 1 place fragment 3")
    assert list(placed.opened) == [10] and placed.opened[10].startswith("opened: fragment 5")


def test_two_loops_that_place_a_fragment_apart_place_it_nowhere():
    """Fragment 3 has two loops: the undecided 0-3 with the guess 1-3 at its true place, and
    the undecided 2-3 with the guess 3-4 a metre away from it: both stand, so 3 stays out;
    with only the first loop it joins."""
    poses = _poses(5)
    every = {(e["source"], e["target"]): e for e in _edges(5)}
    elsewhere = poses[3].copy()
    elsewhere[:3, 3] += [1.0, 0.0, 0.0]
    triangle = [every[p] for p in ((0, 1), (0, 2), (1, 2), (0, 4), (1, 4))]
    right = [_open(every[(0, 3)], undecided=True), _open(every[(1, 3)], guess="ambiguous")]
    wrong = [_open({**every[(2, 3)], "transformation": np.linalg.inv(elsewhere) @ poses[2]},
                   undecided=True),
             _open({**every[(3, 4)], "transformation": np.linalg.inv(poses[4]) @ elsewhere},
                   guess="ambiguous")]
    assert loop_placed_fragments(triangle + right + wrong, _centres(5)) == ({}, {})
    assert sorted(loop_placed_fragments(triangle + right, _centres(5)).kept) == [5, 6]
