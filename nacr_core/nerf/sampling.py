"""Proposal sampling along rays, volume-rendering weights, depths and the NeRF's losses
(depth, interlevel, distortion)."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def spacing_to_t(s: torch.Tensor) -> torch.Tensor:
    """Nerfacto-like spacing: uniform for t < 1, linear in disparity beyond."""
    return torch.where(s < 0.5, 2 * s, 1 / (2 - 2 * s).clamp_min(1e-6))


def t_to_spacing(t: torch.Tensor) -> torch.Tensor:
    return torch.where(t < 1, t / 2, 1 - 1 / (2 * t))


def sample_pdf(
    bins_RS1: torch.Tensor,
    weights_RS: torch.Tensor,
    n: int,
    jitter: bool,
    gen: torch.Generator | None,
) -> torch.Tensor:
    """Resample `n` bin edges from a piecewise-constant pdf over bins (inverse CDF)."""
    w = weights_RS + 1e-5
    pdf = w / w.sum(-1, keepdim=True)
    cdf = torch.cat([torch.zeros_like(pdf[..., :1]), pdf.cumsum(-1).clamp_max(1)], -1)
    R = cdf.shape[0]
    if jitter:
        u = (
            torch.arange(n + 1, device=cdf.device, dtype=cdf.dtype)
            + torch.rand(R, n + 1, generator=gen, device=cdf.device, dtype=cdf.dtype)
        ) / (n + 1)
    else:
        u = torch.linspace(0, 1, n + 1, device=cdf.device, dtype=cdf.dtype).expand(R, n + 1)
    u = u.contiguous()
    idx = torch.searchsorted(cdf, u, right=True).clamp(1, cdf.shape[-1] - 1)
    c0, c1 = cdf.gather(-1, idx - 1), cdf.gather(-1, idx)
    b0, b1 = bins_RS1.gather(-1, idx - 1), bins_RS1.gather(-1, idx)
    frac = ((u - c0) / (c1 - c0).clamp_min(1e-9)).clamp(0, 1)
    return (b0 + frac * (b1 - b0)).detach()


def volume_weights(density_RS: torch.Tensor, t_RS1: torch.Tensor) -> torch.Tensor:
    delta = t_RS1[..., 1:] - t_RS1[..., :-1]
    alpha = 1 - torch.exp(-density_RS * delta)
    trans = torch.exp(
        -torch.cat([torch.zeros_like(delta[..., :1]), (density_RS * delta)[..., :-1]], -1).cumsum(
            -1
        )
    )
    return alpha * trans


def median_depth(t_RS1: torch.Tensor, w_RS: torch.Tensor) -> torch.Tensor:
    """Where the accumulated weight reaches half the ray's total, interpolated within the bin.

    The expected depth (sum of w t) is biased far: the last bin reaches the far plane, and the
    weight the field leaves there pulls the mean out by its huge midpoint. The median is what
    lifting keypoints to 3D needs."""
    cw = w_RS.cumsum(-1)
    half = cw[..., -1:] / 2
    k = torch.searchsorted(cw.detach().contiguous(), half.detach().contiguous()).clamp(
        max=w_RS.shape[-1] - 1
    )
    before = torch.where(k > 0, cw.gather(-1, (k - 1).clamp_min(0)), torch.zeros_like(half))
    frac = ((half - before) / w_RS.gather(-1, k).clamp_min(1e-9)).clamp(0, 1)
    t0, t1 = t_RS1.gather(-1, k), t_RS1.gather(-1, k + 1)
    return (t0 + frac * (t1 - t0))[..., 0]


def depth_loss(
    t_RS1: torch.Tensor, w_RS: torch.Tensor, z_R: torch.Tensor, tolerance: float = 0.0
) -> torch.Tensor:
    """Sparse depth supervision: the expected error of the ray's termination against the
    known depth z, each bin's error relative to z, less `tolerance` (a relative error that
    costs nothing) and capped at 1, and a ray that stops nowhere (1 - accumulation) counted
    at the cap. Smallest when all weight lies in bins within the tolerance of z; every
    bin's weight outside it gets a gradient, wherever the mass sits now."""
    mid = (t_RS1[..., 1:] + t_RS1[..., :-1]) / 2
    err = ((mid - z_R[:, None]).abs() / z_R[:, None] - tolerance).clamp(0.0, 1.0)
    return ((w_RS * err).sum(-1) + (1 - w_RS.sum(-1)).clamp_min(0)).mean()


def interlevel_loss(s_nerf, w_nerf, s_prop_list, w_prop_list) -> torch.Tensor:
    """Proposal weights must bound the field's weights from above (mip-NeRF 360)."""
    w = w_nerf.detach()
    loss = 0.0
    for s_p, w_p in zip(s_prop_list, w_prop_list):
        cw = torch.cat([torch.zeros_like(w_p[..., :1]), w_p.cumsum(-1)], -1)
        lo = torch.searchsorted(s_p.contiguous(), s_nerf[..., :-1].contiguous(), right=True) - 1
        hi = torch.searchsorted(s_p.contiguous(), s_nerf[..., 1:].contiguous(), right=False)
        lo = lo.clamp(0, cw.shape[-1] - 1)
        hi = hi.clamp(0, cw.shape[-1] - 1)
        outer = cw.gather(-1, hi) - cw.gather(-1, lo)
        loss = loss + (F.relu(w - outer) ** 2 / (w + 1e-7)).sum(-1).mean()
    return loss


def distortion_loss(s_RS1: torch.Tensor, w_RS: torch.Tensor) -> torch.Tensor:
    mid = (s_RS1[..., 1:] + s_RS1[..., :-1]) / 2
    interval = s_RS1[..., 1:] - s_RS1[..., :-1]
    cross = (
        w_RS[..., :, None] * w_RS[..., None, :] * (mid[..., :, None] - mid[..., None, :]).abs()
    ).sum((-1, -2))
    return (cross + (w_RS**2 * interval).sum(-1) / 3).mean()


# ----------------------------------------------------------------------------- model
