"""Benchmarks: per-stage time and memory, NeRF PSNR, CRR and CRR + NPR accuracy, the classical
peer, ablations and scaling. Prints JSON lines and a table.

    python -m bench.run [--scenes demo fox temple_ring] [--preset cpu] [--ablations]
                        [--scaling] [--scaling-preset P] [--scaling-factors 1 4 16]
                        [--scaling-map-only 50] [--skip-scene-rows] [--out bench-artifacts]
                        [--set '{"nerf": {"depth_weight": 0.3}}']

--set: settings merged over --preset's for this run, per component (the keys of
nacr_core.presets.PRESETS' entries); a changed setting re-keys the stages it reaches, so
the variant's artifacts sit beside the preset's own.

--scaling: the demo with N times its mapping frames (demo_xN, the same queries), evaluated
end to end for each --scaling-factors N and mapped only for each --scaling-map-only N.

demo is generated under <out>/data; the real scenes are read from ../shared/data.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import luigi
import numpy as np

from pipeline import MAP_STAGES, STAGES

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "data"
ABLATIONS = {
    "DIMM baseline": dict(nerf_aug=False, reference_views=False, confidence=False, mu=0.0),
    "no NeRF aug": dict(nerf_aug=False),
    "mu = 0": dict(mu=0.0),
    "single-stage": dict(single_stage=True),
    "full NaCR": {},
}
METRIC_KEYS = (
    "median_rot_deg",
    "median_trans",
    "median_trans_rel",
    "median_trans_along_rel",
    "recall_2pct_2deg",
    "recall_5pct_5deg",
    "seconds_per_query",
)


def config_classes() -> dict:
    """The config dataclass of each preset component."""
    from nacr_core import (
        classical,
        datasets,
        demo,
        localize,
        nerf,
        novel_views,
        quality,
        refine,
        regressor,
        training,
    )

    return {
        "ingest": datasets.IngestConfig,
        "demo": demo.DemoConfig,
        "nerf": nerf.NerfConfig,
        "classical": classical.ClassicalConfig,
        "novel_views": novel_views.NovelViewConfig,
        "quality": quality.QualityConfig,
        "regressor": regressor.RegressorConfig,
        "stage1": training.TrainConfig,
        "stage2": training.TrainConfig,
        "localize": localize.LocalizeConfig,
        "refine": refine.RefineConfig,
    }


@contextmanager
def preset_settings(preset: str, settings: dict):
    """`preset` with `settings` ({component: {field: value}}) merged over it for the block,
    each checked against its component's config first."""
    from nacr_core import presets

    classes = config_classes()
    for component, values in settings.items():
        if component not in classes or not isinstance(values, dict):
            raise ValueError(
                f"--set takes {{component: {{field: value}}}} with components {sorted(classes)};"
                f" got {component!r}: {values!r}"
            )
        presets.resolve(preset, component, classes[component], **values)
    saved = presets.PRESETS[preset]
    presets.PRESETS[preset] = {
        **saved,
        **{c: {**saved.get(c, {}), **v} for c, v in settings.items()},
    }
    try:
        yield
    finally:
        presets.PRESETS[preset] = saved


@contextmanager
def roots(data_root: Path, artifact_root: Path, preset: str):
    old = {k: os.environ.get(k) for k in ("NACR_DATA_ROOT", "NACR_ARTIFACT_ROOT", "NACR_PRESET")}
    os.environ.update(
        NACR_DATA_ROOT=str(data_root), NACR_ARTIFACT_ROOT=str(artifact_root), NACR_PRESET=preset
    )
    luigi.task_register.Register.clear_instance_cache()
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        luigi.task_register.Register.clear_instance_cache()


def data_root_for(scene: str, out: Path) -> Path:
    """The built-in demo (`demo`, `demo_xN`) is generated under <out>/data; the real scenes
    are read from SHARED."""
    from nacr_core import demo

    return out / "data" if demo.factor_of(scene) else SHARED


