"""Localization: per-patch rays + confidences from the regressor, pose by confidence-weighted
RANSAC (centre from moments, rotation from directions)."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from . import geometry as geo
from .regressor import RayRegressor, image_tensor


@dataclass(frozen=True)
class LocalizeConfig:
    ransac: geo.RansacConfig = field(default_factory=geo.RansacConfig)
    """Solver settings; the centre threshold is a fraction of the scene scale."""
    min_inliers: int = 6
    """A pose with fewer centre or rotation inliers is reported as failed."""
    min_inlier_share: float = 0.15
    """So is one whose inliers are fewer than this share of the finite rays: the rays of an
    image of noise still agree by chance in a few (docs/EXPERIMENTS.md, CRR on images with
    nothing to localize). A failed CRR pose leaves NPR to start from retrieval."""


@dataclass
class Localization:
    uv_N2: np.ndarray
    d_N3: np.ndarray
    m_N3: np.ndarray
    c_d_N: np.ndarray
    c_m_N: np.ndarray
    R_world_from_cam_33: np.ndarray | None
    centre_3: np.ndarray | None
    inliers: int
    seconds: float
    note: str | None = None


def localize(
    model: RayRegressor,
    rgb_HW3: np.ndarray,
    K_33: np.ndarray,
    scene_scale: float,
    config: LocalizeConfig,
    rng: np.random.Generator,
    device: str = "cpu",
) -> Localization:
    t0 = time.time()
    d, m, cd, cm, uv = model.predict(image_tensor(rgb_HW3)[None].to(device))
    d, m = d[0].double().cpu().numpy(), m[0].double().cpu().numpy()
    cd, cm, uv = cd[0].double().cpu().numpy(), cm[0].double().cpu().numpy(), uv.cpu().numpy()
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    cam = geo.cam_directions(uv.astype(np.float64), K_33)
    ok = np.isfinite(d).all(1) & np.isfinite(m).all(1) & np.isfinite(cd) & np.isfinite(cm)
    if ok.sum() < 3:
        return Localization(
            uv, d, m, cd, cm, None, None, 0, time.time() - t0, "fewer than 3 finite rays"
        )
    # solved in the regressor's normalised frame, where its confidences were learned (the
    # joint refinement weighs direction against moment residuals by them), then back
    o, k = model.centre.double().cpu().numpy(), float(model.scale)
    m_norm = (m - np.cross(o, d)) / k
    sol = geo.solve_pose(
        cam[ok], d[ok], m_norm[ok], cd[ok], cm[ok], scene_scale / k, config.ransac, rng
    )
    centre = o + k * sol.centre_3
    inl = int(min(sol.centre_inliers_N.sum(), sol.rotation_inliers_N.sum()))
    need = max(config.min_inliers, math.ceil(config.min_inlier_share * ok.sum()))
    if inl < need:
        return Localization(
            uv,
            d,
            m,
            cd,
            cm,
            None,
            None,
            inl,
            time.time() - t0,
            f"only {inl} of {ok.sum()} rays are RANSAC inliers (< {need})",
        )
    return Localization(uv, d, m, cd, cm, sol.R_world_from_cam_33, centre, inl, time.time() - t0)
