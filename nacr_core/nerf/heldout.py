"""Where a NeRF's error on views it was not fitted on lies. Per held-out view: PSNR over the
whole image, over the content (the hull of the SIFT points it shares with its nearest
mapping views, triangulated at the known poses) against the rest, and over the image centre
against its border; the share of its error in its worst pixels; and the NeRF's depth at
those points' keypoints against their distance, over the scene scale."""

from __future__ import annotations

import cv2
import numpy as np

from .. import classical
from .. import geometry as geo


def seen_points(rgb, K_33, R_wfc_33, centre_3, mapping, scale: float, config, near: int = 4):
    """(keypoints (M, 2), points (M, 3)): SIFT points of a view at its true pose triangulated
    with its `near` nearest mapping views (`mapping`: a TrainingViews) as the NeRF's own
    sparse depth is (`classical.build_map` with `config`), kept where they reproject within
    the config's threshold in both views: the points this view shows, with their
    keypoints (`reference_views` picks the mapping views)."""
    R_N33, c_N3 = np.asarray(mapping.R_world_from_cam), np.asarray(mapping.centres)
    idx = reference_views(R_wfc_33, centre_3, R_N33, c_N3, scale, config.min_baseline, near)
    cmap = classical.build_map(
        [rgb, *(mapping.images[i] for i in idx)],
        np.array([K_33, *(mapping.K[i] for i in idx)]),
        np.concatenate([[R_wfc_33], R_N33[idx]]),
        np.concatenate([[centre_3], c_N3[idx]]),
        config,
    )
    mine = (cmap.image_of_point_N == 0) | (cmap.other_image_N == 0)
    side = np.where(cmap.image_of_point_N == 0, 0, 1)
    uv = cmap.uv_N22[np.arange(len(side)), side]
    return uv[mine].reshape(-1, 2), cmap.points_N3[mine].reshape(-1, 3)


def reference_views(
    R_wfc_33, centre_3, R_N33, centres_N3, scale: float, min_baseline: float, k: int
) -> np.ndarray:
    """The k poses nearest a view (`geometry.nearest_poses` at `scale`) among those at least
    `min_baseline` x `scale` away, as the sparse depth pairs its frames: in a dense
    capture the very nearest fix a point's depth poorly, and the reference would be noisier
    than the NeRF it measures. Fewer than k that far: the k nearest of all."""
    near = geo.PoseNeighbours(R_N33, centres_N3, scale)
    return near.nearest(R_wfc_33, centre_3, k, min_baseline * scale)


def _psnr(a, b, mask) -> float | None:
    if not mask.any():
        return None
    mse = float(((a[mask] - b[mask]) ** 2).mean())
    return float(-10 * np.log10(max(mse, 1e-10)))


