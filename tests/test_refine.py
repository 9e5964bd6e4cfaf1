"""NPR refinement against exactly known geometry, and CRR localization on known rays."""

import numpy as np
import pytest
import torch
from room import AnalyticRenderer

from nacr_core import anchors, demo, localize, matching, refine
from nacr_core import geometry as geo


def test_npr_pulls_a_perturbed_pose_back():
    cfg = demo.DemoConfig(width=320, height=240)
    K = demo.intrinsics(cfg)
    rng = np.random.default_rng(0)
    traj = demo.trajectory(rng, 6, phase=0.2, radius=0.6, height=1.3)
    renderer = AnalyticRenderer(cfg.seed)
    scale = 1.0  # the demo cameras lie about 1 m from their centroid
    for R, c in traj[:3]:
        query, _, _ = renderer.render_image(K, R, c, cfg.width, cfg.height)
        query = (query * 255).round().astype(np.uint8)
        axis = rng.normal(size=3)
        R0 = R @ geo.rotation_from_axis_angle(axis / np.linalg.norm(axis) * np.deg2rad(3))
        step = rng.normal(size=3)
        c0 = c + step / np.linalg.norm(step) * 0.03 * scale
        out = refine.refine(renderer, query, K, R0, c0, refine.RefineConfig())
        assert out.refined, out.note
        assert geo.rotation_error_deg(out.R_world_from_cam_33, R) < 0.3
        assert geo.translation_error(out.centre_3, c) < 0.003 * scale


def test_npr_keeps_the_pose_when_nothing_matches():
    cfg = demo.DemoConfig(width=96, height=72)
    K = demo.intrinsics(cfg)
    flat = np.full((72, 96, 3), 128, np.uint8)  # a textureless query: no SIFT matches
    R, c = np.eye(3), np.array([0.0, 0.0, 1.2])
    out = refine.refine(AnalyticRenderer(), flat, K, R, c, refine.RefineConfig())
    assert not out.refined and "matches" in out.note
    assert np.array_equal(out.R_world_from_cam_33, R) and np.array_equal(out.centre_3, c)


class OracleRegressor:
    """Predicts the true rays of a known camera (plus a corrupted block of patches), so that
    localize() is checked on rays whose truth is known. Its normalised frame is not the
    world's, so the pose also comes back through localize()'s change of frame."""

    centre, scale = torch.tensor([0.3, -0.2, 1.0]), torch.tensor(0.7)

    def __init__(self, K, R, c, width, height, patch, rng):
        self.uv = geo.patch_centres(width, height, patch)
        d, m = geo.plucker_rays(self.uv, K, R, c)
        bad = rng.random(len(d)) < 0.3
        d[bad] = rng.normal(size=(bad.sum(), 3))
        d[bad] /= np.linalg.norm(d[bad], axis=1, keepdims=True)
        m[bad] = rng.normal(size=(bad.sum(), 3))
        conf = np.where(bad, 0.5, 2.0)
        self.out = [torch.as_tensor(x[None]) for x in (d, m, conf, conf)]

    def predict(self, _img):
        return (*self.out, torch.as_tensor(self.uv))


def test_localize_recovers_the_pose_from_known_rays():
    cfg = demo.DemoConfig(width=192, height=144)
    K = demo.intrinsics(cfg)
    rng = np.random.default_rng(1)
    for R, c in demo.trajectory(rng, 4, phase=0.1, radius=0.6, height=1.3):
        model = OracleRegressor(K, R, c, 192, 144, 8, rng)
        loc = localize.localize(
            model,
            np.zeros((144, 192, 3), np.uint8),
            K,
            1.0,
            localize.LocalizeConfig(),
            np.random.default_rng(0),
        )
        assert loc.note is None
        assert geo.rotation_error_deg(loc.R_world_from_cam_33, R) < 1e-4  # arccos floor
        assert geo.translation_error(loc.centre_3, c) < 1e-6
        assert loc.inliers > 0.6 * len(model.uv)


