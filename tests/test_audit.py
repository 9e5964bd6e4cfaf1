"""The orientation audit: epipolar closed forms, turned demo images found and turned back
exactly, and the real scenes (temple_ring's flipped-arm half, fox untouched)."""

import cv2
import numpy as np
import pytest

from nacr_core import audit, datasets, demo
from nacr_core import geometry as geo
from tests.conftest import shared_scene

W, H = 64, 48
K = geo.intrinsics_matrix(60.0, 62.0, 29.0, 25.5)  # principal point off the image centre


def _camera(rng):
    R = geo.rotation_from_axis_angle(rng.normal(size=3) * 0.2)
    return R, rng.normal(size=3) * 0.3 - np.array([0, 0, 4.0]) @ R.T


def _project(X, R, c):
    x = (X - c) @ R @ K.T
    return x[:, :2] / x[:, 2:]


def test_true_matches_lie_on_the_epipolar_geometry_and_turned_ones_do_not():
    rng = np.random.default_rng(0)
    X = rng.uniform(-1, 1, (50, 3))
    (Ra, ca), (Rb, cb) = _camera(rng), _camera(rng)
    ua, ub = _project(X, Ra, ca), _project(X, Rb, cb)
    F = audit.fundamental(K, Ra, ca, K, Rb, cb)
    assert audit.sampson_errors(F, ua, ub).max() < 1e-8
    turned = audit.sampson_errors(F, audit.rotate_uv_180(ua, W, H), ub)
    assert np.median(turned) > 1.0
    # closed form of the turn: the image of the camera rolled by 180 degrees about its axis
    # whose principal point is mirrored through the image centre
    K2 = geo.intrinsics_matrix(60.0, 62.0, W - 29.0, H - 25.5)
    R2 = Ra @ np.diag([-1.0, -1.0, 1.0])
    x = (X - ca) @ R2 @ K2.T
    np.testing.assert_allclose(audit.rotate_uv_180(ua, W, H), x[:, :2] / x[:, 2:], atol=1e-9)


@pytest.fixture(scope="module")
def demo_scene(tmp_path_factory):
    cfg = demo.DemoConfig(width=192, height=144, frames_per_sequence=10, query_frames=4)
    return demo.generate(tmp_path_factory.mktemp("demo") / "demo", cfg)


def test_images_stored_upside_down_are_found_and_turned_back_exactly(demo_scene, tmp_path):
    turned = ["seq1-frame-000003", "seq2-frame-000007", "seq9-frame-000001"]
    bad = tmp_path / "bad"
    for p in demo_scene.rglob("*"):
        if p.is_file():
            q = bad / p.relative_to(demo_scene)
            q.parent.mkdir(parents=True, exist_ok=True)
            img = cv2.imread(str(p)) if p.suffix == ".png" else None
            if img is not None and any(t in p.name for t in turned):
                cv2.imwrite(str(q), img[::-1, ::-1])
            else:
                q.write_bytes(p.read_bytes())
    scene = datasets.load_scene(bad)
    report = datasets.fix_orientation(scene, audit.AuditConfig())
    assert sorted(report["rotated_180"]) == sorted(
        f.frame_id for f in scene.frames if any(t in f.frame_id for t in turned)
    )
    assert len(report["rotated_180"]) == 3 and report["orientation_unverified"] == 0
    good = datasets.load_scene(demo_scene)
    assert datasets.fix_orientation(good, audit.AuditConfig())["rotated_180"] == []
    for f, g in zip(scene.frames, good.frames):
        assert f.frame_id == g.frame_id
        assert np.array_equal(datasets.load_image(f), datasets.load_image(g))


def test_real_temple_ring_half_shot_with_the_arm_flipped_is_turned():
    d = shared_scene("temple_ring")
    scene = datasets.load_scene(d)
    report = datasets.fix_orientation(scene, audit.AuditConfig())
    # the dataset's own gantry angles: latitude +82 deg is the ring with the arm flipped over
    lat = {
        ln.split()[2].removesuffix(".png"): float(ln.split()[0])
        for ln in (d / "templeR_ang.txt").read_text().splitlines()
        if ln.strip()
    }
    assert sorted(report["rotated_180"]) == sorted(k for k, v in lat.items() if v > 0)
    assert len(report["rotated_180"]) == 16 and report["orientation_unverified"] == 0


def test_real_fox_is_left_as_it_is():
    scene = datasets.load_scene(shared_scene("fox"))
    report = datasets.fix_orientation(scene, audit.AuditConfig())
    assert report["rotated_180"] == [] and report["orientation_unverified"] == 0
