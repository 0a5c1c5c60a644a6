"""Every fast path equals the straightforward formulation on random inputs (stated tolerances)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from o3d_geotr.matching import optimal_transport, patches
from o3d_geotr.matching.optimal_transport import LearnableLogOptimalTransport, log_sinkhorn, scaling_sinkhorn
from o3d_geotr.nn import attention, embedding, kpconv
from o3d_geotr.nn.embedding import GeometricStructureEmbedding, pairwise_sq_distances
from o3d_geotr.nn.transformer import GeometricTransformer
from o3d_geotr.registration.lgr import (LGRConfig, correspondence_matrix, direct_inlier_counts,
                                        inlier_counts, local_hypotheses,
                                        padded_correspondence_matrix)
from o3d_geotr.registration.procrustes import weighted_procrustes
from scipy.spatial.transform import Rotation

TOL = 1e-5


def randomise(module: torch.nn.Module, seed: int) -> None:
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.copy_(torch.randn(p.shape, generator=gen) / max(p.shape[-1], 1) ** 0.5)


def cloud(n: int, seed: int, extent: float = 2.0) -> torch.Tensor:
    return torch.from_numpy(np.random.default_rng(seed).uniform(0, extent, (n, 3)).astype(np.float32))


def relative(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).abs().max() / b.abs().max())


@pytest.mark.parametrize("reduction,distance_table", [("max", True), ("mean", True), ("max", False)])
def test_tabulated_embedding_equals_direct(monkeypatch, reduction, distance_table):
    if not distance_table:   # clouds too large for a distance table take the direct term
        monkeypatch.setattr(embedding, "MAX_TABLE_ENTRIES", 0)
    emb = GeometricStructureEmbedding(64, sigma_d=0.2, sigma_a=15, angle_k=3, reduction_a=reduction)
    randomise(emb, 0)
    points = cloud(70, 1, extent=4.0)
    with torch.no_grad():
        direct = emb(points)
        _, _, make_rows = emb.tabulated(points)
        tabulated = torch.cat([make_rows(slice(s, s + 16)) for s in range(0, len(points), 16)])
    assert relative(tabulated, direct) < TOL


def test_tabulated_embedding_gradient_equals_direct():
    """Training takes the tabulated path under autograd (fresh tensors, no reused buffers)."""
    emb = GeometricStructureEmbedding(32, sigma_d=0.2, sigma_a=15, angle_k=3)
    randomise(emb, 0)
    points = cloud(40, 1, extent=3.0)
    weights = torch.randn(40, 40, 32, generator=torch.Generator().manual_seed(2))
    grads = []
    for tabulated in (True, False):
        emb.zero_grad()
        if tabulated:
            _, _, make_rows = emb.tabulated(points)
            out = torch.cat([make_rows(slice(s, s + 16)) for s in range(0, 40, 16)])
        else:
            out = emb(points)
        (out * weights).sum().backward()
        grads.append([p.grad.clone() for p in (emb.proj_d.weight, emb.proj_a.weight, emb.proj_a.bias)])
    for fast, slow in zip(*grads):
        assert relative(fast, slow) < TOL


@pytest.mark.parametrize("lite", [False, True])
def test_transformer_fast_path_equals_paper_formulation(lite):
    model = GeometricTransformer(48, 32, 64, 4, ["self", "cross", "self", "cross"], 0.2, 15.0, 3, lite=lite)
    randomise(model, 2)
    ref, src = cloud(40, 3), cloud(33, 4)
    gen = torch.Generator().manual_seed(5)
    ref_f, src_f = torch.randn(40, 48, generator=gen), torch.randn(33, 48, generator=gen)
    with torch.no_grad():
        fast = model(ref, src, ref_f, src_f, tabulated=True)
        slow = model(ref, src, ref_f, src_f, tabulated=False)
    for a, b in zip(fast, slow):
        assert relative(a, b) < TOL


def test_embedding_rebuilt_per_layer_when_over_memory_budget(monkeypatch):
    model = GeometricTransformer(16, 16, 32, 2, ["self", "cross", "self"], 0.2, 15.0, 3)
    randomise(model, 6)
    ref, src, feats = cloud(30, 7), cloud(25, 8), torch.randn(55, 16, generator=torch.Generator().manual_seed(9))
    with torch.no_grad():
        cached = model(ref, src, feats[:30], feats[30:])
        monkeypatch.setattr(attention, "EMBEDDING_CACHE_BYTES", 0)
        rebuilt = model(ref, src, feats[:30], feats[30:])
    for a, b in zip(cached, rebuilt):
        assert torch.equal(a, b)


def random_ot_inputs(seed: int, scale: float = 3.0):
    gen = torch.Generator().manual_seed(seed)
    scores = torch.randn(6, 20, 17, generator=gen) * scale
    row_masks = torch.rand(6, 20, generator=gen) > 0.3
    col_masks = torch.rand(6, 17, generator=gen) > 0.3
    row_masks[:, 0] = col_masks[:, 0] = True
    return scores, row_masks, col_masks


@pytest.mark.parametrize("scale", [3.0, 30.0])   # 30: exp range beyond float32 (inference dtype)
def test_scaling_sinkhorn_equals_log_domain(scale):
    """Against the log-domain iteration in float64: within float32 rounding of the
    log-probabilities (1e-6 of their magnitude), as accurate as the reference's float32 one."""
    ot = LearnableLogOptimalTransport(100)
    scores, rows, cols = random_ot_inputs(10, scale)
    with torch.no_grad():
        fast = ot(scores, rows, cols)
        exact = LearnableLogOptimalTransport(100, fast=False).double()(scores.double(), rows, cols)
    valid = exact > -1e11
    assert torch.equal(fast > -1e11, valid)
    tolerance = 1e-5 + 1e-6 * float(exact[valid].abs().max())
    assert float((fast.double()[valid] - exact[valid]).abs().max()) < tolerance


