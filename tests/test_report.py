"""The scene report of the tiny demo pipeline: rebuilt from artifacts, compared across two
versions, and opened in headless Chromium."""

from __future__ import annotations

import json
import re

import luigi
import numpy as np
import pytest

import data_contracts as dc
import pipeline
from nacr_core import report
from pipeline import report as page_cli
from tasks import report as tasks_report


@pytest.fixture(scope="module")
def evaluated(tmp_path_factory):
    """The tiny demo evaluated twice: the preset's Stage 2 and one with another rendering-loss
    weight (a second EvaluateScene version over the same map). Returns (artifact root,
    first version's task, second's)."""
    root = tmp_path_factory.mktemp("report")
    (root / "data").mkdir()
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("NACR_DATA_ROOT", str(root / "data"))
        mp.setenv("NACR_ARTIFACT_ROOT", str(root / "artifacts"))
        mp.setenv("NACR_PRESET", "tiny")
        luigi.task_register.Register.clear_instance_cache()
        first, second = (
            pipeline.EvaluateScene(scene="demo"),
            pipeline.EvaluateScene(scene="demo", mu=0.5),
        )
        assert luigi.build([first, second], local_scheduler=True, log_level="WARNING")
        yield root / "artifacts", first, second
    luigi.task_register.Register.clear_instance_cache()


def test_ranked_views_pick_best_median_worst_with_failures_worst():
    errors = {"a": 3.0, "b": np.nan, "c": 0.5, "d": 1.0, "e": 2.0}
    assert tasks_report.ranked_views(errors) == [("best", "c"), ("median", "e"), ("worst", "b")]
    assert tasks_report.ranked_views({"a": 1.0}) == [("best", "a")]
    assert tasks_report.ranked_views({}) == []


def test_headline_marks_each_figure_against_its_goal():
    run = report.Run(
        scene="s",
        version="v",
        meta={},
        metric=True,
        queries=[],
        metrics={
            "crr": {
                "median_rot_deg": 0.5,
                "median_trans": 0.2,
                "recall_5cm_5deg": 0.95,
                "seconds_per_query": 0.1,
            },
            "npr": {
                "median_rot_deg": None,
                "median_trans": 0.01,
                "recall_5cm_5deg": 0.5,
                "seconds_per_query": 0.6,
            },
        },
        gt_centres=np.zeros((0, 3)),
        estimates={},
        mapping_centres=np.zeros((0, 3)),
        up=np.array([0.0, 0, 1]),
    )
    ok = {(h["method"], h["key"]): h["ok"] for h in report.headline(run)}
    assert ok == {
        ("crr", "median_rot_deg"): True,
        ("crr", "median_trans"): False,
        ("crr", "recall_5cm_5deg"): True,
        ("crr", "seconds_per_query"): True,
        ("npr", "median_rot_deg"): False,
        ("npr", "median_trans"): True,
        ("npr", "recall_5cm_5deg"): False,
        ("npr", "seconds_per_query"): False,
    }


def test_report_rebuilds_from_artifacts_without_rerunning(evaluated, tmp_path):
    art, first, _ = evaluated
    before = {p: p.stat().st_mtime_ns for p in art.rglob("manifest.json")}
    out = tmp_path / "page.html"
    args = ["demo", "--artifact-root", str(art), "--version", first.version()]
    assert page_cli.main([*args, "--out", str(out)]) == 0
    assert out.read_text() == (first.artifact_dir / "report.html").read_text()
    assert {p: p.stat().st_mtime_ns for p in art.rglob("manifest.json")} == before
    # every query appears, with its status, and the views are the best, median and worst
    text = out.read_text()
    errors = dc.read_table(first.artifact_dir / "errors.parquet", dc.ERRORS).to_pylist()
    assert {r["frame_id"] for r in errors} and all(r["frame_id"] in text for r in errors)
    views = json.loads((first.artifact_dir / "views.json").read_text())
    assert [v["label"] for v in views] == ["best", "median", "worst"][: len(views)]
    assert all((first.artifact_dir / f).is_file() for v in views for f in v["images"].values())


