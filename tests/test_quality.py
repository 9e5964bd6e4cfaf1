"""BRISQUE and the novel-view sampling rule."""

import cv2
import numpy as np
import pytest

from nacr_core import geometry as geo
from nacr_core import novel_views, quality
from tests.conftest import shared_scene


def natural_image():
    path = shared_scene("fox") / "images" / "0001.jpg"
    img = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)
    return cv2.resize(img, (270, 480), interpolation=cv2.INTER_AREA)


def test_brisque_ranks_sharp_better_than_blurred_and_noised():
    img = natural_image()
    blurred = cv2.GaussianBlur(img, (0, 0), 3)
    noised = np.clip(img + np.random.default_rng(0).normal(0, 25, img.shape), 0, 255)
    s, b, n = (quality.brisque(x.astype(np.uint8)) for x in (img, blurred, noised))
    assert s < 20 and s < b - 20 and s < n - 20


def test_brisque_matches_the_reference_package():
    """Same features as the `brisque` package's own code (called around its numpy>=2 bug),
    same SVR output."""
    pytest.importorskip("skimage")
    from brisque import BRISQUE
    from skimage.color import rgb2gray

    img = natural_image()
    ref = BRISQUE(url=False)
    g = rgb2gray(img)
    half = cv2.resize(g, None, fx=0.5, fy=0.5, interpolation=cv2.INTER_CUBIC)
    feats = [
        float(np.ravel(v)[0])
        for v in (
            *ref.calculate_brisque_features(g, 7, 7 / 6),
            *ref.calculate_brisque_features(half, 7, 7 / 6),
        )
    ]
    ours = quality.features(img)
    assert np.allclose(ours, feats, atol=2e-3)
    assert quality.brisque(img) == pytest.approx(
        ref.calculate_image_quality_score(np.array(feats)), abs=0.1
    )


def test_novel_poses_stay_inside_the_bounds():
    rng = np.random.default_rng(0)
    R = np.array([geo.rotation_from_axis_angle(rng.normal(size=3) * 0.3) for _ in range(20)])
    c = rng.uniform(-1, 1, (20, 3))
    cfg = novel_views.NovelViewConfig(translation_scale=0.2, rotation_scale=0.5)
    b = novel_views.bounds(R, c, cfg)
    assert b.delta_t == pytest.approx(0.2 * (c.max(0) - c.min(0)).max())
    moved, turned = [], []
    for _ in range(500):
        i, Rn, cn = novel_views.sample_pose(rng, R, c, b)
        moved.append(np.linalg.norm(cn - c[i]))
        turned.append(geo.rotation_error_deg(Rn, R[i]))
    assert max(moved) < b.delta_t and max(turned) < b.delta_r_deg
    assert max(moved) > 0.9 * b.delta_t and max(turned) > 0.9 * b.delta_r_deg  # spans them


def test_effective_threshold():
    cfg = quality.QualityConfig()
    assert novel_views.effective_threshold(cfg, [10, 20, 30]) == 50
    assert novel_views.effective_threshold(cfg, [60] * 10) == pytest.approx(60)
    strict = quality.QualityConfig(adapt_to_real=False)
    assert novel_views.effective_threshold(strict, [60] * 10) == 50


def test_views_between_lie_on_the_segment_and_the_geodesic():
    """With no extra move or turn, a `between` pose of two mapping poses has its centre on
    the segment joining theirs and its rotation on the geodesic: its angles to the two sum to
    the angle between them, in the same proportion as the centre's distances."""
    rng = np.random.default_rng(1)
    R = np.array([geo.rotation_from_axis_angle(v) for v in ([0.1, 0.2, 0], [0.5, -0.4, 0.9])])
    c = np.array([[0.0, 0, 0], [1.0, 2, 2]])
    cfg = novel_views.NovelViewConfig(
        placement="between", between_translation=0.0, between_rotation_deg=0.0
    )
    whole = geo.rotation_error_deg(R[0], R[1])
    for _ in range(50):
        i, Rn, cn = novel_views.sample_between(rng, R, c, cfg)
        t = np.linalg.norm(cn - c[i]) / 3.0  # fraction of the way to the other pose
        assert np.linalg.norm(cn - c[i]) + np.linalg.norm(cn - c[1 - i]) == pytest.approx(3.0)
        assert geo.rotation_error_deg(Rn, R[i]) == pytest.approx(t * whole, abs=1e-6)
        assert geo.rotation_error_deg(Rn, R[1 - i]) == pytest.approx((1 - t) * whole, abs=1e-6)
    # the extra move and turn stay within their bounds (here on a pose's own neighbours)
    cfg = novel_views.NovelViewConfig(placement="between", neighbours=1)
    R3 = np.concatenate([R, R[:1]])
    c3 = np.concatenate([c, c[:1] + 0.01])  # pose 2 is pose 0's nearest, and the reverse
    extent = (c3.max(0) - c3.min(0)).max()
    for _ in range(200):
        i, Rn, cn = novel_views.sample_between(rng, R3, c3, cfg)
        if i == 1:
            continue
        seg = c3[2] - c3[0]
        off = cn - c3[0]
        t = np.clip(off @ seg / (seg @ seg), 0, 1)
        assert np.linalg.norm(off - t * seg) <= cfg.between_translation * extent + 1e-9
        assert geo.rotation_error_deg(Rn, R3[0]) <= cfg.between_rotation_deg + 1e-6


