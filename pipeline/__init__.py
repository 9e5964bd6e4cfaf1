"""Entry points for `luigi --module pipeline <Task> --scene <name>`.

- MapScene: a scene's map (ingest, NeRF, anchor index, views, references, Stage 1, Stage 2).
- LocalizeScene: MapScene + localization of the scene's queries (CRR, then NPR refinement).
- EvaluateScene: LocalizeScene + errors, metrics.json and report.html.
- RemapScenes: EvaluateScene (the map, the queries' poses and their errors) for every scene
  under the data root: the cron entry.
Every stage task is re-exported so that it can be run or inspected on its own.
"""

from __future__ import annotations

from pathlib import Path

import luigi

from tasks.anchors import BuildAnchorIndex
from tasks.base import SceneParams, settings
from tasks.ingest import IngestQueries, IngestScene
from tasks.localize import EvaluateScene, LocalizeQueries, RefinePoses, _Queries
from tasks.nerf import FilterViews, FitNerf, RenderViews
from tasks.regressor import RegressorSwitches, SelectReferenceViews, TrainStage1, TrainStage2

# Every stage task of a scene's evaluation, in DAG order (what bench, inspection and tests
# iterate over); IngestQueries stands in for the test split where `--queries` is given.
STAGES = [
    task.__name__
    for task in (
        IngestScene,
        FitNerf,
        BuildAnchorIndex,
        RenderViews,
        FilterViews,
        SelectReferenceViews,
        TrainStage1,
        TrainStage2,
        LocalizeQueries,
        RefinePoses,
        EvaluateScene,
    )
]
MAP_STAGES = STAGES[: STAGES.index("TrainStage2") + 1]  # what MapScene builds

__all__ = [
    "STAGES",
    "MAP_STAGES",
    *STAGES,
    "IngestQueries",
    "MapScene",
    "LocalizeScene",
    "RemapScenes",
]


class _SceneWrapper(RegressorSwitches, SceneParams, luigi.WrapperTask):
    """An entry point that is complete when its TARGET stage (with the same switches) is."""

    TARGET: type = TrainStage2

    def requires(self):
        return self.clone(self.TARGET)


class MapScene(_SceneWrapper):
    """The map of a scene: everything up to Stage-2 training, and NPR's anchor index."""

    TARGET = TrainStage2

    def requires(self):
        return [self.clone(TrainStage2), BuildAnchorIndex(scene=self.scene, preset=self.preset)]


class LocalizeScene(_Queries, _SceneWrapper):
    """Map + refined poses of the scene's queries (`--queries DIR`: of new images)."""

    TARGET = RefinePoses


class RemapScenes(luigi.WrapperTask):
    """EvaluateScene, and so the whole map, for every scene folder under the data root (the
    cron entry)."""

    preset = luigi.Parameter(default="")

    def requires(self):
        root = Path(settings()["data_root"])
        scenes = (
            sorted(p.name for p in root.iterdir() if p.is_dir() and not p.name.startswith("."))
            if root.is_dir()
            else []
        )
        return [EvaluateScene(scene=s, preset=self.preset) for s in scenes]