@pytest.mark.parametrize("group_bytes", [optimal_transport.SINKHORN_GROUP_BYTES, 1])   # 1: a group per patch
def test_scaling_sinkhorn_gradient_equals_log_domain(group_bytes, monkeypatch):
    """Training runs the scaling form through autograd: same loss gradient as the reference's
    log-domain iteration (masked rows and columns included, one group or many), and no NaN."""
    monkeypatch.setattr(optimal_transport, "SINKHORN_GROUP_BYTES", group_bytes)
    scores, rows, cols = random_ot_inputs(12)
    weights = torch.randn(6, 21, 18, generator=torch.Generator().manual_seed(13))
    grads = []
    for fast in (True, False):
        ot = LearnableLogOptimalTransport(100, fast=fast)
        leaf = scores.clone().requires_grad_(True)
        out = ot(leaf, rows, cols)
        (out.clamp(min=-1e3) * weights).sum().backward()
        grads.append((leaf.grad, ot.alpha.grad))
    (fast_scores, fast_alpha), (slow_scores, slow_alpha) = grads
    assert torch.isfinite(fast_scores).all() and torch.isfinite(fast_alpha)
    assert float((fast_scores - slow_scores).abs().max()) < 1e-4 * float(slow_scores.abs().max())
    assert float((fast_alpha - slow_alpha).abs()) < 1e-4 * float(slow_alpha.abs())


def sparse_patches(seed: int, batch: int = 40, size: int = 64, share: float = 0.2):
    """Transport inputs shaped like inference's: wide patches, few valid entries, scattered."""
    gen = torch.Generator().manual_seed(seed)
    scores = torch.randn(batch, size, size, generator=gen) * 3.0
    row_masks = torch.rand(batch, size, generator=gen) < share
    col_masks = torch.rand(batch, size, generator=gen) < share
    row_masks[:, 3] = col_masks[:, 5] = True
    row_masks[0] = True                       # one patch full: no trimming on its rows
    return scores, row_masks, col_masks


@pytest.mark.parametrize("fast", [True, False])
def test_compacted_transport_equals_padded(fast):
    """The transport on valid entries only, scattered back: the padded iteration's valid
    entries within 1e-6 of their magnitude, and the same masked pattern."""
    scores, rows, cols = sparse_patches(20)
    with torch.no_grad():
        compact = LearnableLogOptimalTransport(100, fast=fast, compact=True)(scores, rows, cols)
        padded = LearnableLogOptimalTransport(100, fast=fast, compact=False)(scores, rows, cols)
    valid = padded > -1e11
    assert compact.shape == padded.shape
    assert torch.equal(compact > -1e11, valid)
    assert float((compact[valid] - padded[valid]).abs().max()) <= 1e-6 * float(padded[valid].abs().max())


