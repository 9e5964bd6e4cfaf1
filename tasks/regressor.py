"""SelectReferenceViews, TrainStage1 and TrainStage2: the camera-ray regressor."""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path

import luigi
import numpy as np

import data_contracts as dc
from nacr_core import geometry as geo
from nacr_core import nerf, presets, regressor, training

from .base import ArtifactTask
from .common import frames, last, seed_of, write_log
from .ingest import IngestScene
from .nerf import FilterViews, FitNerf, NovelViewParams


class SelectReferenceViews(ArtifactTask):
    """k-means over the mapping poses; the frames nearest the centroids condition the model
    (as many as the preset's RegressorConfig.references)."""

    CODE_VERSION = 2

    def requires(self):
        return IngestScene(scene=self.scene, preset=self.preset)

    def config(self):
        cfg = presets.resolve(self.preset_name, "regressor", regressor.RegressorConfig)
        return {"references": cfg.references}

    def build(self, out_dir: Path) -> dict:
        fs = frames(self.upstream_dir("IngestScene"))
        train = np.array(fs.select("train"))
        picks, members = regressor.select_references(
            fs.R_N33[train],
            fs.centres_N3[train],
            self.config()["references"],
            seed_of(self.version()),
        )
        idx = train[picks]
        q = geo.quat_from_rotation(fs.R_N33[idx]).reshape(-1, 4)
        c = fs.centres_N3[idx]
        cols = {
            "frame_id": [fs.frame_ids[i] for i in idx],
            "members": members.tolist(),
            **{k: q[:, j] for j, k in enumerate(dc.QUAT)},
            **{k: c[:, j] for j, k in enumerate(dc.CENTRE)},
        }
        dc.write_table(cols, dc.REFERENCES, out_dir / "references.parquet")
        return {"references": [fs.frame_ids[i] for i in idx]}


class RegressorSwitches(NovelViewParams):
    """The regressor's switches: the paper's component table, the backbone, and Stage 1's
    length. They configure TrainStage1 and TrainStage2 and key them through their resolved
    configs (and FilterViews, with synthetic_proportion, upstream of them). Every task after
    the map takes them too, only to name the map it uses: they key those tasks through that
    map's version."""

    nerf_aug = luigi.BoolParameter(
        default=True,
        parsing=luigi.BoolParameter.EXPLICIT_PARSING,
        description="train on NeRF-rendered views too",
    )
    reference_views = luigi.BoolParameter(
        default=True,
        parsing=luigi.BoolParameter.EXPLICIT_PARSING,
        description="condition on reference-view tokens",
    )
    confidence = luigi.BoolParameter(
        default=True,
        parsing=luigi.BoolParameter.EXPLICIT_PARSING,
        description="predict ray confidences",
    )
    single_stage = luigi.BoolParameter(default=False, description="L_R from the start")
    mu = luigi.OptionalFloatParameter(
        default=None, description="rendering-loss weight; unset: the preset's"
    )
    backbone = luigi.OptionalParameter(default=None, description="backbone; unset: the preset's")
    backbone_weights = luigi.OptionalParameter(
        default=None,
        description="backbone checkpoint file (da3: required; xfeat: unset, the packaged one)",
    )
    bf16 = luigi.OptionalBoolParameter(
        default=None,
        description="cnn backbone in bfloat16 (true/false); unset: the preset's "
        "(cpu: where the device runs bfloat16 natively)",
    )
    stage1_steps = luigi.OptionalIntParameter(
        default=None, description="Stage-1 optimisation steps; unset: the preset's"
    )
    KEYED_ELSEWHERE = (
        "nerf_aug",
        "reference_views",
        "confidence",
        "single_stage",
        "mu",
        "backbone",
        "backbone_weights",
        "bf16",
        "stage1_steps",
    )


