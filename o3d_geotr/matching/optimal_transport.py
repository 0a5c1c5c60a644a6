"""Sinkhorn optimal transport with a learnable dustbin (reference `LearnableLogOptimalTransport`).

`log_sinkhorn` is the reference's log-domain iteration; `scaling_sinkhorn` runs the same
iteration in the equivalent scaling form a = mu / (K b), b = nu / (K^T a) with K = exp(Z - max)
in float64: two batched vector-matrix products per iteration instead of two log-sum-exps over
the whole tensor, in inference and in training (it is differentiable, and every masked entry is
kept out of divisions and logs, so no NaN reaches the gradient). It falls back to the log
domain where K underflows. Tests check both values and gradients agree.

Patches are padded to `num_points_in_patch` rows and columns, but few are valid (held-out
synthetic fragments at 5 cm: 11 of 64 on average, 30 at most), and a masked row or column
adds nothing. So the transport runs on the patches compacted to their valid entries
(`valid_first`, trimmed to the most any patch has) and is scattered back into the padded
layout (masked entries: -1e12 less the normaliser, as the scaling iteration leaves them): 4x
fewer kernel entries on those pairs, the same valid entries up to float rounding (a test).
"""
from __future__ import annotations

import torch
from torch import nn

INF = 1e12
# Bytes of float64 kernels iterated together (about 30 patches of 65 x 65).
SINKHORN_GROUP_BYTES = 2 ** 20


def masked_exp(values: torch.Tensor, valid: torch.Tensor, fill: float) -> torch.Tensor:
    """exp(values) where `valid`, `fill` elsewhere, without evaluating exp on the masked
    entries: their -1e12 takes exp's slow path on CPU (about 9x the time per entry), and most
    entries of padded patches are masked."""
    return torch.where(valid, torch.exp(torch.where(valid, values, torch.zeros_like(values))), fill)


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


def scaling_iterations(kernel: torch.Tensor, mu_row: torch.Tensor, nu_row: torch.Tensor,
                       b: torch.Tensor, num_iterations: int, history: dict | None = None
                       ) -> tuple[torch.Tensor, torch.Tensor]:
    """a = mu / (r = b K^T), b = nu / (s = a K), `num_iterations` times, on row vectors
    (B, 1, n): vector-matrix products on contiguous matrices run ~1.5x faster than the column
    form. `history` ({"a": [], "b": [b0], "r": [], "s": []}) collects every iterate."""
    kernel_t = kernel.transpose(1, 2).contiguous()
    for _ in range(num_iterations):
        r = torch.bmm(b, kernel_t)
        a = mu_row / r
        s = torch.bmm(a, kernel)
        b = nu_row / s
        if history is not None:
            for name, value in (("a", a), ("b", b), ("r", r), ("s", s)):
                history[name].append(value)
    return a, b


class _ScalingIterations(torch.autograd.Function):
    """`scaling_iterations` with a hand-written backward for training: the reverse sweep of the
    iterations, and the kernel gradient as two batched products over all iterations at once,
    where autograd records and differentiates several small ops per iteration."""

    @staticmethod
    def forward(ctx, kernel, mu_row, nu_row, b, num_iterations):
        history = {"a": [], "b": [b], "r": [], "s": []}
        a, b = scaling_iterations(kernel, mu_row, nu_row, b, num_iterations, history)
        ctx.save_for_backward(kernel, kernel.transpose(1, 2).contiguous(),
                              *(torch.cat(history[name], dim=1) for name in "abrs"))
        return a, b

    @staticmethod
    def backward(ctx, grad_a, grad_b):
        kernel, kernel_t, a_all, b_all, r_all, s_all = ctx.saved_tensors
        steps = a_all.shape[1]
        grad_a = torch.zeros_like(a_all[:, :1]) if grad_a is None else grad_a
        grad_b = torch.zeros_like(b_all[:, :1]) if grad_b is None else grad_b
        grad_s, grad_r = [], []
        for t in reversed(range(steps)):
            # b_t = nu / s_t, s_t = a_t K;  a_t = mu / r_t, r_t = b_{t-1} K^T
            g_s = -grad_b * b_all[:, t + 1:t + 2] / s_all[:, t:t + 1]
            g_a = torch.baddbmm(grad_a, g_s, kernel_t) if t == steps - 1 else torch.bmm(g_s, kernel_t)
            g_r = -g_a * a_all[:, t:t + 1] / r_all[:, t:t + 1]
            grad_b = torch.bmm(g_r, kernel)
            grad_s.append(g_s), grad_r.append(g_r)
        grad_s, grad_r = torch.cat(grad_s[::-1], dim=1), torch.cat(grad_r[::-1], dim=1)
        # dK_ij = sum_t a_t,i g_s,t,j + g_r,t,i b_{t-1},j
        grad_kernel = torch.bmm(a_all.transpose(1, 2), grad_s) + torch.bmm(grad_r.transpose(1, 2), b_all[:, :-1])
        return grad_kernel, None, None, None, None