class WrongDepth(AnalyticRenderer):
    """The demo room with every depth 15% too long: geometry a NeRF could get wrong."""

    def render_image(self, *args, **kwargs):
        rgb, depth, acc = super().render_image(*args, **kwargs)
        return rgb, depth * 1.15, acc


class FlatColour(AnalyticRenderer):
    """Exact depth, uninformative colour: a NeRF whose renders do not look like the scene."""

    def render_image(self, *args, **kwargs):
        rgb, depth, acc = super().render_image(*args, **kwargs)
        return np.full_like(rgb, 0.5), depth, acc


def anchor_scene(renderer_cls, frames=24, **config):
    """The demo room's `frames` mapping frames along one loop (real images: the exact renders)
    and their anchor index with depth from `renderer_cls` (RefineConfig fields: `config`)."""
    cfg = demo.DemoConfig(width=192, height=144)
    K = demo.intrinsics(cfg)
    rng = np.random.default_rng(3)
    mapping = demo.trajectory(rng, frames, phase=0.0, radius=0.6, height=1.3)
    renderer = renderer_cls(cfg.seed)
    exact = AnalyticRenderer(cfg.seed)
    imgs = [
        (exact.render_image(K, R, c, 192, 144)[0] * 255).round().astype(np.uint8)
        for R, c in mapping
    ]
    bank = anchors.build_index(
        renderer,
        lambda j: (imgs[j], K),
        np.array([R for R, _ in mapping]),
        np.array([c for _, c in mapping]),
        refine.RefineConfig(**config),
    )
    return cfg, K, renderer, bank, mapping


class Recording(AnalyticRenderer):
    """The exact room, recording the camera centre of every whole-image render."""

    def __init__(self, seed):
        super().__init__(seed)
        self.centres = []

    def render_image(self, K_33, R_wfc_33, centre_3, width, height, appearance=None, mask=None):
        if mask is None:
            self.centres.append(np.array(centre_3, float))
        return super().render_image(K_33, R_wfc_33, centre_3, width, height, appearance, mask)


@pytest.mark.parametrize("joint", [False, True])
def test_anchors_recover_a_pose_too_far_off_for_the_render_alone(joint):
    cfg, K, renderer, bank, mapping = anchor_scene(Recording)
    R, c = demo.trajectory(np.random.default_rng(4), 24, phase=0.07, radius=0.62, height=1.25)[5]
    query = (renderer.render_image(K, R, c, 192, 144)[0] * 255).round().astype(np.uint8)
    R0 = R @ geo.rotation_from_axis_angle(np.deg2rad(30) * np.array([0.0, 1.0, 0.0]))
    c0 = c + np.array([1.0, -0.6, 0.3]) * 0.3 / np.linalg.norm([1.0, -0.6, 0.3])  # 30 cm off
    alone = refine.refine(renderer, query, K, R0, c0, refine.RefineConfig(anchors=0))
    assert geo.rotation_error_deg(alone.R_world_from_cam_33, R) > 1.0  # the render alone fails
    renderer.centres.clear()
    config = refine.RefineConfig(joint_anchors=joint)
    out = refine.refine(renderer, query, K, R0, c0, config, anchors=bank.near(R0, c0, 2))
    assert out.refined, out.note
    assert geo.rotation_error_deg(out.R_world_from_cam_33, R) < 0.1
    assert geo.translation_error(out.centre_3, c) < 0.002
    # the anchors' pose replaced the estimate, whose own render would have been wasted: the
    # first whole image rendered is at the anchors' pose, not 30 cm off at the estimate
    assert renderer.centres
    assert min(np.linalg.norm(x - c0) for x in renderer.centres) > 0.25
    assert np.linalg.norm(renderer.centres[0] - c) < 0.01
    # exact depth: most frames pass their self-check (the failures are SIFT's at 192 px on
    # frames that see little of their neighbour's view), the nearest ones here among them
    near = geo.nearest_poses(R0, c0, bank.R_N33, bank.centres_N3, bank.scale, 2)
    assert bank.trusted.mean() > 0.5 and bank.trusted[near].all()