def test_compacted_transport_gradient_equals_padded():
    """Training goes through the compaction's gathers and scatter: the same gradients."""
    scores, rows, cols = sparse_patches(21, batch=12, size=24, share=0.4)
    weights = torch.randn(12, 25, 25, generator=torch.Generator().manual_seed(22))
    grads = []
    for compact in (True, False):
        ot = LearnableLogOptimalTransport(100, compact=compact)
        leaf = scores.clone().requires_grad_(True)
        (ot(leaf, rows, cols).clamp(min=-1e3) * weights).sum().backward()
        grads.append((leaf.grad, ot.alpha.grad))
    (fast_scores, fast_alpha), (slow_scores, slow_alpha) = grads
    assert float((fast_scores - slow_scores).abs().max()) < 1e-5 * float(slow_scores.abs().max())
    assert float((fast_alpha - slow_alpha).abs()) < 1e-5 * float(slow_alpha.abs())


def test_inlier_counts_by_one_product_equal_the_residuals():
    """Expanded squared residuals (float64) count exactly what the (H, C, 3) residuals count
    in float64, float32 hypotheses (not quite orthonormal) and an off-origin scene included;
    the reference's float32 residuals differ only on boundary cases, by 1."""
    gen = torch.Generator().manual_seed(23)
    ref = torch.randn(3000, 3, generator=gen) * 1.5 + torch.tensor([4.0, -2.0, 1.5])
    transforms = torch.eye(4).repeat(300, 1, 1)
    transforms[:, :3, :3] = torch.from_numpy(Rotation.random(300, random_state=23).as_matrix()).float()
    transforms[:, :3, 3] = torch.randn(300, 3, generator=gen)
    transforms[1:120] = transforms[0]             # hypotheses near the right one
    transforms[1:120, :3, 3] += 0.05 * torch.randn(119, 3, generator=gen)
    src = (ref - transforms[0, :3, 3]) @ transforms[0, :3, :3] + 0.1 * torch.randn(3000, 3, generator=gen)
    counts = inlier_counts(ref, src, transforms, 0.2)
    assert int(counts.min()) == 0 and int(counts.max()) > 1000
    assert torch.equal(counts, direct_inlier_counts(ref.double(), src.double(), transforms.double(), 0.2))
    assert int((counts - direct_inlier_counts(ref, src, transforms, 0.2)).abs().max()) <= 1


def test_sinkhorn_iterations_backward_equals_autograd_of_the_loop():
    """The hand-written reverse sweep (training) against autograd through the plain iteration
    loop, float64, padded rows / columns included: equal to 1e-10 of the largest gradient."""
    gen = torch.Generator().manual_seed(14)
    kernel = torch.rand(5, 9, 7, generator=gen, dtype=torch.float64) + 0.05
    mu = torch.rand(5, 1, 9, generator=gen, dtype=torch.float64)
    nu = torch.rand(5, 1, 7, generator=gen, dtype=torch.float64)
    mu[:, :, 6:], nu[:, :, 5:] = 0.0, 0.0                       # padding: a, b exactly 0 there
    start = (nu > 0).double()
    weights_a, weights_b = torch.randn(5, 1, 9, generator=gen), torch.randn(5, 1, 7, generator=gen)
    grads = []
    for iterate in (optimal_transport._ScalingIterations.apply, optimal_transport.scaling_iterations):
        leaf = kernel.clone().requires_grad_(True)
        a, b = iterate(leaf, mu, nu, start, 30)
        ((a * weights_a).sum() + (b * weights_b).sum()).backward()
        grads.append((a.detach(), b.detach(), leaf.grad))
    for fast, plain in zip(*grads):
        assert float((fast - plain).abs().max()) <= 1e-10 * float(plain.abs().max())


