"""NPR settings compared on one map: each variant refines the same CRR poses with the same
NeRF (the artifacts that RefinePoses of the scene and preset reads under <out>, as bench.run
leaves them; built first where absent), so only the refinement settings differ. A variant
that changes the anchor index's settings builds its own index in memory (timed). Prints JSON
lines (per variant and scene: accuracy, NPR seconds a query split into its steps, the index's
build time and size) and a table.

    python -m bench.npr [--out bench-artifacts] [--scenes demo fox temple_ring] [--preset cpu]
                        [--variant '{"anchor_verify_px": 0}' ...] [--set JSON]

A variant is a JSON object of RefineConfig fields over the preset's; none given: the preset.
--set: the map's settings over the preset's, as bench.run's (the map bench.run built with
them).

--more-queries N (demo scenes): also N queries that the scene lacks, rendered along a path of
the query sequence's kind and lit as its queries (`demo.more_queries`), each refined from its
true pose turned by --start-error DEG about a random axis and moved by FRAC of the scene
scale in a random direction (default 5 0.1, about CRR's error on the demo): NPR's accuracy
and seconds a query on more than the scene's 12 queries, apart from CRR's.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import luigi
import numpy as np

from bench.run import (
    add_set_option,
    data_root_for,
    present,
    preset_settings,
    roots,
    scene_parser,
    table,
)
from nacr_core import anchors, demo, metrics, nerf, presets, refine
from nacr_core import geometry as geo
from tasks.anchors import read_index
from tasks.common import frames
from tasks.localize import read_poses


def map_dirs(scene: str, preset: str, out: Path) -> dict[str, Path]:
    """The IngestScene, FitNerf and LocalizeQueries artifacts RefinePoses reads (built where
    absent)."""
    import pipeline

    with roots(data_root_for(scene, out), out / "artifacts", preset):
        task = pipeline.RefinePoses(scene=scene)
        names = ("IngestScene", "FitNerf", "BuildAnchorIndex", "LocalizeQueries")
        if not luigi.build(
            [task.requires()[n] for n in names], local_scheduler=True, log_level="WARNING"
        ):
            raise RuntimeError(f"could not build the map of {scene}")
        return {n: task.upstream_dir(n) for n in names}


def index_size_mb(index_dir: Path) -> float:
    return sum(p.stat().st_size for p in index_dir.iterdir() if p.is_file()) / 2**20


def run_variant(
    scene: str, dirs: dict[str, Path], preset: str, overrides: dict, more=None, start_error=()
) -> dict:
    """One variant's row; `more`: the demo scene's DemoConfig, to add `more_queries`' figures
    (with `start_error`)."""
    fs = frames(dirs["IngestScene"])
    train, test = fs.select("train"), fs.select("test")
    model = nerf.SceneNerf.load(dirs["FitNerf"] / "nerf.pt")
    crr = read_poses(dirs["LocalizeQueries"] / "poses.parquet")
    cfg = presets.resolve(preset, "refine", refine.RefineConfig, **overrides)
    t0 = time.time()
    if set(overrides) & set(anchors.INDEX_FIELDS):
        index = anchors.build_index(
            model, lambda j: fs.nerf_view(train[j]), fs.R_N33[train], fs.centres_N3[train], cfg
        )
        index_s, index_mb = time.time() - t0, None
    else:
        index = read_index(dirs["BuildAnchorIndex"])[0]
        manifest = json.loads((dirs["BuildAnchorIndex"] / "manifest.json").read_text())
        index_s, index_mb = manifest["duration_s"], index_size_mb(dirs["BuildAnchorIndex"])
    index.prepare(cfg)
    Rs, cs, steps, t0 = [], [], [], time.time()
    for i in test:
        query, K = fs.nerf_view(i)
        est = crr[fs.frame_ids[i]]
        ref, start = refine.refine_query(model, index, query, K, est.R, est.centre, cfg)
        # as RefinePoses: an unrefined query keeps CRR's pose (`refine.lost`)
        none = refine.lost(ref, start)
        Rs.append(None if none else ref.R_world_from_cam_33)
        cs.append(None if none else ref.centre_3)
        if ref is not None:
            steps.append({**ref.steps, "inliers": ref.inliers})
    secs = (time.time() - t0) / max(len(test), 1)
    fids = [fs.frame_ids[i] for i in test]
    err = metrics.pose_errors(fids, Rs, cs, fs.R_N33[test], fs.centres_N3[test])
    scale = geo.scene_scale(fs.centres_N3[train])
    summary = metrics.summarise(err, scale, False, secs)
    mean = {
        k: float(np.mean([s[k] for s in steps])) if steps else None
        for k in (*refine.STEPS, "renders")
    }
    inliers = float(np.median([s["inliers"] for s in steps])) if steps else None
    row = {
        "bench": "npr",
        "scene": scene,
        "variant": json.dumps(overrides, sort_keys=True),
        **{k: summary[k] for k in ("queries", "median_rot_deg", "median_trans_rel")},
        "per_query_rot_deg": [round(float(r), 4) for r in err.rot_deg],
        "anchors_trusted": int(index.trusted.sum()),
        "anchor_points": index.points,
        "mapping_frames": len(train),
        "index_s": index_s,
        "index_mb": index_mb,
        "seconds_per_query": secs,
        "median_inliers": inliers,
        **{f"{k}_s" if k != "renders" else k: v for k, v in mean.items()},
    }
    if more is not None:
        row.update(more_queries(more[0], scale, model, index, cfg, more[1], start_error))
    return row


def more_queries(config, scale, model, index, cfg, n: int, start_error, seed: int = 0) -> dict:
    """NPR on n queries that the demo scene of `config` lacks (`demo.more_queries`), each from
    its true pose turned by start_error[0] degrees about a random axis and moved by
    start_error[1] x `scale`: medians, the share within 1 degree, the rotation quartiles."""
    rng = np.random.default_rng(seed)
    K = demo.intrinsics(config)
    Rs, cs, R_gt, c_gt, seconds = [], [], [], [], 0.0
    for R, c, rgb in demo.more_queries(config, n, seed):
        axis, move = rng.normal(size=3), rng.normal(size=3)
        turn = geo.rotation_from_axis_angle(
            axis / np.linalg.norm(axis) * np.deg2rad(start_error[0])
        )
        c0 = c + move / np.linalg.norm(move) * start_error[1] * scale
        t0 = time.time()
        ref, start = refine.refine_query(model, index, rgb, K, turn @ R, c0, cfg)
        seconds += time.time() - t0
        none = refine.lost(ref, start)
        Rs.append(None if none else ref.R_world_from_cam_33)
        cs.append(None if none else ref.centre_3)
        R_gt.append(R)
        c_gt.append(c)
    err = metrics.pose_errors(range(n), Rs, cs, np.array(R_gt), np.array(c_gt))
    s = metrics.summarise(err, scale, False, 0.0)
    rot = np.where(np.isfinite(err.rot_deg), err.rot_deg, np.inf)
    return {
        "more_queries": n,
        "more_median_rot_deg": s["median_rot_deg"],
        "more_median_trans_rel": s["median_trans_rel"],
        "more_within_1deg": float(np.mean(rot <= 1.0)),
        "more_seconds_per_query": seconds / max(n, 1),
        "more_rot_quartiles_deg": [round(float(np.percentile(rot, q)), 4) for q in (25, 75)],
        # per query, None where NPR lost it: for medians over several runs' queries
        "more_per_query_rot_deg": [round(float(r), 4) if r < np.inf else None for r in rot],
    }


def main(argv=None) -> list[dict]:
    ap = scene_parser(__doc__)
    ap.add_argument("--variant", action="append", type=json.loads, default=None)
    ap.add_argument("--more-queries", type=int, default=0, metavar="N")
    ap.add_argument("--start-error", type=float, nargs=2, default=(5.0, 0.1))
    add_set_option(ap)
    args = ap.parse_args(argv)
    with preset_settings(args.preset, args.set):
        return run_benches(args)


def run_benches(args) -> list[dict]:
    rows = []
    for scene in present(args.scenes):
        dirs = map_dirs(scene, args.preset, args.out)
        config = demo.config_of(data_root_for(scene, args.out) / scene)
        more = (config, args.more_queries) if config and args.more_queries > 0 else None
        for overrides in args.variant or [{}]:
            rows.append(run_variant(scene, dirs, args.preset, overrides, more, args.start_error))
            print(json.dumps(rows[-1]), flush=True)
    keys = [
        "scene",
        "variant",
        "median_rot_deg",
        "median_trans_rel",
        "seconds_per_query",
        *(f"{s}_s" for s in refine.STEPS),
        "renders",
        "median_inliers",
        "anchor_points",
        "index_s",
    ]
    if any("more_queries" in r for r in rows):
        keys += [
            "more_median_rot_deg",
            "more_median_trans_rel",
            "more_within_1deg",
            "more_seconds_per_query",
        ]
    print("\n" + table(rows, keys))
    return rows


if __name__ == "__main__":
    main()
