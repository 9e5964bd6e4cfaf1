"""A Nerfacto-class scene NeRF in pure PyTorch (CPU and CUDA alike).

Components: multiresolution hash-grid encoding (gather with a hand-written index_add_ backward,
which is several times faster on CPU than autograd's embedding backward), small density and
colour MLPs, spherical-harmonics direction encoding, per-image appearance embeddings, scene
contraction for unbounded scenes, two proposal networks with resampling, and the interlevel and
distortion losses. The scene normalisation (world -> unit box) is stored with the model: callers
pass and receive world-frame rays and depths only.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from . import checkpoint as ckpt
from . import geometry as geo

log = logging.getLogger("nacr")


@dataclass(frozen=True)
class NerfConfig:
    levels: int = 8
    """Hash-grid levels of the radiance field."""
    features_per_level: int = 2
    """Features stored per hash-table entry."""
    log2_table_size: int = 14
    """log2 of the entries per level's hash table."""
    base_resolution: int = 16
    """Coarsest grid resolution (cells per unit of the contracted [0, 1] cube)."""
    max_resolution: int = 512
    """Finest grid resolution."""
    hidden: int = 64
    """Width of the density and colour MLPs."""
    geo_features: int = 15
    """Geometry features passed from the density MLP to the colour MLP."""
    appearance_dim: int = 16
    """Per-image appearance embedding size."""
    proposal_levels: int = 4
    """Hash-grid levels of each proposal network."""
    proposal_log2_table_size: int = 12
    """log2 table size of each proposal network."""
    proposal_max_resolution: tuple[int, int] = (128, 256)
    """Finest resolution of the two proposal networks."""
    proposal_samples: tuple[int, int] = (32, 16)
    """Samples per ray for the first and the second proposal network."""
    nerf_samples: int = 24
    """Samples per ray for the radiance field."""
    near: float = 0.05
    """Near plane in normalised scene units."""
    far: float = 200.0
    """Far plane in normalised scene units (contraction makes far space finite)."""
    camera_radius: float = 0.5
    """Normalisation of scene-centric captures: camera centres are scaled to lie within this
    radius of their centroid."""
    object_camera_radius: float = 1.5
    """Normalisation of object-centric captures (see `normalisation`): the cameras' radius
    about the content's centre (0 turns the object-centric case off)."""
    steps: int = 2000
    """Optimisation steps."""
    rays_per_batch: int = 1024
    """Rays per step."""
    lr: float = 1e-2
    """Adam learning rate (decayed exponentially to lr / 10 over the run)."""
    interlevel_weight: float = 1.0
    """Weight of the proposal interlevel loss."""
    distortion_weight: float = 0.002
    """Weight of the distortion loss."""
    chunk: int = 4096
    """Rays per chunk when rendering images (bounds memory)."""
    log_every: int = 100
    """Steps between progress lines / log rows."""
    eval_rays: int = 4096
    """Held-out rays rendered for the PSNR figure in the log."""
    depth_weight: float = 0.1
    """Weight of the sparse depth loss (`depth_loss`) on rays through keypoints triangulated
    from the mapping images at their known poses (0: off)."""
    depth_rays: int = 256
    """Sparse-depth rays per step."""
    depth_min_angle_deg: float = 2.0
    """Triangulated points seen with less baseline than this do not supervise depth."""


# ----------------------------------------------------------------------------- hash grid
class _Interp(torch.autograd.Function):
    """(F, M) features: sum_k w[k] table[idx[k]] from corner indices and weights (8, M).

    Corner-major layout: every elementwise op runs along the long point axis (PyTorch's CPU
    kernels are slow when the innermost axis is a corner or feature axis of 2 or 8). Own
    backward: the table's gradient is one weighted bincount a feature on CPU (~2x index_add_
    there; index_add_ on CUDA); the weights' gradient, needed only where the points carry
    gradients (through the frozen NeRF in Stage 2), re-gathers the corner features."""

    @staticmethod
    def forward(ctx, table, idx, w):
        table_T = table.t().contiguous()
        ctx.save_for_backward(table_T, idx, w)
        return torch.stack([(w * _take(row, idx)).sum(0) for row in table_T])

    @staticmethod
    def backward(ctx, grad):
        table_T, idx, w = ctx.saved_tensors
        g_table = g_w = None
        if ctx.needs_input_grad[0]:
            cpu = grad.device.type == "cpu"
            g_table = _table_grad(idx, w, grad, table_T.shape[1], bincount=cpu)
        if ctx.needs_input_grad[2]:
            g_w = sum(_take(row, idx) * g for row, g in zip(table_T, grad))
        return g_table, None, g_w


