"""Local-to-global registration (paper sec. 3.4): one transform hypothesis per superpoint
correspondence from its patch's point correspondences, the hypothesis with most global inliers
wins, then N_r rounds of inlier-weighted SVD refinement (reference `LocalGlobalRegistration`)."""
from __future__ import annotations

from dataclasses import dataclass

import torch

from ..matching.optimal_transport import INF, masked_exp, valid_first
from .procrustes import apply_transform, weighted_procrustes
from .verification import (ambiguity, even_sample, icp_refined, near_shares, overlap_candidates,
                           supported, verified_choice)

# Residual entries verified at once: about 1 MB of float32 residual vectors (H x C x 3),
# 2 MB of float64 squared residuals (H x C).
LGR_GROUP_ELEMENTS = 2 ** 18


@dataclass
class LGRConfig:
    k: int = 3
    acceptance_radius: float = 0.1
    mutual: bool = True
    confidence_threshold: float = 0.05
    use_dustbin: bool = False
    use_global_score: bool = False
    correspondence_threshold: int = 3
    correspondence_limit: int | None = None
    num_refinement_steps: int = 5
    # Geometric verification on the clouds (`verification`; 0: off, the paper's LGR): this
    # many local hypotheses, chosen on an occupancy grid of cells verify_cell grown by
    # verify_dilation cells, refined and judged with LGR's answer by the share of
    # verify_points source points within verify_radius of the target (network units), among
    # those that keep verify_support of the correspondences LGR's answer keeps; with
    # verify_icp_iterations (0: off), each candidate is first refined by point-to-plane ICP
    # of those source points within verify_icp_radius, then half of it. The answer's
    # ambiguity counts as rivals the candidates more than ambiguity_distance from it.
    verify_candidates: int = 0
    verify_cell: float = 0.1
    verify_dilation: int = 1
    verify_radius: float = 0.05
    verify_points: int = 512
    verify_support: float = 0.5
    verify_icp_iterations: int = 0
    verify_icp_radius: float = 0.15
    ambiguity_distance: float = 0.25


def correspondence_matrix(score_mat: torch.Tensor, ref_masks: torch.Tensor, src_masks: torch.Tensor,
                          cfg: LGRConfig) -> torch.Tensor:
    """(B, R, C) boolean matrix of (mutual) top-k point matches above the confidence threshold.

    The top-k runs on each patch pair compacted to its valid rows and columns (a few of the
    padded 64, `valid_first`) and is scattered back. Entries of masked rows and columns must
    score 0, as the exp of the transport's log-assignments leaves them: below any threshold,
    so the matrix is the one of the padded patches (a test)."""
    batch, num_rows, num_cols = score_mat.shape
    rows, cols = valid_first(ref_masks), valid_first(src_masks)
    small = torch.gather(torch.gather(score_mat, 1, rows.unsqueeze(2).expand(-1, -1, num_cols)),
                         2, cols.unsqueeze(1).expand(-1, rows.shape[1], -1))
    valid = torch.gather(ref_masks, 1, rows).unsqueeze(2) & torch.gather(src_masks, 1, cols).unsqueeze(1)
    corr = padded_correspondence_matrix(small, valid, cfg)
    flat = (rows.unsqueeze(2) * num_cols + cols.unsqueeze(1)).reshape(batch, -1)
    out = torch.zeros(batch, num_rows * num_cols, dtype=torch.bool, device=score_mat.device)
    return out.scatter(1, flat, corr.reshape(batch, -1)).view(batch, num_rows, num_cols)


