"""The DINOv2 ViT of Depth Anything 3, written here (timm cannot be imported beside the CPU
torch wheel), loadable from DA3 Small / Base checkpoints.

DA3's variant of DINOv2: patch 14, LayerScale blocks; from block `alt_start` on, the class token
is replaced by a camera token (one for the reference view, view 0, one for the others) and odd
blocks attend globally across all views while even blocks attend within each view; from
`qknorm_start` queries and keys are LayerNorm-ed, from `rope_start` a 2D rotary embedding is
applied (patch positions y+1, x+1; special tokens at 0; in global blocks every patch sits at 1,
so cross-view attention carries no position difference). The output of a block is the
concatenation of the last within-view features and the current features, the latter normed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F


@dataclass(frozen=True)
class VitConfig:
    dim: int = 384
    """Token width (384: ViT-S, 768: ViT-B)."""
    depth: int = 12
    """Transformer blocks."""
    heads: int = 6
    """Attention heads."""
    patch: int = 14
    """Patch size in pixels."""
    pos_grid: int = 37
    """Side of the learned position-embedding grid (518 / 14)."""
    alt_start: int = 4
    """First block of alternating within-view / cross-view attention (-1: never)."""
    qknorm_start: int = 4
    """First block with query/key LayerNorm (-1: never)."""
    rope_start: int = 4
    """First block with 2D rotary position embedding (-1: never)."""
    rope_frequency: float = 100.0
    """RoPE base frequency."""


def _rope_1d(x, pos, freq):
    """Rotary embedding of x (..., N, d) at integer positions pos (B, N)."""
    d = x.shape[-1]
    inv = 1.0 / freq ** (torch.arange(0, d, 2, device=x.device).float() / d)
    ang = pos[..., None].float() * inv  # (B, N, d/2)
    ang = torch.cat([ang, ang], -1).to(x.dtype)[:, None]  # (B, 1, N, d)
    x1, x2 = x[..., : d // 2], x[..., d // 2 :]
    return x * ang.cos() + torch.cat([-x2, x1], -1) * ang.sin()


def rope_2d(x, pos_BN2, freq):
    """2D RoPE: first half of each head's features rotated by y, second half by x."""
    a, b = x.chunk(2, dim=-1)
    return torch.cat([_rope_1d(a, pos_BN2[..., 0], freq), _rope_1d(b, pos_BN2[..., 1], freq)], -1)


