"""How well a map's regressor fits its own mapping images against how well it localizes the
queries: CRR (the preset's solver) on up to --frames mapping images spread over the split and
on every query. A map that is as wrong on its mapping images as on the queries underfits
(more training helps); one that is right on them and wrong on the queries does not generalise.
Beside them, `nearest_*`: the queries' errors had each been given the mapping pose nearest its
true pose (a perfect retrieval); CRR near those figures only recognises mapping views.
`--probe` (the demo only, whose room renders exactly): CRR on views from the evaluated mapping
poses moved and turned by known amounts, and how much of the move and turn it follows.

    python -m bench.fit [--out bench-artifacts] [--scenes demo fox temple_ring] [--preset cpu]
                        [--frames 30] [--stage TrainStage2]
                        [--train '{"steps": 5000}' ...] [--seed 0 ...]
                        [--regressor '{"backbone": "xfeat"}' ...]
                        [--probe '{"move": 0.2, "turn": 0}' ...] [--images nerf]
                        [--solver '{"joint_iterations": 0}' ...]

With no --train: the map's regressor of --stage (under <out>, built where absent).
Each --train variant (TrainConfig fields over the preset's stage1) trains Stage 1 alone from
the map's inputs with each --seed and each --regressor (RegressorConfig fields over the
preset's, e.g. another backbone), so that variants differ only in those fields. Each row
gives the queries' medians and recalls at 2% / 2 deg and 5% / 5 deg, CRR seconds a query, the
training time and the peak resident memory of this process. Prints JSON lines (per scene and
variant) and a table. `--images nerf` (with --train): the variants train and localize on the
NeRF's copies of the images (384 px at `cpu`) instead of the working ones, with the kept novel
views rendered again at that size (`at_nerf_resolution`); give the regressor the patch that
keeps its token grid, e.g. `--regressor '{"backbone": "xfeat", "patch": 24}'` at 3x.
`--solver`: each regressor's CRR again with those RansacConfig fields over the preset's (a
row each, `{}` the preset's solver), so that solvers compare on the same rays.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path

import luigi
import numpy as np

import data_contracts as dc
from bench.run import data_root_for, present, roots, scene_parser, stage_dirs, table
from nacr_core import demo, localize, metrics, nerf, novel_views, presets, regressor, training
from nacr_core import geometry as geo
from nacr_core.imagestack import ImageStack
from tasks.base import PeakMemory


def working_view(fs, i):
    """Frame i's working image and intrinsics."""
    return fs.image(i), fs.K_N33[i]


def crr_summary(model, fs, idx, scale: float, config, view=working_view) -> dict:
    """CRR over frames idx (`view(fs, i)`: an image and its intrinsics): `pose_summary` and
    the seconds a query (image read excluded)."""
    Rs, cs, seconds = [], [], 0.0
    for i in idx:
        img, K = view(fs, i)
        t0 = time.perf_counter()
        loc = localize.localize(model, img, K, scale, config, np.random.default_rng(0))
        seconds += time.perf_counter() - t0
        Rs.append(loc.R_world_from_cam_33)
        cs.append(loc.centre_3)
    return {**pose_summary(fs, idx, Rs, cs, scale), "s_per_query": seconds / max(len(idx), 1)}


def pose_summary(fs, idx, Rs, cs, scale: float) -> dict:
    """Median rotation (deg), translation and its part along the viewing axis (fractions of
    scale) of poses Rs, cs against frames idx's true poses, and the recalls at 2% / 2 deg and
    5% / 5 deg."""
    err = metrics.pose_errors(
        [fs.frame_ids[i] for i in idx], Rs, cs, fs.R_N33[idx], fs.centres_N3[idx]
    )
    s = metrics.summarise(err, scale, False, 0.0)
    out = {k: s[f"median_{k}"] for k in ("rot_deg", "trans_rel", "trans_along_rel")}
    return {
        **out,
        "recall_2pct_2deg": s["recall_2pct_2deg"],
        "recall_5pct_5deg": s["recall_5pct_5deg"],
    }


