"""Slow end-to-end run (python -m pytest -m slow): EvaluateScene on the demo at the `cpu`
preset from nothing. Its final poses (CRR + NPR) must reach the demo's goals (0.3 deg and 1 cm,
medians; docs/BENCHMARKS.md has the measured figures) and beat a naive baseline: the pose of
the mapping image most similar to the query (mean absolute difference of 32x24 grey
thumbnails)."""

import json

import cv2
import luigi
import numpy as np
import pytest

import pipeline
from nacr_core import geometry as geo
from nacr_core import metrics
from tasks.common import frames


def nearest_image_baseline(fs) -> tuple[float, float]:
    def thumb(i):
        return cv2.resize(
            cv2.cvtColor(fs.image(i), cv2.COLOR_RGB2GRAY),
            (32, 24),
            interpolation=cv2.INTER_AREA,
        ).astype(float)

    train, test = fs.select("train"), fs.select("test")
    maps = np.stack([thumb(i) for i in train])
    Rs, cs = [], []
    for i in test:
        j = train[int(np.abs(maps - thumb(i)).mean((1, 2)).argmin())]
        Rs.append(fs.R_N33[j])
        cs.append(fs.centres_N3[j])
    e = metrics.pose_errors(test, Rs, cs, fs.R_N33[test], fs.centres_N3[test])
    return float(np.median(e.rot_deg)), float(np.median(e.trans))


@pytest.mark.slow
def test_evaluate_demo_beats_the_nearest_image_baseline(roots, monkeypatch):
    monkeypatch.setenv("NACR_PRESET", "cpu")
    task = pipeline.EvaluateScene(scene="demo")
    assert luigi.build([task], local_scheduler=True, log_level="WARNING")
    m = json.loads((task.artifact_dir / "metrics.json").read_text())
    fs = frames(task.upstream_dir("IngestScene"))
    base_rot, base_trans = nearest_image_baseline(fs)
    assert m["npr"]["median_rot_deg"] <= 0.3, m["npr"]
    assert m["npr"]["median_trans"] <= 0.01, m["npr"]
    assert m["npr"]["median_rot_deg"] < base_rot, (m["npr"], base_rot)
    assert m["npr"]["median_trans"] < base_trans, (m["npr"], base_trans)
    assert np.isfinite(m["crr"]["median_rot_deg"]) and m["crr"]["queries"] == len(fs.select("test"))
    assert geo.scene_scale(fs.centres_N3[fs.select("train")]) == pytest.approx(m["scene_scale"])