def stage_dirs(task) -> dict[str, Path]:
    """The artifact directory of each stage in `task`'s dependency graph: the versions it
    was built from, which `latest` need not be (another variant's build moves it)."""
    dirs, todo = {}, [task]
    while todo:
        t = todo.pop()
        if hasattr(t, "artifact_dir"):  # MapScene and the like only gather stages
            dirs.setdefault(type(t).__name__, t.artifact_dir)
        todo += luigi.task.flatten(t.requires())
    return dirs


def stage_manifests(task, stages) -> dict[str, dict]:
    """The manifest of each of `stages` in `task`'s dependency graph (`stage_dirs`)."""
    from data_contracts import read_manifest

    dirs = stage_dirs(task)
    return {st: read_manifest(dirs[st] / "manifest.json") for st in stages}


def run_scene(scene: str, preset: str, out: Path, params: dict | None = None) -> dict:
    import pipeline

    with roots(data_root_for(scene, out), out / "artifacts", preset):
        task = pipeline.EvaluateScene(scene=scene, **(params or {}))
        t0 = time.time()
        if not luigi.build([task], local_scheduler=True, log_level="WARNING"):
            raise RuntimeError(f"pipeline failed for {scene}")
        metrics = json.loads((task.artifact_dir / "metrics.json").read_text())
        stages = stage_manifests(task, STAGES)
    row = {
        "bench": "scene",
        "scene": scene,
        "preset": preset,
        "wall_s": time.time() - t0,
        "heldout_psnr": stages["FitNerf"]["figures"].get("heldout_psnr"),
    }
    for st, m in stages.items():
        row[f"{st}_s"] = m["duration_s"]
        row[f"{st}_peak_mb"] = m.get("peak_rss_mb")
    for method in ("crr", "npr"):
        for k in METRIC_KEYS:
            row[f"{method}_{k}"] = metrics[method][k]
    row["map_s"] = sum(stages[s]["duration_s"] for s in MAP_STAGES)
    row["map_peak_mb"] = max(stages[s].get("peak_rss_mb") or 0 for s in MAP_STAGES)
    return row


def run_ablation(scene: str, preset: str, out: Path, params: dict) -> dict:
    """CRR accuracy of one ablation variant: the components in the paper's table are the
    regressor's, so the variant runs to LocalizeQueries (NPR is left out, it would refine
    every variant's poses with the same NeRF)."""
    from tasks.common import frames
    from tasks.localize import LocalizeQueries, evaluate_poses, read_poses

    with roots(data_root_for(scene, out), out / "artifacts", preset):
        task = LocalizeQueries(scene=scene, **params)
        t0 = time.time()
        if not luigi.build([task], local_scheduler=True, log_level="WARNING"):
            raise RuntimeError(f"ablation {params} failed for {scene}")
        fs = frames(task.upstream_dir("IngestScene"))
        poses = read_poses(task.artifact_dir / "poses.parquet")
    _, s = evaluate_poses(fs, poses, metric=False)
    return {
        "bench": "ablation",
        "scene": scene,
        "preset": preset,
        "wall_s": time.time() - t0,
        **{f"crr_{k}": s[k] for k in METRIC_KEYS},
    }


def run_classical(scene: str, preset: str, out: Path) -> dict:
    """The classical peer on the same ingested images (at the NeRF resolution, as NPR sees
    them) and split."""
    from nacr_core import classical, metrics, presets
    from nacr_core import geometry as geo
    from tasks.common import frames
    from tasks.nerf import training_views

    art = out / "artifacts" / scene / "IngestScene" / "latest"
    fs = frames(art)
    train, test = fs.select("train"), fs.select("test")
    cfg = presets.resolve(preset, "classical", classical.ClassicalConfig)
    t0 = time.time()
    views = training_views(fs, train)
    cmap = classical.build_map(
        views.images, np.stack(views.K), fs.R_N33[train], fs.centres_N3[train], cfg
    )
    map_s = time.time() - t0
    Rs, cs, secs = [], [], []
    for i in test:
        R, c, _, s = classical.localize(cmap, *fs.nerf_view(i), cfg)
        Rs.append(R)
        cs.append(c)
        secs.append(s)
    e = metrics.pose_errors(
        [fs.frame_ids[i] for i in test], Rs, cs, fs.R_N33[test], fs.centres_N3[test]
    )
    s = metrics.summarise(e, geo.scene_scale(fs.centres_N3[train]), False, float(np.mean(secs)))
    return {
        "bench": "classical",
        "scene": scene,
        "preset": preset,
        "sift_map_s": map_s,
        "sift_points": len(cmap.points_N3),
        **{f"sift_{k}": s[k] for k in METRIC_KEYS},
    }