def test_retrieved_anchors_recover_a_pose_turned_around():
    cfg, K, renderer, bank, mapping = anchor_scene(AnalyticRenderer)
    R, c = demo.trajectory(np.random.default_rng(4), 24, phase=0.07, radius=0.62, height=1.25)[5]
    query = (renderer.render_image(K, R, c, 192, 144)[0] * 255).round().astype(np.uint8)
    # a CRR pose on the far side of the room, looking back: its nearest frames see other walls
    R0 = geo.rotation_from_axis_angle(np.deg2rad(180) * np.array([0.0, 0.0, 1.0])) @ R
    c0 = np.array([-c[0], -c[1], c[2]])
    near = set(geo.nearest_poses(R0, c0, bank.R_N33, bank.centres_N3, bank.scale, 2).tolist())
    true = set(geo.nearest_poses(R, c, bank.R_N33, bank.centres_N3, bank.scale, 4).tolist())
    assert not near & true
    feats = matching.features(query, refine.RefineConfig().sift_contrast)
    # retrieval finds them from the image alone
    assert set(bank.retrieve(feats, refine.RefineConfig())) <= true
    cfg0 = refine.RefineConfig(retrieval=0)
    without = refine.refine(renderer, query, K, R0, c0, cfg0, anchors=bank.near(R0, c0, 2))
    assert geo.rotation_error_deg(without.R_world_from_cam_33, R) > 90
    out = refine.refine(
        renderer,
        query,
        K,
        R0,
        c0,
        refine.RefineConfig(),
        anchors=bank.near(R0, c0, 2, bank.retrieve(feats, refine.RefineConfig())),
    )
    assert out.refined, out.note
    assert geo.rotation_error_deg(out.R_world_from_cam_33, R) < 0.1
    assert geo.translation_error(out.centre_3, c) < 0.002


def test_a_query_without_an_estimate_is_refined_from_retrieval():
    cfg, K, renderer, bank, mapping = anchor_scene(AnalyticRenderer)
    R, c = demo.trajectory(np.random.default_rng(4), 24, phase=0.07, radius=0.62, height=1.25)[9]
    query = (renderer.render_image(K, R, c, 192, 144)[0] * 255).round().astype(np.uint8)
    ref, start = refine.refine_query(renderer, bank, query, K, None, None, refine.RefineConfig())
    assert start in geo.nearest_poses(R, c, bank.R_N33, bank.centres_N3, bank.scale, 4)
    assert ref.refined, ref.note
    assert geo.rotation_error_deg(ref.R_world_from_cam_33, R) < 0.1
    assert geo.translation_error(ref.centre_3, c) < 0.002
    # with retrieval off there is nothing to start from
    off = refine.RefineConfig(retrieval=0)
    assert refine.refine_query(renderer, bank, query, K, None, None, off) == (None, None)


