"""NPR refinement: render RGB + depth with the scene NeRF at the estimate, match the query to
the render (SIFT + ratio test), lift the render's keypoints to 3D with the rendered depth, and
solve PnP with pycolmap's LO-RANSAC + refinement; iterate while the inlier count grows."""

from __future__ import annotations

import time
from dataclasses import dataclass

import cv2
import numpy as np

from . import geometry as geo


@dataclass(frozen=True)
class RefineConfig:
    iterations: int = 3
    """Render-match-PnP rounds at most."""
    ratio: float = 0.8
    """Lowe ratio-test threshold."""
    min_inliers: int = 12
    """Fewer PnP inliers than this keeps the previous pose."""
    max_error_px: float = 4.0
    """RANSAC reprojection threshold in pixels."""
    min_accumulation: float = 0.9
    """Rendered opacity below which a keypoint's depth is not trusted."""


@dataclass
class Refinement:
    R_world_from_cam_33: np.ndarray
    centre_3: np.ndarray
    refined: bool
    inliers: int
    matches: int
    seconds: float
    note: str | None = None


_SIFT = None


def _sift():
    global _SIFT
    if _SIFT is None:
        _SIFT = cv2.SIFT_create()
    return _SIFT


def match(query_rgb: np.ndarray, render_rgb: np.ndarray, ratio: float):
    """(query uv_N2, render uv_N2) of ratio-test SIFT matches."""
    g1 = cv2.cvtColor(query_rgb, cv2.COLOR_RGB2GRAY)
    g2 = cv2.cvtColor(render_rgb, cv2.COLOR_RGB2GRAY)
    k1, d1 = _sift().detectAndCompute(g1, None)
    k2, d2 = _sift().detectAndCompute(g2, None)
    if d1 is None or d2 is None or len(k1) < 2 or len(k2) < 2:
        return np.zeros((0, 2)), np.zeros((0, 2))
    pairs = cv2.BFMatcher(cv2.NORM_L2).knnMatch(d1, d2, k=2)
    good = [p[0] for p in pairs if len(p) == 2 and p[0].distance < ratio * p[1].distance]
    # OpenCV keypoints use pixel centres at integer coordinates; ours are at +0.5.
    q = np.array([k1[m.queryIdx].pt for m in good], dtype=np.float64).reshape(-1, 2) + 0.5
    r = np.array([k2[m.trainIdx].pt for m in good], dtype=np.float64).reshape(-1, 2) + 0.5
    return q, r


def pnp(uv_N2, X_N3, K_33, width, height, max_error_px):
    import pycolmap

    cam = pycolmap.Camera(
        model="PINHOLE",
        width=int(width),
        height=int(height),
        params=[K_33[0, 0], K_33[1, 1], K_33[0, 2], K_33[1, 2]],
    )
    opts = pycolmap.AbsolutePoseEstimationOptions()
    opts.ransac.max_error = max_error_px
    res = pycolmap.estimate_and_refine_absolute_pose(uv_N2, X_N3, cam, opts)
    if res is None:
        return None
    cfw = res["cam_from_world"]
    R_cw, t_cw = np.asarray(cfw.rotation.matrix()), np.asarray(cfw.translation)
    R, c = geo.invert_rt(R_cw, t_cw)
    return R, c, int(res["num_inliers"])


def photometric_score(query_rgb: np.ndarray, render_rgb01: np.ndarray) -> float:
    """Normalised cross-correlation of the grey query and render (higher is better)."""
    q = cv2.cvtColor(query_rgb, cv2.COLOR_RGB2GRAY).astype(np.float64)
    r = cv2.cvtColor(
        (np.clip(render_rgb01, 0, 1) * 255).astype(np.uint8), cv2.COLOR_RGB2GRAY
    ).astype(np.float64)
    q, r = q - q.mean(), r - r.mean()
    return float((q * r).sum() / max(np.sqrt((q * q).sum() * (r * r).sum()), 1e-9))


def refine(
    nerf,
    query_rgb: np.ndarray,
    K_33: np.ndarray,
    R_wfc_33: np.ndarray,
    centre_3: np.ndarray,
    config: RefineConfig,
    appearance=None,
) -> Refinement:
    """Render-match-PnP rounds. Each new pose must also render closer to the query (NCC) than
    the pose it replaces; otherwise the previous pose is kept and refinement stops."""
    t0 = time.time()
    h, w = query_rgb.shape[:2]
    R, c = R_wfc_33, centre_3
    best = (R, c, 0)  # the last validated pose and its PnP inliers
    best_score, refined, n_matches, note, inliers = -np.inf, False, 0, None, 0
    for it in range(config.iterations + 1):
        rgb, depth, acc = nerf.render_image(K_33, R, c, w, h, appearance)
        score = photometric_score(query_rgb, rgb)
        if it > 0:
            if score <= best_score:
                note = "PnP pose renders worse than the pose it would replace"
                break
            best, refined, note = (R, c, inliers), True, None
        best_score = score
        if it == config.iterations:
            break
        render = (np.clip(rgb, 0, 1) * 255).round().astype(np.uint8)
        q_uv, r_uv = match(query_rgb, render, config.ratio)
        n_matches = len(q_uv)
        if n_matches < config.min_inliers:
            note = f"{n_matches} matches (< {config.min_inliers})"
            break
        # bilinear depth at the sub-pixel keypoint (remap's pixel centres are at integers)
        mx, my = (r_uv[:, 0] - 0.5).astype(np.float32), (r_uv[:, 1] - 0.5).astype(np.float32)
        z = (
            cv2.remap(
                depth.astype(np.float32), mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
            )
            .ravel()
            .astype(np.float64)
        )
        a = cv2.remap(
            acc.astype(np.float32), mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE
        ).ravel()
        good = np.isfinite(z) & (z > 0) & (a >= config.min_accumulation)
        if good.sum() < config.min_inliers:
            note = f"{int(good.sum())} matches with reliable depth (< {config.min_inliers})"
            break
        rays = geo.cam_directions(r_uv[good], K_33) @ best[0].T
        X = best[1] + rays * z[good, None]
        res = pnp(q_uv[good], X, K_33, w, h, config.max_error_px)
        if res is None or res[2] < config.min_inliers:
            note = f"PnP found {0 if res is None else res[2]} inliers (< {config.min_inliers})"
            break
        R, c, inliers = res
    R, c, inl = best
    return Refinement(R, c, refined, inl, n_matches, time.time() - t0, None if refined else note)
