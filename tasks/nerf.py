"""FitNerf, RenderViews and FilterViews: the scene NeRF and its augmentation views."""

from __future__ import annotations

import dataclasses
import functools
import logging
import time
from pathlib import Path

import cv2
import luigi
import numpy as np
import torch

import data_contracts as dc
from nacr_core import classical, datasets, nerf, novel_views, presets, quality, work
from nacr_core import geometry as geo
from nacr_core.imagestack import ImageStack
from nacr_core.nerf import heldout

from .base import ArtifactTask, jsonable
from .common import frames, last, seed_of, write_log
from .ingest import IngestScene

log = logging.getLogger("nacr")


def training_views(
    fs: datasets.FrameSet, idx: list[int], scratch: Path | None = None
) -> nerf.TrainingViews:
    """Frames `idx` at the NeRF resolution (`FrameSet.nerf_view`), decoded one at a time
    into an `ImageStack` mapped from a file in `scratch` (the system's temporary folder if
    None)."""
    K = []

    def images():
        for i in idx:
            rgb, K_i = fs.nerf_view(i)
            K.append(K_i)
            yield rgb

    stack = ImageStack.write(images(), scratch)
    return nerf.TrainingViews(
        stack,
        K,
        [fs.R_N33[i] for i in idx],
        [fs.centres_N3[i] for i in idx],
        [int(fs.appearance_ids[i]) for i in idx],
    )


class FitNerf(ArtifactTask):
    CODE_VERSION = 7
    resources = {"gpu": 1}

    def requires(self):
        return IngestScene(scene=self.scene, preset=self.preset)

    def config(self):
        return presets.resolve(self.preset_name, "nerf", nerf.NerfConfig)

    def triangulation(self) -> classical.ClassicalConfig:
        """The SIFT triangulation that gives the scene's content (normalisation, sparse
        depth): the preset's `classical` section, which the classical peer uses too."""
        return presets.resolve(self.preset_name, "classical", classical.ClassicalConfig)

    def fingerprint(self) -> dict:
        # a preset that changes the triangulation keys the NeRF by it; at its defaults the
        # NeRF's config alone keys the version
        t = self.triangulation()
        return {} if t == classical.ClassicalConfig() else {"triangulation": jsonable(t)}

    def build(self, out_dir: Path) -> dict:
        fs = frames(self.upstream_dir("IngestScene"))
        model, rows, figures = fit_scene(
            fs,
            self.config(),
            self.triangulation(),
            self.torch_device,
            seed_of(self.version()),
            out_dir,
            self.checkpoint_path,
        )
        model.save(out_dir / "nerf.pt")
        write_log(rows, out_dir / "train_log.parquet")
        return figures


def fit_scene(
    fs: datasets.FrameSet,
    cfg: nerf.NerfConfig,
    triangulation: classical.ClassicalConfig,
    device: str,
    seed: int,
    scratch: Path | None = None,
    checkpoint: Path | None = None,
):
    """FitNerf's work on an ingested scene: the NeRF fitted to its mapping images with `cfg`
    (the normalisation, its backdrop settings, its bound and its step count follow from the
    scene), and the held-out figures FitNerf reports. (model, training log rows, figures)."""
    train, test = fs.select("train"), fs.select("test")
    # the images mapped from a file in `scratch`, not held in memory
    views, held_out = training_views(fs, train, scratch), training_views(fs, test, scratch)
    # scene content for the normalisation: SIFT points triangulated from the known poses
    # and for sparse depth supervision
    cmap = classical.build_map(
        views.images, np.stack(views.K), fs.R_N33[train], fs.centres_N3[train], triangulation
    )
    content = cmap.points_N3
    centre, scale, kind = nerf.normalisation(fs.centres_N3[train], cfg, content)
    if kind != "object":  # both are for the backdrop around an object
        cfg = dataclasses.replace(cfg, opacity_weight=0.0, learned_background=False)
    cfg = dataclasses.replace(cfg, steps=cfg.steps_for(len(train)))
    sparse = cmap.depth_observations(fs.centres_N3[train], cfg.depth_min_angle_deg)
    model, rows = nerf.fit(
        views,
        cfg,
        device,
        seed=seed,
        held_out=held_out if test else None,
        normalised=(centre, scale),
        sparse_depth=sparse,
        checkpoint=checkpoint,
        bound=nerf.content_bound(content, centre, scale, kind, cfg),
    )
    # held-out views: PSNR by region, and depth at the triangulated points they see
    held = heldout.summary(
        heldout.evaluate(
            model, held_out, views, geo.scene_scale(fs.centres_N3[train]), triangulation
        )
    )
    figures = {
        "heldout_psnr": held["psnr"],
        "heldout_psnr_fitted_code": heldout.mean_fitted_code_psnr(model, held_out),
        **{f"heldout_{k}": v for k, v in held.items() if k != "psnr"},
        "train_psnr": last(rows, "train_psnr"),
        "steps": cfg.steps,
        "normalisation": kind,
        "bound": model.bound,
        "content_points": len(content),
        "depth_keypoints": len(sparse[0]),
        "keypoint_depth_err_rel": nerf.keypoint_depth_error(model, views.sampler(), sparse),
    }
    return model, rows, figures