def nearest_pose_summary(fs, train, test, scale: float) -> dict:
    """The queries' errors had each been given the mapping pose nearest its true pose (centre
    distance over the scale plus viewing angle, as NPR's anchors): what a perfect image
    retrieval would reach. A regressor no better than this only recognises mapping views."""
    near = [
        train[
            geo.nearest_poses(
                fs.R_N33[i], fs.centres_N3[i], fs.R_N33[train], fs.centres_N3[train], scale, 1
            )[0]
        ]
        for i in test
    ]
    return pose_summary(fs, test, fs.R_N33[near], fs.centres_N3[near], scale)


def followed(est_3, source_3, true_3) -> float:
    """How much of the step from source to true an estimate took: its projection onto the
    step over the step's length (1: all of it, 0: it stayed at the source)."""
    step = np.asarray(true_3) - source_3
    return float((np.asarray(est_3) - source_3) @ step / (step @ step))


def probe_summary(
    model, fs, idx, scale: float, config, demo_config, move: float, turn: float, seed: int = 0
) -> dict:
    """CRR on exact views of the demo room from mapping poses idx moved by `move` (a fraction
    of the scale) in random directions and turned by `turn` degrees about random axes: the
    medians of the errors against those poses, and of how much of the move and of the turn
    the estimates followed (`followed`; a turn as its axis-angle vector in the camera frame).
    A regressor that only recognises mapping views follows neither (0)."""
    rng = np.random.default_rng(seed)
    err_R, err_c, f_move, f_turn, failed = [], [], [], [], 0
    for i in idx:
        axis, direction = (v / np.linalg.norm(v) for v in rng.normal(size=(2, 3)))
        w_turn = axis * np.deg2rad(turn)
        R = fs.R_N33[i] @ geo.rotation_from_axis_angle(w_turn)
        c = fs.centres_N3[i] + direction * move * scale
        img = demo.view(demo_config, R, c, fs.image(i).shape[1::-1])
        loc = localize.localize(model, img, fs.K_N33[i], scale, config, np.random.default_rng(0))
        if loc.centre_3 is None:
            failed += 1
            continue
        err_R.append(geo.rotation_error_deg(loc.R_world_from_cam_33, R))
        err_c.append(np.linalg.norm(loc.centre_3 - c) / scale)
        if move > 0:
            f_move.append(followed(loc.centre_3, fs.centres_N3[i], c))
        if turn > 0:
            w_est = geo.axis_angle_from_rotation(fs.R_N33[i].T @ loc.R_world_from_cam_33)
            f_turn.append(followed(w_est, np.zeros(3), w_turn))

    def median(x):
        return float(np.median(x)) if x else None

    return {
        "probe_move": move,
        "probe_turn_deg": turn,
        "probes": len(idx),
        "failed": failed,
        "rot_deg": median(err_R),
        "trans_rel": median(err_c),
        "move_followed": median(f_move),
        "turn_followed": median(f_turn),
    }


def at_nerf_resolution(stage1, fs, real, syn):
    """The training images at the NeRF's resolution instead of the working one: the mapping
    frames' second copies (`FrameSet.nerf_view`, as FitNerf reads them), and the kept novel
    views rendered again at the same scale from their poses and appearance codes by the
    map's NeRF (the version those views were rendered by). The regressor's patch must grow
    by that scale for the same token grid."""
    from tasks.nerf import training_views

    train = list(fs.select("train"))
    copies = training_views(fs, train)
    real = training.TrainingImages(copies.images, np.array(copies.K), real.R, real.centres)
    if syn is None:
        return real, None
    (w, h), (h2, w2) = fs.sizes_N2[train[0]], real.images[0].shape[:2]
    S = np.diag([w2 / w, h2 / h, 1.0])
    K = S @ syn.K
    dirs = stage_dirs(stage1)
    codes = dc.read_table(dirs["FilterViews"] / "frames.parquet", dc.FRAMES)["appearance_code"]
    nerf_model = nerf.SceneNerf.load(dirs["FitNerf"] / "nerf.pt")

    def rendered():
        for j, code in enumerate(codes.to_pylist()):
            hj, wj = syn.images[j].shape[:2]
            size = round(wj * S[0, 0]), round(hj * S[1, 1])
            pose = K[j], syn.R[j], syn.centres[j]
            yield novel_views.render_view(nerf_model, *pose, *size, code)[0]

    return real, training.TrainingImages(ImageStack.write(rendered()), K, syn.R, syn.centres)


