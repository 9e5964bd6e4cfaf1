"""demo_xN, and how each map stage's work grows with the mapping frames (counts, not times)."""

import json

import luigi
import numpy as np

import pipeline
from nacr_core import demo
from tasks.common import frames


def _map(scene: str) -> dict:
    assert luigi.build([pipeline.MapScene(scene=scene)], local_scheduler=True, log_level="WARNING")
    return {st: pipeline.__dict__[st](scene=scene) for st in pipeline.MAP_STAGES}


def test_demo_xn_has_n_times_the_mapping_frames_and_the_same_queries(roots):
    data, _ = roots
    names = ("demo", "DEMO_x1", "demo_x16", "demo_x0", "demox2")
    assert [demo.factor_of(s) for s in names] == [1, 1, 16, None, None]
    x1, x4 = _map("demo"), _map("demo_x4")
    a = frames(x1["IngestScene"].artifact_dir)
    b = frames(x4["IngestScene"].artifact_dir)
    assert len(b.select("train")) == 4 * len(a.select("train"))
    qa, qb = a.select("test"), b.select("test")
    assert [a.frame_ids[i] for i in qa] == [b.frame_ids[i] for i in qb]
    np.testing.assert_allclose(b.centres_N3[qb], a.centres_N3[qa])
    np.testing.assert_array_equal(b.image(qb[0]), a.image(qa[0]))
    assert json.loads((data / "demo_x4" / "demo.json").read_text())["mapping_factor"] == 4

    # no map stage's work grows faster than its mapping frames; the per-frame ones grow
    grown = {}
    for st in pipeline.MAP_STAGES:
        w1, w4 = _work(x1[st]), _work(x4[st])
        for k, n1 in w1.items():
            ratio = w4.get(k, 0) / n1
            grown[(st, k)] = ratio
            assert ratio <= 4 * 1.15, (st, k, w1[k], w4.get(k))
    assert grown[("IngestScene", "images_read")] > 3
    assert grown[("BuildAnchorIndex", "pairs_matched")] > 3
    assert grown[("RenderViews", "rays_rendered")] > 3


def _work(task) -> dict:
    return json.loads((task.artifact_dir / "manifest.json").read_text())["work"]
