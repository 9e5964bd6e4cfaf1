"""The anchor index: its points against the demo room's ray caster, its round trip through
the artifact, NPR from it, and a corrupted index file rebuilt."""

import dataclasses

import luigi
import numpy as np
import pytest
from conftest import shared_scene
from room import AnalyticRenderer

import pipeline
from nacr_core import anchors, datasets, demo, matching, presets, refine, work
from nacr_core import geometry as geo
from tasks.anchors import read_index, write_index
from tasks.base import _sha256

W, H = 192, 144


def room_index(**config):
    """The demo room's 24 mapping frames (real images: exact renders), their poses, the
    index built on the exact depth with the `cpu` preset's anchor settings, and K."""
    cfg = demo.DemoConfig(width=W, height=H)
    K = demo.intrinsics(cfg)
    mapping = demo.trajectory(np.random.default_rng(3), 24, phase=0.0, radius=0.6, height=1.3)
    renderer = AnalyticRenderer(cfg.seed)
    imgs = [
        (renderer.render_image(K, R, c, W, H)[0] * 255).round().astype(np.uint8) for R, c in mapping
    ]
    rc = presets.resolve("cpu", "refine", refine.RefineConfig, **config)
    R_N33, c_N3 = np.array([R for R, _ in mapping]), np.array([c for _, c in mapping])
    index = anchors.build_index(renderer, lambda j: (imgs[j], K), R_N33, c_N3, rc)
    return index, K, renderer, rc


def test_index_points_lie_on_the_room_surface():
    """The index's world points against the ray caster's distance along each keypoint's ray
    (verified and triangulated as at `cpu`, SIFT at 192 px): those lifted by the (exact) depth
    within 0.1%, the triangulated ones within 1% (98%) and within the 3% that one pixel may
    move them; every point on its keypoint's ray."""
    index, K, _, _ = room_index()
    assert index.trusted.mean() >= 0.4  # the others see too little of their neighbour's view
    err, moved = [], []
    for a, R, c, flags in zip(index.frames, index.R_N33, index.centres_N3, index.flags):
        kept = np.isfinite(a.X_N3).all(1)
        assert (kept == flags[:, 1]).all()  # the points used are the verified ones
        assert (flags[:, 2] <= flags[:, 1]).all() and (flags[:, 1] <= flags[:, 0]).all()
        rays = geo.cam_directions(a.uv_N2[kept], K) @ R.T
        t_true, _ = demo.cast(np.broadcast_to(c, rays.shape), rays)
        t = np.linalg.norm(a.X_N3[kept] - c, axis=1)
        np.testing.assert_allclose((a.X_N3[kept] - c) / t[:, None], rays, atol=1e-9)
        err.append(np.abs(t / t_true - 1))
        moved.append(flags[kept, 2])
    err, moved = np.concatenate(err), np.concatenate(moved)
    assert len(err) > 20 * len(index.frames) and 0.2 < moved.mean() < 0.8
    assert err[~moved].max() < 1e-3
    assert np.mean(err[moved] < 0.01) > 0.98 and err[moved].max() < 0.03


def test_index_round_trip_through_its_tables(tmp_path):
    index, *_ = room_index()
    ids = [f"train/{j:03d}" for j in range(len(index.frames))]
    write_index(index, ids, tmp_path)
    back, back_ids = read_index(tmp_path)
    assert back_ids == ids and back.matcher == index.matcher == "sift"
    np.testing.assert_array_equal(back.trusted, index.trusted)
    np.testing.assert_array_equal(back.checks, index.checks)  # inf (PnP failed) stays inf
    np.testing.assert_allclose(back.R_N33, index.R_N33, atol=1e-12)
    np.testing.assert_allclose(back.centres_N3, index.centres_N3, atol=1e-15)
    for a, b, fa, fb in zip(index.frames, back.frames, index.flags, back.flags):
        np.testing.assert_array_equal(a.uv_N2, b.uv_N2)
        np.testing.assert_array_equal(a.desc_ND, b.desc_ND)  # SIFT's whole numbers, as uint8
        np.testing.assert_array_equal(a.X_N3, b.X_N3)  # NaN where no point
        np.testing.assert_array_equal(fa, fb)