def test_anchor_pose_is_taken_on_geometry_when_renders_do_not_resemble_the_query():
    """The anchors' real-to-real matches replace a pose 3 deg / 5 cm off even where the
    renders cannot tell poses apart (a photometric test would keep the estimate)."""
    cfg, K, flat, bank, mapping = anchor_scene(FlatColour)
    R, c = demo.trajectory(np.random.default_rng(4), 24, phase=0.07, radius=0.62, height=1.25)[5]
    query = (AnalyticRenderer(cfg.seed).render_image(K, R, c, 192, 144)[0] * 255).round()
    query = query.astype(np.uint8)
    R0 = R @ geo.rotation_from_axis_angle(np.deg2rad(3) * np.array([0.6, 0.8, 0.0]))
    c0 = c + np.array([0.03, -0.04, 0.0])
    for pose in ((R0, c0), (R, c)):  # NCC cannot prefer the true pose: 0 at every pose
        assert refine.photometric_score(query, flat.render_image(K, *pose, 192, 144)[0]) == 0
    out = refine.refine(flat, query, K, R0, c0, refine.RefineConfig(), anchors=bank.near(R0, c0, 2))
    assert out.refined
    # the anchors' PnP alone (no render round can match a flat render), SIFT at 192 px
    assert geo.rotation_error_deg(out.R_world_from_cam_33, R) < 0.6
    assert geo.translation_error(out.centre_3, c) < 0.01


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_the_anchors_matches_are_solved_in_one_pnp(seed):
    """Four anchors, each matching 20 query keypoints (0.5 px noise) clustered on one small
    patch of the scene: every anchor's own PnP is ill-conditioned, one PnP on all of their
    matches is not. The refined pose is closer to the truth than any single anchor's."""
    rng = np.random.default_rng(seed)
    K = geo.intrinsics_matrix(200.0, 200.0, 96.0, 72.0)
    frames, uv_q, desc_q = [], [], []
    for u, v in ((40, 30), (150, 35), (45, 115), (155, 110)):  # the four clusters' pixels
        z = rng.uniform(2.0, 3.0)
        centre = np.array([(u - 96) / 200 * z, (v - 72) / 200 * z, z])
        X = centre + rng.uniform(-0.08, 0.08, (20, 3))  # 16 cm across: 11-16 px in the query
        desc = rng.normal(size=(20, 128)).astype(np.float32)
        uv = X[:, :2] / X[:, 2:] * 200 + [96, 72]  # the true camera: identity at the origin
        frames.append(anchors.Anchor(uv, desc, X))
        uv_q.append(uv + rng.normal(0, 0.5, uv.shape))
        desc_q.append(desc)
    feats = matching.Features(np.concatenate(uv_q), np.concatenate(desc_q))
    cfg = refine.RefineConfig(iterations=0, max_error_px=1.0)
    single = []
    for a in frames:
        q_uv, X, _ = anchors.anchor_correspondences(feats, a, cfg)
        R, _, _, _ = matching.solve(q_uv, X, K, 192, 144, cfg)
        single.append(np.inf if R is None else geo.rotation_error_deg(R, np.eye(3)))
    R0 = geo.rotation_from_axis_angle(np.deg2rad(3) * np.array([0.6, 0.8, 0.0]))
    query = np.zeros((144, 192, 3), np.uint8)  # only the anchors' matches count here
    out = refine.refine(
        FlatColour(0),
        query,
        K,
        R0,
        np.array([0.03, -0.04, 0.0]),
        cfg,
        anchors=frames,
        query_feats=feats,
    )
    assert out.refined and out.inliers > max(len(a.X_N3) for a in frames)
    err = geo.rotation_error_deg(out.R_world_from_cam_33, np.eye(3))
    assert err < 0.6 and err < min(single)
    assert np.linalg.norm(out.centre_3) < 0.03


def test_support_counts_the_matches_a_pose_reprojects():
    K = geo.intrinsics_matrix(100.0, 100.0, 50.0, 40.0)
    R = geo.rotation_from_axis_angle(np.array([0.05, -0.1, 0.02]))
    c = np.array([0.1, 0.2, -1.0])
    rng = np.random.default_rng(0)
    uv = rng.uniform([0, 0], [100, 80], (10, 2))
    X = c + (geo.cam_directions(uv, K) @ R.T) * rng.uniform(1, 3, (10, 1))
    uv_obs = uv.copy()
    uv_obs[:3] += [5.0, 0.0]  # three matches 5 px off
    assert matching.support(uv_obs, X, K, R, c, 4.0) == 7
    assert matching.support(uv_obs, X, K, R, c, 6.0) == 10
    behind = 2 * c - X  # the same points mirrored behind the camera centre
    assert matching.support(uv_obs, behind, K, R, c, 1e9) == 0


