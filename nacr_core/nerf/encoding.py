"""The multiresolution hash-grid encoding, scene contraction and the spherical-harmonics
direction encoding.

The encoding has two implementations with the same values: a fused C++ kernel on CPU
(hashgrid.cpp, built on first use into PyTorch's extension cache), and vectorised PyTorch
(gather with a hand-written backward, several times faster on CPU than autograd's embedding
backward) on other devices, where the kernel cannot be built, or with `NACR_HASHGRID=torch`."""

from __future__ import annotations

import functools
import logging
import math
import os
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn

log = logging.getLogger("nacr")


@functools.cache
def _kernel():
    """torch.ops.nacr_hashgrid, compiled from hashgrid.cpp on first use (a few tens of seconds
    once a machine; PyTorch's extension cache keeps it), or None: `NACR_HASHGRID=torch`, or
    the build failed (no C++ compiler or ninja), which is logged once."""
    choice = os.environ.get("NACR_HASHGRID", "auto")
    if choice not in ("auto", "torch"):
        raise ValueError(f"NACR_HASHGRID={choice!r}: expected 'auto' or 'torch'")
    if choice == "torch":
        return None
    t0 = time.time()
    try:
        from torch.utils import cpp_extension

        # No -march=native: the kernel is bound by gathers from random table rows, and the
        # flag measured no faster on the field's encoding at `cpu` sizes, while a build for
        # one CPU would break in an extension cache that machines of another kind share.
        cpp_extension.load(
            name="nacr_hashgrid",
            sources=[str(Path(__file__).with_name("hashgrid.cpp"))],
            extra_cflags=["-O3", "-fopenmp"],
            extra_ldflags=["-fopenmp"],
            is_python_module=False,
        )
    except Exception as e:  # any build failure leaves the PyTorch path
        log.warning(f"hash grid: C++ kernel not built ({type(e).__name__}: {e}); using PyTorch")
        return None
    log.info(f"hash grid: C++ kernel loaded ({time.time() - t0:.1f} s)")
    return torch.ops.nacr_hashgrid


class _Fused(torch.autograd.Function):
    """(N, L * F) features of points x (N, 3) by the C++ kernel; gradients for the table and
    for the points (through the trilinear weights), each only where it is needed."""

    @staticmethod
    def forward(ctx, table, x, levels, primes, mask: int):
        ctx.save_for_backward(table, x, levels, primes)
        ctx.mask = mask
        return _kernel().forward(x, table, levels, primes, mask)

    @staticmethod
    def backward(ctx, grad):
        table, x, levels, primes = ctx.saved_tensors
        need_table, need_x = ctx.needs_input_grad[:2]
        g_table, g_x = _kernel().backward(  # None where not asked for
            grad, x, table, levels, primes, ctx.mask, need_table, need_x
        )
        return g_table, g_x, None, None, None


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
        levels_L3 = torch.tensor(np.stack([res, offsets, dense], 1), dtype=torch.int64)
        self.register_buffer("levels", levels_L3, persistent=False)  # the kernel's view
        self.table = nn.Parameter(torch.empty(int(sum(sizes)), features).uniform_(-1e-4, 1e-4))
        self.out_dim = levels * features
        self.level_rows = [(int(o), int(n)) for o, n in zip(offsets, sizes)]

    def decay(self) -> torch.Tensor:
        """The sum over levels of the level's mean squared feature: Zip-NeRF's normalised
        weight decay, which costs a coarse level's few entries as much as a fine level's
        many, so that detail only a few views constrain must pay for itself."""
        return sum((self.table[o : o + n] ** 2).mean() for o, n in self.level_rows)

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
        t = self.table
        fused = x_N3.device.type == "cpu" and x_N3.dtype == t.dtype
        if fused and t.dtype in (torch.float32, torch.float64) and _kernel() is not None:
            return _Fused.apply(t, x_N3, self.levels, self.primes, self.mask)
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