def test_report_refuses_an_unknown_version(evaluated):
    art, _, _ = evaluated
    with pytest.raises(SystemExit, match="not a complete version"):
        page_cli.main(["demo", "--artifact-root", str(art), "--version", "0123456789ab"])


def test_compare_shows_both_versions_figures(evaluated, tmp_path):
    art, first, second = evaluated
    assert first.version() != second.version()
    out = tmp_path / "compare.html"
    args = ["demo", "--artifact-root", str(art), "--version", second.version()]
    assert page_cli.main([*args, "--compare", first.version(), "--out", str(out)]) == 0
    text = out.read_text()
    a = tasks_report.run_of(first.artifact_dir)
    b = tasks_report.run_of(second.artifact_dir)
    for run in (a, b):
        assert f'data-version="{run.version}"' in text
        for h in report.headline(run):
            cell = report._fmt(h["key"], h["value"], run.metric)
            assert f'data-version="{run.version}">{cell}<' in text


def _browser_or_skip():
    pytest.importorskip("playwright.sync_api", reason="playwright drives the browser check")
    try:
        page_cli.chromium()
    except FileNotFoundError as e:
        pytest.skip(f"{e} (.ci/run installs Debian's chromium)")


def test_report_loads_in_chromium_and_every_plot_is_drawn(evaluated, tmp_path):
    _browser_or_skip()
    art, first, _ = evaluated
    page = first.artifact_dir / "report.html"
    shot = tmp_path / "report.png"
    check = page_cli.check_in_browser(page, shot)
    assert page_cli.problems(check) == []
    assert shot.stat().st_size > 0
    for width in page_cli.WIDTHS:
        c = check[width]
        assert c["console_errors"] == [] and c["requests"] == []
        assert c["scroll_width"] <= c["width"]
        assert [b["name"] for b in c["plots"]] == ["cdf", "trajectory", "curves", "stages"]
        assert all(b["drawn"] > 0.01 and b["w"] > 0 for b in c["plots"])
    # a blank region of the same screenshot is seen as blank: the check can fail
    blank = page_cli._decode(shot.read_bytes())
    w = check["desktop"]["plots"][0]["w"]
    assert (
        page_cli.drawn_fraction(np.full_like(blank, 255), {"x": 0, "y": 0, "w": w, "h": 50}) == 0.0
    )


def test_headline_in_the_browser_equals_metrics_json(evaluated):
    _browser_or_skip()
    from playwright.sync_api import sync_playwright

    _, first, _ = evaluated
    m = json.loads((first.artifact_dir / "metrics.json").read_text())
    with sync_playwright() as p:
        browser = p.chromium.launch(
            executable_path=page_cli.chromium(), args=page_cli.CHROMIUM_ARGS
        )
        tab = browser.new_page()
        tab.goto((first.artifact_dir / "report.html").as_uri())
        cells = tab.eval_on_selector_all(
            ".fig", "els => els.map(e => [e.dataset.method, e.dataset.key, e.dataset.value])"
        )
        ids = tab.eval_on_selector_all(
            "table.sortable tbody tr td:first-child", "els => els.map(e => e.textContent)"
        )
        browser.close()
    assert len(cells) == 8
    for method, key, value in cells:
        want = m[method][key]
        assert (value == "") if want is None else float(value) == want
    errors = dc.read_table(first.artifact_dir / "errors.parquet", dc.ERRORS)
    assert sorted(ids) == sorted(set(errors.column("frame_id").to_pylist()))


def test_report_page_is_self_contained(evaluated):
    _, first, _ = evaluated
    text = (first.artifact_dir / "report.html").read_text()
    text = re.sub(r'xmlns(:\w+)?="[^"]*"', "", text)  # namespace names, never fetched
    assert "http://" not in text and "https://" not in text
    assert re.findall(r'src="([a-z]+):', text) == ["data"] * text.count('src="')
