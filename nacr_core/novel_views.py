"""Novel views for augmentation: perturbed mapping poses and appearance; BRISQUE and hole tests.

The paper's rule: Delta_t and Delta_r are the largest translation and rotation variations over
the mapping poses; a novel pose is a random mapping pose perturbed by delta_t in (0, Delta_t)
and delta_r in (0, Delta_r). Here both are magnitudes: Delta_t = translation_scale x the largest
per-axis extent of the mapping centres, Delta_r = rotation_scale x the largest angle of a mapping
rotation from their mean; delta_t is a random direction with length U(0, Delta_t), delta_r a
random axis with angle U(0, Delta_r), applied in the camera frame. `placement` `between` (the
`cpu` preset's) puts each view between neighbouring mapping poses instead (`sample_between`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import NamedTuple

import cv2
import numpy as np
import torch

from . import geometry as geo
from .quality import QualityConfig

log = logging.getLogger("nacr")


@dataclass(frozen=True)
class NovelViewConfig:
    synthetic_proportion: float = 0.5
    """Number of novel views as a fraction of the mapping frames (paper sweeps 0-1)."""
    translation_scale: float = 0.1
    """Delta_t as a fraction of the largest per-axis extent of the mapping centres."""
    rotation_scale: float = 0.25
    """Delta_r as a fraction of the largest rotation of a mapping view from the mean."""
    appearance_range: tuple[float, float] = (-0.5, 1.5)
    """lambda range for codes e_i + lambda (e_j - e_i): interpolation and extrapolation."""
    placement: str = "perturbed"
    """`perturbed`: the paper's rule (a mapping pose moved and turned within the bounds above).
    `between`: a random point between a mapping pose and one of its `neighbours` nearest
    (centre along the segment, rotation along the geodesic), then moved by up to
    `between_translation` of the extent and turned by up to `between_rotation_deg`: views
    where queries near the capture are, not turned away from it (docs/EXPERIMENTS.md: Scene
    coordinates, seed ensembles and views between mapping poses)."""
    neighbours: int = 4
    """`between`: the partner is one of this many mapping poses nearest (centre distance over
    the scene scale plus the angle / 45 deg)."""
    between_translation: float = 0.03
    """`between`: largest extra move, as a fraction of the largest extent of the centres."""
    between_rotation_deg: float = 3.0
    """`between`: largest extra turn, degrees."""


@dataclass(frozen=True)
class PerturbationBounds:
    delta_t: float
    """Largest centre displacement, scene units."""
    delta_r_deg: float
    """Largest rotation, degrees."""


def bounds(
    R_N33: np.ndarray, centres_N3: np.ndarray, config: NovelViewConfig
) -> PerturbationBounds:
    extent = (centres_N3.max(0) - centres_N3.min(0)).max()
    mean_R = geo.nearest_rotation(R_N33.sum(0))
    angles = [geo.rotation_error_deg(R, mean_R) for R in R_N33]
    return PerturbationBounds(
        float(config.translation_scale * extent), float(config.rotation_scale * max(angles))
    )


def sample_pose(rng: np.random.Generator, R_N33, centres_N3, b: PerturbationBounds):
    """(source index, R_world_from_cam, centre) of one perturbed mapping pose."""
    i = int(rng.integers(len(R_N33)))
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    ang = np.deg2rad(rng.uniform(0, b.delta_r_deg))
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    R = R_N33[i] @ geo.rotation_from_axis_angle(axis * ang)
    c = centres_N3[i] + direction * rng.uniform(0, b.delta_t)
    return i, R, c


def sample_between(
    rng: np.random.Generator, R_N33, centres_N3, config: NovelViewConfig, neighbours=None
):
    """(source index, R_world_from_cam, centre) of one pose between neighbouring mapping
    poses (NovelViewConfig.placement `between`); `neighbours`: their PoseNeighbours, built
    here where not given."""
    if neighbours is None:
        neighbours = geo.PoseNeighbours(R_N33, centres_N3)
    i = int(rng.integers(len(R_N33)))
    k = max(1, min(config.neighbours, len(R_N33) - 1))
    near = neighbours.nearest(R_N33[i], centres_N3[i], k + 1)
    j = int(rng.choice(near[near != i][:k]))
    t = rng.uniform(0, 1)
    R = R_N33[i] @ geo.rotation_from_axis_angle(
        geo.axis_angle_from_rotation(R_N33[i].T @ R_N33[j]) * t
    )
    c = (1 - t) * centres_N3[i] + t * centres_N3[j]
    extent = (centres_N3.max(0) - centres_N3.min(0)).max()
    turn = PerturbationBounds(config.between_translation * extent, config.between_rotation_deg)
    _, R, c = sample_pose(rng, R[None], c[None], turn)
    return i, R, c


def sample_appearance(
    rng: np.random.Generator, embeddings_NA: np.ndarray, config: NovelViewConfig
) -> np.ndarray:
    i, j = rng.integers(len(embeddings_NA), size=2)
    lam = rng.uniform(*config.appearance_range)
    return embeddings_NA[i] + lam * (embeddings_NA[j] - embeddings_NA[i])


class View(NamedTuple):
    """A rendered novel view: the mapping frame it comes from (`source`), its intrinsics,
    pose (world from camera, centre), appearance code, image (RGB uint8) and, where rendered
    with it, its `surface_depth`."""

    source: int
    K: np.ndarray
    R: np.ndarray
    centre: np.ndarray
    code: np.ndarray
    rgb: np.ndarray
    depth: np.ndarray | None = None


def render_candidates(
    model,
    K_N33,
    R_N33,
    centres_N3,
    sizes_N2,
    count: int,
    config: NovelViewConfig,
    rng: np.random.Generator,
):
    """Yield a `View` for each of `count` new views."""
    if config.placement not in ("perturbed", "between"):
        raise ValueError(
            f"novel view placement {config.placement!r}: expected 'perturbed' or 'between'"
        )
    b = bounds(R_N33, centres_N3, config)
    emb = model.appearance.weight.detach().cpu().numpy()
    near = geo.PoseNeighbours(R_N33, centres_N3)
    for _ in range(count):
        if config.placement == "between" and len(R_N33) > 1:
            i, R, c = sample_between(rng, R_N33, centres_N3, config, near)
        else:
            i, R, c = sample_pose(rng, R_N33, centres_N3, b)
        code = sample_appearance(rng, emb, config)
        w, h = (int(x) for x in sizes_N2[i])
        yield View(i, K_N33[i], R, c, code, *render_view(model, K_N33[i], R, c, w, h, code))


def render_view(model, K_33, R_33, centre_3, width: int, height: int, code):
    """The NeRF's image at a pose with an appearance code, RGB uint8 (H, W, 3), and its
    `surface_depth` (H, W)."""
    code = None if code is None else torch.as_tensor(code, dtype=torch.float32)
    with torch.no_grad():
        rgb, depth, acc = model.render_image(K_33, R_33, centre_3, width, height, code)
    rgb = (np.clip(rgb, 0, 1) * 255).round().astype(np.uint8)
    return rgb, np.where(acc > 0.5, depth, np.inf).astype(np.float32)


def effective_threshold(config: QualityConfig, real_scores: list[float]) -> float:
    """The paper's threshold, raised to the real images' own 90th percentile when
    `adapt_to_real` (a scene whose real photos score above 50 would otherwise keep nothing)."""
    if config.adapt_to_real and real_scores:
        return float(max(config.threshold, np.quantile(real_scores, 0.9)))
    return config.threshold


def surface_depth(model, K_33, R_33, centre_3, width: int, height: int) -> np.ndarray:
    """The NeRF's depth along each pixel's unit ray (H, W), inf where the ray's opacity is at
    most one half (it shows the background). Depth does not depend on the appearance code."""
    return render_view(model, K_33, R_33, centre_3, width, height, None)[1]


def see_through(
    depth_HW,
    K_33,
    R_33,
    centre_3,
    source_depth_HW,
    Ks_33,
    Rs_33,
    source_centre_3,
    tolerance: float = 0.1,
    margin: int = 2,
) -> float:
    """Share of a source view's surface points that a view sees through: of the source's
    opaque pixels at least `margin` px inside its silhouette (edge pixels move across it by
    rounding), lifted by `source_depth_HW` and projected into the view, those whose pixel
    there has no surface within `tolerance` of their distance or nearer. A point hidden
    behind a nearer surface is not seen through; one in front of the view's own surface (or
    with none) is: the view shows a hole where the source shows a surface. 0 where no such
    point lands in the view. Depths as `surface_depth` gives them."""
    hs, ws = source_depth_HW.shape
    inner = np.isfinite(source_depth_HW).astype(np.uint8)
    if margin:
        inner = cv2.erode(inner, np.ones((2 * margin + 1,) * 2, np.uint8))
    o, d = geo.pixel_rays(Ks_33, Rs_33, source_centre_3, ws, hs)
    keep = inner.ravel() > 0
    X = o[keep] + d[keep] * source_depth_HW.ravel()[keep, None]
    P = geo.projection_matrix(K_33, R_33, centre_3)
    x = X @ P[:, :3].T + P[:, 3]
    h, w = depth_HW.shape
    front = x[:, 2] > 1e-9
    uv = x[front, :2] / x[front, 2:]
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    if not inside.any():
        return 0.0
    u, v = uv[inside].astype(int).T
    dist = np.linalg.norm(X[front][inside] - np.asarray(centre_3), axis=1)
    return float(np.mean(depth_HW[v, u] > dist * (1 + tolerance)))


class HoleTest:
    """`see_through` of novel views against the mapping view nearest each (by
    `geometry.PoseNeighbours`), whose depth is rendered once."""

    def __init__(self, model, K_N33, R_N33, centres_N3, sizes_N2):
        self.model, self.K, self.R, self.centres = model, K_N33, R_N33, centres_N3
        self.sizes = sizes_N2
        self.near = geo.PoseNeighbours(R_N33, centres_N3)
        self.sources: dict[int, np.ndarray] = {}

    def __call__(self, view: View) -> float:
        h, w = view.rgb.shape[:2]
        depth = view.depth
        if depth is None:
            depth = surface_depth(self.model, view.K, view.R, view.centre, w, h)
        j = int(self.near.nearest(view.R, view.centre, 1)[0])
        pose = self.K[j], self.R[j], self.centres[j]
        if j not in self.sources:
            ws, hs = (int(x) for x in self.sizes[j])
            self.sources[j] = surface_depth(self.model, *pose, ws, hs)
        return see_through(depth, view.K, view.R, view.centre, self.sources[j], *pose)
