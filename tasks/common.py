"""Helpers shared by the stage tasks: reading upstream tables, seeds, train-log tables."""

from __future__ import annotations

from pathlib import Path

import data_contracts as dc
from nacr_core import datasets


def frames(artifact_dir: Path) -> datasets.FrameSet:
    table = dc.read_table(artifact_dir / "frames.parquet", dc.FRAMES)
    return datasets.frame_set(table, artifact_dir)


def seed_of(version: str) -> int:
    """Seeds derive from the artifact version, so a rerun reproduces its artifact."""
    return int(version[:8], 16)


def write_log(rows: list[dict], path: Path) -> None:
    cols = {k: [r[k] for r in rows] for k in ("step", "seconds", "metric", "value")}
    dc.write_table(cols, dc.TRAIN_LOG, path)


def last(rows: list[dict], metric: str) -> float | None:
    vals = [r["value"] for r in rows if r["metric"] == metric]
    return float(vals[-1]) if vals else None
