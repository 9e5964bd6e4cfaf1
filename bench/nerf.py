"""Where a scene NeRF's held-out error lies: per held-out view its PSNR over the image, the
content (the hull of the SIFT points it shares with its nearest mapping views) against the
rest and the centre against the border, and its depth at those points over the scene scale
(`nacr_core.nerf.heldout`, what FitNerf reports), and how much of the error its worst 1% of
pixels carry (`heldout.worst_pixels`). Reads the NeRF of
<out>/artifacts/<scene>/FitNerf/latest, built where there is none.

    python -m bench.nerf [--scenes demo fox temple_ring] [--preset cpu] [--out bench-artifacts]
                         [--appearance] [--coverage]
                         [--fit '{"log2_table_size": 16}' ... [--seed N ...]]

--appearance: also each view's right half with the mean appearance code and with a code
fitted to its left half (`heldout.appearance_on_half`), which tells how much of the error is
lighting the NeRF never saw.
--coverage: also the held-out PSNR by how many mapping views see each pixel's surface
(`heldout.psnr_by_coverage`): error where none of them looks against error where all agree.
--fit: instead, for each variant (NerfConfig fields over the preset's) and each --seed
(default 0), a NeRF fitted to the scene's ingest as FitNerf fits it (`tasks.nerf.fit_scene`),
with FitNerf's held-out figures and the seconds and peak memory of the fit and those
figures together; nothing is stored.
"""

from __future__ import annotations

import dataclasses
import json
import time

import luigi

from bench.run import data_root_for, present, roots, scene_parser, table
from nacr_core import classical, nerf, presets
from nacr_core import geometry as geo
from nacr_core.nerf import heldout
from tasks.base import PeakMemory
from tasks.common import frames
from tasks.nerf import fit_scene, training_views

KEYS = [
    "scene",
    "view",
    "psnr",
    "psnr_content",
    "psnr_background",
    "psnr_centre",
    "psnr_border",
    "worst_1pct_share",
    "psnr_without_worst_1pct",
    "depth_err_rel",
    "depth_points",
]


def run(scene: str, preset: str, out, appearance=False, coverage=False) -> list[dict]:
    import pipeline

    art = out / "artifacts" / scene
    with roots(data_root_for(scene, out), out / "artifacts", preset):
        if not (art / "FitNerf" / "latest").is_dir():
            task = pipeline.FitNerf(scene=scene)
            assert luigi.build([task], local_scheduler=True, log_level="WARNING")
        fs = frames(art / "IngestScene" / "latest")
        train, test = fs.select("train"), fs.select("test")
        model = nerf.SceneNerf.load(art / "FitNerf" / "latest" / "nerf.pt")
        views = training_views(fs, test), training_views(fs, train)
        renders = heldout.render_views(model, views[0])
        per_view = heldout.evaluate(
            model,
            *views,
            geo.scene_scale(fs.centres_N3[train]),
            presets.resolve(preset, "classical", classical.ClassicalConfig),
            renders,
        )
        rows = [
            {"scene": scene, "view": fs.frame_ids[i], **{k: v for k, v in p.items() if k in KEYS}}
            for i, p in zip(test, per_view)
        ]
        for r, i, (mean_render, _) in zip(rows, test, renders) if appearance else ():
            rgb, K = fs.nerf_view(i)
            pose = (K, fs.R_N33[i], fs.centres_N3[i])
            r["psnr_right_mean_code"] = heldout.right_half_psnr(
                model, rgb, *pose, rendered=mean_render
            )
            r["psnr_right_fitted_code"] = heldout.fitted_code_psnr(model, rgb, *pose)
        cover = heldout.psnr_by_coverage(model, *views, renders=renders) if coverage else []
    summary = {"scene": scene, "view": "all", **heldout.summary(per_view)}
    means = ["worst_1pct_share", "psnr_without_worst_1pct"]
    means += ["psnr_right_mean_code", "psnr_right_fitted_code"] if appearance else []
    for k in means:
        summary[k] = sum(r[k] for r in rows) / len(rows)
    return [*rows, summary, *({"scene": scene, **c} for c in cover)]


FIT_KEYS = ["scene", "variant", "seed", "steps", "fit_s", "peak_mb", "heldout_psnr"]
FIT_KEYS += ["heldout_psnr_fitted_code", "heldout_depth_err_rel", "keypoint_depth_err_rel"]
FIT_KEYS += ["train_psnr"]


def fit_variants(scene: str, preset: str, out, variants: list[dict], seeds: list[int]):
    """A row per variant and seed: FitNerf's figures of a NeRF fitted with that config."""
    import pipeline

    with roots(data_root_for(scene, out), out / "artifacts", preset):
        task = pipeline.FitNerf(scene=scene)
        if not luigi.build([task.requires()], local_scheduler=True, log_level="WARNING"):
            raise RuntimeError(f"could not ingest {scene}")
        fs = frames(task.upstream_dir("IngestScene"))
        triangulation = task.triangulation()
        for variant in variants:
            cfg = dataclasses.replace(task.config(), **variant)
            for seed in seeds:
                t0 = time.perf_counter()
                with PeakMemory() as peak:
                    _, _, figures = fit_scene(fs, cfg, triangulation, task.torch_device, seed)
                yield {
                    "scene": scene,
                    "variant": json.dumps(variant),
                    "seed": seed,
                    "fit_s": time.perf_counter() - t0,
                    "peak_mb": peak.peak_mb,
                    **figures,
                }


def main(argv=None) -> list[dict]:
    ap = scene_parser(__doc__)
    ap.add_argument("--appearance", action="store_true", help="fit codes on half images")
    ap.add_argument("--coverage", action="store_true", help="PSNR by mapping views seeing")
    ap.add_argument("--fit", action="append", type=json.loads, default=None)
    ap.add_argument("--seed", type=int, action="append", default=None, help="default: 0")
    args = ap.parse_args(argv)
    rows = []
    for scene in present(args.scenes):
        if args.fit:
            found = fit_variants(scene, args.preset, args.out, args.fit, args.seed or [0])
        else:
            found = run(scene, args.preset, args.out, args.appearance, args.coverage)
        for r in found:
            rows.append(r)
            print(json.dumps(r), flush=True)
    extra = ["psnr_right_mean_code", "psnr_right_fitted_code"] if args.appearance else []
    views = [r for r in rows if "share" not in r]
    print("\n" + table(views, FIT_KEYS if args.fit else KEYS + extra))
    if args.coverage and not args.fit:
        print("\n" + table([r for r in rows if "share" in r], ["scene", "views", "share", "psnr"]))
    return rows


if __name__ == "__main__":
    main()
