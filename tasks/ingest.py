"""IngestScene: any supported layout (or the built-in demo) -> frames.parquet + images;
IngestQueries: a folder of new query images -> queries.parquet + images."""

from __future__ import annotations

from pathlib import Path

import luigi

import data_contracts as dc
from nacr_core import datasets, demo, presets

from .base import ArtifactTask, settings


class IngestScene(ArtifactTask):
    CODE_VERSION = 3  # 2: images at the NeRF resolution too; 3: orientation audit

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
        audit = cfg.orientation_audit and datasets.fix_orientation(scene, cfg.orientation_audit)
        cols = datasets.ingest(scene, out_dir, cfg)
        dc.write_table(cols, dc.FRAMES, out_dir / "frames.parquet")
        return {
            "layout": scene.layout,
            "metric": scene.metric,
            "train_frames": len(scene.split("train")),
            "test_frames": len(scene.split("test")),
            **(audit or {}),
        }


class IngestQueries(ArtifactTask):
    """New query images (a folder the user names, with intrinsics.txt: see
    `datasets.read_query_folder`) at the scene's working resolution -> queries.parquet +
    images. The folder's content keys the version; its path does not."""

    CODE_VERSION = 2  # 2: images at the NeRF resolution too
    queries = luigi.Parameter(description="folder of new query images")

    def significant_params(self) -> dict:
        out = super().significant_params()
        out.pop("queries")  # the folder's content keys the version (fingerprint), not its path
        return out

    def requires(self):
        return None

    def config(self):
        return presets.resolve(self.preset_name, "ingest", datasets.IngestConfig)

    def fingerprint(self) -> dict:
        datasets.read_query_folder(Path(self.queries))  # a clear error before anything runs
        return {"queries": datasets.fingerprint(Path(self.queries))}

    def build(self, out_dir: Path) -> dict:
        qs = datasets.read_query_folder(Path(self.queries))
        cols = datasets.ingest_queries(qs, out_dir, self.config())
        dc.write_table(cols, dc.QUERIES, out_dir / "queries.parquet")
        return {"folder": str(Path(self.queries).resolve()), "queries": len(qs)}