def _table_grad(idx, w, grad, rows: int, bincount: bool):
    """(rows, F) gradient of the table: grad (F, M) spread over the corners idx (8, M) with
    weights w (8, M), by one weighted bincount a feature (fast on CPU) or index_add_."""
    flat = idx.reshape(-1)
    if bincount:
        cols = [torch.bincount(flat, (w * g).reshape(-1), rows) for g in grad]
        return torch.stack(cols, 1).to(grad.dtype)
    out = torch.zeros(rows, len(grad), dtype=grad.dtype, device=grad.device)
    return out.index_add_(0, flat, (w[..., None] * grad.t()).reshape(-1, len(grad)))


def _take(row, idx):
    return row.index_select(0, idx.reshape(-1)).reshape(idx.shape)  # ~2x row[idx] on CPU


PRIMES = (1, 2654435761, 805459861)


class HashEncoding(nn.Module):
    """Multiresolution hash encoding of points in [0, 1]^3 (Müller et al. 2022).

    Indices are formed per axis and combined by broadcasting (2 values per axis instead of 8
    corners x 3 axes), hashed levels use a power-of-two table and a bit mask, and the points
    are the innermost axis throughout: this keeps the integer work small and vectorised, which
    dominates a pure-PyTorch CPU implementation.
    """

    def __init__(self, levels: int, features: int, log2_table: int, base_res: int, max_res: int):
        super().__init__()
        growth = math.exp((math.log(max_res) - math.log(base_res)) / max(levels - 1, 1))
        res = [int(math.floor(base_res * growth**lvl)) for lvl in range(levels)]
        size = 2**log2_table
        dense = [(r + 1) ** 3 <= size for r in res]
        sizes = [(r + 1) ** 3 if dn else size for r, dn in zip(res, dense)]
        offsets = np.concatenate([[0], np.cumsum(sizes)[:-1]])
        self.mask = size - 1
        # corner hashes in int32: (res + 1) * (prime & mask) stays below 2^31
        if (max(res) + 1) * self.mask >= 2**31:
            raise ValueError(f"hash table 2^{log2_table} at resolution {max(res)}: too large")
        primes = torch.tensor(PRIMES, dtype=torch.int64) & self.mask
        self.register_buffer("primes", primes.int(), persistent=False)
        for name, sel in (("d", dense), ("h", [not x for x in dense])):
            r = torch.tensor([x for x, k in zip(res, sel) if k], dtype=torch.int64)
            off = torch.tensor([x for x, k in zip(offsets, sel) if k], dtype=torch.int64)
            self.register_buffer(f"res_{name}", r, persistent=False)
            self.register_buffer(f"off_{name}", off, persistent=False)
        self.table = nn.Parameter(torch.empty(int(sum(sizes)), features).uniform_(-1e-4, 1e-4))
        self.out_dim = levels * features

    def _level_group(self, x_3N, res_L, off_L, dense: bool):
        """(F, L, N) features of the levels res_L at points x (3, N)."""
        res = res_L.to(x_3N.dtype)[None, :, None]
        scaled = x_3N[:, None, :] * res  # (3, L, N)
        base = torch.minimum(torch.floor(scaled).clamp_min(0), res - 1)
        frac = scaled - base  # differentiable in x
        b = base.int()
        off = off_L.int()[:, None]
        if dense:  # row-major (x, y, z) index: the per-axis terms add
            r1 = (res_L + 1).int()
            step = torch.stack([r1 * r1, r1, torch.ones_like(r1)])[:, :, None]
            ax = torch.stack([b * step, b * step + step], 1)  # (3 axes, 2 corners, L, N)
            idx = ax[0][:, None, None] + ax[1][None, :, None] + (ax[2] + off)[None, None]
        else:  # (a p_a ^ b p_b ^ c p_c) & m == ((a (p_a & m)) & m) ^ ...: int32 without overflow
            p = self.primes[:, None, None]
            h0 = (b * p) & self.mask
            ax = torch.stack([h0, (h0 + p) & self.mask], 1)
            idx = (ax[0][:, None, None] ^ ax[1][None, :, None] ^ ax[2][None, None]) + off
        wt = torch.stack([1 - frac, frac], 1)
        w = wt[0][:, None, None] * wt[1][None, :, None] * wt[2][None, None]  # (2, 2, 2, L, N)
        out = _Interp.apply(self.table, idx.reshape(8, -1), w.reshape(8, -1))
        return out.reshape(out.shape[0], len(res_L), -1)

    def forward(self, x_N3: torch.Tensor) -> torch.Tensor:
        """(N, levels * features), level-major."""
        x_3N = x_N3.t().contiguous()
        parts = []
        if len(self.res_d):
            parts.append(self._level_group(x_3N, self.res_d, self.off_d, True))
        if len(self.res_h):
            parts.append(self._level_group(x_3N, self.res_h, self.off_h, False))
        return torch.cat(parts, 1).permute(2, 1, 0).reshape(x_N3.shape[0], -1)


