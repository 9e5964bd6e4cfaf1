"""Two-stage NaCR training of the ray regressor.

Stage 1: L = beta L_RC + gamma L_A on a real:synthetic mix (2:1). Stage 2 adds mu L_R, the
patch-level photometric loss: for every sampled patch, s x s rays spread over the patch from
the predicted ray are rendered by the frozen scene NeRF and compared with the image patch; the
gradient flows through the NeRF into the predicted ray.

Gradient decorrelation: each step draws its patches at random from several images (real and
rendered), so that one step's patches are not one image's correlated neighbourhood. With the
`da3` and `xfeat` backbones, what the frozen network computes is cached once per image (ACE's
buffer of encoder outputs) and only the trainable layers and the head run per step; the
weights-free `cnn` backbone trains whole, so it has nothing frozen to cache.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
import torch.nn.functional as F

from . import checkpoint as ckpt
from . import geometry as geo
from . import presets, work
from .imagestack import ImageStack
from .regressor import RayRegressor, RegressorConfig, image_tensor

log = logging.getLogger("nacr")


@dataclass(frozen=True)
class TrainConfig:
    steps: int = 1500
    """Optimisation steps of this stage."""
    lr: float = 5e-4
    """AdamW learning rate (after `warmup`, cosine-decayed to 1% at the stage's end)."""
    warmup: float = presets.option(0.0)
    """Fraction of the stage over which the rate rises linearly to `lr` from a thousandth of
    it, before its cosine decay over the rest (0: decay from the first step)."""
    weight_decay: float = 0.01
    """AdamW weight decay."""
    real_per_step: int = 4
    """Real images per step."""
    synthetic_per_step: int = 2
    """Rendered images per step (paper: real:synthetic = 2:1); 0 disables augmentation."""
    patches_per_step: int = 1024
    """Patches drawn (shuffled across the step's images) for the losses."""
    alpha: float = 0.1
    """Confidence regulariser in L_RC."""
    rc_beta: float = presets.option(0.0)
    """beta-NLL exponent of L_RC (Seitzer et al. 2022): each ray's term is weighted by its
    confidence to the power -rc_beta, gradient stopped. At 0 (the paper's L_RC) a ray's
    gradient grows with its confidence, which settles at alpha / error^2, so well-fitted rays
    pull hardest and badly predicted ones hardly at all; at 1 every ray's direction and moment
    get the plain squared error's gradient. The confidences settle where they did. Not the
    `cpu` preset's: it kept temple_ring's Stage 1 off its plateau and fitted the rays less
    closely (docs/EXPERIMENTS.md, Confidence-weighted ray loss)."""
    rc_beta_until: float = presets.option(1.0)
    """Fraction of the stage after which L_RC is the paper's again (rc_beta applies before):
    the flattened weighting for the start, where a badly fitted view needs its pull, and
    the paper's for the end, whose confident rays fit the translation closely."""
    moment_weight: float = presets.option(1.0)
    """Weight of L_RC's moment term against its direction term. With learned confidences
    (c = alpha / squared error at their optimum) a constant weight on one term leaves the
    confidences where they were and scales that term's pull on the prediction: above 1 the
    moments, which place the camera centre, are fitted ahead of the directions."""
    beta: float = 1.0
    """Weight of L_RC."""
    gamma: float = 0.2
    """Weight of the adversarial loss (0 disables it)."""
    mu: float = 0.0
    """Weight of the rendering loss L_R (stage 2: 0.1)."""
    render_patches: int = 128
    """Patches per step that the rendering loss renders."""
    render_rays: int = 3
    """s: the rendering loss renders s x s rays per patch."""
    log_every: int = 100
    """Steps between progress lines / log rows."""
    colour_jitter: float = 0.2
    """Per-image random channel gains in 1 +- jitter and offsets in +- jitter / 2 (robustness
    to lighting changes between mapping and query); 0 disables. Not applied where frozen
    features are cached (they are of the unjittered image)."""
    turn: float = 0.0
    """Each step's images as their cameras would see them turned about their centres by a
    random rotation of up to this fraction of the camera's narrower field of view (0.22: 10
    deg at 45 deg, 4 deg on temple_ring's 18 deg): a homography, exact for a pure rotation,
    so new orientations with real pixels (ACE's rotation augmentation, in 3D). Patches that
    leave the source image are not drawn. The largest turn grows linearly from 0 over the
    first half of the stage: turned views delay the point where the regressor first tells
    the views of a ring of similar views apart. 0 disables; not applied where frozen
    features are cached."""
    turn_until: float = 1.0
    """Fraction of the stage after which views are no longer turned (1: turned to the end):
    the stage ends fitting the views as they are (docs/EXPERIMENTS.md: Turns off for the last
    quarter)."""


@dataclass
class TrainingImages:
    images: Sequence[np.ndarray]
    """RGB uint8 (H, W, 3): a list, or an `ImageStack`."""
    K: np.ndarray
    """(N, 3, 3) intrinsics."""
    R: np.ndarray
    """(N, 3, 3) world_from_cam rotations."""
    centres: np.ndarray
    """(N, 3) camera centres, world frame."""


def gt_rays(model: RayRegressor, K_B33, R_B33, c_B3, uv_N2):
    """Ground-truth normalised-frame rays of every patch: d, m (B, N, 3)."""
    Kinv = torch.linalg.inv(K_B33)
    uv1 = torch.cat([uv_N2, torch.ones_like(uv_N2[:, :1])], 1)
    dirs = F.normalize(torch.einsum("bij,nj->bni", Kinv, uv1), dim=-1)
    d = torch.einsum("bij,bnj->bni", R_B33, dirs)
    c = (c_B3 - model.centre) / model.scale
    m = torch.cross(c[:, None].expand_as(d), d, dim=-1)
    return d, m


def ray_confidence_loss(
    d, m, cd, cm, d_gt, m_gt, alpha, beta: float = 0.0, moment_weight: float = 1.0
):
    """L_RC = w_d (c_d ||d_gt - d||^2 - alpha log c_d) + k w_m (c_m ||m_gt - m||^2 - alpha
    log c_m), mean over rays, with w = c^-beta, gradient stopped (beta 0: w = 1), and k the
    moment term's weight."""

    def term(x, x_gt, c):
        t = c * ((x_gt - x) ** 2).sum(-1) - alpha * torch.log(c)
        return t * c.detach() ** -beta if beta else t

    return (term(d, d_gt, cd) + moment_weight * term(m, m_gt, cm)).mean()


def patch_subrays(model, d_P3, m_P3, R_P33, c_P3, K_P33, s: int, patch: int):
    """World rays spread over each patch from its predicted (normalised) ray.

    The origin is the point on the predicted line nearest the camera centre; the s x s
    directions are the predicted direction offset, to first order, by the pixel offsets
    through the camera's rotation and focal lengths. Gradients reach d and m.
    """
    dw, mw = model.to_world(d_P3, m_P3)
    p0 = torch.cross(dw, mw, dim=-1)  # closest point to the origin (unit d)
    o = p0 + ((c_P3 - p0) * dw).sum(-1, keepdim=True) * dw
    off = ((torch.arange(s, dtype=d_P3.dtype, device=d_P3.device) + 0.5) / s - 0.5) * patch
    du, dv = torch.meshgrid(off, off, indexing="xy")
    du, dv = du.reshape(-1), dv.reshape(-1)  # (S,)
    shift = R_P33[:, None, :, 0] * (du[None, :, None] / K_P33[:, None, 0:1, 0]) + R_P33[
        :, None, :, 1
    ] * (dv[None, :, None] / K_P33[:, None, 1:2, 1])
    dirs = F.normalize(dw[:, None] + shift, dim=-1)  # (P, S, 3)
    return o[:, None].expand_as(dirs), dirs, du, dv


def rendering_loss(nerf, model, d_P3, m_P3, R_P33, c_P3, K_P33, img_B3HW01, b_P, uv_P2, s: int):
    """L_R per patch (P,): the s x s rays spread over each patch from its predicted ray,
    rendered by the frozen NeRF, squared colour error to the image patch (colours in [0, 1]),
    averaged over the patch. Differentiable in d and m."""
    o, dirs, du, dv = patch_subrays(model, d_P3, m_P3, R_P33, c_P3, K_P33, s, model.config.patch)
    rgb, _, _ = nerf.render(o.reshape(-1, 3), dirs.reshape(-1, 3))
    target = sample_patch_colours(img_B3HW01, b_P, uv_P2, du, dv)
    return ((rgb.reshape(len(d_P3), -1, 3) - target) ** 2).sum(-1).mean(-1)


def sample_patch_colours(img_B3HW01, b_P, uv_P2, du_S, dv_S):
    """Bilinear image colours (P, S, 3) at patch centre + offsets (pixel coordinates)."""
    H, W = img_B3HW01.shape[-2:]
    u = uv_P2[:, None, 0] + du_S[None]
    v = uv_P2[:, None, 1] + dv_S[None]
    grid = torch.stack([u / W * 2 - 1, v / H * 2 - 1], -1)  # align_corners=False convention
    out = []
    for b in torch.unique(b_P):
        sel = b_P == b
        g = grid[sel][None]
        out.append(
            (sel, F.grid_sample(img_B3HW01[b : b + 1], g, align_corners=False)[0].permute(1, 2, 0))
        )
    res = torch.zeros(len(b_P), len(du_S), 3, dtype=img_B3HW01.dtype, device=img_B3HW01.device)
    for sel, v_ in out:
        res[sel] = v_
    return res


def turn_views(batch_B3HW, K_B33, R_B33, turn: float, patch: int, rng: np.random.Generator):
    """The images as their cameras would see them turned about their centres by random
    rotations Q of up to `turn` times the narrower field of view (uniform axis and angle, per
    image): the pixel u' of the turned view shows the source pixel K Q K^-1 u'. Returns the
    turned images (zeros outside the source), world_from_cam rotations R Q and which patches
    (B, N, row-major) lie wholly inside the source image."""
    B, _, H, W = batch_B3HW.shape
    axis = rng.normal(size=(B, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    k = K_B33.detach().cpu().double().numpy()
    fov = 2 * np.arctan(np.minimum(W / 2 / k[:, 0, 0], H / 2 / k[:, 1, 1]))
    angle = rng.uniform(0, 1, (B, 1)) * turn * fov[:, None]
    Q = np.stack([geo.rotation_from_axis_angle(a) for a in axis * angle])
    Q = torch.as_tensor(Q, dtype=K_B33.dtype, device=K_B33.device)
    Hm = K_B33 @ Q @ torch.linalg.inv(K_B33)
    uv = torch.as_tensor(geo.patch_centres(W, H, 1), dtype=K_B33.dtype, device=K_B33.device)
    src = torch.einsum("bij,nj->bni", Hm, torch.cat([uv, torch.ones_like(uv[:, :1])], 1))
    src = src[..., :2] / src[..., 2:].clamp_min(1e-9)  # behind the camera: far outside
    grid = (src / torch.tensor([W, H], dtype=src.dtype, device=src.device) * 2 - 1).reshape(
        B, H, W, 2
    )
    turned = F.grid_sample(batch_B3HW, grid, align_corners=False, padding_mode="zeros")
    inside = (grid.abs() <= 1).all(-1).to(batch_B3HW.dtype)[:, None]
    inside = inside[..., : H // patch * patch, : W // patch * patch]
    whole = F.avg_pool2d(inside, patch).flatten(1) > 1 - 1e-6
    return turned, R_B33 @ Q, whole


def jitter_colours(batch_B3HW, amount: float, rng: np.random.Generator):
    """Random per-image channel gains and offsets, applied in [0, 1] colour space."""
    B = batch_B3HW.shape[0]
    gain = torch.as_tensor(
        rng.uniform(1 - amount, 1 + amount, (B, 3, 1, 1)),
        dtype=batch_B3HW.dtype,
        device=batch_B3HW.device,
    )
    off = torch.as_tensor(
        rng.uniform(-amount / 2, amount / 2, (B, 1, 1, 1)),
        dtype=batch_B3HW.dtype,
        device=batch_B3HW.device,
    )
    raw = (batch_B3HW * 0.25 + 0.45) * gain + off
    return (raw.clamp(0, 1) - 0.45) / 0.25


def make_model(
    real: TrainingImages, ref_idx: np.ndarray, config: RegressorConfig, device, seed: int = 0
):
    torch.manual_seed(seed)  # initial weights are part of what the artifact version fixes
    centre = real.centres.mean(0)
    scale = max(np.linalg.norm(real.centres - centre, axis=1).max(), 1e-6)
    model = RayRegressor(config, centre, scale).to(device)
    if config.references:
        model.set_references(
            torch.stack([image_tensor(real.images[i]) for i in ref_idx]).to(device)
        )
    return model


class Batch(NamedTuple):
    """One step's images (un-jittered, (B, 3, H, W)), their cameras, real (1) or rendered
    (0) labels, and the frozen blocks' cached output where there is a cache."""

    images: torch.Tensor
    K: torch.Tensor
    R: torch.Tensor
    c: torch.Tensor
    labels: list[float]
    cached: tuple | None


def draw_batch(sets, cache, rng, device) -> Batch:
    """Each set's `n` images for a step, drawn without replacement and made tensors only
    then (the sets stay uint8). `sets`: (images, n, label) triples; `cache`: each set's
    frozen-block outputs."""
    imgs, Ks, Rs, cs, labels, states = [], [], [], [], [], []
    for s, n, label in sets:
        for i in rng.choice(len(s.images), size=min(n, len(s.images)), replace=False):
            imgs.append(image_tensor(s.images[i]))
            if cache is not None:
                states.append(cache[id(s)][i])
            Ks.append(s.K[i])
            Rs.append(s.R[i])
            cs.append(s.centres[i])
            labels.append(label)

    def t(x):
        return torch.as_tensor(np.array(x), dtype=torch.float32, device=device)

    cached = tuple(torch.cat(p) for p in zip(*states)) if cache is not None else None
    return Batch(torch.stack(imgs).to(device), t(Ks), t(Rs), t(cs), labels, cached)


def objective(model, batch: Batch, config: TrainConfig, step: int, rng, nerf, mixed: bool):
    """One step's loss and its terms: beta L_RC on a draw of patches, gamma times the
    adversarial loss where real and rendered images are `mixed`, mu L_R through the frozen
    NeRF, and the mean ray direction error (deg) of the drawn patches."""
    clean, K, R, c = batch.images, batch.K, batch.R, batch.c
    device = clean.device
    trainable = None  # (B, N) patches that may be drawn; None: all
    if config.turn > 0 and batch.cached is None and step <= config.turn_until * config.steps:
        turn = config.turn * min(1.0, 2 * step / config.steps)
        clean, R, trainable = turn_views(clean, K, R, turn, model.config.patch, rng)
    images = clean
    if config.colour_jitter > 0 and batch.cached is None:
        images = jitter_colours(images, config.colour_jitter, rng)
    x, early, uv = model.features(images, batch.cached)
    B, N, C = x.shape
    d_gt, m_gt = gt_rays(model, K, R, c, uv)
    # (drawing from arange(B * N) gives the same patches as drawing from B * N)
    pool = np.arange(B * N) if trainable is None else np.flatnonzero(trainable.cpu().numpy())
    pick = torch.as_tensor(
        rng.choice(pool, size=min(config.patches_per_step, len(pool)), replace=False),
        device=device,
    )
    b_idx, n_idx = pick // N, pick % N
    d, m, cd, cm = model.decode(x.reshape(B * N, C)[pick])
    rc_beta = config.rc_beta if step <= config.rc_beta_until * config.steps else 0.0
    l_rc = ray_confidence_loss(
        d,
        m,
        cd,
        cm,
        d_gt[b_idx, n_idx],
        m_gt[b_idx, n_idx],
        config.alpha,
        rc_beta,
        config.moment_weight,
    )
    loss = config.beta * l_rc
    terms = {"loss_rc": float(l_rc.detach())}
    if config.gamma > 0 and mixed:
        y = torch.as_tensor(batch.labels, dtype=torch.float32, device=device)[b_idx]
        l_adv = (torch.sigmoid(model.adversarial_logits(early, pick)) - y).abs().mean()
        loss = loss + config.gamma * l_adv
        terms["loss_adv"] = float(l_adv.detach())
    if config.mu > 0:
        k = min(config.render_patches, len(pick))
        # the photometric target is the un-jittered image (the NeRF renders true colours)
        l_r = rendering_loss(
            nerf,
            model,
            d[:k],
            m[:k],
            R[b_idx[:k]],
            c[b_idx[:k]],
            K[b_idx[:k]],
            clean * 0.25 + 0.45,
            b_idx[:k],
            uv[n_idx[:k]],
            config.render_rays,
        ).mean()
        loss = loss + config.mu * l_r
        terms["loss_r"] = float(l_r.detach())
    with torch.no_grad():
        cos = (d * d_gt[b_idx, n_idx]).sum(-1).clamp(-1, 1)
        terms["dir_err_deg"] = float(torch.rad2deg(torch.acos(cos)).mean())
    return loss, terms


def schedule(opt, config: TrainConfig):
    """The stage's learning-rate schedule: `config.warmup` of the steps rising linearly, then
    a cosine decay to 1% of `config.lr` at the last step."""
    sched = torch.optim.lr_scheduler
    warm = round(config.warmup * config.steps)
    if not 0 <= warm < config.steps:
        raise ValueError(
            f"TrainConfig.warmup {config.warmup} of {config.steps} steps leaves no step for "
            "the decay: it must be at least 0 and below 1"
        )
    decay = sched.CosineAnnealingLR(opt, config.steps - warm, eta_min=config.lr / 100)
    if not warm:
        return decay
    rise = sched.LinearLR(opt, start_factor=1e-3, total_iters=warm)
    return sched.SequentialLR(opt, [rise, decay], milestones=[warm])


def train(
    model: RayRegressor,
    real: TrainingImages,
    synthetic: TrainingImages | None,
    config: TrainConfig,
    device: str = "cpu",
    seed: int = 0,
    nerf=None,
    progress=None,
    cache_frozen: bool = True,
    checkpoint: Path | None = None,
) -> list[dict]:
    """Train `model` in place for one stage; returns log rows (step, seconds, metric, value).

    `cache_frozen`: with a partly frozen backbone (`da3`, `xfeat`), compute the frozen part
    once per image and train the rest on that cache (ACE's buffer of encoder outputs). The
    cached images are seen as they are: turned views and colour jitter, which would change
    what the frozen part sees, are not applied. Without them (turn and colour_jitter 0) the
    cache gives the same result with less compute per step. `checkpoint`: a file the stage
    saves itself to every `checkpoint.interval` steps and resumes from, to the same weights."""
    rng = np.random.default_rng(seed)
    torch.manual_seed(seed)
    model.train()
    if config.mu > 0 and nerf is None:
        raise ValueError("the rendering loss (mu > 0) needs the scene NeRF")
    if nerf is not None:
        for p in nerf.parameters():
            p.requires_grad_(False)
    params = [p for n, p in model.named_parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=config.lr, weight_decay=config.weight_decay, fused=True)
    sched = schedule(opt, config)
    sets = [(real, config.real_per_step, 1.0)]
    if synthetic is not None and len(synthetic.images) and config.synthetic_per_step:
        sets.append((synthetic, config.synthetic_per_step, 0.0))
    cache = None
    if cache_frozen and model.caches_frozen:
        with torch.no_grad():  # what the frozen blocks compute, once per image
            cache = {
                id(s): [model.frozen_state(image_tensor(im)[None].to(device)) for im in s.images]
                for s, _, _ in sets
            }
        (progress or log.info)(
            f"cached the frozen blocks' output of {sum(map(len, cache.values()))} images"
        )
    rows, t0, start = [], time.time(), 1
    acc: dict[str, list[float]] = {}
    saved = ckpt.resume(checkpoint, model, opt, sched)
    if saved is not None:
        rng.bit_generator.state = saved["rng"]
        rows, acc, start = saved["rows"], saved["acc"], saved["step"] + 1
        (progress or log.info)(f"resuming training from step {saved['step']} ({checkpoint})")
    for step in range(start, config.steps + 1):
        batch = draw_batch(sets, cache, rng, device)
        loss, terms = objective(model, batch, config, step, rng, nerf, len(sets) > 1)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 10.0)
        opt.step()
        sched.step()
        terms["loss"] = float(loss.detach())
        for k_, v in terms.items():
            acc.setdefault(k_, []).append(v)
        if step % config.log_every == 0 or step == config.steps:
            el = time.time() - t0
            means = {k_: float(np.mean(v)) for k_, v in acc.items()}
            rows += [dict(step=step, seconds=el, metric=k_, value=v) for k_, v in means.items()]
            acc = {}
            (progress or log.info)(
                f"train step {step}/{config.steps} "
                + " ".join(f"{k_} {v:.4f}" for k_, v in means.items())
                + f" {work.elapsed(t0, step - start + 1, config.steps - start + 1)}"
            )
        if step % ckpt.interval(config.steps) == 0 and step < config.steps:
            ckpt.save(
                checkpoint, step, model, opt, sched, rng=rng.bit_generator.state, rows=rows, acc=acc
            )
    model.eval()
    return rows


def images_from(frame_set, idx) -> TrainingImages:
    """Frames `idx` of a FrameSet, their images decoded one at a time into an `ImageStack`
    (memory-mapped from the system's temporary folder)."""
    return TrainingImages(
        ImageStack.write(frame_set.image(i) for i in idx),
        frame_set.K_N33[idx],
        frame_set.R_N33[idx],
        frame_set.centres_N3[idx],
    )


def centre_rays_error(model: RayRegressor, imgs: TrainingImages, device="cpu") -> float:
    """Mean angular error (deg) of predicted patch directions on a set of images."""
    errs = []
    for i, im in enumerate(imgs.images):
        d, _, _, _, uv = model.predict(image_tensor(im)[None].to(device))
        K = imgs.K[i]
        gt = geo.cam_directions(uv.cpu().numpy(), K) @ imgs.R[i].T
        cos = np.clip((d[0].cpu().numpy() * gt).sum(1), -1, 1)
        errs.append(np.rad2deg(np.arccos(cos)).mean())
    return float(np.mean(errs))
