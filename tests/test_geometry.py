import dataclasses

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from nacr_core import geometry as geo


def random_pose(rng):
    q = rng.normal(size=4)
    return geo.rotation_from_quat(q), rng.uniform(-3, 3, size=3)


def test_quaternion_round_trip_and_known_value():
    rng = np.random.default_rng(0)
    for _ in range(50):
        R, _ = random_pose(rng)
        assert np.allclose(geo.rotation_from_quat(geo.quat_from_rotation(R)), R, atol=1e-12)
    # 90 degrees about z: q = (cos 45, 0, 0, sin 45)
    Rz = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]])
    assert np.allclose(geo.quat_from_rotation(Rz), [np.sqrt(0.5), 0, 0, np.sqrt(0.5)])


def test_plucker_rays_pass_through_pixels():
    rng = np.random.default_rng(1)
    R, c = random_pose(rng)
    K = geo.intrinsics_matrix(100, 110, 32, 24)
    uv = geo.patch_centres(64, 48, 8)
    d, m = geo.plucker_rays(uv, K, R, c)
    assert np.allclose(np.linalg.norm(d, axis=1), 1)
    # a point along each ray projects back to its pixel
    X = c + 3.0 * d
    Xc = (X - c) @ R  # cam_from_world
    proj = Xc @ K.T
    assert np.allclose(proj[:, :2] / proj[:, 2:], uv)
    assert np.allclose(m, np.cross(c, d))


