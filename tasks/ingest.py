"""IngestScene: any supported layout (or the built-in demo) -> frames.parquet + images;
IngestQueries: a folder of new query images -> queries.parquet + images."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import luigi

import data_contracts as dc
from nacr_core import datasets, demo, presets

from .base import ArtifactTask, settings


class IngestScene(ArtifactTask):
    CODE_VERSION = 3

    def requires(self):
        return None

    def config(self):
        return presets.resolve(self.preset_name, "ingest", datasets.IngestConfig)

    def scene_dir(self) -> Path:
        root = Path(settings()["data_root"])
        # the built-in demo (`demo`, or `demo_xN` with N times its mapping frames),
        # (re)generated where absent or made with another config; a scene of the user's own
        # of that name (no demo.json) is left alone
        factor, d = demo.factor_of(self.scene), root / self.scene
        if factor is not None and (not d.is_dir() or demo.config_of(d) is not None):
            cfg = presets.resolve(self.preset_name, "demo", demo.DemoConfig)
            demo.generate(d, dataclasses.replace(cfg, mapping_factor=factor))
        return datasets.resolve_scene_dir(root, self.scene)

    def fingerprint(self) -> dict:
        d = self.scene_dir()
        # files whose EXIF orientation ingest ignores key the version too: builds that
        # applied the flag made other pixels from the same files
        exif = [
            str(p.relative_to(d))
            for p in datasets.source_files(d)
            if datasets.is_image(p) and datasets.exif_orientation(p) != 1
        ]
        try:
            frames = datasets.load_scene(d, query_every=self.config().query_every).frames
        except datasets.SceneError:  # `build` refuses it, naming the problem
            frames = []
        return {
            "sources": datasets.fingerprint(d),
            **({"exif_ignored": exif} if exif else {}),
            **undistortion_key(frames),
        }

    def build(self, out_dir: Path) -> dict:
        cfg = self.config()
        scene = datasets.load_scene(self.scene_dir(), query_every=cfg.query_every)
        datasets.check_mappable(scene, cfg.long_side)
        exif = datasets.exif_rotated(scene.frames)
        audit = cfg.orientation_audit and datasets.fix_orientation(scene, cfg.orientation_audit)
        cols = datasets.ingest(scene, out_dir, cfg)
        dc.write_table(cols, dc.FRAMES, out_dir / "frames.parquet")
        return {
            "layout": scene.layout,
            "metric": scene.metric,
            "train_frames": len(scene.split("train")),
            "test_frames": len(scene.split("test")),
            "exif_orientation_ignored": exif,
            "ignored_files": scene.ignored,
            **(audit or {}),
        }


class IngestQueries(ArtifactTask):
    """New query images (a folder the user names, with intrinsics.txt: see
    `datasets.read_query_folder`) at the scene's working resolution -> queries.parquet +
    images. The folder's content keys the version; its path does not."""

    CODE_VERSION = 2
    queries = luigi.Parameter(description="folder of new query images")
    KEYED_ELSEWHERE = ("queries",)  # the folder's content keys the version (fingerprint)

    def requires(self):
        return None

    def config(self):
        return presets.resolve(self.preset_name, "ingest", datasets.IngestConfig)

    def fingerprint(self) -> dict:
        qs = datasets.read_query_folder(Path(self.queries))  # a clear error before anything runs
        return {"queries": datasets.fingerprint(Path(self.queries)), **undistortion_key(qs)}

    def build(self, out_dir: Path) -> dict:
        qs = datasets.read_query_folder(Path(self.queries))
        exif = datasets.exif_rotated(qs)
        cols = datasets.ingest_queries(qs, out_dir, self.config())
        dc.write_table(cols, dc.QUERIES, out_dir / "queries.parquet")
        return {
            "folder": str(Path(self.queries).resolve()),
            "queries": len(qs),
            "exif_orientation_ignored": exif,
        }


def undistortion_key(frames) -> dict:
    """Distorted images key the version by how they are undistorted (`datasets.pinhole_K`):
    undistorted at their own intrinsics they kept a black border, where pinhole images
    were always read as stored, so theirs keep their versions."""
    return {"undistortion": "pinhole_K"} if any(f.distortion is not None for f in frames) else {}