def contract(x_N3: torch.Tensor) -> torch.Tensor:
    """mip-NeRF 360 contraction: identity inside the unit ball, into the radius-2 ball outside."""
    norm = x_N3.norm(dim=-1, keepdim=True).clamp_min(1e-9)
    return torch.where(norm <= 1, x_N3, (2 - 1 / norm) * x_N3 / norm)


def sh_encoding(d_N3: torch.Tensor) -> torch.Tensor:
    """Real spherical harmonics up to degree 3 (16 values) of unit directions."""
    x, y, z = d_N3.unbind(-1)
    xx, yy, zz = x * x, y * y, z * z
    return torch.stack(
        [
            torch.full_like(x, 0.28209479177387814),
            -0.48860251190291987 * y,
            0.48860251190291987 * z,
            -0.48860251190291987 * x,
            1.0925484305920792 * x * y,
            -1.0925484305920792 * y * z,
            0.31539156525252005 * (2 * zz - xx - yy),
            -1.0925484305920792 * x * z,
            0.5462742152960396 * (xx - yy),
            -0.5900435899266435 * y * (3 * xx - yy),
            2.890611442640554 * x * y * z,
            -0.4570457994644658 * y * (4 * zz - xx - yy),
            0.3731763325901154 * z * (2 * zz - 3 * xx - 3 * yy),
            -0.4570457994644658 * x * (4 * zz - xx - yy),
            1.445305721320277 * z * (xx - yy),
            -0.5900435899266435 * x * (xx - 3 * yy),
        ],
        dim=-1,
    )


def _mlp(i: int, h: int, o: int, layers: int = 1) -> nn.Sequential:
    mods: list[nn.Module] = [nn.Linear(i, h), nn.ReLU()]
    for _ in range(layers - 1):
        mods += [nn.Linear(h, h), nn.ReLU()]
    mods.append(nn.Linear(h, o))
    return nn.Sequential(*mods)


def _to_unit_cube(x_N3: torch.Tensor) -> torch.Tensor:
    return (contract(x_N3) + 2) / 4


class ProposalNet(nn.Module):
    """Density-only hash grid + tiny MLP guiding where the field samples."""

    def __init__(self, levels, log2_table, max_res):
        super().__init__()
        self.enc = HashEncoding(levels, 2, log2_table, 16, max_res)
        self.mlp = _mlp(self.enc.out_dim, 16, 1)

    def forward(self, x_N3):
        return F.softplus(self.mlp(self.enc(_to_unit_cube(x_N3)))[..., 0] - 1.0)


# ----------------------------------------------------------------------------- sampling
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


