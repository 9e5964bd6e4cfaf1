"""The whole DAG on the demo scene at the seconds-scale `tiny` preset."""

import json
import os
import shutil
from pathlib import Path

import luigi
import numpy as np
import pytest

import data_contracts as dc
import pipeline
from tasks.common import frames
from tasks.localize import read_poses

STAGES = pipeline.STAGES


def test_evaluate_demo_end_to_end_then_rerun_is_a_no_op(roots):
    _, art = roots
    task = pipeline.EvaluateScene(scene="demo")
    assert luigi.build([task], local_scheduler=True, log_level="WARNING")
    for stage in STAGES:
        latest = art / "demo" / stage / "latest"
        assert (latest / "manifest.json").is_file(), stage
    m = json.loads((task.artifact_dir / "metrics.json").read_text())
    for method in ("crr", "npr"):
        assert m[method]["queries"] == 4
        for k in (
            "median_rot_deg",
            "median_trans",
            "median_trans_rel",
            "median_trans_along_rel",
            "recall_2pct_2deg",
            "recall_5pct_5deg",
            "recall_5cm_5deg",
            "seconds_per_query",
        ):
            assert k in m[method]
    # the status of every query is counted; NPR's medians over its refined queries alone
    # are those of the errors table's refined rows
    errors = dc.read_table(task.artifact_dir / "errors.parquet", dc.ERRORS).to_pylist()
    for method in ("crr", "npr"):
        rows = [r for r in errors if r["method"] == method]
        counts = {s: sum(r["status"] == s for r in rows) for s in {r["status"] for r in rows}}
        assert m[method]["status_counts"] == counts
    npr = [r for r in errors if r["method"] == "npr" and r["status"] == "refined"]
    if m["npr"]["status_counts"].get("kept_unrefined"):
        only = m["npr"]["refined_only"]
        assert only["queries"] == len(npr)
        assert only["median_rot_deg"] == pytest.approx(np.median([r["rot_deg"] for r in npr]))
    else:
        assert "refined_only" not in m["npr"]
    # NPR's rows say how long each step took and how many renders it made; CRR's do not
    npr_rows = dc.read_table(art / "demo/RefinePoses/latest/poses.parquet", dc.POSES).to_pylist()
    crr_rows = dc.read_table(art / "demo/LocalizeQueries/latest/poses.parquet", dc.POSES)
    for r in npr_rows:
        steps = [r[f"seconds_{s}"] for s in dc.NPR_STEPS]
        assert min(steps) >= 0 and sum(steps) <= r["seconds"] and r["renders"] >= 0
        assert (r["renders"] == 0) == (r["seconds_render"] == 0)
    assert crr_rows.column("renders").null_count == crr_rows.num_rows
    rays = dc.read_table(art / "demo/LocalizeQueries/latest/rays.parquet", dc.RAYS)
    assert rays.num_rows == 4 * (64 // 8) * (48 // 8)
    q = dc.read_table(art / "demo/FilterViews/latest/quality.parquet", dc.QUALITY)
    kept = dc.read_table(art / "demo/FilterViews/latest/frames.parquet", dc.FRAMES)
    assert kept.num_rows == sum(q.column("kept").to_pylist())
    fig = dc.read_manifest(art / "demo/FilterViews/latest/manifest.json")["figures"]
    scores = [b for b, k in zip(q.column("brisque").to_pylist(), q.column("kept").to_pylist()) if k]
    assert fig["kept_brisque_median"] == pytest.approx(np.median(scores))
    assert fig["kept_brisque_median"] <= fig["threshold"]
    # `tiny` runs the hole test: every attempt's share, the kept ones' within the bound
    holes = dc.read_table(art / "demo/FilterViews/latest/see_through.parquet", dc.SEE_THROUGH)
    assert holes.column("frame_id").to_pylist() == q.column("frame_id").to_pylist()
    seen = [
        s
        for s, k in zip(holes.column("see_through").to_pylist(), q.column("kept").to_pylist())
        if k
    ]
    assert fig["kept_see_through_median"] == pytest.approx(np.median(seen))
    assert max(seen) <= fig["max_see_through"]
    assert set(kept.column("split").to_pylist()) <= {"synthetic"}
    # each training stage reports the losses it trained with: the rendering loss is Stage 2's
    s1, s2 = (
        dc.read_manifest(art / f"demo/{s}/latest/manifest.json")["figures"]
        for s in ("TrainStage1", "TrainStage2")
    )
    assert "loss_r" not in s1 and isinstance(s2["loss_r"], float)
    assert all(isinstance(s[k], float) for s in (s1, s2) for k in ("loss_rc", "dir_err_deg"))
    report = (task.artifact_dir / "report.html").read_text()
    frames = dc.read_table(art / "demo/IngestScene/latest/frames.parquet", dc.FRAMES)
    queries = [
        f
        for f, s in zip(frames.column("frame_id").to_pylist(), frames.column("split").to_pylist())
        if s == "test"
    ]
    assert all(qid in report for qid in queries)

    before = {p: p.stat().st_mtime_ns for p in art.rglob("manifest.json")}
    luigi.task_register.Register.clear_instance_cache()
    assert luigi.build(
        [pipeline.EvaluateScene(scene="demo")], local_scheduler=True, log_level="WARNING"
    )
    after = {p: p.stat().st_mtime_ns for p in art.rglob("manifest.json")}
    assert before == after  # nothing re-ran
    check_new_query_folder(roots)


def check_new_query_folder(roots):
    """The demo's test images as a folder of new queries (intrinsics.txt from their
    calibration): the same ingested cameras, the same rays patch for patch and the same CRR
    outcomes as through the test split, and NPR reports every image."""
    data, art = roots
    folder = data / "new_queries"
    folder.mkdir()
    lines = []
    for img in sorted((data / "demo/test/rgb").glob("*.png")):
        shutil.copy(img, folder / img.name)
        calib = img.name.replace(".color.png", ".calibration.txt")
        K = np.loadtxt(data / "demo/test/calibration" / calib).tolist()
        lines.append(f"{img.name} {K[0][0]!r} {K[1][1]!r} {K[0][2]!r} {K[1][2]!r}")
    (folder / "intrinsics.txt").write_text("\n".join(lines) + "\n")
    luigi.task_register.Register.clear_instance_cache()
    assert luigi.build(
        [pipeline.LocalizeScene(scene="demo", queries=str(folder))],
        local_scheduler=True,
        log_level="WARNING",
    )
    split = pipeline.LocalizeQueries(scene="demo")
    new = pipeline.LocalizeQueries(scene="demo", queries=str(folder))
    assert new.version() != split.version()
    got = read_poses(new.artifact_dir / "poses.parquet")
    assert sorted(got) == sorted(Path(n).stem for n in os.listdir(folder) if n.endswith(".png"))
    # the same pixels and cameras through the same model: the same rays, patch for patch
    key = [("frame_id", "ascending"), ("patch_v", "ascending"), ("patch_u", "ascending")]
    old_rays, new_rays = (
        dc.read_table(t.artifact_dir / "rays.parquet", dc.RAYS).sort_by(key).to_pydict()
        for t in (split, new)
    )
    assert len(new_rays["frame_id"]) == 4 * (64 // 8) * (48 // 8)
    assert ["test/" + f for f in new_rays.pop("frame_id")] == old_rays.pop("frame_id")
    assert new_rays == old_rays
    ingested = dc.read_table(art / "demo/IngestQueries/latest/queries.parquet", dc.QUERIES)
    scene = dc.read_table(art / "demo/IngestScene/latest/frames.parquet", dc.FRAMES)
    test = [i for i, s in enumerate(scene.column("split").to_pylist()) if s == "test"]
    for k in ("width", "height", "fx", "fy", "cx", "cy"):
        assert ingested.column(k).to_pylist() == scene.column(k).take(test).to_pylist(), k
    old = read_poses(split.artifact_dir / "poses.parquet")
    assert all(got[f].status == old[f"test/{f}"].status for f in got)
    npr = pipeline.RefinePoses(scene="demo", queries=str(folder))
    refined = read_poses(npr.artifact_dir / "poses.parquet")
    assert sorted(refined) == sorted(got)
    assert {r.status for r in refined.values()} <= {"refined", "kept_unrefined", "failed"}


def test_ablation_switch_rekeys_training_only(roots):
    base = pipeline.TrainStage2(scene="demo")
    ablated = pipeline.TrainStage2(scene="demo", nerf_aug=False)
    assert base.version() != ablated.version()
    assert "FilterViews" not in ablated.upstream()
    assert base.upstream()["IngestScene"].version() == ablated.upstream()["IngestScene"].version()


def test_bf16_switch_reaches_the_regressor_and_rekeys_it(roots):
    # the tiny preset leaves the backbone in float32; --bf16 true turns it on, re-keying the
    # training stages and what follows, not the map stages below them
    base, fast = (
        pipeline.LocalizeQueries(scene="demo"),
        pipeline.LocalizeQueries(scene="demo", bf16=True),
    )
    s2, s2_fast = base.upstream()["TrainStage2"], fast.upstream()["TrainStage2"]
    assert (s2.regressor_config().bf16, s2_fast.regressor_config().bf16) == (False, True)
    assert base.version() != fast.version() and s2.version() != s2_fast.version()
    assert s2.upstream()["FitNerf"].version() == s2_fast.upstream()["FitNerf"].version()


def test_bf16_auto_resolves_to_what_the_device_runs_natively(roots, monkeypatch):
    # "auto" (the cpu preset's) becomes True or False in the config, and so in the version,
    # by what the device runs natively; --bf16 overrides it either way
    from nacr_core import presets, regressor

    assert presets.PRESETS["cpu"]["regressor"]["bf16"] == "auto"
    assert pipeline.TrainStage1(scene="demo", preset="cpu").regressor_config().bf16 in (
        True,
        False,
    )
    monkeypatch.setitem(presets.PRESETS["tiny"]["regressor"], "bf16", "auto")
    seen = {}
    for native in (True, False):
        monkeypatch.setattr(regressor, "native_bf16", lambda device, native=native: native)
        luigi.task_register.Register.clear_instance_cache()
        s1 = pipeline.TrainStage1(scene="demo")
        seen[native] = (s1.regressor_config().bf16, s1.version())
        forced = pipeline.TrainStage1(scene="demo", bf16=not native).regressor_config().bf16
        assert forced is (not native)
    assert seen[True][0] is True and seen[False][0] is False
    assert seen[True][1] != seen[False][1]


def test_mu_rekeys_stage_two_but_not_stage_one(roots):
    s1, s1_mu0 = pipeline.TrainStage1(scene="demo"), pipeline.TrainStage1(scene="demo", mu=0.0)
    assert s1.version() == s1_mu0.version()  # Stage 1 trains without L_R either way
    single = pipeline.TrainStage1(scene="demo", mu=0.0, single_stage=True)
    assert single.version() != pipeline.TrainStage1(scene="demo", single_stage=True).version()
    s2, s2_mu0 = pipeline.TrainStage2(scene="demo"), pipeline.TrainStage2(scene="demo", mu=0.0)
    assert s2.version() != s2_mu0.version()
    assert s2.upstream()["TrainStage1"].version() == s2_mu0.upstream()["TrainStage1"].version()


def test_stage1_steps_reach_stage_one_and_rekey_from_there(roots):
    # --stage1-steps on the entry point trains Stage 1 that long (the tiny preset's 20
    # otherwise); the map stages below keep their versions, and at its default the
    # parameter leaves every version as it was (not part of the key)
    short = pipeline.EvaluateScene(scene="demo", stage1_steps=7)
    s1 = short.requires()["LocalizeQueries"].upstream()["TrainStage2"].upstream()["TrainStage1"]
    default = pipeline.TrainStage1(scene="demo")
    assert (s1.stage_config("stage1").steps, default.stage_config("stage1").steps) == (7, 20)
    assert s1.version() != default.version()
    assert "stage1_steps" not in default.significant_params()
    assert pipeline.TrainStage1(scene="demo", stage1_steps=None).version() == default.version()
    assert s1.upstream()["FilterViews"].version() == default.upstream()["FilterViews"].version()
    assert luigi.build([s1], local_scheduler=True, log_level="WARNING")
    log = dc.read_table(s1.artifact_dir / "train_log.parquet", dc.TRAIN_LOG)
    assert max(log.column("step").to_pylist()) == 7
    for bad in (0, -5):
        with pytest.raises(ValueError, match=f"--stage1-steps {bad}: must be positive"):
            pipeline.TrainStage1(scene="demo", stage1_steps=bad).version()
    with pytest.raises(ValueError, match="--mu -1.0: the rendering-loss weight"):
        pipeline.TrainStage2(scene="demo", mu=-1.0).version()
    with pytest.raises(ValueError, match="--synthetic-proportion -0.5: cannot be negative"):
        pipeline.RenderViews(scene="demo", synthetic_proportion=-0.5).version()


def test_synthetic_proportion_reaches_the_rendered_views(roots):
    """`--synthetic-proportion` on a training stage renders that many views per mapping frame
    (the tiny preset's 0.3 otherwise), and only the novel-view stages and below re-key."""
    s1 = pipeline.TrainStage1(scene="demo", synthetic_proportion=0.6)
    fv = s1.upstream()["FilterViews"]
    rv = fv.upstream()["RenderViews"]
    default = pipeline.TrainStage1(scene="demo").upstream()["FilterViews"]
    assert rv.version() != default.upstream()["RenderViews"].version()
    assert fv.upstream()["FitNerf"].version() == default.upstream()["FitNerf"].version()
    assert luigi.build([fv, default], local_scheduler=True, log_level="WARNING")
    n_train = len(frames(fv.upstream_dir("IngestScene")).select("train"))
    slots = [
        dc.read_manifest(t.artifact_dir / "manifest.json")["figures"]["slots"]
        for t in (fv, default)
    ]
    assert slots == [round(0.6 * n_train), round(0.3 * n_train)]
    assert len(frames(rv.artifact_dir)) == slots[0]


def test_metrics_separate_npr_queries_kept_unrefined():
    from types import SimpleNamespace

    from nacr_core import geometry as geo
    from tasks.localize import Pose, evaluate_poses

    n = 6  # frames 0-1 map, 2-5 are queries
    c = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [0, 1, 1.0]])
    splits = ["train", "train", "test", "test", "test", "test"]
    fs = SimpleNamespace(
        frame_ids=[f"f{i}" for i in range(n)],
        R_N33=np.stack([np.eye(3)] * n),
        centres_N3=c,
        select=lambda s: [i for i in range(n) if splits[i] == s],
    )
    off = {"f2": 0.01, "f3": 0.02, "f4": 0.3, "f5": None}  # f4 kept unrefined, f5 failed
    status = {"f2": "refined", "f3": "refined", "f4": "kept_unrefined", "f5": "failed"}
    poses = {
        f: Pose(
            status[f],
            None if d is None else np.eye(3),
            None if d is None else c[int(f[1])] + [d, 0, 0],
            {"seconds": 1.0},
        )
        for f, d in off.items()
    }
    _, m = evaluate_poses(fs, poses, metric=True)
    assert m["status_counts"] == {"failed": 1, "kept_unrefined": 1, "refined": 2}
    assert m["queries"] == 4  # every query's median counts the failed one as infinitely off
    assert m["median_trans"] == pytest.approx((0.02 + 0.3) / 2)
    scale = geo.scene_scale(c[:2])
    assert m["refined_only"]["queries"] == 2
    assert m["refined_only"]["median_trans"] == pytest.approx(0.015)
    assert m["refined_only"]["median_trans_rel"] == pytest.approx(0.015 / scale)


def test_fitnerf_takes_the_steps_of_its_image_count_and_leaves_no_image_file(roots, monkeypatch):
    """With `steps_frames` below the demo's mapping images, FitNerf runs (and reports) the
    steps `NerfConfig.steps_for` gives, and its artifact holds only what it wrote."""
    from nacr_core import presets

    tiny = {
        **presets.PRESETS["tiny"],
        "nerf": {**presets.PRESETS["tiny"]["nerf"], "steps_frames": 5},
    }
    monkeypatch.setitem(presets.PRESETS, "tiny", tiny)
    task = pipeline.FitNerf(scene="demo")
    assert luigi.build([task], local_scheduler=True, log_level="WARNING")
    train = len(frames(task.upstream_dir("IngestScene")).select("train"))
    m = dc.read_manifest(task.artifact_dir / "manifest.json")
    expected = round(tiny["nerf"]["steps"] * (train / 5) ** 0.5)
    assert train > 5 and m["figures"]["steps"] == expected > tiny["nerf"]["steps"]
    assert sorted(p.name for p in task.artifact_dir.iterdir()) == sorted(
        ["manifest.json", "nerf.pt", "train_log.parquet"]
    )