def run_scene(
    scene,
    preset,
    out: Path,
    variants,
    seeds,
    n_frames: int,
    stage: str,
    probes=(),
    regressors=({},),
    images="working",
    solvers=({},),
):
    import pipeline

    with roots(data_root_for(scene, out), out / "artifacts", preset):
        final = getattr(pipeline, stage)(scene=scene)  # TrainStage1 or TrainStage2
        stage1 = pipeline.TrainStage1(scene=scene)
        wanted = [final] if variants is None else list(stage1.requires().values())
        if not luigi.build(wanted, local_scheduler=True, log_level="WARNING"):
            raise RuntimeError(f"could not build the map of {scene}")
        fs, real, syn = stage1.data()
        view = working_view
        if images == "nerf":
            real, syn = at_nerf_resolution(stage1, fs, real, syn)
            view = type(fs).nerf_view
        train, test = np.array(fs.select("train")), np.array(fs.select("test"))
        spread = train[np.linspace(0, len(train) - 1, min(n_frames, len(train))).astype(int)]
        scale = geo.scene_scale(fs.centres_N3[train])
        cfg = presets.resolve(preset, "localize", localize.LocalizeConfig)
        base = presets.resolve(preset, "stage1", training.TrainConfig)
        nearest = nearest_pose_summary(fs, train, test, scale)
        demo_config = demo.config_of(data_root_for(scene, out) / scene)
        # the evaluated mapping images, read once for every run's CRR and patch errors
        spread_views = {i: view(fs, i) for i in spread}
        evaluated = training.TrainingImages(
            [spread_views[i][0] for i in spread],
            np.array([spread_views[i][1] for i in spread]),
            fs.R_N33[spread],
            fs.centres_N3[spread],
        )
        if probes and demo_config is None:
            print(f"--probe: {scene} is not the demo room; no probes", file=sys.stderr)
        rows = []
        runs = (
            [(None, None, None)]
            if variants is None
            else [
                (reg, overrides, seed)
                for reg in regressors
                for overrides in variants
                for seed in seeds
            ]
        )
        for reg, overrides, seed in runs:
            t0 = time.time()
            peak = PeakMemory()
            if overrides is None:
                model = regressor.RayRegressor.load(final.artifact_dir / "regressor.pt")
                label, dir_err = f"map ({stage})", None
            else:
                config = dataclasses.replace(stage1.regressor_config(), **reg)
                with peak:
                    model = stage1.initial_model(fs, real, config)
                    log = training.train(
                        model,
                        real,
                        syn,
                        dataclasses.replace(base, **overrides),
                        seed=seed,
                        progress=lambda m: print(f"  {scene}: {m}", file=sys.stderr, flush=True),
                    )
                label = f"stage1 {json.dumps({**reg, **overrides}, sort_keys=True)} seed {seed}"
                dir_err = [r["value"] for r in log if r["metric"] == "dir_err_deg"][-1]
            train_s = time.time() - t0
            patch_err = training.centre_rays_error(model, evaluated)
            for solver in solvers:
                crr = dataclasses.replace(cfg, ransac=dataclasses.replace(cfg.ransac, **solver))
                mapping = crr_summary(model, fs, spread, scale, crr, lambda _, i: spread_views[i])
                queries = crr_summary(model, fs, test, scale, crr, view)
                rows.append(
                    {
                        "bench": "fit",
                        "scene": scene,
                        "variant": label + (f" solver {json.dumps(solver)}" if solver else ""),
                        "seconds": round(time.time() - t0, 1),
                        "final_dir_err_deg": dir_err,
                        "mapping_frames": len(spread),
                        "mapping_patch_dir_err_deg": patch_err,
                        "mapping_rot_deg": mapping["rot_deg"],
                        "mapping_trans_rel": mapping["trans_rel"],
                        "mapping_trans_along_rel": mapping["trans_along_rel"],
                        "queries": len(test),
                        "query_rot_deg": queries["rot_deg"],
                        "query_trans_rel": queries["trans_rel"],
                        "query_trans_along_rel": queries["trans_along_rel"],
                        "query_recall_2pct_2deg": queries["recall_2pct_2deg"],
                        "query_recall_5pct_5deg": queries["recall_5pct_5deg"],
                        "crr_s_per_query": queries["s_per_query"],
                        "train_s": None if overrides is None else round(train_s, 3),
                        "train_peak_rss_mb": None if overrides is None else round(peak.peak_mb),
                        "nearest_rot_deg": nearest["rot_deg"],
                        "nearest_trans_rel": nearest["trans_rel"],
                    }
                )
                print(json.dumps(rows[-1]), flush=True)
            for p in probes if demo_config else ():
                pr = probe_summary(
                    model,
                    fs,
                    spread,
                    scale,
                    cfg,
                    demo_config,
                    p.get("move", 0.0),
                    p.get("turn", 0.0),
                    seed or 0,
                )
                rows.append({"bench": "fit-probe", "scene": scene, "variant": label, **pr})
                print(json.dumps(rows[-1]), flush=True)
        return rows


