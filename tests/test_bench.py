"""The benchmark harness on a tiny setting: every promised column is present and finite."""

import json
import math
from pathlib import Path

import numpy as np
import pytest

from bench import fit, nerf, npr, run
from tasks.common import seed_of


def test_bench_harness_smoke(tmp_path, monkeypatch):
    monkeypatch.setenv("NACR_PRESET", "tiny")
    rows = run.main(
        ["--scenes", "demo", "--preset", "tiny", "--ablations", "--scaling", "--out", str(tmp_path)]
        + ["--scaling-factors", "1", "2", "--scaling-map-only", "4"]
    )
    solver = [r for r in rows if r["bench"] == "solver"][0]
    assert solver["rays"] == 972 and solver["median_ms"] > 0
    scene = [r for r in rows if r["bench"] == "scene"][0]
    timed = [f"{s}_s" for s in run.STAGES] + [f"{s}_peak_mb" for s in run.STAGES]
    for key in [
        "heldout_psnr",
        "map_s",
        "map_peak_mb",
        "sift_map_s",
        "sift_points",
        *timed,
        "crr_seconds_per_query",
        "npr_seconds_per_query",
        "sift_seconds_per_query",
    ]:
        assert isinstance(scene[key], (int, float)) and math.isfinite(scene[key]), key
    for method in ("crr", "npr", "sift"):
        for k in run.METRIC_KEYS:
            # accuracy figures are finite numbers, or None where every query failed
            v = scene[f"{method}_{k}"]
            assert v is None or math.isfinite(v), (method, k, v)
    assert scene["map_peak_mb"] >= scene["FitNerf_peak_mb"] > 50
    ablations = [r for r in rows if r["bench"] == "ablation"]
    assert [r["variant"] for r in ablations] == list(run.ABLATIONS)
    for r in ablations:
        assert r["crr_seconds_per_query"] > 0 and r["wall_s"] >= 0
        for k in run.METRIC_KEYS:
            v = r[f"crr_{k}"]
            assert v is None or math.isfinite(v), (r["variant"], k, v)
    scaling = [r for r in rows if r["bench"] == "scaling"]
    assert [r["factor"] for r in scaling] == [1, 2, 4]
    assert [r["mapping_frames"] for r in scaling] == [
        scaling[0]["mapping_frames"] * f for f in (1, 2, 4)
    ]
    for r in scaling:
        assert r["map_s"] > 0 and r["map_peak_mb"] > 50
        assert math.isfinite(r["time_ratio"]) and math.isfinite(r["memory_ratio"])
        assert r["IngestScene_images_read"] > 0 and r["FitNerf_mb"] > 0
    # 1x and 2x end to end (1x: the scene row's own map), 4x mapped only
    assert scaling[0]["npr_median_rot_deg"] == scene["npr_median_rot_deg"]
    # the same map's stages, though the ablations built other Stage-1 versions since
    assert scaling[0]["map_s"] == scene["map_s"]
    assert scaling[0]["TrainStage1_s"] == scene["TrainStage1_s"]
    assert "npr_seconds_per_query" in scaling[1] and "npr_seconds_per_query" not in scaling[2]

    # bench.nerf on that map's NeRF: a row per held-out view and their summary, whose
    # mean PSNR is FitNerf's own held-out figure; then the pixels by the mapping views that
    # see them, whose squared errors pool to the views' (all of one size)
    rows = nerf.main(
        ["--out", str(tmp_path), "--scenes", "demo", "--preset", "tiny", "--appearance"]
        + ["--coverage"]
    )
    held = [r for r in rows if "share" not in r]
    cover = [r for r in rows if "share" in r]
    assert sum(r["share"] for r in cover) == pytest.approx(1.0)
    pooled = sum(r["share"] * 10 ** (-r["psnr"] / 10) for r in cover)
    assert pooled == pytest.approx(np.mean([10 ** (-r["psnr"] / 10) for r in held[:-1]]))
    assert [r["view"] for r in held][-1] == "all" and len(held) == 1 + 4
    assert all(math.isfinite(r["psnr_right_fitted_code"]) for r in held)
    assert held[-1]["psnr"] == pytest.approx(scene["heldout_psnr"], rel=1e-6)
    assert held[-1]["depth_points"] == sum(r["depth_points"] for r in held[:-1])

    # bench.nerf --fit with the preset's config and FitNerf's own seed fits FitNerf's NeRF
    # again, so its figures are FitNerf's; another variant runs under its own label
    import pipeline

    with run.roots(tmp_path / "data", tmp_path / "artifacts", "tiny"):
        fit_task = pipeline.FitNerf(scene="demo")
        nerf_seed = seed_of(fit_task.version())
        fitted = run.stage_manifests(fit_task, ["FitNerf"])["FitNerf"]["figures"]
    variants = ["--fit", "{}", "--fit", json.dumps({"steps": 7})]
    again, fewer = nerf.main(
        ["--out", str(tmp_path), "--scenes", "demo", "--preset", "tiny", *variants]
        + ["--seed", str(nerf_seed)]
    )
    for k in ("heldout_psnr", "heldout_psnr_fitted_code", "heldout_depth_err_rel", "steps"):
        assert again[k] == fitted[k], k
    # a NeRF of a few steps may end its rays anywhere: the figure's value is test_nerf's
    assert fitted["depth_keypoints"] > 0 and 0 <= fitted["keypoint_depth_err_rel"] < math.inf
    assert again["keypoint_depth_err_rel"] == fitted["keypoint_depth_err_rel"]
    assert json.loads(fewer["variant"]) == {"steps": 7} and fewer["steps"] == 7
    assert fewer["heldout_psnr"] != fitted["heldout_psnr"]
    assert again["fit_s"] > 0 and again["peak_mb"] > 50

    # bench.npr with the preset's settings on that map reproduces RefinePoses' figures (the
    # same NeRF, CRR poses and seeded PnP); a second variant runs beside it under its label
    variants = ["--variant", "{}", "--variant", json.dumps({"anchors": 0, "retrieval": 0})]
    more = ["--more-queries", "3", "--start-error", "2", "0.02"]
    base, bare = npr.main(
        ["--out", str(tmp_path), "--scenes", "demo", "--preset", "tiny", *variants, *more]
    )
    # and NPR on 3 queries the scene lacks, from poses 2 degrees and 0.02 of the scale off
    assert base["more_queries"] == 3 and 0 <= base["more_within_1deg"] <= 1
    assert base["more_seconds_per_query"] > 0
    assert base["more_median_rot_deg"] >= 0 and base["more_median_trans_rel"] >= 0
    per_query = [math.inf if r is None else r for r in base["more_per_query_rot_deg"]]
    assert sorted(per_query)[1] == pytest.approx(base["more_median_rot_deg"], abs=1e-4)
    assert base["queries"] == bare["queries"] > 0
    assert base["median_rot_deg"] == scene["npr_median_rot_deg"]
    assert base["median_trans_rel"] == scene["npr_median_trans_rel"]
    assert json.loads(bare["variant"]) == {"anchors": 0, "retrieval": 0}
    # its cost split: the steps add up to no more than the query's seconds; the index's
    # build time and size come from the BuildAnchorIndex artifact
    steps = sum(base[f"{s}_s"] for s in ("features", "matching", "pnp", "render"))
    assert 0 < steps <= base["seconds_per_query"] and base["median_inliers"] >= 0
    assert base["index_s"] > 0 and base["index_mb"] > 0
    index_dir = tmp_path / "artifacts" / "demo" / "BuildAnchorIndex" / "latest"
    figures = json.loads((index_dir / "manifest.json").read_text())["figures"]
    assert base["anchor_points"] == bare["anchor_points"] == figures["points"]

    # bench.fit: Stage 1 alone with the preset's settings and TrainStage1's own seed trains
    # the map's Stage 1 again, so its figures are those of TrainStage1's regressor
    with run.roots(tmp_path / "data", tmp_path / "artifacts", "tiny"):
        seed = seed_of(pipeline.TrainStage1(scene="demo").version())
    common = ["--out", str(tmp_path), "--scenes", "demo", "--preset", "tiny", "--frames", "5"]
    (stored,) = fit.main([*common, "--stage", "TrainStage1"])
    (again,) = fit.main([*common, "--train", "{}", "--seed", str(seed)])
    (other,) = fit.main([*common, "--train", "{}", "--seed", str(seed + 1)])
    figures = ["mapping_patch_dir_err_deg", "mapping_rot_deg", "mapping_trans_rel"]
    figures += ["query_rot_deg", "query_trans_rel"]
    assert stored["mapping_frames"] == 5 and stored["queries"] == base["queries"]
    assert [stored[k] for k in figures] == [again[k] for k in figures]
    # the nearest mapping pose's error depends on the poses alone
    near = ["nearest_rot_deg", "nearest_trans_rel"]
    assert [stored[k] for k in near] == [other[k] for k in near]
    assert all(math.isfinite(stored[k]) and stored[k] > 0 for k in near)
    # (at this tiny setting every pose may fail; the patch directions' error is a number)
    assert math.isfinite(stored["mapping_patch_dir_err_deg"])
    assert stored["mapping_patch_dir_err_deg"] != other["mapping_patch_dir_err_deg"]

    # backbones and seeds side by side: one row each, with recalls, CRR time and memory
    xfeat = json.dumps({"backbone": "xfeat", "trainable_blocks": 1})
    rows = fit.main(
        [
            *common,
            "--train",
            '{"steps": 4}',
            "--seed",
            "0",
            "--seed",
            "1",
            "--regressor",
            "{}",
            "--regressor",
            xfeat,
        ]
    )
    assert [r["variant"] for r in rows] == [
        f"stage1 {json.dumps({**reg, 'steps': 4}, sort_keys=True)} seed {seed}"
        for reg in ({}, json.loads(xfeat))
        for seed in (0, 1)
    ]
    assert len({r["mapping_patch_dir_err_deg"] for r in rows}) == 4
    for r in rows:
        assert 0 <= r["query_recall_2pct_2deg"] <= r["query_recall_5pct_5deg"] <= 1
        assert r["crr_s_per_query"] > 0 and r["train_s"] > 0 and r["train_peak_rss_mb"] > 50

    # --images nerf: at `tiny` the NeRF's copies are the working images, and the kept novel
    # views rendered again from their poses and codes are the stored ones, so Stage 1 on
    # them trains the same regressor
    with run.roots(tmp_path / "data", tmp_path / "artifacts", "tiny"):
        stage1 = pipeline.TrainStage1(scene="demo")
        fs, real, syn = stage1.data()
        real_n, syn_n = fit.at_nerf_resolution(stage1, fs, real, syn)
    assert len(syn_n.images) == len(syn.images) > 0
    for a, b in [(real.images, real_n.images), (syn.images, syn_n.images)]:
        assert all((x == y).all() for x, y in zip(a, b))
    assert (syn_n.K == syn.K).all() and (real_n.K == real.K).all()
    (working,), (at_nerf,) = (
        fit.main([*common, "--train", '{"steps": 4}', *images])
        for images in ([], ["--images", "nerf"])
    )
    assert [working[k] for k in figures] == [at_nerf[k] for k in figures]


