"""The held-out NeRF figures against closed forms and the demo room's exact ray caster."""

import numpy as np
import pytest
from room import AnalyticRenderer

from nacr_core import classical, demo
from nacr_core import geometry as geo
from nacr_core.nerf import TrainingViews, heldout

W, H = 192, 144


def test_view_errors_by_region_and_depth_are_the_closed_forms():
    real = np.full((H, W, 3), 0.5)
    rendered = real.copy()
    rendered[:, : W // 2] += 0.1  # the left half off by 0.1: PSNR 20 dB there
    uv = np.array([[150.5, 20.5], [180.5, 20.5], [180.5, 120.5], [150.5, 120.5]])  # right
    centre = np.zeros(3)
    X = np.array([[0, 0, 2.0], [0, 0, 2.0], [0, 0, 4.0], [0, 0, 4.0]])
    depth = np.full((H, W), 2.2)  # 0.2 too far at the first two points, 1.8 short at the rest
    e = heldout.view_errors(rendered, depth, real, uv, X, centre, scale=2.0)
    assert e["psnr"] == pytest.approx(-10 * np.log10(0.01 / 2))
    assert e["psnr_content"] == pytest.approx(100.0)  # the hull lies in the exact half
    assert e["psnr_background"] < e["psnr"]
    assert e["psnr_centre"] == pytest.approx(e["psnr"])  # the centre box is split evenly
    assert e["depth_points"] == 4
    assert e["depth_err_rel"] == pytest.approx(np.median([0.1, 0.1, 0.9, 0.9]))
    masks = heldout.regions((H, W), uv)
    assert masks["centre"].sum() == (H - 2 * (H // 4)) * (W - 2 * (W // 4))
    assert 30 * 100 <= masks["content"].sum() <= 32 * 102  # the 30 x 100 px quadrilateral
    assert not heldout.regions((H, W), uv[:2])["content"].any()


def test_worst_pixels_share_and_the_psnr_without_them_are_the_closed_forms():
    real = np.full((H, W, 3), 0.5)
    rendered = real + 0.1  # squared error 0.01 everywhere ...
    n = H * W // 100
    far = np.random.default_rng(0).choice(H * W, n, replace=False)
    rendered.reshape(-1, 3)[far] = 1.0  # ... but 0.25 at the worst 1% of the pixels
    share, psnr = heldout.worst_pixels(rendered, real)
    assert share == pytest.approx(n * 0.25 / (n * 0.25 + (H * W - n) * 0.01))
    assert psnr == pytest.approx(20.0)
    e = heldout.view_errors(
        rendered, np.ones((H, W)), real, np.zeros((0, 2)), np.zeros((0, 3)), np.zeros(3), scale=1.0
    )
    assert (e["worst_1pct_share"], e["psnr_without_worst_1pct"]) == pytest.approx((share, psnr))
    # error spread evenly: the worst 1% carry their share of it, and the rest scores the PSNR
    share, psnr = heldout.worst_pixels(real + 0.1, real)
    assert share == pytest.approx(n / (H * W))
    assert psnr == pytest.approx(20.0)


def test_held_out_view_of_the_exact_room_has_exact_depth_at_the_points_it_sees():
    """Points a fifth view shares with four mapping renders of the room, triangulated at the
    true poses: each lies on its keypoint's ray at the caster's depth, so the caster, taken
    as the NeRF, scores (near) zero depth error."""
    room = AnalyticRenderer()
    K = demo.intrinsics(demo.DemoConfig(width=W, height=H))
    poses = demo.trajectory(np.random.default_rng(3), 30, phase=0.0, radius=0.6, height=1.25)
    mapping, held = poses[:8:2], poses[1]
    imgs = [
        (room.render_image(K, R, c, W, H)[0] * 255).round().astype(np.uint8) for R, c in mapping
    ]
    mapping = TrainingViews(imgs, [K] * 4, [R for R, _ in mapping], [c for _, c in mapping])
    rgb = (room.render_image(K, *held, W, H)[0] * 255).round().astype(np.uint8)
    config = classical.ClassicalConfig()
    uv, X = heldout.seen_points(rgb, K, *held, mapping, 1.0, config)
    assert len(uv) >= 10
    # each point near its keypoint's ray at the caster's depth there (SIFT keypoints on
    # 192 px images triangulate to a few per cent)
    _, depth, _ = room.render_image(K, *held, W, H)
    px = np.floor(uv).astype(int)
    true = depth[px[:, 1], px[:, 0]]
    rel = np.abs(np.linalg.norm(X - held[1], axis=1) - true) / true
    assert np.median(rel) < 0.02 and rel.max() < 0.1
    views = TrainingViews([rgb], [K], [held[0]], [held[1]], [0])
    (e,) = heldout.evaluate(room, views, mapping, 1.0, config)
    assert e["depth_points"] == len(uv)
    assert e["depth_err_rel"] == pytest.approx(np.median(rel * true), rel=1e-6)
    assert e["psnr"] > 40  # the caster against its own rounded image
    s = heldout.summary([e, e])
    assert s["depth_points"] == 2 * len(uv) and s["psnr"] == pytest.approx(e["psnr"])


def test_reference_views_keep_the_sparse_depths_minimum_baseline():
    """In a dense capture the nearest views at least min_baseline x scale away, nearest
    first; with too few that far, the nearest of all."""
    dist = np.array([0.01, 0.02, 0.03, 0.04, 0.06, 0.07, 0.08, 0.09, 0.5])
    centres = np.stack([dist, np.zeros(9), np.zeros(9)], 1)
    R = np.repeat(np.eye(3)[None], 9, 0)

    def picked(min_baseline):
        return list(
            heldout.reference_views(np.eye(3), np.zeros(3), R, centres, 1.0, min_baseline, 4)
        )

    assert picked(0.05) == [4, 5, 6, 7]
    assert picked(0.0) == [0, 1, 2, 3]
    assert picked(0.3) == [0, 1, 2, 3]  # only one view that far


def test_a_code_fitted_to_the_left_half_recovers_the_right_half_of_a_relit_view():
    """A view rendered with an appearance code far from every mapping image's: with the mean
    code its right half is off; with the code fitted to its left half it is (nearly) the
    NeRF's own render again, so the figure leaves the lighting out and keeps the rest."""
    torch = pytest.importorskip("torch")
    from spheres import SPHERE_NERF

    from nacr_core.nerf import SceneNerf

    torch.manual_seed(0)
    model = SceneNerf(SPHERE_NERF, 4)
    with torch.no_grad():  # a field with colour, and a colour MLP that the code moves
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.3)
    K = geo.intrinsics_matrix(30.0, 30.0, 16.0, 12.0)
    R, c = np.eye(3), np.array([0.0, 0.0, -2.5])
    relit = torch.full((SPHERE_NERF.appearance_dim,), 1.5)
    rgb = (model.render_image(K, R, c, 32, 24, relit)[0] * 255).round().astype(np.uint8)
    mean = heldout.right_half_psnr(model, rgb, K, R, c)
    whole = model.render_image(K, R, c, 32, 24)[0]  # a render handed in is used, not redone
    assert abs(heldout.right_half_psnr(model, rgb, K, R, c, rendered=whole) - mean) < 1e-3
    assert heldout.right_half_psnr(model, rgb, K, R, c, rendered=rgb / 255.0) == 100.0
    fitted = heldout.mean_fitted_code_psnr(model, TrainingViews([rgb], [K], [R], [c], [0]))
    assert fitted > mean + 15 and fitted > 25, (mean, fitted)
    assert heldout.mean_fitted_code_psnr(model, TrainingViews([], [], [], [], [])) is None


class _Plane:
    """The plane z = 2 in grey, rendered exactly: a NeRF stand-in with a known surface."""

    def render_image(self, K, R, c, w, h):
        o, d = geo.pixel_rays(K, R, c, w, h)
        depth = ((2.0 - o[:, 2]) / d[:, 2]).reshape(h, w)
        return np.full((h, w, 3), 0.5), depth, np.ones((h, w))


K_PLANE = np.array([[100.0, 0, 50], [0, 100.0, 50], [0, 0, 1]])
A_POSE = (np.eye(3), np.zeros(3))  # looking along +z at the plane, which it sees for x in [-1, 1]
B_POSE = (np.eye(3), np.array([1.0, 0, 0]))  # sees x in [0, 2]


def test_views_seeing_counts_the_cameras_that_see_a_point_unhidden():
    plane = _Plane()
    cams = [
        (K_PLANE, R, c, plane.render_image(K_PLANE, R, c, 100, 100)[1]) for R, c in (A_POSE, B_POSE)
    ]
    X = [
        [0, 0, 2.0],  # on the plane where both see it
        [0, 0, 1.0],  # in front of the surface both see there
        [0, 0, 3.0],  # behind it: hidden
        [0, 0, -1.0],  # behind both cameras
        [10, 0, 2.0],  # outside both images
        [1.5, 0, 2.0],  # on the plane where only B sees it
        [np.nan, 0, 2.0],  # a ray that ended nowhere
    ]
    assert list(heldout.views_seeing(np.array(X), cams)) == [2, 0, 0, 0, 0, 1, 0]


def test_psnr_by_coverage_bins_each_pixel_by_the_mapping_views_that_see_it():
    """A held-out view at A's pose over mapping views A, B, B: its left half (x < 0) is
    seen by A alone, its right half by all three. The left half renders 0.1 off: 20 dB."""
    plane = _Plane()
    real = np.full((100, 100, 3), 0.5)
    real[:, :50] += 0.1
    view = TrainingViews([(real * 255).astype(np.float64)], [K_PLANE], [A_POSE[0]], [A_POSE[1]])
    poses = [A_POSE, B_POSE, B_POSE]
    mapping = TrainingViews(
        [np.zeros((100, 100, 3))] * 3, [K_PLANE] * 3, [R for R, _ in poses], [c for _, c in poses]
    )
    rows = heldout.psnr_by_coverage(plane, view, mapping)
    assert [r["views"] for r in rows] == ["1-2", "3-5"]
    assert [r["share"] for r in rows] == [0.5, 0.5]
    assert rows[0]["psnr"] == pytest.approx(20.0, abs=1e-6) and rows[1]["psnr"] == 100.0
    # renders handed in are what it compares: the real image as its own render is exact
    (depth,) = [d for _, d in heldout.render_views(plane, view)]
    exact = heldout.psnr_by_coverage(plane, view, mapping, renders=[(real, depth)])
    assert [r["psnr"] for r in exact] == [100.0, 100.0]
