"""A classical peer for the benchmarks: SIFT + a map triangulated from the known mapping poses +
PnP (pycolmap LO-RANSAC with refinement) per query. FitNerf uses the triangulated points to
find where the scene's content is (its normalisation)."""

from __future__ import annotations

import time
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial import cKDTree

from . import geometry as geo
from .matching import features, pnp, ratio_pairs


@dataclass(frozen=True)
class ClassicalConfig:
    neighbours: int = 4
    """Mapping neighbours (by camera distance) each mapping image is matched with."""
    min_baseline: float = 0.05
    """Neighbours nearer than this fraction of the scene scale are passed over for the nearest
    beyond it: their rays meet at too small an angle to triangulate, and as a capture gets
    denser its nearest neighbours would all be such (a demo of 16 times the frames kept a
    sixth of the points, docs/EXPERIMENTS.md: Scaling)."""
    ratio: float = 0.8
    """Lowe ratio test."""
    max_reproj_px: float = 2.0
    """Triangulated points reprojecting worse than this in either view are dropped."""
    retrieval: int = 4
    """Mapping images (most matches) whose points a query is matched against."""
    max_error_px: float = 4.0
    """PnP RANSAC threshold."""


@dataclass
class ImageFeatures:
    uv_N2: np.ndarray
    desc_ND: np.ndarray


def sift(rgb: np.ndarray) -> ImageFeatures:
    return ImageFeatures(*features(rgb))


@dataclass
class ClassicalMap:
    points_N3: np.ndarray
    desc_ND: np.ndarray
    image_of_point_N: np.ndarray
    """The first of the two mapping images a point was triangulated from."""
    other_image_N: np.ndarray
    """The second one."""
    uv_N22: np.ndarray
    """The point's keypoint in each of its two images."""
    angle_deg_N: np.ndarray
    """Triangulation angle between the two viewing rays."""

    def depth_observations(self, centres_N3: np.ndarray, min_angle_deg: float):
        """(image index (M,), keypoint uv (M, 2), distance along the unit ray (M,)) of every
        point seen from at least `min_angle_deg` of baseline, once from each of its images:
        the sparse depth that supervises the NeRF's geometry."""
        ok = self.angle_deg_N >= min_angle_deg
        img = np.concatenate([self.image_of_point_N[ok], self.other_image_N[ok]])
        uv = np.concatenate([self.uv_N22[ok, 0], self.uv_N22[ok, 1]])
        X = np.concatenate([self.points_N3[ok]] * 2)
        return img, uv, np.linalg.norm(X - centres_N3[img], axis=1)


def _neighbours(tree, centre_3, k: int, r_min: float) -> np.ndarray:
    """The k centres of `tree` nearest `centre_3` at a distance of at least r_min (and
    above 0: never the frame itself), nearest first."""
    close = len(tree.query_ball_point(centre_3, r_min)) if r_min > 0 else 1
    m = min(close + k, tree.n)
    dist, idx = (np.atleast_1d(a) for a in tree.query(centre_3, m))
    keep = (dist >= r_min) & (dist > 0)
    return idx[keep][:k]


def build_map(images, K_N33, R_N33, centres_N3, config: ClassicalConfig) -> ClassicalMap:
    feats = [sift(im) for im in images]
    pts, descs, owners, others, uvs, angles = [], [], [], [], [], []
    tree = cKDTree(centres_N3)
    r_min = config.min_baseline * geo.scene_scale(centres_N3)
    for i in range(len(images)):
        for j in _neighbours(tree, centres_N3[i], config.neighbours, r_min):
            if j < i:
                continue  # each pair once
            mt = ratio_pairs(feats[i].desc_ND, feats[j].desc_ND, config.ratio)
            if len(mt) < 8:
                continue
            Pi = geo.projection_matrix(K_N33[i], R_N33[i], centres_N3[i])
            Pj = geo.projection_matrix(K_N33[j], R_N33[j], centres_N3[j])
            ui, uj = feats[i].uv_N2[mt[:, 0]], feats[j].uv_N2[mt[:, 1]]
            Xh = cv2.triangulatePoints(Pi, Pj, ui.T, uj.T).T
            X = Xh[:, :3] / Xh[:, 3:]
            ei, zi = geo.reprojection_errors(Pi, X, ui)
            ej, zj = geo.reprojection_errors(Pj, X, uj)
            ok = (ei < config.max_reproj_px) & (ej < config.max_reproj_px) & (zi > 0) & (zj > 0)
            ri, rj = X[ok] - centres_N3[i], X[ok] - centres_N3[j]
            cos = (ri * rj).sum(1) / (np.linalg.norm(ri, axis=1) * np.linalg.norm(rj, axis=1))
            pts.append(X[ok])
            descs.append(feats[i].desc_ND[mt[ok, 0]])
            owners.append(np.full(ok.sum(), i))
            others.append(np.full(ok.sum(), j))
            uvs.append(np.stack([ui[ok], uj[ok]], 1))
            angles.append(np.degrees(np.arccos(np.clip(cos, -1, 1))))
    if not pts:
        none = np.zeros(0, int)
        return ClassicalMap(
            np.zeros((0, 3)),
            np.zeros((0, 128), np.float32),
            none,
            none,
            np.zeros((0, 2, 2)),
            np.zeros(0),
        )
    return ClassicalMap(*(np.concatenate(a) for a in (pts, descs, owners, others, uvs, angles)))


def localize(cmap: ClassicalMap, rgb: np.ndarray, K_33: np.ndarray, config: ClassicalConfig):
    """(R_world_from_cam, centre, inliers, seconds); R and centre are None on failure."""
    t0 = time.time()
    f = sift(rgb)
    mt = ratio_pairs(f.desc_ND, cmap.desc_ND, config.ratio)
    if len(mt) < 6:
        return None, None, 0, time.time() - t0
    votes = np.bincount(cmap.image_of_point_N[mt[:, 1]])
    best = np.argsort(votes)[::-1][: config.retrieval]
    mt = mt[np.isin(cmap.image_of_point_N[mt[:, 1]], best)]
    h, w = rgb.shape[:2]
    res = pnp(f.uv_N2[mt[:, 0]], cmap.points_N3[mt[:, 1]], K_33, w, h, config.max_error_px)
    if res is None:
        return None, None, 0, time.time() - t0
    return res[0], res[1], res[2], time.time() - t0
