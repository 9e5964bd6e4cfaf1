"""Every reader on tiny fixtures with known poses, the real scenes, bad input, the demo."""

import dataclasses
import fcntl
import json
import subprocess
import sys
import time
from pathlib import Path

import cv2
import luigi
import numpy as np
import pytest

import data_contracts as dc
from nacr_core import datasets, demo
from nacr_core import geometry as geo
from tests.conftest import shared_scene

W, H = 40, 30


def fmt(values) -> str:
    return " ".join(f"{float(x):.17g}" for x in values)


K = geo.intrinsics_matrix(50.0, 52.0, 19.5, 15.25)


def poses(n=5, seed=0):
    rng = np.random.default_rng(seed)
    return [(geo.rotation_from_quat(rng.normal(size=4)), rng.uniform(-1, 1, 3)) for _ in range(n)]


def write_img(path: Path, seed=0):
    path.parent.mkdir(parents=True, exist_ok=True)
    img = np.random.default_rng(seed).integers(0, 255, (H, W, 3), dtype=np.uint8)
    cv2.imwrite(str(path), img)


def write_ace(d: Path, ps, focal_only=False):
    for i, (R, c) in enumerate(ps):
        split = "test" if i == 0 else "train"
        write_img(d / split / "rgb" / f"f{i:03d}.color.png", i)
        (d / split / "poses").mkdir(parents=True, exist_ok=True)
        (d / split / "calibration").mkdir(parents=True, exist_ok=True)
        np.savetxt(d / split / "poses" / f"f{i:03d}.pose.txt", geo.make_4x4(R, c))
        np.savetxt(
            d / split / "calibration" / f"f{i:03d}.calibration.txt", [K[0, 0]] if focal_only else K
        )


def write_colmap(d: Path, ps, model="PINHOLE", params=None):
    (d / "sparse" / "0").mkdir(parents=True)
    params = params or [K[0, 0], K[1, 1], K[0, 2], K[1, 2]]
    (d / "sparse/0/cameras.txt").write_text(f"1 {model} {W} {H} {fmt(params)}\n")
    lines = []
    for i, (R, c) in enumerate(ps):
        R_cw, t_cw = geo.invert_rt(R, c)
        q = geo.quat_from_rotation(R_cw)
        lines.append(f"{i + 1} {fmt(q)} {fmt(t_cw)} 1 f{i:03d}.png")
        lines.append("")
        write_img(d / "images" / f"f{i:03d}.png", i)
    (d / "sparse/0/images.txt").write_text("\n".join(lines) + "\n")
    (d / "sparse/0/points3D.txt").write_text("")


def write_transforms(d: Path, ps, dist=None):
    frames = []
    for i, (R, c) in enumerate(ps):
        T = geo.make_4x4(R @ np.diag([1.0, -1, -1]), c)  # OpenCV -> OpenGL camera axes
        frames.append({"file_path": f"images/f{i:03d}.png", "transform_matrix": T.tolist()})
        write_img(d / "images" / f"f{i:03d}.png", i)
    meta = {
        "w": W,
        "h": H,
        "fl_x": K[0, 0],
        "fl_y": K[1, 1],
        "cx": K[0, 2],
        "cy": K[1, 2],
        "frames": frames,
        **(dist or {}),
    }
    (d / "transforms.json").write_text(json.dumps(meta))


def write_llff(d: Path, ps):
    rows = []
    for i, (R, c) in enumerate(ps):
        M = np.concatenate(
            [
                np.stack([R[:, 1], R[:, 0], -R[:, 2]], 1),
                c[:, None],
                np.array([[H], [W], [K[0, 0]]]),
            ],
            1,
        )
        rows.append(np.concatenate([M.ravel(), [0.1, 10.0]]))
        write_img(d / "images" / f"f{i:03d}.png", i)
    np.save(d / "poses_bounds.npy", np.array(rows))


def write_middlebury(d: Path, ps):
    lines = [str(len(ps))]
    for i, (R, c) in enumerate(ps):
        R_cw, t_cw = geo.invert_rt(R, c)
        vals = [*K.ravel(), *R_cw.ravel(), *t_cw]
        lines.append(f"f{i:03d}.png " + fmt(vals))
        write_img(d / f"f{i:03d}.png", i)
    (d / "scene_par.txt").write_text("\n".join(lines) + "\n")


WRITERS = {
    "ace": write_ace,
    "colmap": write_colmap,
    "transforms": write_transforms,
    "llff": write_llff,
    "middlebury": write_middlebury,
}