def depth_loss(t_RS1: torch.Tensor, w_RS: torch.Tensor, z_R: torch.Tensor) -> torch.Tensor:
    """Sparse depth supervision: the expected error of the ray's termination against the
    known depth z, each bin's error relative to z and capped at 1, and a ray that stops
    nowhere (1 - accumulation) counted at the cap. Smallest when all weight lies in the bin
    that holds z; every bin's weight gets a gradient, wherever the mass sits now."""
    mid = (t_RS1[..., 1:] + t_RS1[..., :-1]) / 2
    err = ((mid - z_R[:, None]).abs() / z_R[:, None]).clamp(max=1.0)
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
class SceneNerf(nn.Module):
    def __init__(self, config: NerfConfig, num_images: int, centre_3=(0, 0, 0), scale=1.0):
        super().__init__()
        c = config
        self.config = c
        self.register_buffer("centre", torch.tensor(centre_3, dtype=torch.float32))
        self.register_buffer("scale", torch.tensor(float(scale)))
        self.enc = HashEncoding(
            c.levels, c.features_per_level, c.log2_table_size, c.base_resolution, c.max_resolution
        )
        self.density_mlp = _mlp(self.enc.out_dim, c.hidden, 1 + c.geo_features)
        self.colour_mlp = _mlp(c.geo_features + 16 + c.appearance_dim, c.hidden, 3, layers=2)
        self.appearance = nn.Embedding(max(num_images, 1), c.appearance_dim)
        nn.init.normal_(self.appearance.weight, std=0.01)
        self.proposals = nn.ModuleList(
            [
                ProposalNet(c.proposal_levels, c.proposal_log2_table_size, r)
                for r in c.proposal_max_resolution
            ]
        )

    # -- appearance
    def appearance_codes(self, appearance, n: int) -> torch.Tensor:
        """None: the mean embedding; int or (n,) long tensor: those images'; float: codes."""
        emb = self.appearance.weight
        if appearance is None:
            return emb.mean(0).expand(n, -1)
        if isinstance(appearance, int):
            return emb[appearance].expand(n, -1)
        appearance = torch.as_tensor(appearance, device=emb.device)
        if appearance.dtype in (torch.int32, torch.int64):
            return self.appearance(appearance.expand(n) if appearance.dim() == 0 else appearance)
        code = appearance.to(emb.dtype)
        return code.expand(n, -1) if code.dim() == 1 else code

    # -- fields
    def field(self, x_RS3, d_R3, app_RA):
        """Density (R, S) and colour (R, S, 3) at S points on each of R rays (direction d,
        appearance code app). The colour MLP's first layer sees [geometry features, SH(d),
        app]; the direction and appearance terms are per ray, computed once and broadcast."""
        R, S = x_RS3.shape[:2]
        h = self.density_mlp(self.enc(_to_unit_cube(x_RS3.reshape(-1, 3))))
        density = F.softplus(h[:, 0] - 1.0).reshape(R, S)
        first, g = self.colour_mlp[0], self.config.geo_features
        per_ray = F.linear(
            torch.cat([sh_encoding(d_R3), app_RA], -1), first.weight[:, g:], first.bias
        )
        hidden = F.linear(h[:, 1:], first.weight[:, :g]).reshape(R, S, -1) + per_ray[:, None]
        return density, torch.sigmoid(self.colour_mlp[1:](hidden))

    def sample(self, o_R3, d_R3, jitter: bool, gen=None):
        """Proposal sampling in normalised space. Returns field bins t (R, S+1) and extras."""
        c = self.config
        R = o_R3.shape[0]
        s0, s1 = t_to_spacing(torch.tensor(c.near)), t_to_spacing(torch.tensor(c.far))
        u = torch.linspace(
            0, 1, c.proposal_samples[0] + 1, device=o_R3.device, dtype=o_R3.dtype
        ).expand(R, -1)
        if jitter:
            u = (
                u
                + (torch.rand(R, 1, generator=gen, device=o_R3.device, dtype=o_R3.dtype) - 0.5)
                / c.proposal_samples[0]
            )
            u = u.clamp(0, 1)
        s = s0 + (s1 - s0) * u
        s_props, w_props = [], []
        n_next = list(c.proposal_samples[1:]) + [c.nerf_samples]
        for net, n in zip(self.proposals, n_next):
            t = spacing_to_t(s)
            mid = ((t[..., 1:] + t[..., :-1]) / 2).detach()
            x = o_R3[:, None] + mid[..., None] * d_R3[:, None]
            dens = net(x.reshape(-1, 3)).reshape(R, -1)
            w = volume_weights(dens, t)
            s_props.append(s)
            w_props.append(w)
            s = sample_pdf(s, w.detach(), n, jitter, gen)
        return spacing_to_t(s), s, s_props, w_props

    def render_normalised(self, o_R3, d_R3, app_RA, t_RS1=None, jitter=False, gen=None):
        extras = {}
        if t_RS1 is None:
            t_RS1, s, s_props, w_props = self.sample(o_R3.detach(), d_R3.detach(), jitter, gen)
            extras = {"s": s, "s_props": s_props, "w_props": w_props}
        mid = (t_RS1[..., 1:] + t_RS1[..., :-1]) / 2
        dens, rgb = self.field(o_R3[:, None] + mid[..., None] * d_R3[:, None], d_R3, app_RA)
        w = volume_weights(dens, t_RS1)
        acc = w.sum(-1)
        out = {
            "rgb": (w[..., None] * rgb).sum(1),
            "acc": acc,
            "depth": median_depth(t_RS1, w),
            "weights": w,
            "t": t_RS1,
        }
        return {**out, **extras}

    def render(self, rays_o_R3, rays_d_R3, appearance=None, t_RS1=None):
        """World rays -> (rgb_R3, depth_R, accumulation_R); differentiable in o and d.

        Directions need not be unit: they are normalised, and depth is the world distance along
        the unit direction. `t_RS1` fixes the (normalised) sample bins instead of proposal
        sampling (used to check gradients against finite differences).
        """
        d = rays_d_R3 / rays_d_R3.norm(dim=-1, keepdim=True)
        o = (rays_o_R3 - self.centre.to(rays_o_R3.dtype)) * self.scale.to(rays_o_R3.dtype)
        app = self.appearance_codes(appearance, o.shape[0])
        out = self.render_normalised(o, d, app.to(o.dtype), t_RS1)
        return out["rgb"], out["depth"] / self.scale.to(o.dtype), out["acc"]

    @torch.no_grad()
    def render_chunked(self, rays_o_R3, rays_d_R3, appearance=None):
        rgbs, depths, accs = [], [], []
        app = self.appearance_codes(appearance, rays_o_R3.shape[0])
        for i in range(0, rays_o_R3.shape[0], self.config.chunk):
            sl = slice(i, i + self.config.chunk)
            r, dp, a = self.render(rays_o_R3[sl], rays_d_R3[sl], app[sl])
            rgbs.append(r)
            depths.append(dp)
            accs.append(a)
        return torch.cat(rgbs), torch.cat(depths), torch.cat(accs)

    def render_image(self, K_33, R_wfc_33, centre_3, width, height, appearance=None, mask=None):
        """RGB (H, W, 3) in [0, 1], depth (H, W) along each pixel's unit ray and accumulated
        opacity (H, W), as numpy arrays. With `mask` (H, W) bool only those pixels are
        rendered; the others are RGB 0, depth NaN, opacity 0."""
        o, d = geo.pixel_rays(K_33, R_wfc_33, centre_3, width, height)
        keep = np.ones(len(o), bool) if mask is None else np.asarray(mask, bool).ravel()
        hw = (height, width)
        rgb, depth, acc = (
            np.zeros((*hw, 3), np.float32),
            np.full(hw, np.nan, np.float32),
            np.zeros(hw, np.float32),
        )
        if not keep.any():
            return rgb, depth, acc
        dev = self.centre.device
        out = self.render_chunked(
            torch.as_tensor(o[keep], dtype=torch.float32, device=dev),
            torch.as_tensor(d[keep], dtype=torch.float32, device=dev),
            appearance,
        )
        for f, x in zip((rgb, depth, acc), out, strict=True):
            f.reshape(height * width, -1)[keep] = x.cpu().numpy().reshape(int(keep.sum()), -1)
        return rgb, depth, acc

    # -- persistence
    def save(self, path) -> None:
        torch.save(
            {
                "config": asdict(self.config),
                "num_images": self.appearance.num_embeddings,
                "state": self.state_dict(),
            },
            path,
        )

    @classmethod
    def load(cls, path, device="cpu") -> SceneNerf:
        blob = torch.load(path, map_location=device, weights_only=True)
        cfg = blob["config"]
        cfg = NerfConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in cfg.items()})
        model = cls(cfg, blob["num_images"])
        model.load_state_dict(blob["state"])
        return model.to(device).eval()