def regions(shape_hw, uv_M2) -> dict[str, np.ndarray]:
    """Masks of the content (the convex hull of `uv_M2`; nothing with fewer than 3 points),
    the background (the rest), the centre (the middle half of each side, a quarter of the
    image) and the border (the rest)."""
    h, w = shape_hw
    content = np.zeros((h, w), np.uint8)
    if len(uv_M2) >= 3:
        hull = cv2.convexHull(np.round(uv_M2 - 0.5).astype(np.int32))
        cv2.fillConvexPoly(content, hull, 1)
    centre = np.zeros((h, w), bool)
    centre[h // 4 : h - h // 4, w // 4 : w - w // 4] = True
    content = content.astype(bool)
    return {"content": content, "background": ~content, "centre": centre, "border": ~centre}


WORST_SHARE = 0.01
"""The share of a view's pixels, those furthest off, that `worst_pixels` sets apart."""


def worst_pixels(rendered_rgb, real_rgb, share: float = WORST_SHARE) -> tuple[float, float]:
    """(the share of the view's squared error that its worst `share` of pixels carry, the
    PSNR over the other pixels): whether a view's error is spread over it or held by a few
    pixels far off (thin structure, holes)."""
    se = ((np.asarray(rendered_rgb) - np.asarray(real_rgb)) ** 2).mean(-1).ravel()
    n = max(1, int(len(se) * share))
    worst = np.partition(se, len(se) - n)[len(se) - n :].sum()
    rest = (se.sum() - worst) / max(len(se) - n, 1)
    return float(worst / max(se.sum(), 1e-20)), float(-10 * np.log10(max(rest, 1e-10)))


def view_errors(rendered_rgb, depth_hw, real_rgb, uv_M2, X_M3, centre_3, scale: float) -> dict:
    """One held-out view's figures: psnr, psnr_<region> for each of `regions`, the share of
    the squared error in its worst 1% of pixels and the PSNR over the rest (`worst_pixels`),
    and the median relative depth error at its seen points (None without any) and their
    count. `rendered_rgb`, `real_rgb`: (H, W, 3) in [0, 1]; depth along each pixel's unit
    ray."""
    h, w = depth_hw.shape
    out = {"psnr": _psnr(rendered_rgb, real_rgb, np.ones((h, w), bool))}
    out["worst_1pct_share"], out["psnr_without_worst_1pct"] = worst_pixels(rendered_rgb, real_rgb)
    for name, mask in regions((h, w), uv_M2).items():
        out[f"psnr_{name}"] = _psnr(rendered_rgb, real_rgb, mask)
    px = np.clip(np.floor(uv_M2).astype(int), 0, [w - 1, h - 1]).reshape(-1, 2)
    d = depth_hw[px[:, 1], px[:, 0]]
    err = np.abs(d - np.linalg.norm(X_M3 - centre_3, axis=1)) / max(scale, 1e-9)
    err = err[np.isfinite(err)]
    out["depth_err_rel"] = float(np.median(err)) if len(err) else None
    out["depth_points"] = int(len(err))
    out["depth_errors"] = err
    return out


def render_views(model, views) -> list[tuple[np.ndarray, np.ndarray]]:
    """(colour, depth) of every view of `views` at its own size, with the mean appearance
    code: what `evaluate` and `psnr_by_coverage` compare, rendered once for both."""
    return [
        model.render_image(K, R, c, rgb.shape[1], rgb.shape[0])[:2]
        for rgb, K, R, c in zip(views.images, views.K, views.R_world_from_cam, views.centres)
    ]


def evaluate(model, views, mapping, scale: float, config, renders=None) -> list[dict]:
    """`view_errors` of every view of `views` (a TrainingViews at the NeRF's resolution,
    with their true poses) against points triangulated with the `mapping` views (`config`:
    a ClassicalConfig), each rendered once with the mean appearance code (or `renders`, those
    of `render_views`)."""
    renders = render_views(model, views) if renders is None else renders
    out = []
    for rgb, K, R, c, (rendered, depth) in zip(
        views.images, views.K, views.R_world_from_cam, views.centres, renders
    ):
        uv, X = seen_points(rgb, K, R, np.asarray(c), mapping, scale, config)
        out.append(view_errors(rendered, depth, rgb / 255.0, uv, X, np.asarray(c), scale))
    return out


def summary(per_view: list[dict]) -> dict:
    """The mean of each PSNR over the views, and the median depth error over every seen
    point of every view (with their count)."""
    out = {}
    for k in ("psnr", *(f"psnr_{r}" for r in ("content", "background", "centre", "border"))):
        v = [p[k] for p in per_view if p[k] is not None]
        out[k] = float(np.mean(v)) if v else None
    err = np.concatenate([p["depth_errors"] for p in per_view] + [np.zeros(0)])
    out["depth_err_rel"] = float(np.median(err)) if len(err) else None
    out["depth_points"] = int(len(err))
    return out


def appearance_on_half(model, rgb, K_33, R_wfc_33, centre_3, steps=30, rays=1024, lr=0.05):
    """An appearance code fitted to the left half of a view (the NeRF frozen; Adam on the
    code alone, from the mean code), as nerfstudio evaluates held-out views: the right half
    then measures the geometry and colour, not the lighting the NeRF never saw."""
    import torch

    h, w = rgb.shape[:2]
    o, d = geo.pixel_rays(K_33, R_wfc_33, centre_3, w, h)
    left = (np.arange(h * w) % w) < w // 2
    dev = model.appearance.weight.device
    target = torch.as_tensor(rgb.reshape(-1, 3)[left] / 255.0, dtype=torch.float32, device=dev)
    o, d = (torch.as_tensor(a[left], dtype=torch.float32, device=dev) for a in (o, d))
    code = model.appearance.weight.detach().mean(0).clone().requires_grad_(True)
    opt = torch.optim.Adam([code], lr=lr)
    gen = torch.Generator().manual_seed(0)
    frozen = [p for p in model.parameters() if p.requires_grad]
    for p in frozen:
        p.requires_grad_(False)
    try:
        for _ in range(steps):
            pick = torch.randint(len(o), (min(rays, len(o)),), generator=gen).to(dev)
            out, _, _ = model.render(o[pick], d[pick], code.expand(len(pick), -1))
            loss = ((out - target[pick]) ** 2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
    finally:
        for p in frozen:
            p.requires_grad_(True)
    return code.detach()


def right_half_psnr(model, rgb, K_33, R_wfc_33, centre_3, code=None, rendered=None) -> float:
    """PSNR of the view's right half rendered with `code` (None: the mean code); `rendered`:
    the whole view already rendered with that code (`render_views`), then nothing is."""
    h, w = rgb.shape[:2]
    right = np.zeros((h, w), bool)
    right[:, w // 2 :] = True
    if rendered is None:
        rendered = model.render_image(K_33, R_wfc_33, centre_3, w, h, code, mask=right)[0]
    return _psnr(rendered, rgb / 255.0, right)


def fitted_code_psnr(model, rgb, K_33, R_wfc_33, centre_3) -> float | None:
    """The view's right-half PSNR rendered with an appearance code fitted to its left half
    (`appearance_on_half`): nerfstudio's held-out figure, which leaves out lighting that no
    mapping image showed."""
    code = appearance_on_half(model, rgb, K_33, R_wfc_33, centre_3)
    return right_half_psnr(model, rgb, K_33, R_wfc_33, centre_3, code)


def mean_fitted_code_psnr(model, views) -> float | None:
    """`fitted_code_psnr` averaged over `views` (a TrainingViews); None without views."""
    out = [
        fitted_code_psnr(model, rgb, K, R, np.asarray(c))
        for rgb, K, R, c in zip(views.images, views.K, views.R_world_from_cam, views.centres)
    ]
    out = [v for v in out if v is not None]
    return float(np.mean(out)) if out else None


COVERAGE_BINS = (0, 1, 3, 6, 11, 21)
"""Lower edges of `psnr_by_coverage`'s bins of mapping views: 0, 1-2, 3-5, 6-10, 11-20, 21+."""


def views_seeing(X_N3, cameras, tolerance: float = 0.05) -> np.ndarray:
    """How many of `cameras` see each point (N,): it lies in front of the camera, projects
    inside its depth map and is no more than `tolerance` of its distance nearer or farther
    than the depth there (not hidden behind another surface). `cameras`: (K, R
    world_from_cam, centre, depth (h, w) along each pixel's unit ray at K)."""
    X = np.asarray(X_N3, float)
    n = np.zeros(len(X), int)
    for K, R, c, depth in cameras:
        P = geo.projection_matrix(K, R, c)
        x = X @ P[:, :3].T + P[:, 3]  # (u z, v z, z): z the depth along the optical axis
        z = x[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = x[:, :2] / z[:, None]
        h, w = depth.shape
        inside = (z > 0) & np.isfinite(uv).all(1)
        inside &= (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
        px = np.where(inside[:, None], uv, 0).astype(int)
        dist = np.linalg.norm(X - c, axis=1)
        with np.errstate(invalid="ignore"):
            n += inside & (np.abs(depth[px[:, 1], px[:, 0]] - dist) <= tolerance * dist)
    return n


def psnr_by_coverage(model, views, mapping, shrink: int = 4, renders=None) -> list[dict]:
    """Held-out PSNR by how many mapping views see each pixel's surface: every view of
    `views` rendered with the mean code (or `renders`, those of `render_views`), each
    pixel's point at its rendered depth counted by `views_seeing` against the `mapping`
    views' own rendered depths (at 1/`shrink` of their size). Per `COVERAGE_BINS` bin: its
    share of the pixels and its PSNR over them. It tells error the mapping views could not
    have prevented (what none of them sees) from error where they all agree (the fit's)."""
    cams = []
    for rgb, K, R, c in zip(mapping.images, mapping.K, mapping.R_world_from_cam, mapping.centres):
        h, w = rgb.shape[:2]
        Ks = np.diag([1 / shrink, 1 / shrink, 1.0]) @ np.asarray(K)
        cams.append(
            (Ks, R, np.asarray(c), model.render_image(Ks, R, c, w // shrink, h // shrink)[1])
        )
    se, count = np.zeros(len(COVERAGE_BINS)), np.zeros(len(COVERAGE_BINS))
    renders = render_views(model, views) if renders is None else renders
    for rgb, K, R, c, (rendered, depth) in zip(
        views.images, views.K, views.R_world_from_cam, views.centres, renders
    ):
        h, w = rgb.shape[:2]
        o, d = geo.pixel_rays(K, R, c, w, h)
        seen = views_seeing(o + d * depth.reshape(-1, 1), cams)
        err = ((rendered - rgb / 255.0) ** 2).mean(-1).ravel()
        b = np.searchsorted(COVERAGE_BINS, seen, side="right") - 1
        se += np.bincount(b, err, len(COVERAGE_BINS))
        count += np.bincount(b, minlength=len(COVERAGE_BINS))
    edges = [*COVERAGE_BINS[1:], None]
    return [
        {
            "views": f"{lo}+" if hi is None else f"{lo}-{hi - 1}",
            "share": float(n / count.sum()),
            "psnr": float(-10 * np.log10(max(s / n, 1e-10))),
        }
        for lo, hi, s, n in zip(COVERAGE_BINS, edges, se, count)
        if n
    ]
