"""The scene normalisation, the training views and rays, and the fit loop."""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from .. import checkpoint as ckpt
from .. import work
from ..imagestack import ImageStack
from .config import NerfConfig
from .model import SceneNerf
from .sampling import depth_loss, distortion_loss, interlevel_loss

log = logging.getLogger("nacr")

MIN_CONTENT_POINTS = 100
"""Triangulated points below which neither the object-centric normalisation nor the content
bound trusts their spread."""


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
    enough = content_N3 is not None and len(content_N3) >= MIN_CONTENT_POINTS
    if config.object_camera_radius > 0 and enough:
        m = np.median(content_N3, axis=0)
        r90 = np.percentile(np.linalg.norm(content_N3 - m, axis=1), 90)
        cams = np.linalg.norm(centres_N3 - m, axis=1).max()
        if r90 * config.object_camera_radius <= 0.5 * cams:
            return m, config.object_camera_radius / cams, "object"
    centre = centres_N3.mean(0)
    radius = np.linalg.norm(centres_N3 - centre, axis=1).max()
    return centre, config.camera_radius / max(radius, 1e-6), "scene"


def content_bound(content_N3, centre_3, scale: float, kind: str, config: NerfConfig) -> float:
    """The radius about the normalised origin beyond which an object-centric NeRF has no
    density: `config.object_bound` times the 99th percentile of the content points'
    normalised distances. 0 (unbounded) for a scene-centric capture, without the setting, or
    with fewer than `MIN_CONTENT_POINTS` points (as `normalisation` needs)."""
    few = content_N3 is None or len(content_N3) < MIN_CONTENT_POINTS
    if kind != "object" or config.object_bound <= 0 or few:
        return 0.0
    r = np.linalg.norm((np.asarray(content_N3) - centre_3) * scale, axis=1)
    return float(config.object_bound * np.percentile(r, 99))


# ----------------------------------------------------------------------------- fitting
@dataclass
class TrainingViews:
    """Images with their cameras, as the fitting loop consumes them."""

    images: Sequence[np.ndarray]
    """RGB uint8 (H, W, 3) per view: a list, or an `ImageStack` (memory-mapped)."""
    K: list[np.ndarray]
    R_world_from_cam: list[np.ndarray]
    centres: list[np.ndarray]
    appearance_ids: list[int] = field(default_factory=list)

    def sampler(self) -> RaySampler:
        return RaySampler(self)


class RaySampler:
    """Every pixel of the views as a ray, made when it is drawn: memory is the images' uint8
    pixels (3 bytes a ray), not ~100 bytes of float origins, directions and colours. Views
    whose images are an `ImageStack` are sampled from its memory-mapped pixels, uncopied."""

    def __init__(self, views: TrainingViews):
        ims = views.images
        if not isinstance(ims, ImageStack):  # a list: its pixels copied into one array
            ims = ImageStack(
                np.concatenate([im.reshape(-1, 3) for im in ims]), [im.shape[:2] for im in ims]
            )
        self.starts, self.rgb = ims.starts, ims.pixels
        self.width = np.array([w for _, w in ims.shapes])
        self.n = int(self.starts[-1])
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
        return o, d, torch.from_numpy(self.rgb[pick]).float() / 255.0, ids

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


def keypoint_depth_error(model, sampler: RaySampler, sparse_depth, limit: int = 4096):
    """Median |t - z| / z of the NeRF's depth t at up to `limit` of the triangulated keypoints
    of the views it was fitted on (`fit`'s `sparse_depth`: view index, uv, distance z), drawn
    at a fixed seed; None where there are none. These are the points NPR's anchors lift, and
    a fit can be further off there than its held-out views' depth error shows
    (docs/EXPERIMENTS.md, Held-out NeRF error)."""
    view, uv, z = sparse_depth
    if len(z) == 0:
        return None
    pick = np.random.default_rng(0).permutation(len(z))[:limit]
    o, d, _ = sampler.rays_at(view[pick], uv[pick])
    dev = model.centre.device
    t = model.render_chunked(o.to(dev), d.to(dev))[1].cpu().numpy().ravel()
    return float(np.median(np.abs(t - z[pick]) / z[pick]))


def psnr(a, b) -> float:
    mse = float(((np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2).mean())
    return float(-10 * np.log10(max(mse, 1e-10)))


def border_colour(images) -> torch.Tensor:
    """The median RGB (in [0, 1]) of the images' outermost pixels: where a plain backdrop
    shows, its colour, which the learned background starts from (an empty ray must show it
    from the first step, or the density fills the space to show it instead)."""
    rims = [np.concatenate([im[0], im[-1], im[:, 0], im[:, -1]]) for im in images]
    return torch.as_tensor(np.median(np.concatenate(rims), 0) / 255.0, dtype=torch.float32)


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
    bound: float = 0.0,
) -> tuple[SceneNerf, list[dict]]:
    """Fit a SceneNerf to the training views (`normalised`: (centre, scale) from
    `normalisation`; default: the cameras' rule). `sparse_depth`: (view index (M,), keypoint
    uv (M, 2), world distance along the unit ray (M,)) of triangulated keypoints, fitted with
    `depth_loss` at `config.depth_weight`. `checkpoint`: a file the fit saves itself to every
    `checkpoint.interval` steps and resumes from, to the same weights. `bound`: the
    normalised radius beyond which the field has no density (`content_bound`; 0: none).
    Returns the model and log rows (step, seconds, metric, value)."""
    gen = torch.Generator(device="cpu").manual_seed(seed)
    torch.manual_seed(seed)
    centre, scale = normalised or normalisation(np.array(train.centres), config)[:2]
    (progress or log.info)(f"nerf: normalisation scale {scale:.4g}")
    model = SceneNerf(config, len(train.images), centre, scale).to(device)
    model.bound = float(bound)
    if model.background is not None:
        with torch.no_grad():
            model.background.copy_(torch.logit(border_colour(train.images), eps=1e-3))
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
            loss = loss + config.depth_weight * depth_loss(
                out["t"][B:], out["weights"][B:], z, config.depth_tolerance
            )
        if config.opacity_weight > 0:
            loss = loss + config.opacity_weight * out["acc"][:B].mean()
        if config.backdrop_weight > 0 and model.background is not None:
            bg = torch.sigmoid(model.background).detach()
            backdrop = ((target - bg).abs().amax(-1) <= config.backdrop_tolerance).float()
            # rising over the first half of the fit: at full weight from the start it emptied
            # the test spheres' field before their colours had made them opaque
            ramp = min(1.0, 2 * step / config.steps)
            loss = loss + ramp * config.backdrop_weight * (out["acc"][:B] * backdrop).mean()
        if config.grid_decay > 0:
            loss = loss + config.grid_decay * model.grid_decay()
        if config.appearance_spread > 0:
            loss = loss + config.appearance_spread * model.appearance_spread()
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
            timing = work.elapsed(t0, step - start + 1, config.steps - start + 1)
            (progress or log.info)(f"{msg} {timing}")
        if step % ckpt.interval(config.steps) == 0 and step < config.steps:
            ckpt.save(checkpoint, step, model, opt, sched, gen=gen.get_state(), rows=rows)
    return model.eval(), rows
