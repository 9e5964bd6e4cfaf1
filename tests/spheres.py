"""A tiny analytic scene (coloured spheres), rendered exactly, and a NeRF fitted to it."""

import numpy as np

from nacr_core import geometry as geo
from nacr_core import nerf
from nacr_core.demo import look_at

SPHERES = [
    ((0.0, 0.0, 0.0), 0.5, (0.9, 0.2, 0.1)),
    ((0.6, 0.3, 0.2), 0.3, (0.1, 0.8, 0.3)),
    ((-0.5, -0.4, 0.3), 0.25, (0.2, 0.3, 0.9)),
]
BACKGROUND = np.array([0.15, 0.15, 0.15])

SPHERE_NERF = nerf.NerfConfig(
    levels=6,
    log2_table_size=12,
    max_resolution=128,
    hidden=32,
    proposal_levels=3,
    proposal_log2_table_size=10,
    proposal_max_resolution=(64, 128),
    proposal_samples=(24, 12),
    nerf_samples=12,
    steps=400,
    rays_per_batch=512,
    log_every=100,
    eval_rays=512,
)


def _cast(K, R, c, w, h, background=BACKGROUND):
    """Nearest sphere hit per pixel: depth along the unit ray (inf: background), colours."""
    o, d = geo.pixel_rays(K, R, c, w, h)
    best = np.full(len(d), np.inf)
    col = np.tile(background, (len(d), 1))
    for centre, r, colour in SPHERES:
        oc = o - centre
        b = (oc * d).sum(1)
        disc = b * b - (oc * oc).sum(1) + r * r
        t = -b - np.sqrt(np.maximum(disc, 0))
        hit = (disc > 0) & (t > 0) & (t < best)
        best[hit] = t[hit]
        col[hit] = colour
    return best.reshape(h, w), col.reshape(h, w, 3)


def sphere_image(K, R, c, w, h, background=BACKGROUND):
    return (_cast(K, R, c, w, h, background)[1] * 255).round().astype(np.uint8)


def sphere_depth(K, R, c, w, h):
    return _cast(K, R, c, w, h)[0]


def ring_views(n, phase=0.0, w=32, h=24, background=BACKGROUND):
    K = geo.intrinsics_matrix(30, 30, w / 2, h / 2)
    views = nerf.TrainingViews([], [], [], [], [])
    for i in range(n):
        a = 2 * np.pi * i / n + phase
        c = np.array([2.5 * np.cos(a), 2.5 * np.sin(a), 0.6 * np.sin(3 * a)])
        R = look_at(c, np.zeros(3))
        views.images.append(sphere_image(K, R, c, w, h, background))
        views.K.append(K)
        views.R_world_from_cam.append(R)
        views.centres.append(c)
        views.appearance_ids.append(i)
    return views


def fit_spheres():
    """(model, log rows, training views, held-out views) of a NeRF fitted to the spheres."""
    train, test = ring_views(16), ring_views(4, phase=0.3)
    model, rows = nerf.fit(train, SPHERE_NERF, seed=0)
    return model, rows, train, test