def test_npr_from_the_index_recovers_a_pose_far_off():
    """A query 30 deg / 30 cm off refined from the index read back from its tables, as
    RefinePoses does: within 0.1 deg / 2 mm, with its steps timed."""
    index, K, renderer, rc = room_index()
    R, c = demo.trajectory(np.random.default_rng(4), 24, phase=0.07, radius=0.62, height=1.25)[5]
    query = (renderer.render_image(K, R, c, W, H)[0] * 255).round().astype(np.uint8)
    R0 = R @ geo.rotation_from_axis_angle(np.deg2rad(30) * np.array([0.0, 1.0, 0.0]))
    c0 = c + np.array([1.0, -0.6, 0.3]) * 0.3 / np.linalg.norm([1.0, -0.6, 0.3])
    rounds = dataclasses.replace(rc, iterations=3)
    ref, start = refine.refine_query(renderer, index, query, K, R0, c0, rounds)
    assert start is None and ref.refined, ref.note
    assert geo.rotation_error_deg(ref.R_world_from_cam_33, R) < 0.1
    assert geo.translation_error(ref.centre_3, c) < 0.002
    assert set(ref.steps) == {*refine.STEPS, "renders"}
    assert 0 < sum(ref.steps[s] for s in refine.STEPS) <= ref.seconds + 1e-3
    assert 1 <= ref.steps["renders"] <= 1 + rounds.iterations
    # without render rounds (`cpu`) NPR renders nothing, and lands from the anchors alone
    assert rc.iterations == 0
    ref0, _ = refine.refine_query(renderer, index, query, K, R0, c0, rc)
    assert ref0.refined and ref0.steps["renders"] == 0 and ref0.steps["render"] == 0
    # the joint PnP used the matches of at least one and at most every anchor it was given
    assert 1 <= ref0.anchors <= rc.anchors + rc.retrieval
    assert geo.rotation_error_deg(ref0.R_world_from_cam_33, R) < 0.5


def test_a_corrupted_index_file_is_detected_and_rebuilt(roots):
    data, art = roots
    task = pipeline.BuildAnchorIndex(scene="demo")
    assert luigi.build([task], local_scheduler=True, log_level="WARNING")
    points = task.artifact_dir / "anchor_points.parquet"
    want = _sha256(points)
    desc = task.artifact_dir / "descriptors.npy"
    blob = bytearray(desc.read_bytes())
    blob[-1] ^= 0xFF  # one descriptor byte flipped: still a loadable array
    desc.write_bytes(bytes(blob))
    luigi.task_register.Register.clear_instance_cache()
    again = pipeline.BuildAnchorIndex(scene="demo")
    assert luigi.build([again], local_scheduler=True, log_level="WARNING")
    assert again.artifact_dir == task.artifact_dir
    broken = list(task.stage_dir.glob(f".broken-{task.version()}-*"))
    assert len(broken) == 1  # the corrupted version moved aside, not deleted
    assert _sha256(points) == want  # rebuilt to the same index
    assert _sha256(desc) != _sha256(broken[0] / "descriptors.npy")


def test_an_index_of_one_matcher_is_refused_by_npr_set_to_the_other():
    index, K, renderer, rc = room_index()
    query = np.zeros((H, W, 3), np.uint8)
    other = dataclasses.replace(rc, matcher="xfeat")
    with pytest.raises(ValueError, match="built with the 'sift' matcher; NPR is set to 'xfeat'"):
        refine.refine_query(renderer, index, query, K, *index_pose(index, 0), other)
    with pytest.raises(ValueError, match="matcher 'orb'"):
        refine.RefineConfig(matcher="orb")


def index_pose(index, j):
    return index.R_N33[j], index.centres_N3[j]


def epipolar_px(K_33, frame_a, frame_b, uv_a, uv_b):
    """Distances (pixels) of uv_b from the epipolar lines of uv_a, from the frames' poses."""
    R = frame_b.R_world_from_cam_33.T @ frame_a.R_world_from_cam_33  # b from a
    t = frame_b.R_world_from_cam_33.T @ (frame_a.centre_3 - frame_b.centre_3)
    Ki = np.linalg.inv(K_33)
    F = Ki.T @ geo.skew(t) @ R @ Ki
    lines = np.c_[uv_a, np.ones(len(uv_a))] @ F.T
    return np.abs((lines * np.c_[uv_b, np.ones(len(uv_b))]).sum(1)) / np.linalg.norm(
        lines[:, :2], axis=1
    )


def test_every_matcher_matches_real_frames_along_their_epipolar_lines():
    """Every matcher's matches between neighbouring fox frames (known poses, 384 px): most
    lie within 1 px of the epipolar line the poses give; XFeat's keypoints sit on whole
    pixels, so its matches (mutual nearest neighbours or LighterGlue) are the less precise."""
    frames_ = datasets.load_scene(shared_scene("fox")).frames[:2]
    (a_img, K), (b_img, _) = (datasets.working_image(f, 384) for f in frames_)
    med = {}
    for matcher in refine.MATCHERS:
        rc = refine.RefineConfig(matcher=matcher)
        (ua, da), (ub, db) = matching.extract(a_img, rc), matching.extract(b_img, rc)
        p = matching.match(matching.Features(ua, da), matching.Features(ub, db), rc)
        e = epipolar_px(K, *frames_, ua[p[:, 0]], ub[p[:, 1]])
        assert len(p) > 200 and np.mean(e < 1.0) > 0.5, (matcher, len(p), np.median(e))
        med[matcher] = np.median(e)
    assert med["sift"] < med["xfeat"]


class CountingRetrieval:
    """An index whose retrievals are counted."""

    def __init__(self, index):
        self.index, self.calls = index, 0

    def __getattr__(self, name):
        return getattr(self.index, name)

    def retrieve(self, *args):
        self.calls += 1
        return self.index.retrieve(*args)


