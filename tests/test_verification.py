"""Geometric verification of LGR's choice (`o3d_geotr.registration.verification`)."""
from __future__ import annotations

import dataclasses

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from o3d_geotr.registration.lgr import LGRConfig, refine_transforms, verified_transform
from o3d_geotr.registration.procrustes import apply_transform
from o3d_geotr.registration.verification import (OccupancyGrid, even_sample, icp_refined, motion_distance,
                                                  near_shares)
from pipelines.evaluation.motion_errors import rotation_error_degrees
from pipelines.reconstruction.motions import deviation


def _transforms(count: int, seed: int, degrees: float, metres: float) -> torch.Tensor:
    rng = np.random.default_rng(seed)
    out = np.tile(np.eye(4), (count, 1, 1))
    out[:, :3, :3] = Rotation.from_rotvec(rng.normal(size=(count, 3)) * np.radians(degrees)).as_matrix()
    out[:, :3, 3] = rng.normal(size=(count, 3)) * metres
    return torch.from_numpy(out).float()


def _room(seed: int, count: int = 3000) -> torch.Tensor:
    """Points on the floor and two walls of a 4 x 3 x 2.5 m corner, with a box on the floor."""
    rng = np.random.default_rng(seed)
    floor = np.c_[rng.uniform(0, 4, count), rng.uniform(0, 3, count), np.zeros(count)]
    wall_x = np.c_[np.zeros(count // 2), rng.uniform(0, 3, count // 2), rng.uniform(0, 2.5, count // 2)]
    wall_y = np.c_[rng.uniform(0, 4, count // 2), np.zeros(count // 2), rng.uniform(0, 2.5, count // 2)]
    box = np.c_[rng.uniform(1, 1.6, count // 3), rng.uniform(1, 1.4, count // 3), rng.uniform(0, 0.8, count // 3)]
    return torch.from_numpy(np.concatenate([floor, wall_x, wall_y, box])).float()


def test_batched_refinement_equals_each_hypothesis_refined_alone():
    gen = torch.Generator().manual_seed(3)
    ref = torch.rand(2000, 3, generator=gen) * 3
    src = ref + 0.05 * torch.randn(2000, 3, generator=gen)
    scores = torch.rand(2000, generator=gen)
    starts = _transforms(6, 3, 5.0, 0.1)
    cfg = LGRConfig(acceptance_radius=0.2)
    batched = refine_transforms(ref, src, scores, starts, cfg)
    for start, refined in zip(starts, batched):
        torch.testing.assert_close(refined, refine_transforms(ref, src, scores, start, cfg),
                                   rtol=0, atol=1e-5)


def test_occupancy_shares_equal_the_cell_neighbourhoods_counted_one_by_one():
    """A moved point counts if its cell is within `dilation` cells (in every axis) of a cell
    holding a target point: checked point by point on random clouds and motions."""
    target = _room(0, 600)
    points = even_sample(_room(1, 900), 256)
    transforms = _transforms(20, 1, 4.0, 0.15)
    for cell, dilation in ((0.1, 1), (0.05, 2), (0.07, 0)):
        grid = OccupancyGrid(target, cell, dilation)
        origin = grid.origin.double().numpy()
        occupied = {tuple(c) for c in np.floor((target.double().numpy() - origin) / cell).astype(int)}
        expected = []
        for transform in transforms:
            cells = np.floor((apply_transform(points, transform).double().numpy() - origin) / cell).astype(int)
            near = [any((c[0] + i, c[1] + j, c[2] + k) in occupied
                        for i in range(-dilation, dilation + 1) for j in range(-dilation, dilation + 1)
                        for k in range(-dilation, dilation + 1)) for c in cells]
            expected.append(np.mean(near))
        np.testing.assert_allclose(grid.shares(points, transforms).numpy(), expected, atol=1e-6)


def test_occupancy_grid_of_a_wide_target_stays_bounded():
    """A target 2 x 1.5 x 1.25 km at 10 cm cells would need ~4 x 10^12 cells; the cells grow
    instead, and a point on the target still counts."""
    from o3d_geotr.registration import verification
    target = _room(5, 300) * 500.0
    grid = OccupancyGrid(target, 0.1, 1)
    assert grid.occupied.numel() <= verification.MAX_GRID_CELLS and grid.cell > 1.0
    assert float(grid.shares(target[:50], torch.eye(4)[None])[0]) == 1.0


def test_near_shares_count_points_within_the_radius():
    target, points = _room(2, 500), _room(3, 200)
    transforms = _transforms(5, 2, 3.0, 0.05)
    moved = apply_transform(points, transforms)
    distances = torch.cdist(moved.double(), target.double()[None].expand(5, -1, -1)).min(dim=2).values
    np.testing.assert_allclose(near_shares(target, points, transforms, 0.05),
                               (distances < 0.05).double().mean(dim=1).numpy())


def _verify_with_ambiguity(lgr_answer, hypotheses, target, source, ref_corr, src_corr, cfg):
    return verified_transform(lgr_answer, hypotheses, ref_corr, src_corr, torch.ones(len(ref_corr)),
                              target, source, cfg)


def _verify(lgr_answer, hypotheses, target, source, ref_corr, src_corr, cfg):
    return _verify_with_ambiguity(lgr_answer, hypotheses, target, source, ref_corr, src_corr, cfg)[0]


def test_verification_prefers_the_hypothesis_the_clouds_bear_out():
    """LGR's answer slides the source 0.6 m along the floor; one local hypothesis is 2 degrees
    and 5 cm off the truth, the rest far off. Refined on the correspondences (300 right, 300
    wrong) the near one reaches the truth and wins; where LGR's answer is the truth, it stays
    (ties go to it); a candidate with under `verify_support` of LGR's support is not taken."""
    target = _room(4)
    truth = _transforms(1, 4, 20.0, 0.5)[0]
    source = apply_transform(target, torch.linalg.inv(truth))
    slid = truth.clone()
    slid[0, 3] += 0.6
    near = _transforms(1, 5, 2.0, 0.05)[0] @ truth
    hypotheses = torch.cat([_transforms(30, 6, 60.0, 1.0), near[None], _transforms(30, 7, 60.0, 1.0)])
    rng = np.random.default_rng(8)
    right, wrong = rng.choice(len(target), 300, replace=False), rng.choice(len(target), (2, 300))
    ref_corr = torch.cat([target[right], target[wrong[0]]])
    src_corr = torch.cat([source[right], source[wrong[1]]])
    cfg = dataclasses.replace(LGRConfig(acceptance_radius=0.2), verify_candidates=4)
    chosen = _verify(slid, hypotheses, target, source, ref_corr, src_corr, cfg)
    torch.testing.assert_close(chosen, truth, rtol=0, atol=1e-4)
    assert torch.equal(_verify(truth, hypotheses, target, source, ref_corr, src_corr, cfg), truth)
    # The slide supported by 2000 matches of its own: the truth's 300 are under half of them.
    slid_corr = torch.randint(len(target), (2000,), generator=torch.Generator().manual_seed(9))
    ref_many = torch.cat([ref_corr, target[slid_corr]])
    src_many = torch.cat([src_corr, apply_transform(target[slid_corr], torch.linalg.inv(slid))])
    assert torch.equal(_verify(slid, hypotheses, target, source, ref_many, src_many, cfg), slid)


def test_icp_refines_candidates_near_the_truth_onto_it():
    """Candidates 3 degrees and 10 cm off a room corner's true alignment end within 5 mm and
    0.3 degrees of it after `icp_refined` (point-to-plane ICP of a 512-point source sample),
    and the verification, given such an answer and correspondences that agree with it
    exactly (so LGR's own refinement keeps it where it is), returns it refined."""
    target = _room(10)
    truth = _transforms(1, 11, 20.0, 0.5)[0]
    source = apply_transform(target, torch.linalg.inv(truth))
    starts = _transforms(3, 12, 3.0, 0.1) @ truth
    cfg = dataclasses.replace(LGRConfig(acceptance_radius=0.2), verify_candidates=2,
                              verify_icp_iterations=15, verify_icp_radius=0.15)
    refined = icp_refined(starts, target, even_sample(source, cfg.verify_points), cfg)
    for estimate in refined:
        assert rotation_error_degrees(estimate.double().numpy(), truth.double().numpy()) < 0.3
        assert float(torch.linalg.norm(estimate[:3, 3] - truth[:3, 3])) < 0.005
    ref_corr = target[:500]
    src_corr = apply_transform(ref_corr, torch.linalg.inv(starts[0]))
    chosen = _verify(starts[0], starts[1:], target, source, ref_corr, src_corr, cfg)
    torch.testing.assert_close(chosen, truth, rtol=0, atol=5e-3)
    unrefined = _verify(starts[0], starts[1:], target, source, ref_corr, src_corr,
                        dataclasses.replace(cfg, verify_icp_iterations=0))
    assert float(torch.linalg.norm(unrefined[:3, 3] - truth[:3, 3])) > 0.05


def test_motion_distance_equals_the_one_at_a_time_formula_and_is_exact_near_zero():
    """On random motions the batched distance equals the straightforward one (the centre's
    displacement plus `rotation_error_degrees` in radians) within 1e-12; a float32-rounded
    rotation is 0 from itself (an arccos of the cosine alone gives up to 4e-4 there)."""
    motions = _transforms(12, 13, 90.0, 1.0).double()
    centre = torch.tensor([1.5, -0.4, 2.0], dtype=torch.float64)
    expected = [float(np.linalg.norm((m[:3, :3] - motions[0, :3, :3]).numpy() @ centre.numpy()
                                     + (m[:3, 3] - motions[0, :3, 3]).numpy()))
                + np.radians(rotation_error_degrees(m.numpy(), motions[0].numpy()))
                for m in motions]
    np.testing.assert_allclose(motion_distance(motions, motions[0], centre).numpy(), expected,
                               rtol=0, atol=1e-12)
    rounded = _transforms(20, 14, 90.0, 1.0).float().double()
    assert float(motion_distance(rounded, rounded, centre).max()) < 1e-6
    assert [deviation(m.numpy(), m.numpy(), centre.numpy()) for m in rounded] == \
        motion_distance(rounded, rounded, centre).tolist()


def _corridor(seed: int, count: int = 3000) -> torch.Tensor:
    """Floor and side walls of a 6 x 2 x 2.5 m corridor centred on the origin: the same under
    a half turn about the vertical axis."""
    rng = np.random.default_rng(seed)
    floor = np.c_[rng.uniform(-3, 3, count), rng.uniform(-1, 1, count), np.zeros(count)]
    side = np.c_[rng.uniform(-3, 3, count), np.full(count, 1.0), rng.uniform(0, 2.5, count)]
    half = np.r_[floor, side]
    return torch.from_numpy(np.r_[half, half * [-1, -1, 1]]).float()


def test_ambiguity_tells_a_unique_answer_from_a_guess_between_two():
    """In a room corner the right answer has no rival that the clouds bear out (ambiguity
    below 0.3); in a corridor alike at both ends the half-turned alignment puts as much of
    the source onto the target (ambiguity 1), whichever of the two is chosen."""
    cfg = dataclasses.replace(LGRConfig(acceptance_radius=0.2), verify_candidates=4)
    target = _room(14)
    truth = _transforms(1, 15, 20.0, 0.5)[0]
    source = apply_transform(target, torch.linalg.inv(truth))
    hypotheses = _transforms(40, 16, 60.0, 1.0)
    ref_corr = target[:400]
    src_corr = apply_transform(ref_corr, torch.linalg.inv(truth))
    chosen, doubt = _verify_with_ambiguity(truth, hypotheses, target, source, ref_corr, src_corr, cfg)
    assert torch.equal(chosen, truth) and doubt < 0.3

    target = _corridor(17)
    source = apply_transform(target, torch.linalg.inv(truth))
    turn = torch.diag(torch.tensor([-1.0, -1.0, 1.0, 1.0]))
    flipped = turn @ truth          # then the half turn about the corridor's axis
    pick = torch.randperm(len(target), generator=torch.Generator().manual_seed(18))[:400]
    ref_corr = torch.cat([target[pick[:200]], target[pick[200:]]])
    src_corr = torch.cat([apply_transform(target[pick[:200]], torch.linalg.inv(truth)),
                          apply_transform(target[pick[200:]], torch.linalg.inv(flipped))])
    hypotheses = torch.cat([_transforms(20, 19, 60.0, 1.0), flipped[None]])
    chosen, doubt = _verify_with_ambiguity(truth, hypotheses, target, source, ref_corr, src_corr, cfg)
    assert doubt > 0.95