def test_benches_skip_absent_scenes_and_say_so(tmp_path, monkeypatch, capsys):
    (tmp_path / "fox").mkdir()
    monkeypatch.setattr(run, "SHARED", tmp_path)
    assert run.present(["demo", "fox", "temple_ring", "demo_x16"]) == ["demo", "fox", "demo_x16"]
    assert run.data_root_for("demo_x16", Path("o")) == Path("o/data")
    assert run.data_root_for("fox", Path("o")) == tmp_path
    assert (
        capsys.readouterr().err == f"skipping temple_ring: {tmp_path / 'temple_ring'} is absent\n"
    )


def test_nearest_pose_summary_is_the_error_of_the_nearest_mapping_pose():
    """Queries made from mapping poses by a known turn and shift: a perfect retrieval returns
    those mapping poses, so its medians are the turn and the shift (over the scale)."""
    from types import SimpleNamespace

    import numpy as np

    from nacr_core import geometry as geo

    ang = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    centres = np.stack([np.cos(ang), np.sin(ang), np.zeros(12)], 1)  # scale 1 (radius)
    R = np.stack([geo.rotation_from_axis_angle([0, 0, a]) for a in ang])
    turns = np.deg2rad([1.0, 2.0, 3.0])
    shifts = [0.01, 0.02, 0.03]
    qR = [R[j] @ geo.rotation_from_axis_angle([t, 0, 0]) for j, t in zip((0, 4, 8), turns)]
    qc = [centres[j] + [0, 0, s] for j, s in zip((0, 4, 8), shifts)]
    fs = SimpleNamespace(
        frame_ids=[f"f{i}" for i in range(15)],
        R_N33=np.concatenate([R, qR]),
        centres_N3=np.concatenate([centres, qc]),
    )
    s = fit.nearest_pose_summary(fs, np.arange(12), np.arange(12, 15), 1.0)
    assert np.isclose(s["rot_deg"], 2.0) and np.isclose(s["trans_rel"], 0.02)