def test_scaling_sinkhorn_falls_back_when_the_kernel_underflows():
    scores, rows, cols = random_ot_inputs(11, scale=400.0)   # exp range beyond float64
    padded = torch.nn.functional.pad(scores, (0, 1, 0, 1))
    log_mu = torch.full((6, 21), -np.log(37.0))
    log_nu = torch.full((6, 18), -np.log(37.0))
    out = scaling_sinkhorn(padded, log_mu, log_nu, 50)
    assert torch.allclose(out, log_sinkhorn(padded, log_mu, log_nu, 50), atol=1e-3)
    leaf = padded.clone().requires_grad_(True)
    scaling_sinkhorn(leaf, log_mu, log_nu, 50).sum().backward()
    assert torch.isfinite(leaf.grad).all()


def reference_kpconv(conv: kpconv.KPConv, s_feats, q_points, s_points, neighbors) -> torch.Tensor:
    """The reference KPConv forward, verbatim in structure."""
    s_points = torch.cat((s_points, torch.zeros_like(s_points[:1, :]) + 1e6), 0)
    nb = s_points[neighbors, :] - q_points.unsqueeze(1)
    diff = nb.unsqueeze(2) - conv.kernel_points
    weights = torch.clamp(1 - torch.sqrt(torch.sum(diff ** 2, dim=3)) / conv.sigma, min=0.0).transpose(1, 2)
    padded = torch.cat((s_feats, torch.zeros_like(s_feats[:1, :])), 0)
    nf = padded[neighbors]
    out = torch.sum(torch.matmul(torch.matmul(weights, nf).permute(1, 0, 2), conv.weights), dim=0)
    num = torch.clamp(torch.sum(torch.gt(torch.sum(nf, dim=-1), 0.0), dim=-1), min=1)
    return out / num.unsqueeze(1) + conv.bias


def test_chunked_kpconv_equals_reference_formula(monkeypatch):
    conv = kpconv.KPConv(8, 12, 15, radius=0.3, sigma=0.25)
    randomise(conv, 12)
    with torch.no_grad():
        conv.kernel_points.copy_(torch.randn(15, 3, generator=torch.Generator().manual_seed(13)) * 0.2)
    s_points, q_points = cloud(300, 14, 1.0), cloud(120, 15, 1.0)
    feats = torch.randn(300, 8, generator=torch.Generator().manual_seed(16))
    d2 = pairwise_sq_distances(q_points, s_points)
    neighbors = torch.where(d2 < 0.09, torch.argsort(d2, dim=1), 300)[:, :20]
    monkeypatch.setattr(kpconv, "KPCONV_CHUNK_ROWS", 37)
    with torch.no_grad():
        assert relative(conv(feats, q_points, s_points, neighbors),
                        reference_kpconv(conv, feats, q_points, s_points, neighbors)) < TOL


def reference_partition(points, nodes, k):
    sq = pairwise_sq_distances(points, nodes)
    p2n = sq.min(dim=1)[1]
    masks = torch.zeros(len(nodes), dtype=torch.bool)
    masks.index_fill_(0, p2n, True)
    match = torch.zeros_like(sq, dtype=torch.bool)
    match[torch.arange(len(points)), p2n] = True
    sq.masked_fill_(~match, 1e12)
    knn = sq.topk(k=k, dim=0, largest=False)[1].T.contiguous()
    knn_masks = torch.eq(p2n[knn], torch.arange(len(nodes)).unsqueeze(1))
    knn.masked_fill_(~knn_masks, len(points))
    return p2n, masks, knn, knn_masks


def test_chunked_partition_equals_dense_reference(monkeypatch):
    points, nodes = cloud(900, 17), cloud(40, 18)
    nodes[-1] += 50.0                                   # a node no point is nearest to
    monkeypatch.setattr(patches, "PARTITION_CHUNK_ROWS", 128)
    ours = patches.point_to_node_partition(points, nodes, 16)
    theirs = reference_partition(points, nodes, 16)
    for a, b in zip(ours, theirs):
        assert torch.equal(a, b)
    assert not ours[1][-1]