@settings(max_examples=50, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_pose_from_noiseless_rays(seed):
    rng = np.random.default_rng(seed)
    R, c = random_pose(rng)
    K = geo.intrinsics_matrix(150, 150, 48, 36)
    uv = geo.patch_centres(96, 72, 8)
    d, m = geo.plucker_rays(uv, K, R, c)
    cam = geo.cam_directions(uv, K)
    w = np.ones(len(d))
    sol = geo.solve_pose(
        cam, d, m, w, w, scene_scale=1.0, config=geo.RansacConfig(), rng=np.random.default_rng(0)
    )
    assert np.abs(sol.R_world_from_cam_33 - R).max() < 1e-6
    assert np.abs(sol.centre_3 - c).max() < 1e-6


def test_ransac_with_forty_percent_outliers():
    rng = np.random.default_rng(7)
    R, c = random_pose(rng)
    K = geo.intrinsics_matrix(300, 300, 252, 189)
    uv = geo.patch_centres(504, 378, 14)  # 36 x 27 = 972 rays
    assert len(uv) == 972
    d, m = geo.plucker_rays(uv, K, R, c)
    cam = geo.cam_directions(uv, K)
    scale = 2.0
    # small noise on all rays: ~0.2 deg on directions, 0.2% of scale on the centre
    d_noisy = d + rng.normal(scale=0.003, size=d.shape)
    d_noisy /= np.linalg.norm(d_noisy, axis=1, keepdims=True)
    c_noisy = c + rng.normal(scale=0.004 * scale, size=(len(d), 3))
    m_noisy = np.cross(c_noisy, d_noisy)
    bad = rng.random(len(d)) < 0.4
    d_rand = rng.normal(size=(bad.sum(), 3))
    d_rand /= np.linalg.norm(d_rand, axis=1, keepdims=True)
    d_noisy[bad] = d_rand
    m_noisy[bad] = np.cross(rng.uniform(-5, 5, size=(bad.sum(), 3)), d_rand)
    conf = np.ones(len(d))
    sol = geo.solve_pose(
        cam, d_noisy, m_noisy, conf, conf, scale, geo.RansacConfig(), np.random.default_rng(0)
    )
    assert geo.rotation_error_deg(sol.R_world_from_cam_33, R) < 0.1
    assert geo.translation_error(sol.centre_3, c) < 0.01 * scale
    # outliers are (mostly) rejected
    assert sol.centre_inliers_N[bad].mean() < 0.1


def test_confidence_weighting_picks_the_confident_rays():
    # Two consistent camera hypotheses; the confident half must win even as the minority.
    rng = np.random.default_rng(3)
    K = geo.intrinsics_matrix(100, 100, 32, 24)
    uv = geo.patch_centres(64, 48, 4)
    cam = geo.cam_directions(uv, K)
    R1, c1 = random_pose(rng)
    R2, c2 = random_pose(rng)
    d1, m1 = geo.plucker_rays(uv, K, R1, c1)
    d2, m2 = geo.plucker_rays(uv, K, R2, c2)
    first = np.arange(len(uv)) < len(uv) * 0.4
    d = np.where(first[:, None], d1, d2)
    m = np.where(first[:, None], m1, m2)
    conf = np.where(first, 10.0, 0.1)
    sol = geo.solve_pose(cam, d, m, conf, conf, 1.0, geo.RansacConfig(), rng)
    assert geo.rotation_error_deg(sol.R_world_from_cam_33, R1) < 1e-4
    assert geo.translation_error(sol.centre_3, c1) < 1e-6


def test_joint_refinement_reaches_the_pose_from_a_perturbed_start():
    rng = np.random.default_rng(2)
    R, c = random_pose(rng)
    K = geo.intrinsics_matrix(150, 150, 48, 36)
    uv = geo.patch_centres(96, 72, 8)
    d, m = geo.plucker_rays(uv, K, R, c)
    w = rng.uniform(0.5, 2, len(d))
    R0 = geo.rotation_from_axis_angle([0.03, -0.02, 0.01]) @ R  # 2.1 deg off
    c0 = c + np.array([0.1, -0.05, 0.08])
    Rr, cr = geo.refine_pose_on_rays(R0, c0, geo.cam_directions(uv, K), d, m, w, w, 10)
    assert np.abs(Rr - R).max() < 1e-9
    assert np.abs(cr - c).max() < 1e-9


def test_joint_refinement_places_a_narrow_view_closer_along_its_axis():
    """An 18 deg field of view whose regressed directions are noisier than its moments (each
    noise independent, the confidences its inverse variances): the two RANSACs intersect the
    regressed lines, whose direction noise a narrow view turns into centre error along its
    axis; the joint refinement puts the centre on the pose's own bundle of directions."""
    rng = np.random.default_rng(0)
    f = 64 / np.tan(np.deg2rad(9))
    K = geo.intrinsics_matrix(f, f, 64, 48)
    uv = geo.patch_centres(128, 96, 8)
    cam = geo.cam_directions(uv, K)
    sd, sm = 0.01, 0.002
    wd, wm = np.full(len(uv), sd**-2), np.full(len(uv), sm**-2)
    config = geo.RansacConfig(centre_threshold=0.1, angle_threshold_deg=5)
    errors = {0: [], 10: []}
    for t in range(20):
        R, c = geo.rotation_from_quat(rng.normal(size=4)), rng.normal(size=3)
        c /= np.linalg.norm(c)  # a unit from the origin, as in a normalised ring of cameras
        d, m = geo.plucker_rays(uv, K, R, c)
        d = d + rng.normal(scale=sd, size=d.shape)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        m = m + rng.normal(scale=sm, size=m.shape)
        for n, e in errors.items():
            cfg = dataclasses.replace(config, joint_iterations=n)
            sol = geo.solve_pose(cam, d, m, wd, wm, 1.0, cfg, np.random.default_rng(t))
            e.append(
                (
                    geo.rotation_error_deg(sol.R_world_from_cam_33, R),
                    geo.translation_error(sol.centre_3, c),
                )
            )
    ransac, joint = np.median(errors[0], axis=0), np.median(errors[10], axis=0)
    assert joint[1] < ransac[1] / 3, (ransac, joint)
    assert joint[0] < ransac[0], (ransac, joint)


def test_errors_closed_form():
    R = geo.rotation_from_axis_angle([0, 0, np.deg2rad(3.0)])
    assert np.isclose(geo.rotation_error_deg(R, np.eye(3)), 3.0)
    assert np.isclose(geo.translation_error([1, 2, 2], [0, 0, 0]), 3.0)
    pts = np.array([[1, 0, 0], [-1, 0, 0], [0, 2, 0], [0, -2, 0]], float)
    assert np.isclose(geo.scene_scale(pts), 1.5)


def test_pose_neighbours_equal_the_nearest_poses_rule():
    """The k-d tree search returns exactly the brute-force rule's indices, in its order, on
    poses spread over a room and on poses that share one centre (only the angle decides)."""
    rng = np.random.default_rng(3)
    n = 400
    R = np.array([geo.rotation_from_axis_angle(v) for v in rng.normal(size=(n, 3))])
    for c in (rng.uniform(-2, 2, size=(n, 3)), np.zeros((n, 3))):
        scale = geo.scene_scale(c) or 1.0
        index = geo.PoseNeighbours(R, c, scale)
        for _ in range(40):
            Rq = geo.rotation_from_axis_angle(rng.normal(size=3))
            cq = rng.uniform(-2, 2, size=3)
            for k in (1, 5, 30, n + 5):
                want = geo.nearest_poses(Rq, cq, R, c, scale, k)
                np.testing.assert_array_equal(index.nearest(Rq, cq, k), want)
        np.testing.assert_array_equal(index.nearest(R[7], c[7], 3)[:1], [7])


def test_pose_neighbours_beyond_a_distance_equal_the_rule_on_the_far_poses():
    """With min_distance: the brute-force rule over the poses at least that far, in its
    order; with fewer than k that far, the k nearest of all."""
    rng = np.random.default_rng(4)
    n = 400
    R = np.array([geo.rotation_from_axis_angle(v) for v in rng.normal(size=(n, 3))])
    c = rng.uniform(-2, 2, size=(n, 3))
    scale = geo.scene_scale(c)
    index = geo.PoseNeighbours(R, c, scale)
    for _ in range(40):
        Rq, cq = geo.rotation_from_axis_angle(rng.normal(size=3)), rng.uniform(-2, 2, size=3)
        for d, k in ((0.5, 1), (1.0, 5), (2.0, 30)):
            far = np.flatnonzero(np.linalg.norm(c - cq, axis=1) >= d)
            want = far[geo.nearest_poses(Rq, cq, R[far], c[far], scale, k)]
            got = index.nearest(Rq, cq, k, min_distance=d)
            np.testing.assert_array_equal(got, want)
            assert (np.linalg.norm(c[got] - cq, axis=1) >= d).all()
    everything = index.nearest(R[0], c[0], 5, min_distance=100.0)
    np.testing.assert_array_equal(everything, index.nearest(R[0], c[0], 5))


class _RaysModel:
    """A stand-in regressor that predicts the given rays for every image."""

    centre, scale = torch.zeros(3), torch.tensor(1.0)  # its normalised frame: the world's

    def __init__(self, d, m, uv):
        self.out = [torch.as_tensor(a, dtype=torch.float32) for a in (d, m)]
        self.uv = torch.as_tensor(uv, dtype=torch.float32)

    def predict(self, img):
        d, m = (a[None] for a in self.out)
        ones = torch.ones(1, len(self.uv))
        return d, m, ones, ones, self.uv


@pytest.mark.parametrize("agreeing,localized", [(144, True), (30, True), (16, False)])
def test_crr_fails_a_pose_that_too_few_of_the_rays_support(agreeing, localized):
    """Of a 128 x 72 image's 144 patch rays, `agreeing` come from the true pose and the rest
    point anywhere: a pose is reported only from 15% of the rays (and 6) on."""
    from nacr_core import localize

    rng = np.random.default_rng(5)
    R, c = random_pose(rng)
    K = geo.intrinsics_matrix(110, 110, 64, 36)
    uv = geo.patch_centres(128, 72, 8)
    d, m = geo.plucker_rays(uv, K, R, c)
    bad = np.arange(len(uv)) >= agreeing
    d[bad] = rng.normal(size=(bad.sum(), 3))
    d[bad] /= np.linalg.norm(d[bad], axis=1, keepdims=True)
    m[bad] = np.cross(rng.uniform(-3, 3, (bad.sum(), 3)), d[bad])
    img = np.zeros((72, 128, 3), np.uint8)
    cfg = localize.LocalizeConfig()
    loc = localize.localize(_RaysModel(d, m, uv), img, K, 1.0, cfg, np.random.default_rng(0))
    if localized:
        assert loc.note is None and loc.inliers >= agreeing - 1
        assert geo.rotation_error_deg(loc.R_world_from_cam_33, R) < 0.01
        assert geo.translation_error(loc.centre_3, c) < 1e-3
    else:
        assert loc.R_world_from_cam_33 is None and loc.centre_3 is None
        assert loc.note == f"only {loc.inliers} of 144 rays are RANSAC inliers (< 22)"
