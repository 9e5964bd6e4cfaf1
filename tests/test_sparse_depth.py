"""Sparse depth: keypoints triangulated from the known mapping poses supervise the NeRF."""

import dataclasses

import cv2
import numpy as np
import pytest
import torch
from spheres import SPHERE_NERF, ring_views, sphere_depth

from nacr_core import classical, nerf
from nacr_core import geometry as geo
from nacr_core.demo import look_at


def test_depth_loss_closed_form():
    t = torch.tensor([[1.0, 2.0, 3.0, 200.0]])
    z = torch.tensor([2.5])
    loss = lambda w: float(nerf.depth_loss(t, torch.tensor([w]), z))  # noqa: E731
    assert loss([0.0, 1.0, 0.0]) == pytest.approx(0.0)  # all weight in the bin at z
    assert loss([1.0, 0.0, 0.0]) == pytest.approx(1.0 / 2.5)  # |1.5 - 2.5| / 2.5
    assert loss([0.0, 0.0, 1.0]) == pytest.approx(1.0)  # the far bin: capped
    assert loss([0.0, 0.5, 0.0]) == pytest.approx(0.5)  # half the ray stops nowhere
    assert loss([0.0, 0.0, 0.0]) == pytest.approx(1.0)
    # a tolerance of 0.1 of z costs nothing within 0.25 of it and takes 0.1 off each bin's
    # error beyond, the cap kept
    tol = lambda w, z=z: float(nerf.depth_loss(t, torch.tensor([w]), z, 0.1))  # noqa: E731
    assert tol([1.0, 0.0, 0.0]) == pytest.approx(0.4 - 0.1)
    assert tol([0.0, 0.0, 1.0]) == pytest.approx(1.0)
    assert tol([0.0, 1.0, 0.0], torch.tensor([2.3])) == pytest.approx(0.0)  # 0.2 / 2.3 < 0.1
    assert tol([0.0, 0.5, 0.0]) == pytest.approx(0.5)


def test_depth_loss_moves_the_termination_to_the_known_depth():
    """Gradient descent on a free density profile puts the ray's median depth at z."""
    t = torch.linspace(0.5, 4.5, 41)[None]
    log_density = torch.full((1, 40), -2.0, requires_grad=True)
    z = torch.tensor([3.03])
    opt = torch.optim.Adam([log_density], lr=0.1)
    for _ in range(300):
        w = nerf.volume_weights(log_density.exp(), t)
        loss = nerf.depth_loss(t, w, z)
        opt.zero_grad()
        loss.backward()
        opt.step()
    w = nerf.volume_weights(log_density.exp(), t).detach()
    assert float(nerf.median_depth(t, w)) == pytest.approx(3.03, abs=0.1)  # one bin
    assert float(w.sum()) > 0.95


def _plane_image(K, R, c, w, h, texture):
    """A camera's view of the textured plane z = 0, texture pixel = 100 * (x, y) + 200."""
    o, d = geo.pixel_rays(K, R, c, w, h)
    s = -o[:, 2] / d[:, 2]
    X = o + s[:, None] * d
    mx = (100 * X[:, 0] + 200).reshape(h, w).astype(np.float32)
    my = (100 * X[:, 1] + 200).reshape(h, w).astype(np.float32)
    return cv2.remap(texture, mx, my, cv2.INTER_LINEAR)