def normalisation(
    centres_N3: np.ndarray, config: NerfConfig, content_N3: np.ndarray | None = None
) -> tuple[np.ndarray, float, str]:
    """World -> normalised space, x_n = (x - centre) * scale: (centre, scale, kind).

    `content_N3` are scene points (triangulated from the mapping images). The capture is
    object-centric when, with the cameras at `object_camera_radius` about the content's median,
    90% of the content lies within radius 0.5 (a small object inside a ring of cameras, as in
    temple_ring): the content's median goes to the origin and the cameras to that radius, so
    the object spans the grid's fine cells instead of a few. Otherwise (rooms, the fox) the
    camera centroid goes to the origin with the cameras within `camera_radius`."""
    if config.object_camera_radius > 0 and content_N3 is not None and len(content_N3) >= 100:
        m = np.median(content_N3, axis=0)
        r90 = np.percentile(np.linalg.norm(content_N3 - m, axis=1), 90)
        cams = np.linalg.norm(centres_N3 - m, axis=1).max()
        if r90 * config.object_camera_radius <= 0.5 * cams:
            return m, config.object_camera_radius / cams, "object"
    centre = centres_N3.mean(0)
    radius = np.linalg.norm(centres_N3 - centre, axis=1).max()
    return centre, config.camera_radius / max(radius, 1e-6), "scene"