def test_anchor_self_check_rejects_wrong_depth():
    _, _, _, bank, mapping = anchor_scene(WrongDepth)
    R, c = mapping[3]
    assert bank.near(R, c, 2) == []  # depth 15% off: no anchor recovers its neighbour's pose
    near = geo.nearest_poses(R, c, bank.R_N33, bank.centres_N3, bank.scale, 2)
    assert all(rot > 1.0 or tr > 0.02 for rot, tr in bank.checks[near])
    # the same frames with the exact depth pass
    assert anchor_scene(AnalyticRenderer)[3].trusted[near].all()


def test_verifying_matches_keep_points_a_known_view_confirms():
    """A keypoint's world point is verified where it reprojects onto the keypoint it matches
    in a view at a known pose; a point 10% too deep, one without a point (NaN) and one no view
    matches are not."""
    K = geo.intrinsics_matrix(300.0, 300.0, 160.0, 120.0)
    rng = np.random.default_rng(4)
    uv = rng.uniform([20, 20], [300, 220], (21, 2))  # the anchor: identity pose at the origin
    X = geo.cam_directions(uv, K) * rng.uniform(1.5, 2.5, (21, 1))
    desc = rng.normal(size=(21, 128)).astype(np.float32)

    def project(X_N3, R, c):  # pinhole with K's focal 300 and principal point (160, 120)
        x = (X_N3 - c) @ R  # camera coordinates (R: world from camera)
        return x[:, :2] / x[:, 2:] * 300.0 + [160.0, 120.0]

    poses = [
        (geo.rotation_from_axis_angle(np.array([0, 0.15, 0])), np.array([0.4, 0, 0])),
        (geo.rotation_from_axis_angle(np.array([0.1, 0, 0])), np.array([0, 0.4, 0])),
    ]
    seen = [slice(0, 15), slice(10, 20)]
    views = [(project(X[s], R, c), desc[s], K, R, c) for (R, c), s in zip(poses, seen)]
    lifted = X.copy()
    lifted[[3, 4]] *= 1.1  # depth 10% off along the anchor's rays: seen by the first view only
    lifted[17] = np.nan
    hits = anchors.verifying_matches(uv, desc, lifted, views, refine.RefineConfig(), 0.5)
    ok = anchors.confirmed(21, hits)
    want = np.ones(21, bool)
    want[[3, 4, 17, 20]] = False  # 20: in no view
    assert ok.tolist() == want.tolist()
    # the 10% depth error moves those points by pixels in the first view
    shift = project(lifted[[3, 4]], *poses[0]) - views[0][0][[3, 4]]
    assert (np.linalg.norm(shift, axis=1) > 2).all()


def test_depth_along_rays_recovers_the_true_depth_from_matches_at_known_poses():
    """Exact matches in two views at known poses give the true distance along each ray from
    a start 3% off; a ray seen only from the anchor's own centre (no parallax) gets none."""
    K = geo.intrinsics_matrix(600.0, 600.0, 160.0, 120.0)
    rng = np.random.default_rng(7)
    o = np.array([0.1, -0.2, 0.3])
    R0 = geo.rotation_from_axis_angle(np.array([0.05, -0.1, 0.02]))
    rays = geo.cam_directions(rng.uniform([60, 40], [260, 200], (12, 2)), K) @ R0.T
    t_true = rng.uniform(1.5, 2.5, 12)
    X = o + rays * t_true[:, None]
    poses = [
        (R0 @ geo.rotation_from_axis_angle(np.array([0, 0.15, 0])), o + [0.6, 0, 0]),
        (R0 @ geo.rotation_from_axis_angle(np.array([0.1, 0, 0])), o + [0, 0.6, 0.1]),
        (R0 @ geo.rotation_from_axis_angle(np.array([0, 0.1, 0.1])), o),  # same centre
    ]
    views = [(None, None, K, R, c) for R, c in poses]

    def seen(idx, R, c):
        x = (X[idx] - c) @ R @ K.T
        return idx, x[:, :2] / x[:, 2:]

    matches = [seen(np.arange(0, 8), *poses[0]), seen(np.arange(5, 12), *poses[1])]
    t = anchors.depth_along_rays(o, rays, t_true * 1.03, matches, views[:2], 0.01)
    np.testing.assert_allclose(t, t_true, rtol=1e-9)
    only_rotated = [
        (np.array([], int), np.zeros((0, 2))),
        (np.array([], int), np.zeros((0, 2))),
        seen(np.arange(12), *poses[2]),
    ]
    assert np.isnan(anchors.depth_along_rays(o, rays, t_true, only_rotated, views, 1.0)).all()