def test_triangulated_depth_observations_lie_on_the_plane():
    rng = np.random.default_rng(0)
    texture = cv2.resize(rng.integers(0, 256, (50, 50, 3), dtype=np.uint8), (400, 400))
    texture = cv2.GaussianBlur(texture, (5, 5), 1.0)
    K = geo.intrinsics_matrix(200, 200, 80, 60)
    centres = np.array([[x, 0.1 * x, -2.0] for x in (-0.3, -0.1, 0.1, 0.3)])
    Rs = np.array([look_at(c, np.zeros(3), up_3=(0, -1, 0)) for c in centres])
    renders = [_plane_image(K, R, c, 160, 120, texture) for R, c in zip(Rs, centres)]
    cmap = classical.build_map(renders, np.array([K] * 4), Rs, centres, classical.ClassicalConfig())
    assert len(cmap.points_N3) > 100
    np.testing.assert_allclose(np.median(np.abs(cmap.points_N3[:, 2])), 0, atol=0.01)
    # triangulation angles by the law of cosines in the triangle point, camera i, camera j
    ci, cj = centres[cmap.image_of_point_N], centres[cmap.other_image_N]
    a = np.linalg.norm(cmap.points_N3 - ci, axis=1)
    b = np.linalg.norm(cmap.points_N3 - cj, axis=1)
    cos = (a**2 + b**2 - np.linalg.norm(ci - cj, axis=1) ** 2) / (2 * a * b)
    np.testing.assert_allclose(cmap.angle_deg_N, np.degrees(np.arccos(cos)), atol=1e-4)
    img, uv, dist = cmap.depth_observations(centres, min_angle_deg=0.0)
    assert len(img) == 2 * len(cmap.points_N3)
    # each observation's distance is the plane's depth along that keypoint's ray
    rays = np.einsum("nij,nj->ni", Rs[img], geo.cam_directions(uv, K))
    true = -centres[img, 2] / rays[:, 2]
    assert np.median(np.abs(dist - true) / true) < 0.01
    # pairs closer than 6 deg of baseline (neighbours here are ~5.8 deg apart) are dropped
    kept = cmap.depth_observations(centres, min_angle_deg=6.0)[0]
    assert 0 < len(kept) < len(img)
    assert len(kept) == 2 * (cmap.angle_deg_N >= 6.0).sum()


def test_sparse_depth_improves_the_spheres_geometry(sphere_nerf):
    """A few views leave the geometry ambiguous; true depth at 40 pixels a view fixes it."""
    _, _, _, test = sphere_nerf
    cfg = dataclasses.replace(SPHERE_NERF, steps=300)
    train = ring_views(6)
    rng = np.random.default_rng(0)
    img, uv, z = [], [], []
    for k, (K, R, c) in enumerate(zip(train.K, train.R_world_from_cam, train.centres)):
        depth = sphere_depth(K, R, c, 32, 24)
        ys, xs = np.nonzero(np.isfinite(depth))
        pick = rng.choice(len(xs), 40, replace=False)
        img += [k] * 40
        uv.append(np.stack([xs[pick] + 0.5, ys[pick] + 0.5], 1))
        z.append(depth[ys[pick], xs[pick]])
    sparse = np.array(img), np.concatenate(uv), np.concatenate(z)

    def depth_error(model):
        errs = []
        for K, R, c in zip(test.K, test.R_world_from_cam, test.centres):
            _, depth, acc = model.render_image(K, R, c, 32, 24)
            true = sphere_depth(K, R, c, 32, 24)
            on = np.isfinite(true)
            errs.append(np.abs(depth[on] - true[on]) / true[on])
        return float(np.median(np.concatenate(errs)))

    without = depth_error(nerf.fit(train, cfg, seed=0)[0])
    with_depth = depth_error(nerf.fit(train, cfg, seed=0, sparse_depth=sparse)[0])
    assert with_depth < 0.6 * without, (with_depth, without)


def test_triangulation_pairs_skip_neighbours_nearer_than_the_minimum_baseline():
    """Cameras 0.01 apart on a line: each is paired with the nearest ones at least r_min
    away on either side (none nearer, never itself), and with its plain nearest at r_min 0."""
    from scipy.spatial import cKDTree

    centres = np.stack([np.arange(100) * 0.01, np.zeros(100), np.zeros(100)], 1)
    tree = cKDTree(centres)
    got = classical._neighbours(tree, centres[50], 4, 0.045)
    assert sorted(got.tolist()) == [44, 45, 55, 56]
    np.testing.assert_allclose(np.abs(got - 50)[:2], 5)  # nearest first
    assert sorted(classical._neighbours(tree, centres[50], 2, 0.0).tolist()) == [49, 51]
    assert sorted(classical._neighbours(tree, centres[0], 3, 0.045).tolist()) == [5, 6, 7]