class Attention(nn.Module):
    def __init__(self, dim, heads, qk_norm: bool, rope_freq: float | None):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, dim * 3)
        self.q_norm = nn.LayerNorm(dim // heads) if qk_norm else nn.Identity()
        self.k_norm = nn.LayerNorm(dim // heads) if qk_norm else nn.Identity()
        self.proj = nn.Linear(dim, dim)
        self.rope_freq = rope_freq

    def forward(self, x, pos=None):
        B, N, C = x.shape
        q, k, v = self.qkv(x).reshape(B, N, 3, self.heads, C // self.heads).permute(2, 0, 3, 1, 4)
        q, k = self.q_norm(q), self.k_norm(k)
        if self.rope_freq is not None and pos is not None:
            q, k = rope_2d(q, pos, self.rope_freq), rope_2d(k, pos, self.rope_freq)
        out = F.scaled_dot_product_attention(q, k, v)
        return self.proj(out.transpose(1, 2).reshape(B, N, C))


class LayerScale(nn.Module):
    def __init__(self, dim):
        super().__init__()
        self.gamma = nn.Parameter(torch.ones(dim))

    def forward(self, x):
        return x * self.gamma


class Mlp(nn.Module):
    def __init__(self, dim, hidden):
        super().__init__()
        self.fc1, self.fc2 = nn.Linear(dim, hidden), nn.Linear(hidden, dim)

    def forward(self, x):
        return self.fc2(F.gelu(self.fc1(x)))


class Block(nn.Module):
    def __init__(self, dim, heads, qk_norm, rope_freq):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = Attention(dim, heads, qk_norm, rope_freq)
        self.ls1 = LayerScale(dim)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = Mlp(dim, 4 * dim)
        self.ls2 = LayerScale(dim)

    def forward(self, x, pos=None):
        x = x + self.ls1(self.attn(self.norm1(x), pos))
        return x + self.ls2(self.mlp(self.norm2(x)))


class PatchEmbed(nn.Module):
    def __init__(self, patch, dim):
        super().__init__()
        self.proj = nn.Conv2d(3, dim, patch, patch)

    def forward(self, x):
        return self.proj(x).flatten(2).transpose(1, 2)


class DA3Vit(nn.Module):
    def __init__(self, config: VitConfig):
        super().__init__()
        c = self.config = config
        self.patch_embed = PatchEmbed(c.patch, c.dim)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, c.dim))
        if c.alt_start != -1:
            self.camera_token = nn.Parameter(torch.randn(1, 2, c.dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, c.pos_grid**2 + 1, c.dim))
        self.blocks = nn.ModuleList(
            [
                Block(
                    c.dim,
                    c.heads,
                    c.qknorm_start != -1 and i >= c.qknorm_start,
                    c.rope_frequency if c.rope_start != -1 and i >= c.rope_start else None,
                )
                for i in range(c.depth)
            ]
        )
        self.norm = nn.LayerNorm(c.dim, eps=1e-6)

    # -- weights
    @classmethod
    def from_state_dict(cls, state: dict, **overrides) -> DA3Vit:
        """Build from a DA3 (or DINOv2) state dict, inferring the architecture from it; the
        keys may carry any prefix (e.g. `model.backbone.pretrained.`)."""
        state = strip_prefix(state)
        dim = state["patch_embed.proj.weight"].shape[0]
        depth = 1 + max(int(k.split(".")[1]) for k in state if k.startswith("blocks."))
        qk = [i for i in range(depth) if f"blocks.{i}.attn.q_norm.weight" in state]
        alt = "camera_token" in state
        cfg = VitConfig(
            dim=dim,
            depth=depth,
            heads=dim // 64,
            patch=state["patch_embed.proj.weight"].shape[-1],
            pos_grid=int(math.isqrt(state["pos_embed"].shape[1] - 1)),
            alt_start=overrides.pop("alt_start", 4 if alt else -1),
            qknorm_start=qk[0] if qk else -1,
            rope_start=overrides.pop("rope_start", 4 if alt else -1),
            **overrides,
        )
        model = cls(cfg)
        missing, unexpected = model.load_state_dict(state, strict=False)
        if missing:
            raise ValueError(f"DA3 checkpoint lacks weights: {missing[:5]} ...")
        return model

    # -- forward
    def _pos_embed(self, h, w):
        """Position embedding for an h x w patch grid: DINOv2's bicubic interpolation with
        scale factors (n + 0.1) / grid (kept exactly, for weight compatibility)."""
        n = self.config.pos_grid
        pe = self.pos_embed.float()
        if h == w == n:
            return self.pos_embed
        grid = pe[:, 1:].reshape(1, n, n, -1).permute(0, 3, 1, 2)
        grid = F.interpolate(grid, scale_factor=((h + 0.1) / n, (w + 0.1) / n), mode="bicubic")
        grid = grid.permute(0, 2, 3, 1).reshape(1, h * w, -1)
        return torch.cat([pe[:, :1], grid], 1).to(self.pos_embed.dtype)

    def forward(self, views_BS3HW: torch.Tensor, layers=(-1,)):
        """Tokens of every view. Returns, per requested layer, (patch features (B, S, N, 2D),
        camera token (B, S, 2D)); view 0 is the reference view."""
        _, out = self.run(self.embed(views_BS3HW), 0, self.config.depth, layers)
        return [out[i % self.config.depth] for i in layers]

    def embed(self, views_BS3HW: torch.Tensor):
        """The state before block 0: (tokens (B, S, 1+N, D), last local tokens, grid h, w)."""
        B, S, _, H, W = views_BS3HW.shape
        c = self.config
        h, w = H // c.patch, W // c.patch
        x = self.patch_embed(views_BS3HW.reshape(B * S, 3, H, W))
        x = torch.cat([self.cls_token.expand(B * S, -1, -1), x], 1)
        x = (x + self._pos_embed(h, w)).reshape(B, S, 1 + h * w, c.dim)
        return x, x, h, w

    def run(self, state, start: int, stop: int, layers=()):
        """Blocks start..stop-1 on a state from `embed` or an earlier `run`: the frozen first
        blocks can run once and be cached, the trainable rest on every step. Returns the new
        state and {layer: (patch features, camera token)} for the wanted layers run."""
        x, local_x, h, w = state
        B, S = x.shape[:2]
        c = self.config
        yy, xx = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
        patch_pos = torch.stack([yy, xx], -1).reshape(1, h * w, 2).to(x.device) + 1
        special = torch.zeros(1, 1, 2, dtype=patch_pos.dtype, device=x.device)
        pos_local = torch.cat([special, patch_pos], 1)  # (1, 1+N, 2)
        pos_global = torch.cat([special, torch.ones_like(patch_pos)], 1)
        wanted = {i % c.depth for i in layers}
        out = {}
        for i in range(start, stop):
            blk = self.blocks[i]
            use_rope = c.rope_start != -1 and i >= c.rope_start
            if c.alt_start != -1 and i == c.alt_start:
                cam = torch.cat(
                    [
                        self.camera_token[:, :1].expand(B, 1, -1),
                        self.camera_token[:, 1:].expand(B, S - 1, -1),
                    ],
                    1,
                )
                x = x.clone()
                x[:, :, 0] = cam
            if c.alt_start != -1 and i >= c.alt_start and i % 2 == 1:
                pos = pos_global.repeat(B, S, 1) if use_rope else None
                x = blk(x.reshape(B, S * (1 + h * w), c.dim), pos).reshape(B, S, 1 + h * w, -1)
            else:
                pos = pos_local.expand(B * S, -1, -1) if use_rope else None
                x = blk(x.reshape(B * S, 1 + h * w, c.dim), pos).reshape(B, S, 1 + h * w, -1)
                local_x = x
            if i in wanted:
                feats = torch.cat([local_x, self.norm(x)], -1)
                out[i] = (feats[:, :, 1:], torch.cat([local_x[:, :, 0], x[:, :, 0]], -1))
        return (x, local_x, h, w), out


def strip_prefix(state: dict) -> dict:
    key = next((k for k in state if k.endswith("patch_embed.proj.weight")), None)
    if key is None:
        raise ValueError("not a DINOv2/DA3 state dict: no patch_embed.proj.weight")
    prefix = key[: -len("patch_embed.proj.weight")]
    return {k[len(prefix) :]: v for k, v in state.items() if k.startswith(prefix)}


def load_checkpoint(path) -> dict:
    """A state dict from a .safetensors or torch file the user names."""
    path = str(path)
    if path.endswith(".safetensors"):
        try:
            from safetensors.torch import load_file
        except ImportError as e:
            raise RuntimeError(
                f"{path}: reading .safetensors needs `pip install safetensors`"
            ) from e
        return load_file(path)
    blob = torch.load(path, map_location="cpu", weights_only=True)
    return blob.get("state_dict", blob.get("model", blob)) if isinstance(blob, dict) else blob