def padded_correspondence_matrix(score_mat: torch.Tensor, valid: torch.Tensor, cfg: LGRConfig
                                 ) -> torch.Tensor:
    """`correspondence_matrix` on the patches as given; `valid` (B, R, C) marks the entries
    of valid point pairs."""
    batch, rows, cols = score_mat.shape
    ref_scores, ref_idx = score_mat.topk(k=min(cfg.k, cols), dim=2)
    ref_mat = torch.zeros_like(score_mat).scatter_(2, ref_idx, ref_scores) > cfg.confidence_threshold
    src_scores, src_idx = score_mat.topk(k=min(cfg.k, rows), dim=1)
    src_mat = torch.zeros_like(score_mat).scatter_(1, src_idx, src_scores) > cfg.confidence_threshold
    corr = (ref_mat & src_mat) if cfg.mutual else (ref_mat | src_mat)
    return corr & valid


def inliers(ref_points, src_points, transform, radius: float) -> torch.Tensor:
    """Correspondences within `radius` under a (4, 4) or each of (H, 4, 4) transforms."""
    return torch.linalg.norm(ref_points - apply_transform(src_points, transform), dim=-1) < radius


def inlier_scores(ref_points, src_points, scores, transform, radius: float) -> torch.Tensor:
    return scores * inliers(ref_points, src_points, transform, radius).to(scores.dtype)


# Unit roundoff of float32, and the slack of the error bound of a float32 dot product.
FLOAT32_EPS = 2.0 ** -24
DOT_BOUND_SLACK = 2.0