def test_vectorised_local_hypotheses_equal_per_patch_svd():
    gen = torch.Generator().manual_seed(19)
    patch_of = torch.sort(torch.randint(0, 12, (200,), generator=gen))[0]
    ref, src = torch.randn(200, 3, generator=gen), torch.randn(200, 3, generator=gen)
    scores = torch.rand(200, generator=gen)
    ours = local_hypotheses(ref, src, scores, patch_of, 12, threshold=3)
    expected = [weighted_procrustes(src[patch_of == p], ref[patch_of == p], scores[patch_of == p])
                for p in range(12) if int((patch_of == p).sum()) >= 3]
    assert torch.allclose(ours, torch.stack(expected), atol=1e-5)


@pytest.mark.parametrize("block_type", ["unary", "last"])
def test_decoder_linear_before_upsampling_equals_concat_first(block_type):
    from o3d_geotr.nn.blocks import LastUnaryBlock, UnaryBlock, nearest_upsample
    block = UnaryBlock(96, 32, 8) if block_type == "unary" else LastUnaryBlock(96, 32)
    randomise(block, 20)
    gen = torch.Generator().manual_seed(21)
    coarse, skip = torch.randn(50, 64, generator=gen), torch.randn(200, 32, generator=gen)
    up = torch.randint(0, 51, (200, 3), generator=gen)           # 50 = pad row
    with torch.no_grad():
        fast = block.forward_upsampled(coarse, up, skip)
        slow = block(torch.cat([nearest_upsample(coarse, up), skip], dim=1))
    assert relative(fast, slow) < TOL


def test_influence_cache_reuses_only_identical_kernels():
    points = cloud(200, 22, 1.0)
    d2 = pairwise_sq_distances(points, points)
    neighbors = torch.argsort(d2, dim=1)[:, :12]
    feats = torch.rand(200, 4, generator=torch.Generator().manual_seed(23))
    convs = [kpconv.KPConv(4, 6, 15, 0.3, 0.25) for _ in range(3)]
    for i, conv in enumerate(convs):
        randomise(conv, 24)
        with torch.no_grad():
            conv.kernel_points.copy_(torch.randn(15, 3, generator=torch.Generator().manual_seed(25 + (i == 2))) * 0.2)
    cache = kpconv.InfluenceCache()
    with torch.no_grad():
        for conv in convs:
            assert torch.equal(conv(feats, points, points, neighbors, cache), conv(feats, points, points, neighbors))
    assert len(cache.entries) == 2


def test_group_norm_on_rows_equals_torch_group_norm():
    from o3d_geotr.nn.blocks import GroupNorm
    block = GroupNorm(8, 64)
    randomise(block, 26)
    x = torch.randn(500, 64, generator=torch.Generator().manual_seed(27)) * 3 + 1.5
    with torch.no_grad():
        expected = block.norm(x.T.unsqueeze(0)).squeeze(0).T
        assert relative(block(x), expected) < TOL


def test_radius_neighbours_of_a_batch_with_a_cloud_smaller_than_the_limit():
    from o3d_geotr.ops.pyramid import radius_neighbors
    big, small = cloud(300, 28, 0.5).numpy(), cloud(20, 29, 0.5).numpy()
    points, lengths = np.concatenate([big, small]), np.array([300, 20])
    table = radius_neighbors(points, points, lengths, lengths, radius=10.0, limit=50)
    assert table.shape == (320, 50)
    assert np.all(table[300:, 20:] == 320) and np.all(np.sort(table[300:, :20], 1) == np.arange(300, 320))
    d2 = ((points[:, None] - np.concatenate([points, [[np.inf] * 3]])[table]) ** 2).sum(-1)
    assert np.all(np.diff(d2[:300], axis=1) >= 0)     # sorted by distance