def test_followed_is_the_share_of_the_step_taken():
    import numpy as np

    src, true = np.zeros(3), np.array([2.0, 0.0, 0.0])
    assert fit.followed(src, src, true) == 0.0
    assert fit.followed(true, src, true) == 1.0
    # half way along, whatever the estimate does across the step
    assert fit.followed([1.0, 5.0, -3.0], src, true) == 0.5


def test_probe_summary_of_an_oracle_and_of_a_regressor_that_stays_at_the_source(monkeypatch):
    """With localize replaced by one that returns the probe's own pose, the errors are 0 and
    all of the move and turn is followed; by one that returns the unmoved mapping pose, the
    errors are the move (over the scale) and the turn, and nothing is followed."""
    from types import SimpleNamespace

    import numpy as np

    from nacr_core import demo
    from nacr_core import geometry as geo

    ang = np.linspace(0, 2 * np.pi, 6, endpoint=False)
    R = np.stack([geo.rotation_from_axis_angle([0, 0, a]) for a in ang])
    fs = SimpleNamespace(
        R_N33=R,
        centres_N3=np.stack([np.cos(ang), np.sin(ang), np.zeros(6)], 1),
        K_N33=np.stack([np.eye(3)] * 6),
        image=lambda i: np.zeros((6, 8, 3), np.uint8),
    )
    shown = []
    monkeypatch.setattr(demo, "view", lambda cfg, R, c, size: shown.append((R, c)) or size)

    def run(answer):
        def localize(model, img, K, scale, config, rng):
            assert tuple(img) == (8, 6)  # probed at the frame's working size
            R_, c_ = answer()
            return SimpleNamespace(R_world_from_cam_33=R_, centre_3=c_)

        monkeypatch.setattr(fit.localize, "localize", localize)
        return fit.probe_summary(None, fs, np.arange(6), 2.0, None, None, 0.1, 4.0)

    oracle = run(lambda: shown[-1])
    assert oracle["failed"] == 0 and oracle["probes"] == 6
    assert np.isclose(oracle["rot_deg"], 0, atol=1e-5) and np.isclose(oracle["trans_rel"], 0)
    assert np.isclose(oracle["move_followed"], 1) and np.isclose(oracle["turn_followed"], 1)
    sources = iter(range(6))

    def at_source():
        i = next(sources)
        return fs.R_N33[i], fs.centres_N3[i]

    stay = run(at_source)
    assert np.isclose(stay["rot_deg"], 4.0) and np.isclose(stay["trans_rel"], 0.1)
    assert np.isclose(stay["move_followed"], 0) and np.isclose(stay["turn_followed"], 0)


