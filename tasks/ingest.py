"""IngestScene: any supported layout (or the built-in demo) -> frames.parquet + images."""

from __future__ import annotations

from pathlib import Path

import data_contracts as dc
from nacr_core import datasets, demo, presets

from .base import ArtifactTask, settings


class IngestScene(ArtifactTask):
    CODE_VERSION = 1

    def requires(self):
        return None

    def config(self):
        return presets.resolve(self.preset_name, "ingest", datasets.IngestConfig)

    def scene_dir(self) -> Path:
        root = Path(settings()["data_root"])
        if self.scene.lower() == "demo" and not (root / "demo").is_dir():
            demo.generate(root / "demo", presets.resolve(self.preset_name, "demo", demo.DemoConfig))
        return datasets.resolve_scene_dir(root, self.scene)

    def fingerprint(self) -> dict:
        return {"sources": datasets.fingerprint(self.scene_dir())}

    def build(self, out_dir: Path) -> dict:
        cfg = self.config()
        scene = datasets.load_scene(self.scene_dir(), query_every=cfg.query_every)
        cols = datasets.ingest(scene, out_dir, cfg)
        dc.write_table(cols, dc.FRAMES, out_dir / "frames.parquet")
        return {
            "layout": scene.layout,
            "metric": scene.metric,
            "train_frames": len(scene.split("train")),
            "test_frames": len(scene.split("test")),
        }