def test_radius_neighbours_decide_the_boundary_shell_in_float32():
    """Pairs within float rounding of the radius: the same sets as a full float32 d^2 < r^2."""
    from o3d_geotr.ops.pyramid import radius_neighbors
    rng = np.random.default_rng(31)
    radius = 0.0625
    base = rng.uniform(-3, 3, (400, 3)).astype(np.float32)
    directions = rng.normal(size=(400, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    stretch = 1 + rng.uniform(-3e-7, 3e-7, (400, 1))
    points = np.concatenate([base, (base + directions * radius * stretch).astype(np.float32)])
    lengths = np.array([len(points)])
    table = radius_neighbors(points, points, lengths, lengths, radius, limit=64)
    diff = points[:, None, :] - points[None, :, :]
    d2 = diff[..., 0] * diff[..., 0] + diff[..., 1] * diff[..., 1] + diff[..., 2] * diff[..., 2]
    inside = d2 < np.float32(radius) * np.float32(radius)
    shell_inside = inside[np.arange(400), np.arange(400) + 400]
    assert 0.1 < shell_inside.mean() < 0.9      # the shell really straddles the radius
    for row, expected in zip(table, inside):
        assert set(row[row < len(points)].tolist()) == set(np.nonzero(expected)[0].tolist())


def test_running_maxpool_equals_max_over_gathered_neighbours():
    from o3d_geotr.nn.blocks import maxpool
    gen = torch.Generator().manual_seed(30)
    feats = torch.randn(100, 16, generator=gen)
    neighbors = torch.randint(0, 101, (40, 9), generator=gen)     # 100 = pad (zero features)
    expected = kpconv.gather_rows(feats, neighbors).max(dim=1)[0]
    assert torch.equal(maxpool(feats, neighbors), expected)
    # Under autograd (training) the gathered max itself runs: the same values.
    assert torch.equal(maxpool(feats.clone().requires_grad_(True), neighbors), expected)


def test_grouped_inlier_counts_equal_one_batched_pass(monkeypatch):
    from o3d_geotr.registration import lgr
    from o3d_geotr.registration.procrustes import apply_transform
    gen = torch.Generator().manual_seed(40)
    src = torch.rand(500, 3, generator=gen)
    ref = src + 0.05 * torch.randn(500, 3, generator=gen)
    transforms = torch.eye(4).repeat(37, 1, 1)
    transforms[:, :3, 3] = 0.03 * torch.randn(37, 3, generator=gen)
    expected = (torch.linalg.norm(ref.unsqueeze(0) - apply_transform(src.unsqueeze(0), transforms),
                                  dim=2) < 0.08).sum(dim=1)
    monkeypatch.setattr(lgr, "LGR_GROUP_ELEMENTS", 3 * 500 * 5)      # groups of 5 hypotheses
    assert torch.equal(lgr.inlier_counts(ref, src, transforms, 0.08), expected)


def test_masked_exp_equals_exp_of_log_assignments():
    """The exp that skips masked entries gives exp's values bit for bit on a transport output
    with padded rows and columns (masked entries hold about -1e12: exp is exactly 0)."""
    torch.manual_seed(3)
    scores = torch.randn(40, 12, 9) * 4
    row_masks, col_masks = torch.rand(40, 12) > 0.4, torch.rand(40, 9) > 0.4
    row_masks[:, 0], col_masks[:, 0] = True, True
    out = LearnableLogOptimalTransport(50)(scores, row_masks, col_masks)[:, :-1, :-1]
    assert bool((out < -optimal_transport.INF / 2).any())
    fast = optimal_transport.masked_exp(out, out > -optimal_transport.INF / 2, 0.0)
    assert torch.equal(fast, torch.exp(out))


@pytest.mark.parametrize("k, mutual", [(3, True), (5, True), (8, False)])
def test_compacted_correspondence_matrix_equals_padded(k, mutual):
    """The top-k matches found on the patches compacted to their valid entries are those of the
    padded patches, for patches with fewer valid entries than k too."""
    gen = torch.Generator().manual_seed(k)
    scores = torch.randn(40, 24, 20, generator=gen) * 3.0
    rows, cols = torch.rand(40, 24, generator=gen) > 0.8, torch.rand(40, 20, generator=gen) > 0.8
    rows[:, 0] = cols[:, 0] = True
    assert int(rows.sum(1).min()) < k
    with torch.no_grad():
        out = LearnableLogOptimalTransport(30)(scores, rows, cols)[:, :-1, :-1]
    score_mat = optimal_transport.masked_exp(out, out > -optimal_transport.INF / 2, 0.0)
    cfg = LGRConfig(k=k, mutual=mutual, confidence_threshold=0.02)
    padded = padded_correspondence_matrix(score_mat, rows.unsqueeze(2) & cols.unsqueeze(1), cfg)
    assert padded.any()
    assert torch.equal(correspondence_matrix(score_mat, rows, cols, cfg), padded)
