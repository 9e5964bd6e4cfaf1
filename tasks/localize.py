"""LocalizeQueries, RefinePoses (NPR) and EvaluateScene."""

from __future__ import annotations

import datetime as dt
import json
import time
from pathlib import Path
from typing import NamedTuple

import luigi
import numpy as np

import data_contracts as dc
from data_contracts import read_manifest
from nacr_core import datasets, localize, metrics, nerf, presets, refine, regressor, report
from nacr_core import geometry as geo

from . import report as tasks_report
from .anchors import BuildAnchorIndex, read_index
from .base import ArtifactTask, machine, source_commit
from .common import frames, seed_of
from .ingest import IngestQueries, IngestScene
from .nerf import FitNerf
from .regressor import RegressorSwitches, TrainStage2


def _pose_columns(rows: list[dict]) -> dict:
    cols = {k: [] for k in dc.POSES.columns}
    for r in rows:
        R, c = r.get("R"), r.get("c")
        q = geo.quat_from_rotation(R) if R is not None else [None] * 4
        for k, v in zip(dc.QUAT, q):
            cols[k].append(None if v is None else float(v))
        for k, v in zip(dc.CENTRE, c if c is not None else [None] * 3):
            cols[k].append(None if v is None else float(v))
        for k in cols:
            if k not in (*dc.QUAT, *dc.CENTRE):
                cols[k].append(r.get(k))
    return cols


class Pose(NamedTuple):
    """One row of a poses table: its status, rotation (world from camera) and centre (None
    without a pose), and the whole row."""

    status: str
    R: np.ndarray | None
    centre: np.ndarray | None
    row: dict


def read_poses(path: Path) -> dict[str, Pose]:
    """frame_id -> its Pose."""
    out = {}
    for r in dc.read_table(path, dc.POSES).to_pylist():
        ok = r["qw"] is not None
        R = geo.rotation_from_quat([r[k] for k in dc.QUAT]) if ok else None
        c = np.array([r[k] for k in dc.CENTRE]) if ok else None
        out[r["frame_id"]] = Pose(r["status"], R, c, r)
    return out


def evaluate_poses(fs, poses: dict, metric: bool):
    """One method's poses (from `read_poses`) against the test split's ground truth: the
    per-query errors and their metrics summary (scale: the mapping cameras')."""
    train, test = fs.select("train"), fs.select("test")
    fids = [fs.frame_ids[i] for i in test]
    return metrics.evaluate(
        fids,
        [poses[f].status for f in fids],
        [poses[f].R for f in fids],
        [poses[f].centre for f in fids],
        [poses[f].row["seconds"] for f in fids],
        fs.R_N33[test],
        fs.centres_N3[test],
        geo.scene_scale(fs.centres_N3[train]),
        metric,
    )


class _Queries:
    """The `queries` switch of the localization stages: a folder of new query images in
    place of the scene's test split. The folder's path is in the Luigi task id but not in
    the version: its content keys the version through IngestQueries."""

    queries = luigi.Parameter(
        default="", description="folder of new query images + intrinsics.txt; empty: test split"
    )
    KEYED_ELSEWHERE = ("queries",)

    def query_requires(self) -> dict:
        if not self.queries:
            return {}
        task = IngestQueries(scene=self.scene, preset=self.preset, queries=self.queries)
        return {"IngestQueries": task}

    def query_frames(self, scene: datasets.FrameSet) -> tuple[datasets.FrameSet, list[int]]:
        """The frames to localize and their indices: the folder's images, or the test split
        of `scene` (the IngestScene frames)."""
        if self.queries:
            d = self.upstream_dir("IngestQueries")
            fs = datasets.frame_set(dc.read_table(d / "queries.parquet", dc.QUERIES), d)
            return fs, list(range(len(fs)))
        return scene, scene.select("test")


