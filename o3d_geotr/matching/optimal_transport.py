"""Sinkhorn optimal transport with a learnable dustbin (reference `LearnableLogOptimalTransport`).

`log_sinkhorn` is the reference's log-domain iteration; `scaling_sinkhorn` runs the same
iteration in the equivalent scaling form a = mu / (K b), b = nu / (K^T a) with K = exp(Z - max)
in float64: two batched vector-matrix products per iteration instead of two log-sum-exps over
the whole tensor, in inference and in training (it is differentiable, and every masked entry is
kept out of divisions and logs, so no NaN reaches the gradient). It falls back to the log
domain where K underflows. Tests check both values and gradients agree.
"""
from __future__ import annotations

import torch
from torch import nn

INF = 1e12
# Bytes of float64 kernels iterated together (about 30 patches of 65 x 65).
SINKHORN_GROUP_BYTES = 2 ** 20


def log_sinkhorn(scores: torch.Tensor, log_mu: torch.Tensor, log_nu: torch.Tensor,
                 num_iterations: int) -> torch.Tensor:
    u, v = torch.zeros_like(log_mu), torch.zeros_like(log_nu)
    for _ in range(num_iterations):
        u = log_mu - torch.logsumexp(scores + v.unsqueeze(1), dim=2)
        v = log_nu - torch.logsumexp(scores + u.unsqueeze(2), dim=1)
    return scores + u.unsqueeze(2) + v.unsqueeze(1)


def _safe_log(values: torch.Tensor, keep: torch.Tensor) -> torch.Tensor:
    """log(values) where `keep`, 0 elsewhere (those entries are masked out of the result)."""
    return torch.where(keep, torch.log(torch.where(keep, values, torch.ones_like(values))), 0.0)


def scaling_sinkhorn(scores: torch.Tensor, log_mu: torch.Tensor, log_nu: torch.Tensor,
                     num_iterations: int) -> torch.Tensor:
    z = scores.double()
    valid = z > -INF / 2
    shift = torch.where(valid, z, torch.full_like(z, -torch.inf)).amax(dim=(1, 2), keepdim=True).detach()
    # Masked entries (whole padding rows / columns) hold 1, not 0: their a or b is exactly 0,
    # so they add nothing, and no 0 / 0 needs guarding inside the loop.
    kernel = torch.where(valid, torch.exp(z - shift), torch.ones_like(z))
    kernel_t = kernel.transpose(1, 2).contiguous()
    mu, nu = torch.exp(log_mu.double()), torch.exp(log_nu.double())
    rows, cols = mu > 0, nu > 0
    # Row vectors (B, 1, n): vector-matrix products on contiguous matrices run ~1.5x faster
    # than the column form (bmm with one column). Patches go in groups whose kernels stay in
    # the CPU cache for all iterations (256 demo patches: 90 -> 62 ms); groups are independent.
    # Each group is sliced once, outside the iterations: under autograd every slice's backward
    # fills a zero gradient of the whole tensor, so slicing per iteration made training steps
    # spend most of their time in those fills.
    mu_row, nu_row = mu.unsqueeze(1), nu.unsqueeze(1)
    group = max(1, SINKHORN_GROUP_BYTES // (kernel[0].numel() * kernel.element_size()))
    scalings = []
    for start in range(0, len(kernel), group):
        part = slice(start, start + group)
        part_kernel, part_kernel_t = kernel[part], kernel_t[part]
        part_mu, part_nu = mu_row[part], nu_row[part]
        b = cols[part].to(nu.dtype).unsqueeze(1)
        for _ in range(num_iterations):
            a = part_mu / torch.matmul(b, part_kernel_t)
            b = part_nu / torch.matmul(a, part_kernel)
        scalings.append((a.squeeze(1), b.squeeze(1)))
    a, b = (torch.cat(parts) for parts in zip(*scalings))
    good = (torch.isfinite(a).all(dim=1) & torch.isfinite(b).all(dim=1)
            & ((a > 0) | ~rows).all(dim=1) & ((b > 0) | ~cols).all(dim=1))
    if not bool(good.all()) and torch.is_grad_enabled():
        return log_sinkhorn(scores, log_mu, log_nu, num_iterations)   # a clean graph
    log_a, log_b = _safe_log(a, rows & good.unsqueeze(1)), _safe_log(b, cols & good.unsqueeze(1))
    out = z - shift + log_a.unsqueeze(2) + log_b.unsqueeze(1)
    out = torch.where(valid, out, torch.full_like(out, -INF)).to(scores.dtype)
    if not bool(good.all()):
        bad = ~good
        out[bad] = log_sinkhorn(scores[bad], log_mu[bad], log_nu[bad], num_iterations)
    return out


class LearnableLogOptimalTransport(nn.Module):
    """Entropic OT between two patches, with a dustbin row/column scored by `alpha`."""

    def __init__(self, num_iterations: int, fast: bool = True):
        super().__init__()
        self.num_iterations = num_iterations
        self.fast = fast
        self.alpha = nn.Parameter(torch.tensor(1.0))

    def forward(self, scores: torch.Tensor, row_masks: torch.Tensor, col_masks: torch.Tensor
                ) -> torch.Tensor:
        """scores (B, R, C), masks (B, R)/(B, C) of valid entries -> (B, R+1, C+1) log-assignment."""
        batch, num_row, num_col = scores.shape
        pad_rows = torch.zeros(batch, num_row + 1, dtype=torch.bool, device=scores.device)
        pad_rows[:, :num_row] = ~row_masks
        pad_cols = torch.zeros(batch, num_col + 1, dtype=torch.bool, device=scores.device)
        pad_cols[:, :num_col] = ~col_masks
        masked = pad_rows.unsqueeze(2) | pad_cols.unsqueeze(1)
        padded = torch.cat([torch.cat([scores, self.alpha.expand(batch, num_row, 1)], dim=-1),
                            self.alpha.expand(batch, 1, num_col + 1)], dim=1)
        padded = padded.masked_fill(masked, -INF)

        valid_rows, valid_cols = row_masks.float().sum(1), col_masks.float().sum(1)
        norm = -torch.log(valid_rows + valid_cols)
        log_mu = norm.unsqueeze(1).repeat(1, num_row + 1)
        log_mu[:, num_row] = torch.log(valid_cols) + norm
        log_mu[pad_rows] = -INF
        log_nu = norm.unsqueeze(1).repeat(1, num_col + 1)
        log_nu[:, num_col] = torch.log(valid_rows) + norm
        log_nu[pad_cols] = -INF

        if self.fast:
            # float64 also in training: in float32 the gradient of mu / (K b) overflows where
            # K b is tiny although the forward values are finite (NaN weights after one step).
            out = scaling_sinkhorn(padded, log_mu, log_nu, self.num_iterations)
        else:
            out = log_sinkhorn(padded, log_mu, log_nu, self.num_iterations)
        return out - norm.view(-1, 1, 1)