def scaling_sinkhorn(scores: torch.Tensor, log_mu: torch.Tensor, log_nu: torch.Tensor,
                     num_iterations: int) -> torch.Tensor:
    z = scores.double()
    valid = z > -INF / 2
    shift = torch.where(valid, z, torch.full_like(z, -torch.inf)).amax(dim=(1, 2), keepdim=True).detach()
    # Masked entries (whole padding rows / columns) hold 1, not 0: their a or b is exactly 0,
    # so they add nothing, and no 0 / 0 needs guarding inside the loop.
    kernel = masked_exp(z - shift, valid, 1.0)
    mu, nu = torch.exp(log_mu.double()), torch.exp(log_nu.double())
    rows, cols = mu > 0, nu > 0
    # Patches go in groups whose kernels stay in the CPU cache for all iterations (256 demo
    # patches: 90 -> 62 ms); groups are independent. Under autograd, the iterations' own
    # backward (`_ScalingIterations`) replaces autograd's per-op graph.
    iterate = _ScalingIterations.apply if torch.is_grad_enabled() and kernel.requires_grad \
        else scaling_iterations
    mu_row, nu_row = mu.unsqueeze(1), nu.unsqueeze(1)
    group = max(1, SINKHORN_GROUP_BYTES // (kernel[0].numel() * kernel.element_size()))
    scalings = []
    for start in range(0, len(kernel), group):
        part = slice(start, start + group)
        a, b = iterate(kernel[part], mu_row[part], nu_row[part],
                       cols[part].to(nu.dtype).unsqueeze(1), num_iterations)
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


def valid_first(masks: torch.Tensor) -> torch.Tensor:
    """(B, k) column order that puts each row's valid entries first, in their order, k the
    most valid entries of any row (at least 1)."""
    order = torch.argsort((~masks).to(torch.int8), dim=1, stable=True)
    return order[:, :max(1, int(masks.sum(1).max()))]


def _with_dustbin(order: torch.Tensor, dustbin: int) -> torch.Tensor:
    return torch.cat([order, order.new_full((len(order), 1), dustbin)], dim=1)


class LearnableLogOptimalTransport(nn.Module):
    """Entropic OT between two patches, with a dustbin row/column scored by `alpha`.
    `compact`: iterate on the patches' valid entries only (module docstring)."""

    def __init__(self, num_iterations: int, fast: bool = True, compact: bool = True):
        super().__init__()
        self.num_iterations = num_iterations
        self.fast = fast
        self.compact = compact
        self.alpha = nn.Parameter(torch.tensor(1.0))

    def forward(self, scores: torch.Tensor, row_masks: torch.Tensor, col_masks: torch.Tensor
                ) -> torch.Tensor:
        """scores (B, R, C), masks (B, R)/(B, C) of valid entries -> (B, R+1, C+1) log-assignment."""
        if not self.compact:
            return self._padded(scores, row_masks, col_masks)
        batch, num_row, num_col = scores.shape
        rows, cols = valid_first(row_masks), valid_first(col_masks)
        small = self._padded(torch.gather(torch.gather(scores, 1, rows.unsqueeze(2).expand(
            -1, -1, num_col)), 2, cols.unsqueeze(1).expand(-1, rows.shape[1], -1)),
            torch.gather(row_masks, 1, rows), torch.gather(col_masks, 1, cols))
        masked = torch.full((batch,), -INF, dtype=scores.dtype, device=scores.device) \
            - self._normaliser(row_masks, col_masks)
        out = masked.view(-1, 1).expand(batch, (num_row + 1) * (num_col + 1)).to(small.dtype)
        rows, cols = _with_dustbin(rows, num_row), _with_dustbin(cols, num_col)
        flat = (rows.unsqueeze(2) * (num_col + 1) + cols.unsqueeze(1)).reshape(batch, -1)
        return out.scatter(1, flat, small.reshape(batch, -1)).view(batch, num_row + 1, num_col + 1)

    @staticmethod
    def _normaliser(row_masks: torch.Tensor, col_masks: torch.Tensor) -> torch.Tensor:
        """-log(valid rows + valid columns) per patch."""
        return -torch.log(row_masks.float().sum(1) + col_masks.float().sum(1))

    def _padded(self, scores: torch.Tensor, row_masks: torch.Tensor, col_masks: torch.Tensor
                ) -> torch.Tensor:
        """`forward` on the patches as given, masked entries included."""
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
        norm = self._normaliser(row_masks, col_masks)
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