def inlier_counts(ref_points: torch.Tensor, src_points: torch.Tensor, transforms: torch.Tensor,
                  radius: float) -> torch.Tensor:
    """(H,) number of correspondences within `radius` under each of the (H, 4, 4) transforms.

    The squared residuals of all hypotheses come from one matrix product instead of an
    (H, C, 3) residual tensor (~7x faster at 1000 hypotheses x 13000 correspondences): about
    the centroids c_q, c_p, with q' = q - c_q, p' = p - c_p and t' = t + R c_p - c_q,
    |q - R p - t|^2 = |q'|^2 + p'^T R^T R p' + |t'|^2 - 2 q'^T R p' - 2 q'^T t' + 2 (R^T t')^T p'
    (R^T R kept: float32 rotations are orthonormal only to ~1e-7), linear in per-correspondence
    features (q' p'^T, p' p'^T, q', p', |q'|^2, 1). The features and weights are formed in
    float64; the product runs in float32 (~3.5x faster), and every residual that float32
    rounding could put on the wrong side of radius^2 (the dot-product error bound,
    n u sum |w_i| max |f_i|, doubled) is decided again in float64, so the counts are those of
    the float64 expansion, whose cancellation stays far below float32 rounding of the direct
    residual (`direct_inlier_counts`; a test: equal counts on random inputs). Hypotheses go in
    groups whose (group, C) residuals stay in the CPU cache.
    """
    q, p = ref_points.double(), src_points.double()
    centre_q, centre_p = q.mean(0), p.mean(0)
    q, p = q - centre_q, p - centre_p
    features = torch.cat([(q.unsqueeze(2) * p.unsqueeze(1)).reshape(-1, 9),
                          (p.unsqueeze(2) * p.unsqueeze(1)).reshape(-1, 9), q, p,
                          q.square().sum(1, keepdim=True), torch.ones_like(q[:, :1])], dim=1)
    rotations = transforms[:, :3, :3].double()
    shifted = transforms[:, :3, 3].double() + rotations @ centre_p - centre_q
    weights = torch.cat([-2.0 * rotations.reshape(-1, 9),
                         (rotations.transpose(1, 2) @ rotations).reshape(-1, 9), -2.0 * shifted,
                         2.0 * (rotations.transpose(1, 2) @ shifted.unsqueeze(2)).squeeze(2),
                         torch.ones(len(transforms), 1, dtype=torch.float64, device=q.device),
                         shifted.square().sum(1, keepdim=True)], dim=1)
    features_32, weights_32 = features.float(), weights.float()
    # Error of the float32 product against the float64 one: the rounding of both factors and
    # of the n-term sum, at most (n + 2) u sum_i |w_i f_i| <= (n + 2) u |w|_1 max_c |f_c|_inf.
    gamma = DOT_BOUND_SLACK * (features.shape[1] + 2) * FLOAT32_EPS
    bands = gamma * weights.abs().sum(1) * float(features.abs().max()) + FLOAT32_EPS * radius ** 2
    limit = radius ** 2
    group = max(1, LGR_GROUP_ELEMENTS // max(1, len(src_points)))
    counts = []
    for start in range(0, len(transforms), group):
        margins = (weights_32[start:start + group] @ features_32.T).sub_(limit)
        band = bands[start:start + group].float().unsqueeze(1)
        count = (margins < -band).sum(dim=1)
        rows, cols = torch.nonzero(margins.abs_() <= band, as_tuple=True)
        if len(rows):
            exact = (weights[start + rows] * features[cols]).sum(1) < limit
            count = count.index_add(0, rows, exact.to(count.dtype))
        counts.append(count)
    return torch.cat(counts)


def direct_inlier_counts(ref_points: torch.Tensor, src_points: torch.Tensor,
                         transforms: torch.Tensor, radius: float) -> torch.Tensor:
    """`inlier_counts` from the (H, C, 3) residuals themselves (the reference's form), in
    groups of hypotheses like it."""
    group = max(1, LGR_GROUP_ELEMENTS // max(1, 3 * len(src_points)))
    return torch.cat([inliers(ref_points, src_points, transforms[start:start + group], radius).sum(dim=1)
                      for start in range(0, len(transforms), group)])


def local_hypotheses(ref_points, src_points, scores, patch_of, num_patches: int, threshold: int
                     ) -> torch.Tensor:
    """One weighted-SVD transform per patch with >= `threshold` correspondences, in patch order.

    Correspondences arrive grouped by patch (row-major nonzero), as the reference relies on.
    """
    counts = torch.bincount(patch_of, minlength=num_patches)
    kept = torch.nonzero(counts >= threshold, as_tuple=True)[0]
    if len(kept) == 0:
        return ref_points.new_zeros(0, 4, 4)
    slot = torch.full((num_patches,), -1, dtype=torch.long, device=patch_of.device)
    slot[kept] = torch.arange(len(kept), device=patch_of.device)
    starts = torch.cumsum(counts, 0) - counts
    position = torch.arange(len(patch_of), device=patch_of.device) - starts[patch_of]
    use = slot[patch_of] >= 0
    width = int(counts[kept].max())
    batch_ref = ref_points.new_zeros(len(kept), width, 3)
    batch_src = src_points.new_zeros(len(kept), width, 3)
    batch_scores = scores.new_zeros(len(kept), width)
    target = (slot[patch_of][use], position[use])
    batch_ref[target], batch_src[target], batch_scores[target] = ref_points[use], src_points[use], scores[use]
    return weighted_procrustes(batch_src, batch_ref, batch_scores)


def refine_transforms(ref_points: torch.Tensor, src_points: torch.Tensor, scores: torch.Tensor,
                      transforms: torch.Tensor, cfg: LGRConfig) -> torch.Tensor:
    """LGR's refinement: N_r rounds of SVD weighted by the scores of the correspondences
    within the acceptance radius, of a (4, 4) transform or of each of (H, 4, 4)."""
    batched = transforms.ndim == 3
    src_fit = src_points.expand(len(transforms), -1, -1) if batched else src_points
    ref_fit = ref_points.expand(len(transforms), -1, -1) if batched else ref_points
    transform = transforms
    for _ in range(cfg.num_refinement_steps):
        weights = inlier_scores(ref_points, src_points, scores, transform, cfg.acceptance_radius)
        transform = weighted_procrustes(src_fit, ref_fit, weights)
    return transform


def verified_transform(transform: torch.Tensor, hypotheses: torch.Tensor, ref_points: torch.Tensor,
                       src_points: torch.Tensor, scores: torch.Tensor, ref_cloud: torch.Tensor,
                       src_cloud: torch.Tensor, cfg: LGRConfig) -> tuple[torch.Tensor, float]:
    """LGR's refined `transform`, or the local hypothesis, refined as it is (and by ICP with
    `cfg.verify_icp_iterations`), that the clouds bear out better (`verification`), with the
    answer's `verification.ambiguity`; `ref_points` / `src_points` / `scores`: the
    correspondences LGR verifies on."""
    sample = even_sample(src_cloud, cfg.verify_points)
    chosen = hypotheses[overlap_candidates(hypotheses, ref_cloud, sample, cfg)]
    candidates = torch.cat([transform[None], refine_transforms(ref_points, src_points, scores, chosen, cfg)])
    if cfg.verify_icp_iterations:
        candidates = icp_refined(candidates, ref_cloud, sample, cfg)
    support = inlier_counts(ref_points, src_points, candidates, cfg.acceptance_radius)
    shares, allowed = near_shares(ref_cloud, sample, candidates, cfg.verify_radius), supported(support, cfg)
    choice = verified_choice(shares, allowed)
    return candidates[choice], ambiguity(candidates, shares, allowed, choice, sample, cfg)


def local_to_global_registration(ref_knn_points: torch.Tensor, src_knn_points: torch.Tensor,
                                 ref_knn_masks: torch.Tensor, src_knn_masks: torch.Tensor,
                                 matching_scores: torch.Tensor, node_scores: torch.Tensor,
                                 cfg: LGRConfig, ref_cloud: torch.Tensor | None = None,
                                 src_cloud: torch.Tensor | None = None):
    """Patch points (B, K, 3), masks (B, K), log-assignment (B, K, K) (dustbin removed unless
    cfg.use_dustbin) -> (ref_corr_points, src_corr_points, corr_scores, transform 4x4,
    ambiguity). `ref_cloud` / `src_cloud`: the clouds the network saw, for
    `cfg.verify_candidates`; ambiguity: `verification.ambiguity` of the verified answer, None
    without the verification."""
    # Masked entries hold -1e12 (exp: exactly 0).
    score_mat = masked_exp(matching_scores, matching_scores > -INF / 2, 0.0)
    corr_mat = correspondence_matrix(score_mat, ref_knn_masks, src_knn_masks, cfg)
    if cfg.use_global_score:
        score_mat = score_mat * node_scores.view(-1, 1, 1)
    score_mat = score_mat * corr_mat.to(score_mat.dtype)
    patch, ref_i, src_i = torch.nonzero(corr_mat, as_tuple=True)
    ref_corr, src_corr = ref_knn_points[patch, ref_i], src_knn_points[patch, src_i]
    corr_scores = score_mat[patch, ref_i, src_i]
    if len(corr_scores) == 0:
        return ref_corr, src_corr, corr_scores, torch.eye(4, dtype=ref_corr.dtype, device=ref_corr.device), None

    ver_ref, ver_src, ver_scores = ref_corr, src_corr, corr_scores
    if cfg.correspondence_limit is not None and len(corr_scores) > cfg.correspondence_limit:
        ver_scores, sel = corr_scores.topk(k=cfg.correspondence_limit, largest=True)
        ver_ref, ver_src = ref_corr[sel], src_corr[sel]

    hypotheses = local_hypotheses(ref_corr, src_corr, corr_scores, patch, len(corr_mat),
                                  cfg.correspondence_threshold)
    if len(hypotheses) > 0:
        start = hypotheses[inlier_counts(ver_ref, ver_src, hypotheses, cfg.acceptance_radius).argmax()]
    else:  # degenerate: start from all correspondences
        start = weighted_procrustes(ver_src, ver_ref, ver_scores)
    transform, doubt = refine_transforms(ver_ref, ver_src, ver_scores, start, cfg), None
    if cfg.verify_candidates and len(hypotheses) > 0 and ref_cloud is not None and src_cloud is not None:
        transform, doubt = verified_transform(transform, hypotheses, ver_ref, ver_src, ver_scores,
                                              ref_cloud, src_cloud, cfg)
    return ref_corr, src_corr, corr_scores, transform, doubt