def _write_views(out_dir: Path, views: list[tuple[str, int, novel_views.View]]) -> None:
    """frames.parquet and images/<slot>.png of (frame id, slot, View) triples."""
    (out_dir / "images").mkdir(exist_ok=True)
    paths = [f"images/{slot:05d}.png" for _, slot, _ in views]
    for path, (_, _, v) in zip(paths, views):
        cv2.imwrite(str(out_dir / path), cv2.cvtColor(v.rgb, cv2.COLOR_RGB2BGR))
    cols = datasets.frames_columns(
        [fid for fid, _, _ in views],
        ["synthetic"] * len(views),
        paths,
        np.array([v.K for _, _, v in views]).reshape(-1, 3, 3),
        np.array([v.R for _, _, v in views]).reshape(-1, 3, 3),
        np.array([v.centre for _, _, v in views]).reshape(-1, 3),
        [(v.rgb.shape[1], v.rgb.shape[0]) for _, _, v in views],
        appearance_codes=[v.code for _, _, v in views],
    )
    dc.write_table(cols, dc.FRAMES, out_dir / "frames.parquet")


class NovelViewParams:
    """How many novel views to render; it keys RenderViews through its config and FilterViews
    through RenderViews."""

    synthetic_proportion = luigi.OptionalFloatParameter(
        default=None, description="novel views per mapping frame; unset: the preset's"
    )
    KEYED_ELSEWHERE = ("synthetic_proportion",)


class _NovelViewTask(NovelViewParams, ArtifactTask):
    def view_config(self):
        cfg = presets.resolve(self.preset_name, "novel_views", novel_views.NovelViewConfig)
        if self.synthetic_proportion is not None:
            if self.synthetic_proportion < 0:
                raise ValueError(
                    f"--synthetic-proportion {self.synthetic_proportion}: cannot be negative"
                )
            cfg = dataclasses.replace(cfg, synthetic_proportion=self.synthetic_proportion)
        return cfg

    # Each loaded once, when first used: FilterViews asks for one view per rejected slot,
    # and needs the NeRF only for those and for the hole test.
    @functools.cached_property
    def ingest(self):
        return frames(self.upstream_dir("IngestScene"))

    @functools.cached_property
    def scene_nerf(self):
        return nerf.SceneNerf.load(self.upstream_dir("FitNerf") / "nerf.pt", self.torch_device)

    def candidates(self, count: int, rng):
        ingest = self.ingest
        train = ingest.select("train")
        return novel_views.render_candidates(
            self.scene_nerf,
            ingest.K_N33[train],
            ingest.R_N33[train],
            ingest.centres_N3[train],
            ingest.sizes_N2[train],
            count,
            self.view_config(),
            rng,
        )