@pytest.mark.parametrize("layout", sorted(WRITERS))
def test_reader_recovers_known_poses_and_intrinsics(tmp_path, layout):
    ps = poses()
    WRITERS[layout](tmp_path, ps)
    scene = datasets.load_scene(tmp_path)
    assert scene.layout == layout
    by_name = {f.image_path.name.split(".")[0]: f for f in scene.frames}
    for i, (R, c) in enumerate(ps):
        f = by_name[f"f{i:03d}"]
        assert np.allclose(f.R_world_from_cam_33, R, atol=1e-6)
        assert np.allclose(f.centre_3, c, atol=1e-6)
        if layout != "llff":  # LLFF has one focal and a centred principal point
            assert np.allclose(f.K_33, K, atol=1e-9)
    assert [f.split for f in sorted(scene.frames, key=lambda f: f.image_path.name)][0] == "test"


def test_ace_single_focal_calibration(tmp_path):
    write_ace(tmp_path, poses(), focal_only=True)
    f = datasets.load_scene(tmp_path).frames[0]
    assert np.allclose(f.K_33, geo.intrinsics_matrix(50, 50, W / 2, H / 2))


def test_two_formats_ingest_to_the_same_poses(tmp_path, roots):
    from tasks.ingest import IngestScene

    data, _ = roots
    ps = poses(9, seed=4)
    write_colmap(data / "a", ps)
    write_middlebury(data / "b", ps)
    tables = []
    for name in "ab":
        t = IngestScene(scene=name)
        assert luigi.build([t], local_scheduler=True, log_level="WARNING")
        tables.append(dc.read_table(t.artifact_dir / "frames.parquet", dc.FRAMES))
    for col in (*dc.QUAT, *dc.CENTRE, "fx", "cx"):
        assert np.allclose(
            tables[0].column(col).to_numpy(), tables[1].column(col).to_numpy(), atol=1e-6
        )
    assert tables[0].column("split").to_pylist() == tables[1].column("split").to_pylist()


def test_distortion_is_removed_on_ingest(tmp_path):
    """A distorted image of a dot, once undistorted, shows it where the undistorted image's
    pinhole intrinsics project it, and a white photograph undistorts to white everywhere:
    no border pixel is left without a source pixel."""
    dist = {"k1": -0.3, "k2": 0.08, "p1": 0.001, "p2": -0.001}
    write_transforms(tmp_path, poses(2), dist)
    # Draw a dot at a known undistorted location, but distorted, into image 0.
    u0, v0 = 5.5, 4.5  # near the corner, where the distortion moves pixels most
    xn = np.array([[(u0 - K[0, 2]) / K[0, 0], (v0 - K[1, 2]) / K[1, 1], 1.0]])
    pd, _ = cv2.projectPoints(
        xn, np.zeros(3), np.zeros(3), K, np.array([dist[k] for k in ("k1", "k2", "p1", "p2")])
    )
    img = np.zeros((H * 4, W * 4, 3), np.uint8)  # draw at 4x for sub-pixel accuracy
    cv2.circle(img, tuple(np.round(pd[0, 0] * 4).astype(int)), 4, (255, 255, 255), -1)
    cv2.imwrite(
        str(tmp_path / "images/f000.png"), cv2.resize(img, (W, H), interpolation=cv2.INTER_AREA)
    )
    scene = datasets.load_scene(tmp_path)
    f = [f for f in scene.frames if f.image_path.name == "f000.png"][0]
    assert f.distortion is not None
    out = datasets.load_image(f).astype(float).sum(2)
    vv, uu = np.mgrid[:H, :W] + 0.5
    centroid = np.array([(out * uu).sum(), (out * vv).sum()]) / out.sum()
    K_new = datasets.pinhole_K(f)
    expect = (K_new @ xn[0])[:2]
    assert np.linalg.norm(expect - [u0, v0]) > 0.5  # the new intrinsics moved the dot
    err = np.linalg.norm(centroid - expect)
    assert err < 0.3
    white = np.full((H, W, 3), 255, np.uint8)
    cv2.imwrite(str(tmp_path / "images/f001.png"), white)
    g = [f for f in scene.frames if f.image_path.name == "f001.png"][0]
    pincushion = dataclasses.replace(g, distortion=np.array([0.2, 0.0, 0.0, 0.0]))
    for frame in (g, pincushion):
        assert datasets.load_image(frame).min() == 255
    # at the photograph's own K, a pincushion camera's border would be left black
    assert cv2.undistort(white, K, pincushion.distortion).min() < 128
    raw = cv2.imread(str(f.image_path)).astype(float).sum(2)
    raw_c = np.array([(raw * uu).sum(), (raw * vv).sum()]) / raw.sum()
    assert np.linalg.norm(raw_c - [u0, v0]) > 3 * err  # the test would catch a no-op