def test_axis_angle_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(100):
        axis = rng.normal(size=3)
        v = axis / np.linalg.norm(axis) * rng.uniform(0, np.pi - 1e-3)
        assert np.allclose(geo.axis_angle_from_rotation(geo.rotation_from_axis_angle(v)), v)
    assert np.allclose(geo.axis_angle_from_rotation(np.eye(3)), 0)


def test_unknown_view_placement_is_refused():
    cfg = novel_views.NovelViewConfig(placement="around")
    R, c = np.stack([np.eye(3)] * 2), np.zeros((2, 3))
    gen = novel_views.render_candidates(None, R, R, c, np.ones((2, 2)), 1, cfg, None)
    with pytest.raises(ValueError, match="'around'"):
        next(gen)


def plane_depth(K, centre, width, height, z=5.0):
    """Depth along each pixel's unit ray to the plane z = `z`, camera looking along +z."""
    _, d = geo.pixel_rays(K, np.eye(3), centre, width, height)
    return ((z - centre[2]) / d[:, 2]).reshape(height, width).astype(np.float32)


def test_see_through_counts_the_source_surface_that_a_hole_shows_and_not_what_is_hidden():
    # A plane 5 in front of both cameras; the view is 0.2 to the side, so each source pixel
    # lands exactly 100 * 0.2 / 5 = 4 columns further left: 60 of 64 columns land inside.
    K = np.array([[100.0, 0, 32], [0, 100.0, 24], [0, 0, 1]])
    src, view = np.zeros(3), np.array([0.2, 0, 0])
    source = plane_depth(K, src, 64, 48)
    depth = plane_depth(K, view, 64, 48)
    args = (K, np.eye(3), view, source, K, np.eye(3), src)
    assert novel_views.see_through(depth, *args) == 0
    holed = depth.copy()
    holed[:, 20:30] = np.inf  # 10 of the 60 columns the source's points land in
    assert novel_views.see_through(holed, *args) == pytest.approx(10 / 60)
    behind = depth.copy()
    behind[:, 20:30] *= 1.5  # a surface behind the plane: still a hole in it
    assert novel_views.see_through(behind, *args) == pytest.approx(10 / 60)
    occluded = depth.copy()
    occluded[:, 20:30] = 2.0  # something in front hides the plane: nothing seen through
    assert novel_views.see_through(occluded, *args) == 0


def test_see_through_ignores_the_source_silhouette_and_views_it_does_not_reach():
    K = np.array([[100.0, 0, 32], [0, 100.0, 24], [0, 0, 1]])
    src = np.zeros(3)
    source = np.full((48, 64), np.inf, np.float32)
    source[10:30, 10:40] = plane_depth(K, src, 64, 48)[10:30, 10:40]  # a square of surface
    depth = np.full((48, 64), np.inf, np.float32)
    depth[10:30, 10:40] = source[10:30, 10:40]
    depth[10:30, 10:11] = np.inf  # the view misses the square's edge column by rounding
    args = (K, np.eye(3), src, source, K, np.eye(3), src)
    assert novel_views.see_through(depth, *args) == 0  # edge pixels are not counted
    assert novel_views.see_through(depth, *args, margin=0) == pytest.approx(20 / 600)
    away = geo.rotation_from_axis_angle(np.array([0, np.pi, 0]))  # the view looks away
    assert novel_views.see_through(depth, K, away, src, source, K, np.eye(3), src) == 0


class PlaneNerf:
    """render_image of the plane z = 5 (opacity 1), with columns 20-29 empty from any pose
    but the mapping poses: a surface the samplers miss away from where they were fitted."""

    def __init__(self, mapping_centres):
        self.mapping, self.calls = np.asarray(mapping_centres), 0

    def render_image(self, K, R, centre, width, height, appearance=None):
        self.calls += 1
        depth = plane_depth(K, centre, width, height)
        if not np.any(np.all(np.isclose(self.mapping, centre), axis=1)):
            depth[:, 20:30] = 0  # no opacity there
        acc = (depth > 0).astype(np.float32)
        return np.zeros((height, width, 3), np.float32), depth, acc


def test_hole_test_compares_each_view_with_its_nearest_mapping_view_rendered_once():
    K = np.array([[100.0, 0, 32], [0, 100.0, 24], [0, 0, 1]])
    centres = np.array([[0.0, 0, 0], [3.0, 0, 0]])
    model = PlaneNerf(centres)
    test = novel_views.HoleTest(
        model, np.stack([K] * 2), np.stack([np.eye(3)] * 2), centres, np.array([[64, 48]] * 2)
    )
    near_first = novel_views.View(
        0, K, np.eye(3), np.array([0.2, 0, 0]), None, np.zeros((48, 64, 3))
    )
    # from the mapping pose at x = 0 the hole is 10 of the 60 columns its points land in
    assert test(near_first) == pytest.approx(10 / 60)
    assert test(near_first) == pytest.approx(10 / 60)
    assert model.calls == 3  # the mapping view's depth once, each view's own twice
    rendered = near_first._replace(
        depth=novel_views.surface_depth(model, K, np.eye(3), near_first.centre, 64, 48)
    )
    calls = model.calls
    assert test(rendered) == pytest.approx(10 / 60) and model.calls == calls  # depth given
    # from x = 3 the view at 2.8 has its hole in the columns its points land in from there
    near_second = near_first._replace(centre=np.array([2.8, 0, 0]))
    assert test(near_second) == pytest.approx(10 / 60)
    assert model.calls == calls + 2
