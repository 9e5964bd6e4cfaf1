"""NPR refinement against exactly known geometry, and CRR localization on known rays."""

import numpy as np

from nacr_core import demo, refine
from nacr_core import geometry as geo


def test_npr_pulls_a_perturbed_pose_back():
    cfg = demo.DemoConfig(width=320, height=240)
    K = demo.intrinsics(cfg)
    rng = np.random.default_rng(0)
    traj = demo.trajectory(rng, 6, phase=0.2, radius=0.6, height=1.3)
    renderer = demo.AnalyticRenderer(cfg.seed)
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
    out = refine.refine(demo.AnalyticRenderer(), flat, K, R, c, refine.RefineConfig())
    assert not out.refined and "matches" in out.note
    assert np.array_equal(out.R_world_from_cam_33, R) and np.array_equal(out.centre_3, c)