def test_retrieval_runs_only_where_the_nearest_anchors_are_weak():
    """With `retrieve_below`, a query whose estimate is near the truth is refined from the
    anchors nearest it without retrieval; one turned around (its nearest frames see other
    walls) still retrieves the frames that see what it sees, and lands."""
    index, K, renderer, rc = room_index()
    rc = dataclasses.replace(rc, iterations=0, retrieve_below=30)
    R, c = demo.trajectory(np.random.default_rng(4), 24, phase=0.07, radius=0.62, height=1.25)[5]
    query = (renderer.render_image(K, R, c, W, H)[0] * 255).round().astype(np.uint8)
    near = CountingRetrieval(index)
    R0 = R @ geo.rotation_from_axis_angle(np.deg2rad(3) * np.array([0.6, 0.8, 0.0]))
    ref, _ = refine.refine_query(renderer, near, query, K, R0, c + [0.03, -0.04, 0.0], rc)
    assert ref.refined and ref.inliers >= 30 and near.calls == 0
    assert geo.rotation_error_deg(ref.R_world_from_cam_33, R) < 0.5
    turned = CountingRetrieval(index)
    R1 = geo.rotation_from_axis_angle(np.deg2rad(180) * np.array([0.0, 0.0, 1.0])) @ R
    ref, _ = refine.refine_query(renderer, turned, query, K, R1, np.array([-c[0], -c[1], c[2]]), rc)
    assert turned.calls == 1 and ref.refined, ref.note
    assert geo.rotation_error_deg(ref.R_world_from_cam_33, R) < 0.5


def test_visual_words_rank_the_frame_a_query_shares_descriptors_with_first():
    """Frames made of descriptors about their own few of 40 well-apart centres: a query of
    one frame's centres (new noise, a fifth of its descriptors foreign) is most like that
    frame by its bag of words."""
    rng = np.random.default_rng(0)
    centres = rng.normal(size=(40, 32)) * 10
    own = [rng.choice(40, 6, replace=False) for _ in range(12)]

    def descs(ids, n=60):
        return centres[rng.choice(ids, n)] + rng.normal(size=(n, 32))

    words = anchors.VisualWords.of([descs(ids) for ids in own], words=40)
    assert words.frames_NW.shape == (12, 40)
    np.testing.assert_allclose(np.linalg.norm(words.frames_NW, axis=1), 1, atol=1e-5)
    for j, ids in enumerate(own):
        query = np.concatenate([descs(ids, 40), descs(rng.choice(40, 3), 10)])
        assert np.argmax(words.frames_NW @ words.bag(query)) == j


def test_a_shortlisted_retrieval_matches_only_the_shortlist_and_finds_the_same_frames():
    """Over a short list of 6 of the room's 24 frames, retrieval matches 6 frames a query and
    puts first the frames that matching every frame puts first."""
    index, K, renderer, rc = room_index()
    every = dataclasses.replace(rc, retrieval_shortlist=0)
    short = dataclasses.replace(rc, retrieval_shortlist=6)
    assert index.prepare(short).words.frames_NW.shape[0] == 24
    path = demo.trajectory(np.random.default_rng(4), 24, phase=0.07, radius=0.62, height=1.25)
    for R, c in path[::4]:
        query = (renderer.render_image(K, R, c, W, H)[0] * 255).round().astype(np.uint8)
        feats = matching.features(query, rc.sift_contrast)
        with work.measure() as counts:
            found = index.retrieve(feats, short)
        assert counts[work.PAIRS_MATCHED] == 6
        assert found == index.retrieve(feats, every)


def test_batched_retrieval_votes_count_what_the_ratio_test_keeps():
    """`ratio_votes` over the room's frames, in groups of a few frames, gives each frame the
    number of matches that OpenCV's matcher with Lowe's ratio test keeps; a frame of one
    descriptor or none gets no vote, and a query descriptor with two equally near
    descriptors in a frame fails the test there."""
    index, K, renderer, rc = room_index()
    R, c = demo.trajectory(np.random.default_rng(4), 24, phase=0.07, radius=0.62, height=1.25)[9]
    query = (renderer.render_image(K, R, c, W, H)[0] * 255).round().astype(np.uint8)
    q = matching.features(query, rc.sift_contrast).desc
    descs = [a.desc_ND for a in index.frames]
    twice = np.concatenate([q[:5], q[:5]])  # q[:5] each at distance 0 twice: no vote
    descs += [q[:1], q[:0], twice, np.concatenate([twice, q[5:9]])]
    expected = [len(matching.ratio_pairs(q, d, rc.ratio)) for d in descs]
    assert max(expected[:24]) > 40 and expected[-4:-1] == [0, 0, 0] and expected[-1] >= 4
    got = matching.ratio_votes(q, descs, rc.ratio, chunk=5 * 200 * len(q))
    assert got.tolist() == expected