def main(argv=None) -> list[dict]:
    ap = scene_parser(__doc__)
    ap.add_argument("--frames", type=int, default=30, help="mapping images evaluated")
    ap.add_argument("--train", action="append", type=json.loads, default=None)
    ap.add_argument("--seed", type=int, action="append", default=None, help="default: 0")
    reg_help = 'RegressorConfig fields over the preset\'s, e.g. \'{"backbone": "xfeat"}\''
    ap.add_argument("--regressor", action="append", type=json.loads, default=None, help=reg_help)
    ap.add_argument("--stage", default="TrainStage2", choices=["TrainStage1", "TrainStage2"])
    probe_help = 'demo only: e.g. \'{"move": 0.2, "turn": 0}\' (see probe_summary)'
    ap.add_argument("--probe", action="append", type=json.loads, default=[], help=probe_help)
    images_help = "the regressor's images: the working ones, or the NeRF's copies (--train only)"
    ap.add_argument("--images", choices=["working", "nerf"], default="working", help=images_help)
    solver_help = "RansacConfig fields over the preset's, e.g. '{\"joint_iterations\": 0}'"
    ap.add_argument("--solver", action="append", type=json.loads, default=None, help=solver_help)
    args = ap.parse_args(argv)
    if args.images == "nerf" and (args.train is None or args.probe):
        ap.error("--images nerf trains Stage 1 variants (--train) and takes no --probe")
    rows = []
    for scene in present(args.scenes):
        rows += run_scene(
            scene,
            args.preset,
            args.out,
            args.train,
            args.seed or [0],
            args.frames,
            args.stage,
            args.probe,
            args.regressor or [{}],
            args.images,
            args.solver or [{}],
        )
    keys = [
        "scene",
        "variant",
        "mapping_rot_deg",
        "mapping_trans_rel",
        "query_rot_deg",
        "query_trans_rel",
        "query_recall_2pct_2deg",
        "query_recall_5pct_5deg",
        "nearest_rot_deg",
        "nearest_trans_rel",
        "crr_s_per_query",
        "train_s",
        "train_peak_rss_mb",
    ]
    print("\n" + table([r for r in rows if r["bench"] == "fit"], keys))
    probe_rows = [r for r in rows if r["bench"] == "fit-probe"]
    if probe_rows:
        keys = [
            "scene",
            "variant",
            "probe_move",
            "probe_turn_deg",
            "rot_deg",
            "trans_rel",
            "move_followed",
            "turn_followed",
            "failed",
        ]
        print("\n" + table(probe_rows, keys))
    return rows


if __name__ == "__main__":
    main()
