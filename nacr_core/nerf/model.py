"""The scene NeRF: fields, proposal networks, appearance embeddings, rendering and
persistence."""

from __future__ import annotations

from dataclasses import asdict

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from .. import geometry as geo
from .. import work
from .config import NerfConfig
from .encoding import HashEncoding, contract, sh_encoding
from .sampling import median_depth, sample_pdf, spacing_to_t, t_to_spacing, volume_weights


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


class SceneNerf(nn.Module):
    def __init__(self, config: NerfConfig, num_images: int, centre_3=(0, 0, 0), scale=1.0):
        super().__init__()
        c = config
        self.config = c
        self.register_buffer("centre", torch.tensor(centre_3, dtype=torch.float32))
        self.register_buffer("scale", torch.tensor(float(scale)))
        # radius in normalised space beyond which there is no density (0: none); `save`
        # stores it beside the state, which training checkpoints share with older maps
        self.bound = 0.0
        self.enc = HashEncoding(
            c.levels, c.features_per_level, c.log2_table_size, c.base_resolution, c.max_resolution
        )
        self.density_mlp = _mlp(self.enc.out_dim, c.hidden, 1 + c.geo_features)
        if not 0 <= c.sh_degree <= 3:
            raise ValueError(f"NerfConfig.sh_degree must be 0-3, got {c.sh_degree}")
        self.sh_values = (c.sh_degree + 1) ** 2
        self.colour_mlp = _mlp(
            c.geo_features + self.sh_values + c.appearance_dim, c.hidden, 3, layers=2
        )
        self.appearance = nn.Embedding(max(num_images, 1), c.appearance_dim)
        nn.init.normal_(self.appearance.weight, std=0.01)
        # logits of the colour an empty ray ends on (`fit` starts it from the images' border
        # colour); absent: black
        self.background = nn.Parameter(torch.zeros(3)) if c.learned_background else None
        self.proposals = nn.ModuleList(
            [
                ProposalNet(c.proposal_levels, c.proposal_log2_table_size, r)
                for r in c.proposal_max_resolution
            ]
        )

    def _inside(self, density, x):
        """`density` where the normalised points `x` (same leading shape, then 3) lie within
        the bound, 0 beyond it."""
        if self.bound <= 0:
            return density
        return density * (x.norm(dim=-1) <= self.bound).to(density.dtype)

    def grid_decay(self) -> torch.Tensor:
        """`HashEncoding.decay` of the field's grid and the proposals' grids together."""
        return self.enc.decay() + sum(p.enc.decay() for p in self.proposals)

    # -- appearance
    def appearance_spread(self) -> torch.Tensor:
        """The per-image codes' mean squared distance from their mean code."""
        emb = self.appearance.weight
        return (emb - emb.mean(0)).square().sum(1).mean()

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
        density = self._inside(F.softplus(h[:, 0] - 1.0).reshape(R, S), x_RS3)
        first, g = self.colour_mlp[0], self.config.geo_features
        per_ray = F.linear(
            torch.cat([sh_encoding(d_R3)[:, : self.sh_values], app_RA], -1),
            first.weight[:, g:],
            first.bias,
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
            dens = self._inside(net(x.reshape(-1, 3)).reshape(R, -1), x)
            w = volume_weights(dens, t)
            s_props.append(s)
            w_props.append(w)
            s = sample_pdf(s, w.detach(), n, jitter, gen)
        return spacing_to_t(s), s, s_props, w_props

    def render_normalised(self, o_R3, d_R3, app_RA, t_RS1=None, jitter=False, gen=None):
        work.count(work.RAYS_RENDERED, o_R3.shape[0])
        extras = {}
        if t_RS1 is None:
            t_RS1, s, s_props, w_props = self.sample(o_R3.detach(), d_R3.detach(), jitter, gen)
            extras = {"s": s, "s_props": s_props, "w_props": w_props}
        mid = (t_RS1[..., 1:] + t_RS1[..., :-1]) / 2
        dens, rgb = self.field(o_R3[:, None] + mid[..., None] * d_R3[:, None], d_R3, app_RA)
        w = volume_weights(dens, t_RS1)
        acc = w.sum(-1)
        rgb = (w[..., None] * rgb).sum(1)
        if self.background is not None:
            rgb = rgb + (1 - acc)[:, None] * torch.sigmoid(self.background).to(rgb.dtype)
        out = {
            "rgb": rgb,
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
                "bound": self.bound,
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
        model.bound = float(blob.get("bound", 0.0))  # saved before the bound: unbounded
        return model.to(device).eval()