class LocalizeQueries(_Queries, RegressorSwitches, ArtifactTask):
    """Rays + confidences per patch of every query, then the pose by weighted RANSAC."""

    CODE_VERSION = 3

    def requires(self):
        return {
            "IngestScene": IngestScene(scene=self.scene, preset=self.preset),
            "TrainStage2": self.clone(TrainStage2),
            **self.query_requires(),
        }

    def config(self):
        return presets.resolve(self.preset_name, "localize", localize.LocalizeConfig)

    def build(self, out_dir: Path) -> dict:
        scene = frames(self.upstream_dir("IngestScene"))
        fs, queries = self.query_frames(scene)
        model = regressor.RayRegressor.load(
            self.upstream_dir("TrainStage2") / "regressor.pt", self.torch_device
        )
        scale = geo.scene_scale(scene.centres_N3[scene.select("train")])
        rng = np.random.default_rng(seed_of(self.version()))
        rays = {k: [] for k in dc.RAYS.columns}
        rows = []
        for i in queries:
            loc = localize.localize(
                model, fs.image(i), fs.K_N33[i], scale, self.config(), rng, self.torch_device
            )
            n = len(loc.uv_N2)
            rays["frame_id"] += [fs.frame_ids[i]] * n
            for k, v in (
                ("patch_u", loc.uv_N2[:, 0]),
                ("patch_v", loc.uv_N2[:, 1]),
                ("c_d", loc.c_d_N),
                ("c_m", loc.c_m_N),
            ):
                rays[k] += v.tolist()
            for j, k in enumerate(dc.RAY_D):
                rays[k] += loc.d_N3[:, j].tolist()
            for j, k in enumerate(dc.RAY_M):
                rays[k] += loc.m_N3[:, j].tolist()
            rows.append(
                dict(
                    frame_id=fs.frame_ids[i],
                    R=loc.R_world_from_cam_33,
                    c=loc.centre_3,
                    status="ok" if loc.centre_3 is not None else "failed",
                    inliers=loc.inliers,
                    matches=None,
                    mean_confidence=float(np.mean(loc.c_d_N * loc.c_m_N)),
                    seconds=loc.seconds,
                    note=loc.note,
                )
            )
        dc.write_table(rays, dc.RAYS, out_dir / "rays.parquet")
        dc.write_table(_pose_columns(rows), dc.POSES, out_dir / "poses.parquet")
        return {
            "queries": len(rows),
            "failed": sum(r["status"] == "failed" for r in rows),
            "seconds_per_query": float(np.mean([r["seconds"] for r in rows] or [0])),
        }


class RefinePoses(_Queries, RegressorSwitches, ArtifactTask):
    """NPR: PnP on the query's matches to the anchor index's frames near its CRR pose (and
    retrieval's), then the render-match-PnP rounds the preset asks for."""

    CODE_VERSION = 14

    def requires(self):
        return {
            "IngestScene": IngestScene(scene=self.scene, preset=self.preset),
            "FitNerf": FitNerf(scene=self.scene, preset=self.preset),
            "BuildAnchorIndex": BuildAnchorIndex(scene=self.scene, preset=self.preset),
            "LocalizeQueries": self.clone(LocalizeQueries),
            **self.query_requires(),
        }

    def config(self):
        return presets.resolve(self.preset_name, "refine", refine.RefineConfig)

    def build(self, out_dir: Path) -> dict:
        fs = frames(self.upstream_dir("IngestScene"))
        qs, queries = self.query_frames(fs)
        model = nerf.SceneNerf.load(self.upstream_dir("FitNerf") / "nerf.pt", self.torch_device)
        crr = read_poses(self.upstream_dir("LocalizeQueries") / "poses.parquet")
        index_dir = self.upstream_dir("BuildAnchorIndex")
        (index, map_ids), cfg = read_index(index_dir), self.config()
        index.prepare(cfg)
        rows, npr_s = [], []
        for i in queries:
            fid, (query, K) = qs.frame_ids[i], qs.nerf_view(i)
            est = crr[fid]
            row = est.row
            base = dict(frame_id=fid, mean_confidence=row["mean_confidence"])
            t0 = time.time()
            ref, start = refine.refine_query(model, index, query, K, est.R, est.centre, cfg)
            npr_s.append(time.time() - t0)
            no_pose = refine.lost(ref, start)
            start = None if start is None else map_ids[start]
            seconds = npr_s[-1] + row["seconds"]  # the query's whole time: CRR, then NPR
            steps = {f"seconds_{s}": ref.steps[s] for s in dc.NPR_STEPS} if ref else {}
            if ref:
                steps.update(renders=ref.steps["renders"], anchors=ref.anchors)
            if no_pose:
                note = f"no CRR pose to refine ({row['note']})"
                if ref is not None:
                    note += f"; NPR from mapping frame {start}: {ref.note}"
                failed = dict(status="failed", inliers=0, matches=None, seconds=seconds)
                rows.append(dict(**base, **failed, **steps, note=note))
                continue
            rows.append(
                dict(
                    **base,
                    **steps,
                    R=ref.R_world_from_cam_33,
                    c=ref.centre_3,
                    status="refined" if ref.refined else "kept_unrefined",
                    inliers=ref.inliers,
                    matches=ref.matches,
                    seconds=seconds,
                    note=f"no CRR pose ({row['note']}); NPR from mapping frame {start}"
                    if start
                    else ref.note,
                )
            )
        dc.write_table(_pose_columns(rows), dc.POSES, out_dir / "poses.parquet")
        renders = [r["renders"] for r in rows if "renders" in r]
        return {
            "refined": sum(r["status"] == "refined" for r in rows),
            "queries": len(rows),
            "npr_seconds_per_query": float(np.mean(npr_s)) if rows else None,
            "renders_per_query": float(np.mean(renders)) if renders else None,
        }