def run_solver() -> dict:
    from bench import solver

    return solver.main(repeats=30)


SCALING = (1, 4, 16)  # demo_xN evaluated end to end
SCALING_MAP_ONLY = (50,)  # demo_xN mapped (MapScene) only


def run_scaling(preset: str, out: Path, factors=SCALING, map_only=SCALING_MAP_ONLY):
    """A row per demo_xN (`factors` end to end, `map_only` through MapScene), each yielded
    once built: per stage its seconds, peak RSS, artifact size and work counts; the map's
    time and memory against the 1x map's; CRR and NPR accuracy and seconds a query."""
    import pipeline
    from nacr_core import demo, presets

    base = presets.resolve(preset, "demo", demo.DemoConfig)
    first = None
    for factor in sorted({*factors, *map_only}):
        scene = "demo" if factor == 1 else f"demo_x{factor}"
        whole = factor in factors
        with roots(out / "data", out / "artifacts", preset):
            task = (pipeline.EvaluateScene if whole else pipeline.MapScene)(scene=scene)
            if not luigi.build([task], local_scheduler=True, log_level="WARNING"):
                raise RuntimeError(f"the scaling run failed for {scene}")
            ms = stage_manifests(task, STAGES if whole else MAP_STAGES)
            metrics = json.loads((task.artifact_dir / "metrics.json").read_text()) if whole else {}
        row = {
            "bench": "scaling",
            "preset": preset,
            "factor": factor,
            "mapping_frames": base.frames_per_sequence * factor * base.mapping_sequences,
            "map_s": sum(ms[s]["duration_s"] for s in MAP_STAGES),
            "map_peak_mb": max(ms[s].get("peak_rss_mb") or 0 for s in MAP_STAGES),
        }
        for st, m in ms.items():
            d = out / "artifacts" / scene / st / m["version"]
            row[f"{st}_s"] = m["duration_s"]
            row[f"{st}_peak_mb"] = m.get("peak_rss_mb")
            row[f"{st}_mb"] = sum(f["bytes"] for f in m["files"].values()) / 2**20
            row.update({f"{st}_{k}": v for k, v in m.get("work", {}).items()})
            assert d.is_dir()
        if whole:
            for method in ("crr", "npr"):
                for k in METRIC_KEYS:
                    row[f"{method}_{k}"] = metrics[method][k]
        first = first or row
        row["time_ratio"] = row["map_s"] / first["map_s"]
        row["memory_ratio"] = row["map_peak_mb"] / first["map_peak_mb"]
        yield row


def table(rows: list[dict], keys: list[str]) -> str:
    def fmt(v):
        if isinstance(v, float):
            return f"{v:.4g}"
        return "-" if v is None else str(v)

    lines = [" | ".join(keys), " | ".join("---" for _ in keys)]
    lines += [" | ".join(fmt(r.get(k)) for k in keys) for r in rows]
    return "\n".join(lines)


def scene_parser(doc: str) -> argparse.ArgumentParser:
    """The benches' common options: --scenes, --preset, --out."""
    ap = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--scenes", nargs="+", default=["demo", "fox", "temple_ring"])
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--out", default="bench-artifacts", type=Path, help="artifacts under OUT")
    return ap