class LowerHalfOff(AnalyticRenderer):
    """The demo room with the depth of the image's lower half 5% too long."""

    def render_image(self, *args, **kwargs):
        rgb, depth, acc = super().render_image(*args, **kwargs)
        depth = depth.copy()
        depth[depth.shape[0] // 2 :] *= 1.05
        return rgb, depth, acc


def test_anchor_verification_drops_the_keypoints_with_wrong_depth():
    """An anchor whose NeRF depth is 5% off on half the image still passes its self-check;
    verified by its neighbours at 0.5 px, it keeps only keypoints of the right half, each
    lifted exactly as with the true depth."""
    exact = anchor_scene(AnalyticRenderer)[3].frames[3]
    bank = anchor_scene(LowerHalfOff)[3]
    plain = bank.frames[3]
    lower = plain.uv_N2[:, 1] > 72
    assert plain is not None and np.isfinite(plain.X_N3[lower]).all(1).sum() > 50
    a = anchor_scene(LowerHalfOff, anchor_verify_px=0.5)[3].frames[3]
    kept = np.isfinite(a.X_N3).all(1)
    assert kept.sum() >= 3 and not kept[lower].any()
    np.testing.assert_allclose(a.X_N3[kept], exact.X_N3[kept], atol=1e-9)


class DepthLong(AnalyticRenderer):
    """The demo room with every depth 1.5% too long (by a few tenths of a pixel in the
    neighbouring frames: the verification keeps such points)."""

    def render_image(self, *args, **kwargs):
        rgb, depth, acc = super().render_image(*args, **kwargs)
        return rgb, depth * 1.015, acc


def test_triangulated_anchor_points_leave_the_nerf_depth_error_behind():
    """Verified keypoints of an anchor whose depth is 1.5% long, moved along their rays to
    the depth their matches in the verifying frames give, lie several times closer to the
    true surface; the same keypoints are kept, each still on its ray."""
    exact = anchor_scene(AnalyticRenderer)[3].frames[3]
    nerf = anchor_scene(DepthLong, anchor_verify_px=0.5)[3].frames[3]
    cfg, K, _, bank, mapping = anchor_scene(DepthLong, anchor_verify_px=0.5, anchor_triangulate=0.1)
    tri = bank.frames[3]
    kept = np.isfinite(tri.X_N3).all(1)
    assert kept.sum() >= 10 and kept.tolist() == np.isfinite(nerf.X_N3).all(1).tolist()
    err_nerf = np.linalg.norm(nerf.X_N3[kept] - exact.X_N3[kept], axis=1)
    err_tri = np.linalg.norm(tri.X_N3[kept] - exact.X_N3[kept], axis=1)
    assert np.median(err_tri) < 0.4 * np.median(err_nerf), (err_tri, err_nerf)
    P = geo.projection_matrix(K, *mapping[3])
    assert geo.reprojection_errors(P, tri.X_N3[kept], tri.uv_N2[kept])[0].max() < 1e-6


def test_a_looser_gate_triangulates_points_whose_nerf_depth_is_off():
    """With the lower half of an anchor's depth 5% off, verification at 0.5 px drops that
    half; a gate of 8 px lets its matches triangulate it, and the points it keeps lie on the
    true surface, each on its ray. A gate of the verification's own bound changes nothing."""
    cfg = dict(anchor_verify_px=0.5, anchor_triangulate=0.1)
    exact = anchor_scene(AnalyticRenderer)[3].frames[3]
    _, K, _, plain, mapping = anchor_scene(LowerHalfOff, **cfg)
    gated = anchor_scene(LowerHalfOff, anchor_gate_px=8.0, **cfg)[3].frames[3]
    lower = gated.uv_N2[:, 1] > 72
    kept_plain = np.isfinite(plain.frames[3].X_N3).all(1)
    kept = np.isfinite(gated.X_N3).all(1)
    assert not kept_plain[lower].any() and kept[lower].sum() >= 10
    assert (kept | ~kept_plain).all()  # every point verification kept is kept
    err = np.linalg.norm(gated.X_N3[kept] - exact.X_N3[kept], axis=1)
    depth = np.linalg.norm(exact.X_N3[kept] - mapping[3][1], axis=1)
    assert np.median(err[lower[kept]] / depth[lower[kept]]) < 0.005  # 5% off before
    P = geo.projection_matrix(K, *mapping[3])
    assert geo.reprojection_errors(P, gated.X_N3[kept], gated.uv_N2[kept])[0].max() < 1e-6
    same = anchor_scene(LowerHalfOff, anchor_gate_px=0.5, **cfg)[3]
    for a, b in zip(plain.frames, same.frames):
        np.testing.assert_array_equal(a.X_N3, b.X_N3)


def test_verifying_frames_at_a_baseline_catch_the_depth_error_of_a_dense_capture():
    """A capture 4 times as dense as the demo's loop whose depth is 5% long on the lower half
    of every image: verified by its nearest frames (a hundredth of the depth away, where 5%
    moves a point by a tenth of a pixel) the anchors keep that half's points; where both
    nearest lie within a fifth of the depth, verified by the nearest beyond it, they keep
    (nearly) only the exact half's. On the loop at the demo's density, whose nearest frames
    lie beyond a tenth of the depth, a tenth changes nothing."""
    cfg = dict(frames=96, anchor_verify_px=0.5, anchor_verify_frames=2)
    _, K, _, near, _ = anchor_scene(LowerHalfOff, **cfg)
    far = anchor_scene(LowerHalfOff, anchor_verify_baseline=0.2, **cfg)[3]

    def depth_errors(bank):
        out = []
        for a, R, c in zip(bank.frames, bank.R_N33, bank.centres_N3):
            kept = np.isfinite(a.X_N3).all(1)
            rays = geo.cam_directions(a.uv_N2[kept], K) @ R.T
            t_true, _ = demo.cast(np.broadcast_to(c, rays.shape), rays)
            out.append(np.linalg.norm(a.X_N3[kept] - c, axis=1) / t_true - 1)
        return np.concatenate(out)

    err_near, err_far = depth_errors(near), depth_errors(far)
    assert np.mean(err_near > 0.04) > 0.3  # the wrong half confirmed by the nearest frames
    assert len(err_far) > 5 * len(far.frames) and np.mean(err_far > 0.01) < 0.05, err_far
    sparse = [
        anchor_scene(LowerHalfOff, **{**cfg, "frames": 24, "anchor_verify_baseline": b})[3]
        for b in (0.0, 0.1)
    ]
    for a, b in zip(*(bank.frames for bank in sparse)):
        np.testing.assert_array_equal(a.X_N3, b.X_N3)


def test_a_dense_capture_verifies_beyond_its_own_distance():
    """Frames 0.0099 apart along a line, their points 1 away: every 4 nearest lie within a
    tenth of the depth, so the verifying frames are the nearest at least 0.1 away (from the
    11th on), or 0.2 with `anchor_verify_beyond` (the 21st); frames 0.15 apart are verified
    by their nearest whatever it says."""
    X = np.array([[0.0, 0.0, 1.0]])
    for spacing, beyond, first in ((0.0099, 0.0, 11), (0.0099, 0.2, 21), (0.15, 0.2, 1)):
        centres = np.c_[np.arange(60) * spacing, np.zeros(60), np.zeros(60)]
        near = geo.PoseNeighbours(np.repeat(np.eye(3)[None], 60, 0), centres)
        cfg = refine.RefineConfig(
            anchor_verify_frames=4, anchor_verify_baseline=0.1, anchor_verify_beyond=beyond
        )
        got = anchors._verifying_frames(0, X, np.eye(3), centres[0], near, cfg)
        assert sorted(got) == list(range(first, first + 4)), (spacing, beyond, got)


def test_lift_closed_form_and_depth_edges():
    """Keypoints lift to centre + unit ray * depth; those on a depth edge (a wall at 1 m in
    front of one at 2 m) or on thin opacity are not lifted."""
    K = geo.intrinsics_matrix(50.0, 50.0, 20.0, 15.0)
    R = geo.rotation_from_axis_angle(np.array([0.1, -0.2, 0.05]))
    c = np.array([0.3, -0.1, 1.0])
    depth = np.where(np.arange(40)[None, :] < 20, 1.0, 2.0) * np.ones((30, 1))
    acc = np.ones((30, 40))
    acc[:5] = 0.5
    uv = np.array([[5.5, 10.5], [30.5, 20.5], [19.5, 10.5], [20.5, 12.5], [8.5, 2.5]])
    good, X = anchors.lift(uv, depth, acc, K, R, c, refine.RefineConfig())
    assert good.tolist() == [True, True, False, False, False]
    want = c + (geo.cam_directions(uv[:2], K) @ R.T) * np.array([[1.0], [2.0]])
    np.testing.assert_allclose(X, want, atol=1e-12)
    off = refine.RefineConfig(max_depth_step=0.0)  # edges kept: the pixels beside the edge
    assert anchors.lift(uv, depth, acc, K, R, c, off)[0].tolist() == [True, True, True, True, False]


def test_lower_sift_contrast_threshold_finds_more_keypoints_on_a_faint_image():
    cfg = demo.DemoConfig(width=192, height=144)
    K = demo.intrinsics(cfg)
    R, c = demo.trajectory(np.random.default_rng(2), 4, phase=0.0, radius=0.6, height=1.3)[0]
    rgb = AnalyticRenderer(cfg.seed).render_image(K, R, c, 192, 144)[0]
    faint = ((0.3 + 0.4 * rgb) * 255).round().astype(np.uint8)  # 40% of the contrast
    default, low = matching.features(faint, 0.04)[0], matching.features(faint, 0.02)[0]
    assert len(low) > 1.5 * len(default) > 10
    # the stronger keypoints are found either way: every default one is among the low ones
    d = np.linalg.norm(default[:, None] - low[None], axis=-1).min(1)
    assert np.mean(d < 1e-3) > 0.95


def test_depth_at_keypoint_blocks_lifts_as_the_whole_depth_map():
    """An anchor's depth is rendered only at its keypoints' 3 x 3 blocks: lifting them from
    that sparse map gives exactly what the full map gives (bilinear depth, edge test)."""
    cfg = demo.DemoConfig(width=192, height=144)
    K = demo.intrinsics(cfg)
    R, c = demo.trajectory(np.random.default_rng(5), 8, phase=0.1, radius=0.6, height=1.3)[2]
    renderer = AnalyticRenderer(cfg.seed)
    rgb, depth, acc = renderer.render_image(K, R, c, 192, 144)
    uv = matching.features((rgb * 255).round().astype(np.uint8))[0]
    mask = anchors.keypoint_mask(uv, 192, 144)
    assert len(uv) > 50 and mask.mean() < 0.5
    _, sparse, sparse_acc = renderer.render_image(K, R, c, 192, 144, mask=mask)
    assert np.isnan(sparse[~mask]).all() and (sparse_acc[~mask] == 0).all()
    config = refine.RefineConfig()
    good, X = anchors.lift(uv, depth, acc, K, R, c, config)
    good_s, X_s = anchors.lift(uv, sparse, sparse_acc, K, R, c, config)
    assert good.sum() > 50 and good.tolist() == good_s.tolist()
    np.testing.assert_array_equal(X, X_s)