class EvaluateScene(RegressorSwitches, ArtifactTask):
    """Errors of CRR and CRR + NPR against the ground truth, metrics.json and report.html."""

    CODE_VERSION = 5

    def requires(self):
        return {
            "IngestScene": IngestScene(scene=self.scene, preset=self.preset),
            "FitNerf": FitNerf(scene=self.scene, preset=self.preset),
            "LocalizeQueries": self.clone(LocalizeQueries),
            "RefinePoses": self.clone(RefinePoses),
        }

    def write_views(self, out_dir: Path, fs, test, npr_rot_deg, poses: dict) -> None:
        """The best, median and worst queries by NPR's rotation error: each query image
        beside the NeRF's renders at its CRR and its CRR + NPR pose (`poses`: method ->
        `read_poses`), at the NeRF's resolution."""
        model = nerf.SceneNerf.load(self.upstream_dir("FitNerf") / "nerf.pt", self.torch_device)
        picks = tasks_report.ranked_views(dict(zip((fs.frame_ids[i] for i in test), npr_rot_deg)))
        images = {}
        for _, fid in picks:
            query, K = fs.nerf_view(fs.frame_ids.index(fid))
            h, w = query.shape[:2]
            images[fid] = {"query": query}
            for m, p in poses.items():
                name = report.METHODS[m]
                if p[fid].R is not None:
                    rgb, _, _ = model.render_image(K, p[fid].R, p[fid].centre, w, h)
                    images[fid][name] = (np.clip(rgb, 0, 1) * 255).round().astype(np.uint8)
        tasks_report.write_views(out_dir, picks, images)

    def build(self, out_dir: Path) -> dict:
        ing_dir = self.upstream_dir("IngestScene")
        fs = frames(ing_dir)
        train, test = fs.select("train"), fs.select("test")
        scale = geo.scene_scale(fs.centres_N3[train])
        metric = bool(read_manifest(ing_dir / "manifest.json")["figures"].get("metric"))
        errs, summary, statuses, poses = {}, {}, {}, {}
        for method, stage in tasks_report.STAGE_OF.items():
            poses[method] = p = read_poses(self.upstream_dir(stage) / "poses.parquet")
            errs[method], summary[method] = evaluate_poses(fs, p, metric)
            statuses[method] = [p[f].status for f in errs[method].frame_ids]
        cols = metrics.error_columns(errs, statuses, scale)
        dc.write_table(cols, dc.ERRORS, out_dir / "errors.parquet")
        summary["scene_scale"] = scale
        (out_dir / "metrics.json").write_text(json.dumps(summary, indent=2))
        self.write_views(out_dir, fs, test, errs["npr"].rot_deg, poses)
        upstream = {k: t.version() for k, t in self.upstream().items()}
        meta = {
            "date": dt.datetime.now(dt.UTC).date().isoformat(),
            "commit": source_commit(),
            "preset": self.preset_name,
            "machine": machine(self.torch_device),
        }
        run = tasks_report.collect(out_dir, self.version(), self.stage_dir.parent, upstream, meta)
        report.write(out_dir / "report.html", run)
        return {
            f"{m}_{k}": summary[m][k]
            for m in ("crr", "npr")
            for k in ("median_rot_deg", "median_trans", "median_trans_rel")
        }