def add_set_option(ap: argparse.ArgumentParser) -> None:
    """--set JSON: settings over --preset's for the run (`preset_settings`)."""
    ap.add_argument(
        "--set",
        type=json.loads,
        default={},
        metavar="JSON",
        help='settings over --preset\'s, e.g. \'{"nerf": {"depth_weight": 0.3}}\'',
    )


def present(scenes: list[str]) -> list[str]:
    """The scenes that can run here: the demo (`demo_xN` too), and the real scenes found
    under SHARED."""
    from nacr_core import demo

    out = []
    for scene in scenes:
        if demo.factor_of(scene) or (SHARED / scene).is_dir():
            out.append(scene)
        else:
            print(f"skipping {scene}: {SHARED / scene} is absent", file=sys.stderr)
    return out


def main(argv=None) -> list[dict]:
    ap = scene_parser(__doc__)
    ap.add_argument("--ablations", action="store_true", help="the component table, per scene")
    ap.add_argument(
        "--scaling", action="store_true", help="demo_xN: 1x, 4x, 16x end to end, 50x mapped"
    )
    ap.add_argument("--scaling-factors", type=int, nargs="+", default=list(SCALING))
    ap.add_argument("--scaling-map-only", type=int, nargs="*", default=list(SCALING_MAP_ONLY))
    ap.add_argument(
        "--skip-scene-rows", action="store_true", help="only the ablation / scaling rows"
    )
    ap.add_argument(
        "--scaling-preset", default=None, help="preset of the scaling rows (default: --preset)"
    )
    add_set_option(ap)
    args = ap.parse_args(argv)
    with preset_settings(args.preset, args.set):
        return run_benches(args)


def run_benches(args) -> list[dict]:
    rows = [run_solver()]
    for scene in present(args.scenes):
        if not args.skip_scene_rows:
            row = run_scene(scene, args.preset, args.out)
            row.update(run_classical(scene, args.preset, args.out))
            row["bench"] = "scene"
            row["settings"] = args.set
            rows.append(row)
            print(json.dumps(row), flush=True)
        if args.ablations:
            for name, params in ABLATIONS.items():
                r = run_ablation(scene, args.preset, args.out, params)
                r["variant"] = name
                rows.append(r)
                print(json.dumps(r), flush=True)
    if args.scaling:
        preset = args.scaling_preset or args.preset
        for r in run_scaling(preset, args.out, args.scaling_factors, args.scaling_map_only):
            rows.append(r)
            print(json.dumps(r), flush=True)
    scenes = [r for r in rows if r["bench"] == "scene"]
    print(
        "\n"
        + table(
            scenes,
            [
                "scene",
                "heldout_psnr",
                "FitNerf_s",
                "FitNerf_peak_mb",
                "map_s",
                "map_peak_mb",
                "crr_median_rot_deg",
                "crr_median_trans_rel",
                "npr_median_rot_deg",
                "npr_median_trans_rel",
                "sift_median_rot_deg",
                "sift_median_trans_rel",
                "crr_seconds_per_query",
                "npr_seconds_per_query",
                "sift_seconds_per_query",
            ],
        )
    )
    abl = [r for r in rows if r["bench"] == "ablation"]
    if abl:
        print(
            "\n"
            + table(
                abl,
                [
                    "scene",
                    "variant",
                    "crr_median_rot_deg",
                    "crr_median_trans_rel",
                    "crr_recall_5pct_5deg",
                    "wall_s",
                ],
            )
        )
    sc = [r for r in rows if r["bench"] == "scaling"]
    if sc:
        print(
            "\n"
            + table(
                sc,
                [
                    "preset",
                    "factor",
                    "mapping_frames",
                    "map_s",
                    "map_peak_mb",
                    "time_ratio",
                    "memory_ratio",
                    "crr_median_rot_deg",
                    "crr_median_trans_rel",
                    "npr_median_rot_deg",
                    "npr_median_trans_rel",
                    "crr_seconds_per_query",
                    "npr_seconds_per_query",
                ],
            )
        )
    return rows


if __name__ == "__main__":
    main()