class RenderViews(_NovelViewTask):
    """Novel views at perturbed mapping poses with perturbed appearance (first attempts)."""

    CODE_VERSION = 2

    def requires(self):
        return {
            "IngestScene": IngestScene(scene=self.scene, preset=self.preset),
            "FitNerf": FitNerf(scene=self.scene, preset=self.preset),
        }

    def config(self):
        return self.view_config()

    def build(self, out_dir: Path) -> dict:
        n_train = len(self.ingest.select("train"))
        count = int(round(self.config().synthetic_proportion * n_train))
        rng = np.random.default_rng(seed_of(self.version()))
        views, t0, tenth = [], time.time(), max(1, count // 10)
        with torch.no_grad():
            for k, view in enumerate(self.candidates(count, rng)):
                views.append((f"syn{k:05d}-a0", k, view))
                if (k + 1) % tenth == 0 or k + 1 == count:
                    self.set_progress_percentage(100 * (k + 1) // max(count, 1))
                    log.info(f"novel views: {k + 1}/{count} {work.elapsed(t0, k + 1, count)}")
        _write_views(out_dir, views)
        return {"views": len(views)}


class FilterViews(_NovelViewTask):
    """BRISQUE-score every rendered view and, with `max_see_through` set, test it for holes
    against its nearest mapping view (`novel_views.see_through`); a view that fails is
    re-rendered at a new pose (up to max_attempts). quality.parquet records every attempt,
    see_through.parquet (where the test runs) its share seen through."""

    CODE_VERSION = 2

    def requires(self):
        return {
            "IngestScene": IngestScene(scene=self.scene, preset=self.preset),
            "FitNerf": FitNerf(scene=self.scene, preset=self.preset),
            "RenderViews": self.clone(RenderViews),  # with this task's synthetic_proportion
        }

    def config(self):
        return presets.resolve(self.preset_name, "quality", quality.QualityConfig)

    def build(self, out_dir: Path) -> dict:
        cfg = self.config()
        ingest = self.ingest
        train = ingest.select("train")
        real = [quality.brisque(ingest.image(i)) for i in train[:: max(1, len(train) // 10)]]
        thr = novel_views.effective_threshold(cfg, real)
        holes = None
        if cfg.max_see_through < 1:
            poses = ingest.K_N33, ingest.R_N33, ingest.centres_N3, ingest.sizes_N2
            holes = novel_views.HoleTest(self.scene_nerf, *(a[train] for a in poses))
        rendered = frames(self.upstream_dir("RenderViews"))
        tab = dc.read_table(self.upstream_dir("RenderViews") / "frames.parquet", dc.FRAMES)
        codes = tab.column("appearance_code").to_pylist()
        rng = np.random.default_rng(seed_of(self.version()))
        q = {k: [] for k in ("frame_id", "slot", "attempt", "brisque", "kept")}
        seen_by = {"frame_id": [], "see_through": []}
        kept, t0, tenth = [], time.time(), max(1, len(rendered) // 10)
        for slot in range(len(rendered)):
            view = novel_views.View(
                slot,
                rendered.K_N33[slot],
                rendered.R_N33[slot],
                rendered.centres_N3[slot],
                np.asarray(codes[slot]),
                rendered.image(slot),
            )
            for attempt in range(cfg.max_attempts):
                if attempt:
                    with torch.no_grad():
                        view = next(iter(self.candidates(1, rng)))
                fid = f"syn{slot:05d}-a{attempt}"
                s = quality.brisque(view.rgb)
                ok = bool(np.isfinite(s) and s <= thr)
                if holes:
                    seen_by["frame_id"].append(fid)
                    seen_by["see_through"].append(holes(view))
                    ok = ok and seen_by["see_through"][-1] <= cfg.max_see_through
                for k, v in zip(q, (fid, slot, attempt, float(s), ok)):
                    q[k].append(v)
                if ok:
                    kept.append((fid, slot, view))
                    break
            if (slot + 1) % tenth == 0 or slot + 1 == len(rendered):
                self.set_progress_percentage(100 * (slot + 1) // len(rendered))
                done = f"{slot + 1}/{len(rendered)} {work.elapsed(t0, slot + 1, len(rendered))}"
                log.info(f"filter views: {done}")
        _write_views(out_dir, kept)
        dc.write_table(q, dc.QUALITY, out_dir / "quality.parquet")
        kept_rows = np.array(q["kept"], bool)
        figures = {
            "threshold": thr,
            "kept": len(kept),
            "slots": len(rendered),
            "attempts": len(q["slot"]),
            "real_brisque_median": float(np.median(real)),
            "kept_brisque_median": (
                float(np.median(np.array(q["brisque"])[kept_rows])) if kept else None
            ),
        }
        if holes:
            dc.write_table(seen_by, dc.SEE_THROUGH, out_dir / "see_through.parquet")
            seen = np.array(seen_by["see_through"])
            figures |= {
                "max_see_through": cfg.max_see_through,
                "rejected_see_through": int(np.sum(seen > cfg.max_see_through)),
                "kept_see_through_median": (float(np.median(seen[kept_rows])) if kept else None),
            }
        return figures