def test_hashgrid_bench_times_both_paths_and_finds_them_equal(capsys):
    from bench import hashgrid
    from nacr_core.nerf import encoding

    rows = hashgrid.main(["--preset", "tiny", "--repeats", "2"])
    paths = [r["path"] for r in rows]
    assert paths == (["cpp", "torch"] if encoding._kernel() is not None else ["torch"])
    for r in rows:
        assert r["fit step s"] > 0 and r["render 384x216 s"] > 0
        assert r["field forward ms"] > 0 and r["proposal 1 forward+backward ms"] > 0
    if len(rows) == 2:  # features, table gradients and losses: the same up to rounding
        assert 0 <= rows[0]["max difference"] <= 1e-6
    assert "| path |" in capsys.readouterr().out


def test_set_merges_settings_over_the_preset_for_the_run_alone():
    import copy

    import pipeline
    from nacr_core import nerf as nerf_core
    from nacr_core import presets

    def key(stage):
        return getattr(pipeline, stage)(scene="demo", preset="cpu").settings_key()

    before, keys = copy.deepcopy(presets.PRESETS), {s: key(s) for s in ("IngestScene", "FitNerf")}
    with run.preset_settings("cpu", {"nerf": {"depth_weight": 0.3}}):
        cfg = presets.resolve("cpu", "nerf", nerf_core.NerfConfig)
        # the one setting changes, the preset's others stay, and the stage it reaches re-keys
        assert (cfg.depth_weight, cfg.steps) == (0.3, before["cpu"]["nerf"]["steps"])
        assert key("FitNerf") != keys["FitNerf"] and key("IngestScene") == keys["IngestScene"]
    assert presets.PRESETS == before and key("FitNerf") == keys["FitNerf"]
    with pytest.raises(ValueError, match="components"), run.preset_settings("cpu", {"nerv": {}}):
        pass
    with pytest.raises(ValueError, match="no fields"):
        with run.preset_settings("cpu", {"nerf": {"depth_wieght": 0.3}}):
            pass
    assert presets.PRESETS == before
    # every component a preset sets can be set
    assert set().union(*presets.PRESETS.values()) <= set(run.config_classes())