# ----------------------------------------------------------------------------- fitting
@dataclass
class TrainingViews:
    """Images with their cameras, as the fitting loop consumes them."""

    images: list[np.ndarray]
    """RGB uint8 (H, W, 3) per view."""
    K: list[np.ndarray]
    R_world_from_cam: list[np.ndarray]
    centres: list[np.ndarray]
    appearance_ids: list[int] = field(default_factory=list)

    def sampler(self) -> RaySampler:
        return RaySampler(self)


class RaySampler:
    """Every pixel of the views as a ray, made when it is drawn: memory is the images' uint8
    pixels (3 bytes a ray), not ~100 bytes of float origins, directions and colours."""

    def __init__(self, views: TrainingViews):
        self.width = np.array([im.shape[1] for im in views.images])
        counts = np.array([im.shape[0] * im.shape[1] for im in views.images])
        self.starts = np.concatenate([[0], np.cumsum(counts)])
        self.n = int(self.starts[-1])
        self.rgb = torch.as_tensor(np.concatenate([im.reshape(-1, 3) for im in views.images]))
        self.K_inv = np.linalg.inv(np.asarray(views.K, dtype=np.float64))
        self.R = np.asarray(views.R_world_from_cam, dtype=np.float64)
        self.c = np.asarray(views.centres, dtype=np.float64)
        ids = views.appearance_ids or list(range(len(views.images)))
        self.ids = np.asarray(ids, dtype=np.int64)

    def rays(self, pick):
        """Rays of flat pixel indices `pick`: world origins (P, 3), unit directions (P, 3)
        (float32 tensors), colours in [0, 1] (P, 3) and appearance ids (P,)."""
        pick = np.asarray(pick, dtype=np.int64)
        img = np.searchsorted(self.starts, pick, side="right") - 1
        local = pick - self.starts[img]
        w = self.width[img]
        o, d, ids = self.rays_at(img, np.stack([local % w + 0.5, local // w + 0.5], 1))
        return o, d, self.rgb[torch.as_tensor(pick)].float() / 255.0, ids

    def rays_at(self, img, uv_P2):
        """Rays through sub-pixel points `uv_P2` of views `img`: origins, unit directions,
        appearance ids."""
        uv1 = np.concatenate([uv_P2, np.ones((len(uv_P2), 1))], 1)
        d = np.einsum("nij,nj->ni", self.K_inv[img], uv1)
        d = np.einsum("nij,nj->ni", self.R[img], d / np.linalg.norm(d, axis=1, keepdims=True))
        return (
            torch.as_tensor(self.c[img]).float(),
            torch.as_tensor(d).float(),
            torch.as_tensor(self.ids[img]),
        )


def psnr(a, b) -> float:
    mse = float(((np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2).mean())
    return float(-10 * np.log10(max(mse, 1e-10)))


def fit(
    train: TrainingViews,
    config: NerfConfig,
    device: str = "cpu",
    seed: int = 0,
    held_out: TrainingViews | None = None,
    progress=None,
    normalised: tuple[np.ndarray, float] | None = None,
    sparse_depth: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    checkpoint: Path | None = None,
) -> tuple[SceneNerf, list[dict]]:
    """Fit a SceneNerf to the training views (`normalised`: (centre, scale) from
    `normalisation`; default: the cameras' rule). `sparse_depth`: (view index (M,), keypoint
    uv (M, 2), world distance along the unit ray (M,)) of triangulated keypoints, fitted with
    `depth_loss` at `config.depth_weight`. `checkpoint`: a file the fit saves itself to every
    `checkpoint.interval` steps and resumes from, to the same weights. Returns the model and
    log rows (step, seconds, metric, value)."""
    gen = torch.Generator(device="cpu").manual_seed(seed)
    torch.manual_seed(seed)
    centre, scale = normalised or normalisation(np.array(train.centres), config)[:2]
    (progress or log.info)(f"nerf: normalisation scale {scale:.4g}")
    model = SceneNerf(config, len(train.images), centre, scale).to(device)
    rays = train.sampler()
    centre_t = torch.as_tensor(centre).float()
    eval_batch = None
    if held_out is not None and held_out.images:
        ho = held_out.sampler()
        pick = torch.randperm(ho.n, generator=gen)[: config.eval_rays]
        eo, ed, ec, _ = ho.rays(pick.numpy())
        eval_batch = (eo.to(device), ed.to(device), ec.numpy())
    opt = torch.optim.Adam(model.parameters(), lr=config.lr, eps=1e-15, fused=True)
    sched = torch.optim.lr_scheduler.ExponentialLR(opt, gamma=0.1 ** (1 / max(config.steps, 1)))
    use_depth = sparse_depth is not None and len(sparse_depth[0]) > 0 and config.depth_weight > 0
    if use_depth:
        (progress or log.info)(f"nerf: sparse depth at {len(sparse_depth[0])} keypoints")
    rows, t0, start = [], time.time(), 1
    saved = ckpt.resume(checkpoint, model, opt, sched)
    if saved is not None:
        gen.set_state(saved["gen"])
        rows, start = saved["rows"], saved["step"] + 1
        (progress or log.info)(f"nerf: resuming from step {saved['step']} ({checkpoint})")
    B = config.rays_per_batch
    for step in range(start, config.steps + 1):
        pick = torch.randint(0, rays.n, (B,), generator=gen)
        bo, bd, target, bids = rays.rays(pick.numpy())
        if use_depth:  # sparse-depth rays ride in the same batch, after the colour rays
            j = torch.randint(0, len(sparse_depth[0]), (config.depth_rays,), generator=gen)
            j = j.numpy()
            do, dd, dids = rays.rays_at(sparse_depth[0][j], sparse_depth[1][j])
            bo, bd, bids = torch.cat([bo, do]), torch.cat([bd, dd]), torch.cat([bids, dids])
            z = torch.as_tensor(sparse_depth[2][j] * scale).float().to(device)
        bo, bd, target = ((bo - centre_t) * scale).to(device), bd.to(device), target.to(device)
        out = model.render_normalised(
            bo,
            bd,
            model.appearance(bids.to(device)),
            jitter=True,
            gen=gen if device == "cpu" else None,
        )
        loss_rgb = F.mse_loss(out["rgb"][:B], target)
        s = out["s"]
        loss = (
            loss_rgb
            + config.interlevel_weight
            * interlevel_loss(s, out["weights"], out["s_props"], out["w_props"])
            + config.distortion_weight * distortion_loss(s, out["weights"])
        )
        if use_depth:
            loss = loss + config.depth_weight * depth_loss(out["t"][B:], out["weights"][B:], z)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        if step % config.log_every == 0 or step == config.steps:
            el = time.time() - t0
            rows += [
                dict(step=step, seconds=el, metric="loss", value=float(loss.detach())),
                dict(
                    step=step,
                    seconds=el,
                    metric="train_psnr",
                    value=float(-10 * torch.log10(loss_rgb.detach())),
                ),
            ]
            msg = (
                f"nerf step {step}/{config.steps} loss {float(loss.detach()):.4f} "
                f"train PSNR {rows[-1]['value']:.2f}"
            )
            if eval_batch is not None:
                model.eval()
                pr, _, _ = model.render_chunked(eval_batch[0], eval_batch[1])
                model.train()
                rows.append(
                    dict(
                        step=step,
                        seconds=el,
                        metric="heldout_psnr",
                        value=psnr(pr.cpu().numpy(), eval_batch[2]),
                    )
                )
                msg += f" held-out PSNR {rows[-1]['value']:.2f}"
            (progress or log.info)(f"{msg} ({el:.0f} s)")
        if step % ckpt.interval(config.steps) == 0 and step < config.steps:
            ckpt.save(checkpoint, step, model, opt, sched, gen=gen.get_state(), rows=rows)
    return model.eval(), rows