def test_only_a_distorted_scene_keys_its_version_by_the_undistortion(roots):
    """The undistortion to `pinhole_K` changed a distorted scene's images and nothing else:
    its ingest re-keys, a pinhole scene's keeps its version."""
    from tasks.ingest import IngestScene

    data, _ = roots
    write_transforms(data / "plain", poses(4))
    write_transforms(data / "lens", poses(4), {"k1": 0.1, "k2": 0.0, "p1": 0.0, "p2": 0.0})
    plain, lens = (IngestScene(scene=n).fingerprint() for n in ("plain", "lens"))
    assert "undistortion" not in plain and lens["undistortion"] == "pinhole_K"


def test_scene_name_lookup(tmp_path):
    (tmp_path / "wayspots_bears").mkdir()
    (tmp_path / "Chess").mkdir()
    assert datasets.resolve_scene_dir(tmp_path, "Bears").name == "wayspots_bears"
    assert datasets.resolve_scene_dir(tmp_path, "chess").name == "Chess"
    with pytest.raises(datasets.SceneError, match=r"no such scene.*Chess.*wayspots_bears"):
        datasets.resolve_scene_dir(tmp_path, "fire")


def _break(case: str, d: Path):
    if case == "missing folder":
        return
    write_ace(d, poses())
    p = sorted((d / "train" / "poses").glob("*.txt"))[1]
    if case == "empty image":
        sorted((d / "train/rgb").glob("*.png"))[0].write_bytes(b"")
    elif case == "unreadable image":
        sorted((d / "train/rgb").glob("*.png"))[0].write_bytes(b"not a png")
    elif case == "cut-short jpeg":  # OpenCV decodes it, the missing rows grey
        png = sorted((d / "train/rgb").glob("*.png"))[0]
        jpg = cv2.imencode(".jpg", cv2.imread(str(png)))[1].tobytes()
        png.unlink()
        png.with_suffix(".jpg").write_bytes(jpg[: len(jpg) // 2])
    elif case == "count mismatch":
        p.unlink()
    elif case == "non-orthonormal":
        T = np.loadtxt(p)
        T[0, 0] *= 1.5
        np.savetxt(p, T)
    elif case == "nan":
        T = np.loadtxt(p)
        T[1, 3] = np.nan
        np.savetxt(p, T)
    elif case == "bad focal":
        c = sorted((d / "train/calibration").glob("*.txt"))[0]
        np.savetxt(c, geo.intrinsics_matrix(-5, 50, 20, 15))
    elif case == "malformed pose":
        p.write_text("1 0 0\n0 1 0\n0 0 1\n")
    elif case == "unparsable calibration":
        sorted((d / "train/calibration").glob("*.txt"))[0].write_text("fx = 50\n")
    elif case == "principal point outside":
        c = sorted((d / "train/calibration").glob("*.txt"))[0]
        np.savetxt(c, geo.intrinsics_matrix(50, 50, 100, 15))
    elif case == "implausible focal":
        c = sorted((d / "train/calibration").glob("*.txt"))[0]
        np.savetxt(c, geo.intrinsics_matrix(0.5, 0.5, 20, 15))  # 2 atan(40) = 177.14 deg
    elif case == "too few frames":
        p.unlink()
        for kind in ("rgb", "calibration"):
            sorted((d / "train" / kind).glob("f002.*"))[0].unlink()
    elif case == "one point":
        for q in (d / "train" / "poses").glob("*.txt"):
            T = np.loadtxt(q)
            T[:3, 3] = [0.5, -0.25, 1.0]
            np.savetxt(q, T)
    elif case == "mixed sizes":
        img = np.zeros((W, W, 3), np.uint8)  # square among 4:3 frames
        cv2.imwrite(str(sorted((d / "train/rgb").glob("*.png"))[1]), img)


@pytest.mark.parametrize(
    "case,message",
    [
        ("missing folder", "no such scene"),
        ("empty image", "empty"),
        ("unreadable image", "cannot be decoded"),
        ("cut-short jpeg", r"rgb/f001.color.jpg: the JPEG is cut short"),
        ("count mismatch", "no partner: calibration/f002.calibration.txt, rgb/f002.color.png"),
        ("non-orthonormal", "not orthonormal"),
        ("nan", "NaN"),
        ("bad focal", "focal length must be positive"),
        ("malformed pose", "has 3 rows x 3 columns, expected 4 x 4"),
        ("unparsable calibration", r"f001.calibration.txt: cannot parse numbers"),
        ("principal point outside", r"principal point \(100, 15\) lies outside the 40x30"),
        ("implausible focal", r"f001.color.png: fx=0.5 px gives a 177.14 deg field of view"),
        ("too few frames", "3 mapping .* frames; NaCR maps scenes of at least 4"),
        ("one point", "every mapping camera sits at one point"),
        ("mixed sizes", r"more than one aspect ratio.*these do not: f002.color.png \(40x40\)"),
    ],
)
def test_bad_input_raises_and_leaves_no_artifact(roots, case, message):
    from tasks.ingest import IngestScene

    data, art = roots
    if case != "missing folder":
        _break(case, data / "bad")
    t = IngestScene(scene="bad")
    with pytest.raises(datasets.SceneError, match=message):
        t.run() if case != "missing folder" else t.version()
    assert not t.complete() if case != "missing folder" else True
    done = list(art.rglob("manifest.json")) if art.exists() else []
    assert done == []
    leftovers = (
        [p for p in art.rglob("*") if p.is_dir() and p.name.startswith(".tmp")]
        if art.exists()
        else []
    )
    assert leftovers == []


def test_real_temple_ring_bbox_projects_inside_every_image():
    scene = datasets.load_scene(shared_scene("temple_ring"))
    assert len(scene.frames) == 47 and len(scene.split("test")) == 6
    lo = np.array([-0.023121, -0.038009, -0.091940])
    hi = np.array([0.078626, 0.121636, -0.017395])
    corners = np.array(
        [[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
    )
    for f in scene.frames:
        Xc = (corners - f.centre_3) @ f.R_world_from_cam_33
        assert np.all(Xc[:, 2] > 0)
        uv = Xc @ f.K_33.T
        uv = uv[:, :2] / uv[:, 2:]
        assert np.all((uv >= 0) & (uv < [f.width, f.height]))


def test_real_fox_axes_meet_in_front_of_every_camera():
    scene = datasets.load_scene(shared_scene("fox"))
    assert len(scene.frames) == 67 and scene.frames[0].distortion is not None
    axes = np.array([f.R_world_from_cam_33[:, 2] for f in scene.frames])
    centres = np.array([f.centre_3 for f in scene.frames])
    p = geo.centre_from_rays(axes, np.cross(centres, axes))
    for f in scene.frames:
        assert (p - f.centre_3) @ f.R_world_from_cam_33[:, 2] > 0


def test_real_fox_frames_undistort_with_no_black_border():
    """fox's lens is pincushion at its top and bottom edges: at its own K the undistorted
    frame's outermost rows show no photograph (black); at `pinhole_K` every row does."""
    f = datasets.load_scene(shared_scene("fox")).frames[0]
    dist = np.asarray(f.distortion, dtype=np.float64)
    grey = datasets.load_image(f).mean(-1)
    own_K = cv2.undistort(datasets.read_source_rgb(f.image_path), f.K_33, dist).mean(-1)
    assert own_K[0].max() < 8 and own_K[-1].mean() < 60  # the border the fix removes
    rows, cols = grey.mean(1), grey.mean(0)
    assert min(rows[0], rows[-1], cols[0], cols[-1]) > 0.5 * np.median(grey)


def test_demo_is_deterministic_and_pixels_show_the_hit_surface(tmp_path):
    cfg = demo.DemoConfig(width=32, height=24, frames_per_sequence=3, query_frames=2)
    a = demo.generate(tmp_path / "a", cfg)
    b = demo.generate(tmp_path / "b", cfg)
    for pa in sorted(a.rglob("*.png")):
        pb = b / pa.relative_to(a)
        assert np.array_equal(cv2.imread(str(pa)), cv2.imread(str(pb)))
    scene = datasets.load_scene(a)
    assert len(scene.split("train")) == 6 and len(scene.split("test")) == 2
    rng = np.random.default_rng(0)
    for f in scene.frames:
        img = datasets.load_image(f)
        for _ in range(5):
            u, v = rng.integers(0, 32), rng.integers(0, 24)
            d = geo.cam_directions(np.array([[u + 0.5, v + 0.5]]), f.K_33) @ f.R_world_from_cam_33.T
            t, surf = demo.cast(f.centre_3[None], d)
            colour = demo.surface_colour(f.centre_3 + t[:, None] * d, surf, cfg.seed)[0]
            if f.split == "test":
                colour = np.clip(colour * np.array(demo.query_gain(cfg)), 0, 1)
            assert np.abs(img[v, u] / 255.0 - colour).max() <= 1 / 255 + 1e-9
    # the room is textured: neighbouring surfaces differ, images are not flat
    assert img.std() > 10


def test_more_demo_queries_are_new_poses_rendered_exactly_and_lit_as_the_queries(tmp_path):
    cfg = demo.DemoConfig(width=32, height=24, frames_per_sequence=3, query_frames=2)
    scene = datasets.load_scene(demo.generate(tmp_path / "demo", cfg))
    more = demo.more_queries(cfg, 4)
    assert len(more) == 4
    for (R, c, img), (R2, c2, img2) in zip(more, demo.more_queries(cfg, 4)):
        assert np.array_equal(img, img2) and np.array_equal(R, R2) and np.array_equal(c, c2)
        assert min(np.linalg.norm(f.centre_3 - c) for f in scene.frames) > 1e-6
        d = geo.cam_directions(np.array([[10.5, 7.5]]), demo.intrinsics(cfg)) @ R.T
        t, surf = demo.cast(c[None], d)
        colour = demo.surface_colour(c + t[:, None] * d, surf, cfg.seed)[0]
        colour = np.clip(colour * np.array(demo.query_gain(cfg)), 0, 1)
        assert np.abs(img[7, 10] / 255.0 - colour).max() <= 1 / 255 + 1e-9


def test_demo_with_another_config_is_regenerated(tmp_path):
    small = demo.DemoConfig(width=32, height=24, frames_per_sequence=3, query_frames=2)
    root = demo.generate(tmp_path / "demo", small)
    mtime = (root / "demo.json").stat().st_mtime_ns
    assert demo.generate(root, small) == root and (root / "demo.json").stat().st_mtime_ns == mtime
    big = demo.DemoConfig(width=40, height=30, frames_per_sequence=5, query_frames=2)
    demo.generate(root, big)  # e.g. the scene of another preset in the same data root
    scene = datasets.load_scene(root)
    assert len(scene.split("train")) == 10 and {(f.width, f.height) for f in scene.frames} == {
        (40, 30)
    }
    # nothing left aside but the (empty) generation lock
    assert sorted(p.name for p in tmp_path.iterdir()) == [".demo.lock", "demo"]


def test_concurrent_demo_generators_render_the_scene_once(tmp_path):
    # Two pipeline runs starting at once both find no demo. With the lock held here, both
    # generators start and wait; once it is released, one renders the scene and the other
    # finds it in place (before, the second moved the first's finished scene aside while
    # the first run was reading it).
    code = (
        "import logging, sys; from pathlib import Path; from nacr_core import demo; "
        "logging.basicConfig(level=logging.INFO); "
        "demo.generate(Path(sys.argv[1]), demo.DemoConfig(width=32, height=24, "
        "frames_per_sequence=3, query_frames=2))"
    )
    root = tmp_path / "demo"
    with open(tmp_path / ".demo.lock", "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        procs = [
            subprocess.Popen(
                [sys.executable, "-c", code, str(root)],
                cwd=Path(__file__).parents[1],
                stderr=subprocess.PIPE,
                text=True,
            )
            for _ in range(2)
        ]
        time.sleep(3)  # both past their imports, waiting on the lock
        assert [p.poll() for p in procs] == [None, None] and not root.exists()
        fcntl.flock(lock, fcntl.LOCK_UN)
    logs = [p.communicate(timeout=120)[1] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], logs
    assert sum("demo: rendered test/seq9" in log for log in logs) == 1, logs
    assert len(datasets.load_scene(root).split("train")) == 6
    assert sorted(p.name for p in tmp_path.iterdir()) == [".demo.lock", "demo"]


def _query_folder(d: Path, lines: str, names=("a.png", "b.png"), size=(80, 60)) -> Path:
    d.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    for n in names:
        cv2.imwrite(str(d / n), rng.integers(0, 255, (size[1], size[0], 3), dtype=np.uint8))
    (d / datasets.QUERY_INTRINSICS).write_text(lines)
    return d


def test_query_folder_reads_cameras_and_ingests_at_the_working_size(tmp_path):
    d = _query_folder(tmp_path / "q", "# name fx fy cx cy\na.png 70 71 40 30\n* 50 50 41 29\n")
    qs = datasets.read_query_folder(d)
    assert [f.frame_id for f in qs] == ["a", "b"] and {f.split for f in qs} == {"query"}
    np.testing.assert_array_equal(qs[0].K_33, geo.intrinsics_matrix(70, 71, 40, 30))
    np.testing.assert_array_equal(qs[1].K_33, geo.intrinsics_matrix(50, 50, 41, 29))
    assert np.isnan(qs[0].centre_3).all()  # poses are unknown
    out = tmp_path / "art"
    cols = datasets.ingest_queries(qs, out, datasets.IngestConfig(long_side=40))
    dc.write_table(cols, dc.QUERIES, out / "queries.parquet")
    fs = datasets.frame_set(dc.read_table(out / "queries.parquet", dc.QUERIES), out)
    assert fs.image(0).shape == (30, 40, 3) and list(fs.splits) == ["query", "query"]
    # half the size: every intrinsic halves (pixel centres at +0.5)
    np.testing.assert_allclose(fs.K_N33[0], geo.intrinsics_matrix(35, 35.5, 20, 15))
    assert fs.nerf_view(0)[0].shape == (30, 40, 3)  # no NeRF copy: the working image
    np.testing.assert_array_equal(fs.nerf_view(0)[1], fs.K_N33[0])


@pytest.mark.parametrize("nerf_side,size", [(60, (45, 60)), (500, (60, 80))])
def test_nerf_resolution_copy_has_its_own_intrinsics(tmp_path, nerf_side, size):
    """The NeRF-resolution copy: the source resized to nerf_long_side (never above the source
    size), with intrinsics that project a point where the source's do, scaled."""
    d = _query_folder(tmp_path / "q", "* 70 71 40 30\n", names=("a.png",))
    qs = datasets.read_query_folder(d)
    out = tmp_path / "art"
    cfg = datasets.IngestConfig(long_side=40, nerf_long_side=nerf_side)
    cols = datasets.ingest_queries(qs, out, cfg)
    dc.write_table(cols, dc.QUERIES, out / "queries.parquet")
    fs = datasets.frame_set(dc.read_table(out / "queries.parquet", dc.QUERIES), out)
    rgb, K = fs.nerf_view(0)
    assert rgb.shape[:2] == size
    s = size[1] / 80  # scale from the 80 x 60 source
    np.testing.assert_allclose(K, geo.intrinsics_matrix(70 * s, 71 * s, 40 * s, 30 * s))
    src = cv2.cvtColor(cv2.imread(str(d / "a.png")), cv2.COLOR_BGR2RGB)
    want = cv2.resize(src, (size[1], size[0]), interpolation=cv2.INTER_AREA)
    np.testing.assert_array_equal(rgb, want)
    assert fs.image(0).shape == (30, 40, 3)  # the working image is unchanged
    from tasks.nerf import training_views  # what FitNerf fits: the NeRF-resolution copy

    views = training_views(fs, [0])
    np.testing.assert_array_equal(views.images[0], rgb)
    np.testing.assert_array_equal(views.K[0], K)


@pytest.mark.parametrize(
    "lines,names,message",
    [
        (None, ("a.png",), "intrinsics.txt: missing"),
        ("a.png 70 71 40\n", ("a.png",), "line 1: expected 'name fx fy cx cy"),
        ("a.png 70 nan 40 30\n", ("a.png",), "line 1: expected"),
        ("a.png 0 70 40 30\n", ("a.png",), "positive focal"),
        ("a.png 70 70 40 30\n", ("a.png", "b.png"), r"b.png: no intrinsics"),
        ("a.png 70 70 40 30\nc.png 70 70 40 30\n", ("a.png",), r"not in .*\['c.png'\]"),
        ("a.png 70 70 40 30\na.png 1 1 1 1\n", ("a.png",), "line 2: a.png is given twice"),
        ("* 70 70 40 30\n", (), "no query images"),
    ],
)
def test_bad_query_folder_names_the_file_and_the_problem(tmp_path, lines, names, message):
    d = _query_folder(tmp_path / "q", lines or "", names)
    if lines is None:
        (d / datasets.QUERY_INTRINSICS).unlink()
    with pytest.raises(datasets.SceneError, match=message):
        datasets.read_query_folder(d)
    with pytest.raises(datasets.SceneError, match="does not exist"):
        datasets.read_query_folder(tmp_path / "nowhere")


@pytest.mark.parametrize("progressive", [False, True])
def test_a_cut_short_jpeg_query_is_refused_and_a_whole_one_read(tmp_path, progressive):
    d = _query_folder(tmp_path / "q", "* 70 70 40 30\n", names=())
    rng = np.random.default_rng(1)
    bgr = cv2.GaussianBlur(rng.integers(0, 255, (60, 80, 3), dtype=np.uint8), (5, 5), 0)
    flags = [cv2.IMWRITE_JPEG_PROGRESSIVE, int(progressive)]
    jpg = cv2.imencode(".jpg", bgr, flags)[1].tobytes()
    scans = jpg.count(b"\xff\xda")
    assert scans > 1 if progressive else scans == 1
    (d / "whole.jpg").write_bytes(jpg + b"\x00" * 64)  # bytes after the end-of-image marker
    (q,) = datasets.read_query_folder(d)
    want = cv2.imdecode(np.frombuffer(jpg, np.uint8), cv2.IMREAD_COLOR)
    np.testing.assert_array_equal(
        datasets.read_source_rgb(q.image_path), cv2.cvtColor(want, cv2.COLOR_BGR2RGB)
    )
    for cut in (0.5, 0.9):
        (d / "cut.jpg").write_bytes(jpg[: int(len(jpg) * cut)])
        assert cv2.imread(str(d / "cut.jpg")) is not None  # OpenCV alone takes it
        with pytest.raises(datasets.SceneError, match=r"cut.jpg: the JPEG is cut short"):
            datasets.read_query_folder(d)
        with pytest.raises(datasets.SceneError, match=r"cut.jpg: the JPEG is cut short"):
            datasets.read_source_rgb(d / "cut.jpg")


def test_demo_view_is_the_frame_as_stored_and_as_ingested(tmp_path):
    """demo.view at a frame's pose reproduces its image file and, shrunk, its working image."""
    cfg = demo.DemoConfig(width=48, height=36, frames_per_sequence=3, query_frames=2)
    root = demo.generate(tmp_path / "demo", cfg)
    assert demo.config_of(root) == cfg and demo.config_of(tmp_path) is None
    scene = datasets.load_scene(root)
    f = scene.frames[0]
    assert np.array_equal(demo.view(cfg, f.R_world_from_cam_33, f.centre_3), datasets.load_image(f))
    small, _ = datasets.working_image(f, 32)
    view = demo.view(cfg, f.R_world_from_cam_33, f.centre_3, small.shape[1::-1])
    assert np.array_equal(view, small)
    moved = demo.view(cfg, f.R_world_from_cam_33, f.centre_3 + [0.1, 0, 0], small.shape[1::-1])
    assert not np.array_equal(moved, small)


def _ingest(scene: str):
    """IngestScene run as the pipeline runs it; returns its manifest's figures and frames."""
    from tasks.ingest import IngestScene

    t = IngestScene(scene=scene)
    assert luigi.build([t], local_scheduler=True, log_level="WARNING")
    fs = datasets.frame_set(
        dc.read_table(t.artifact_dir / "frames.parquet", dc.FRAMES), t.artifact_dir
    )
    return dc.read_manifest(t.artifact_dir / "manifest.json")["figures"], fs


def test_every_image_format_and_suffix_case_is_read_and_other_files_listed(roots):
    data, _ = roots
    d = data / "formats"
    write_ace(d, poses(6))
    rgb = d / "train" / "rgb"
    for i, suffix in zip((1, 2, 3, 4), (".tif", ".JPG", ".Jpg", ".webp")):
        src = rgb / f"f{i:03d}.color.png"
        cv2.imwrite(str(src.with_suffix(suffix)), cv2.imread(str(src)))
        src.unlink()
    (rgb / "notes.txt").write_text("capture notes")
    figures, fs = _ingest("formats")
    assert len(fs) == 6 and figures["train_frames"] == 5
    assert figures["ignored_files"] == ["train/rgb/notes.txt"]


def test_grey_16_bit_and_rgba_images_follow_the_documented_rule(tmp_path):
    rng = np.random.default_rng(0)
    grey = rng.integers(0, 256, (H, W), dtype=np.uint8)
    cv2.imwrite(str(tmp_path / "grey.png"), grey)
    np.testing.assert_array_equal(
        datasets.read_source_rgb(tmp_path / "grey.png"), np.repeat(grey[..., None], 3, 2)
    )
    deep = rng.integers(0, 65536, (H, W, 3), dtype=np.uint16)
    deep[0, 0] = [0, 257 * 128, 65535]
    cv2.imwrite(str(tmp_path / "deep.png"), deep)
    out = datasets.read_source_rgb(tmp_path / "deep.png")
    np.testing.assert_array_equal(out, np.round(deep[..., ::-1] / 257).astype(np.uint8))
    assert out[0, 0].tolist() == [255, 128, 0]  # BGR on disk, RGB out
    bgra = rng.integers(0, 256, (H, W, 4), dtype=np.uint8)
    bgra[0, 0] = [10, 20, 30, 0]  # transparent: white
    bgra[0, 1] = [10, 20, 30, 255]  # opaque: as stored
    bgra[0, 2] = [0, 0, 0, 51]  # 20% black over white
    cv2.imwrite(str(tmp_path / "rgba.png"), bgra)
    out = datasets.read_source_rgb(tmp_path / "rgba.png")
    assert out[0, 0].tolist() == [255, 255, 255] and out[0, 1].tolist() == [30, 20, 10]
    assert out[0, 2].tolist() == [204, 204, 204]


def test_exif_orientation_is_ignored_and_reported(roots):
    from PIL import Image

    data, _ = roots
    d = data / "phone"
    write_ace(d, poses(6))
    src = sorted((d / "train" / "rgb").glob("*.png"))[0]
    stored = cv2.cvtColor(cv2.imread(str(src)), cv2.COLOR_BGR2RGB)
    exif = Image.Exif()
    exif[0x0112] = 6  # "rotate 90 CW to display"
    jpg = src.with_suffix(".jpg")
    Image.fromarray(stored).save(jpg, quality=100, exif=exif)
    src.unlink()
    assert datasets.exif_orientation(jpg) == 6
    figures, fs = _ingest("phone")
    assert figures["exif_orientation_ignored"] == ["train/f001.color"]
    i = fs.frame_ids.index("train/f001.color")
    assert fs.image(i).shape == (48, 64, 3)  # landscape as stored (tiny: 64 px), not turned
    want = cv2.cvtColor(
        cv2.imread(str(jpg), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION), cv2.COLOR_BGR2RGB
    )
    frame = next(f for f in datasets.load_scene(d).frames if f.frame_id == "train/f001.color")
    np.testing.assert_array_equal(datasets.load_image(frame), want)


@pytest.mark.parametrize(
    "layout,edit,message",
    [
        ("transforms", lambda m: m["frames"][1].pop("file_path"), "frame 1 has no file_path"),
        (
            "transforms",
            lambda m: m["frames"][2].pop("transform_matrix"),
            "frame 2 has no transform_matrix",
        ),
        (
            "transforms",
            lambda m: m["frames"][0].update(transform_matrix=[["a"] * 4] * 4),
            "frame 0 transform_matrix is not numeric",
        ),
        ("middlebury", None, r"line 3 \(f001.png\): a field is not a number"),
    ],
)
def test_malformed_fields_name_the_file_and_the_field(roots, layout, edit, message):
    from tasks.ingest import IngestScene

    data, _ = roots
    d = data / "bad"
    WRITERS[layout](d, poses(6))
    if layout == "transforms":
        meta = json.loads((d / "transforms.json").read_text())
        edit(meta)
        (d / "transforms.json").write_text(json.dumps(meta))
    else:
        lines = (d / "scene_par.txt").read_text().splitlines()
        lines[2] = lines[2].replace(lines[2].split()[5], "x1.0", 1)
        (d / "scene_par.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(datasets.SceneError, match=message):
        IngestScene(scene="bad").run()


def test_ace_files_pair_by_name_not_by_order(tmp_path):
    ps = poses(6)
    write_ace(tmp_path, ps)
    # names that sort differently in each folder still pair by frame
    rgb = tmp_path / "train" / "rgb"
    (rgb / "f003.color.png").rename(rgb / "f003.zz.png")
    scene = datasets.read_ace(tmp_path)
    for f in scene.frames:
        i = int(f.frame_id.split("/")[1][1:4])
        np.testing.assert_allclose(f.centre_3, ps[i][1], atol=1e-12)


@pytest.mark.parametrize(
    "lines,message",
    [
        ("* 70 70 90 30\n", r"a.png \(intrinsics from .*\): principal point \(90, 30\) lies "),
        ("* 70 70 40 -2\n", "principal point"),
        ("* 0.01 0.01 40 30\n", "fx=0.01 px gives a 179.97 deg field of view over 80 px"),
        ("* 5000 5000 40 30\n", "fx=5000 px gives a 0.92 deg field of view"),
    ],
)
def test_implausible_query_intrinsics_are_refused(tmp_path, lines, message):
    d = _query_folder(tmp_path / "q", lines, ("a.png",))
    with pytest.raises(datasets.SceneError, match=message):
        datasets.read_query_folder(d)


def test_a_demo_of_another_preset_is_regenerated_by_ingest(roots):
    data, _ = roots
    other = demo.DemoConfig(width=48, height=36, frames_per_sequence=6, query_frames=2)
    demo.generate(data / "demo", other)
    from nacr_core import presets

    tiny = presets.resolve("tiny", "demo", demo.DemoConfig)
    figures, fs = _ingest("demo")
    assert demo.config_of(data / "demo") == tiny
    assert figures["train_frames"] == tiny.mapping_sequences * tiny.frames_per_sequence