class _Training(RegressorSwitches, ArtifactTask):
    """What both training stages share: their configs from the preset and the switches,
    their inputs, and training into regressor.pt + train_log.parquet."""

    resources = {"gpu": 1}
    STAGE: str  # the preset's TrainConfig section: stage1 or stage2

    def regressor_config(self) -> regressor.RegressorConfig:
        cfg = presets.resolve(self.preset_name, "regressor", regressor.RegressorConfig)
        bf16 = cfg.bf16 if self.bf16 is None else self.bf16
        if bf16 == "auto":  # what this device runs natively: part of the version
            bf16 = regressor.native_bf16(self.torch_device)
        return dataclasses.replace(
            cfg,
            references=cfg.references if self.reference_views else 0,
            confidence=self.confidence,
            backbone=self.backbone or cfg.backbone,
            weights=self.backbone_weights or cfg.weights,
            bf16=bf16,
        )

    def stage_config(self, stage: str) -> training.TrainConfig:
        cfg = presets.resolve(self.preset_name, stage, training.TrainConfig)
        stage2 = presets.resolve(self.preset_name, "stage2", training.TrainConfig)
        mu = stage2.mu if self.mu is None else self.mu
        if mu < 0:
            raise ValueError(f"--mu {mu}: the rendering-loss weight cannot be negative")
        if not self.nerf_aug:
            cfg = dataclasses.replace(cfg, synthetic_per_step=0, gamma=0.0)
        if stage == "stage1" and self.stage1_steps is not None:
            if self.stage1_steps <= 0:
                raise ValueError(f"--stage1-steps {self.stage1_steps}: must be positive")
            cfg = dataclasses.replace(cfg, steps=self.stage1_steps)
        if stage == "stage2":
            return dataclasses.replace(cfg, mu=mu, steps=0 if self.single_stage else cfg.steps)
        return dataclasses.replace(cfg, mu=mu if self.single_stage else 0.0)

    def inputs(self) -> dict:
        req = {
            "IngestScene": IngestScene(scene=self.scene, preset=self.preset),
            "SelectReferenceViews": SelectReferenceViews(scene=self.scene, preset=self.preset),
        }
        if self.nerf_aug:
            req["FilterViews"] = self.clone(FilterViews)
        if self.stage_config(self.STAGE).mu > 0:
            req["FitNerf"] = FitNerf(scene=self.scene, preset=self.preset)
        return req

    def data(self):
        ingest = frames(self.upstream_dir("IngestScene"))
        real = training.images_from(ingest, np.array(ingest.select("train")))
        syn = None
        if "FilterViews" in self.upstream():
            fv = frames(self.upstream_dir("FilterViews"))
            if len(fv):
                syn = training.images_from(fv, np.arange(len(fv)))
        return ingest, real, syn

    def nerf_model(self):
        if "FitNerf" not in self.upstream():
            return None
        return nerf.SceneNerf.load(self.upstream_dir("FitNerf") / "nerf.pt", self.torch_device)

    def config(self):
        return {"regressor": self.regressor_config(), "train": self.stage_config(self.STAGE)}

    def train_and_save(self, model, real, syn, out_dir: Path) -> dict:
        """Run this stage's training, write weights and train_log.parquet, return figures."""
        rows = training.train(
            model,
            real,
            syn,
            self.stage_config(self.STAGE),
            self.torch_device,
            seed=seed_of(self.version()),
            nerf=self.nerf_model(),
            checkpoint=self.checkpoint_path,
        )
        model.save(out_dir / "regressor.pt")
        write_log(rows, out_dir / "train_log.parquet")
        figures = {k: last(rows, k) for k in ("loss_rc", "loss_r", "dir_err_deg")}
        return {k: v for k, v in figures.items() if v is not None}  # loss_r: Stage 2's alone


class TrainStage1(_Training):
    """L_RC + adversarial feature alignment on a 2:1 real:rendered mix."""

    CODE_VERSION = 3
    STAGE = "stage1"

    def requires(self):
        return self.inputs()

    def initial_model(self, ingest, real, config=None) -> regressor.RayRegressor:
        """The untrained regressor, conditioned on the selected reference views (`config`:
        another RegressorConfig than this stage's, for benchmarks)."""
        refs = (
            dc.read_table(
                self.upstream_dir("SelectReferenceViews") / "references.parquet", dc.REFERENCES
            )
            .column("frame_id")
            .to_pylist()
        )
        train_ids = [ingest.frame_ids[i] for i in ingest.select("train")]
        return training.make_model(
            real,
            np.array([train_ids.index(r) for r in refs]),
            config or self.regressor_config(),
            self.torch_device,
        )

    def build(self, out_dir: Path) -> dict:
        ingest, real, syn = self.data()
        model = self.initial_model(ingest, real)
        figures = self.train_and_save(model, real, syn, out_dir)
        return {**figures, "synthetic_views": 0 if syn is None else len(syn.images)}


class TrainStage2(_Training):
    """Stage 1's objective plus mu L_R through the frozen NeRF, at a lower learning rate."""

    CODE_VERSION = 3
    STAGE = "stage2"

    def requires(self):
        return {**self.inputs(), "TrainStage1": self.clone(TrainStage1)}

    def build(self, out_dir: Path) -> dict:
        cfg = self.stage_config("stage2")
        src = self.upstream_dir("TrainStage1") / "regressor.pt"
        if cfg.steps == 0:
            shutil.copy(src, out_dir / "regressor.pt")
            write_log([], out_dir / "train_log.parquet")
            return {"steps": 0}
        _, real, syn = self.data()
        model = regressor.RayRegressor.load(src, self.torch_device)
        return {**self.train_and_save(model, real, syn, out_dir), "steps": cfg.steps}
