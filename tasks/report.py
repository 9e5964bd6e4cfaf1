"""The scene report from artifacts on disk: the views EvaluateScene renders for it, and the
`report.Run` gathered from an EvaluateScene version and everything upstream of it, so that a
page can be rebuilt (`python -m pipeline.report`) without rerunning any stage."""

from __future__ import annotations

import json
from pathlib import Path

import imageio.v3 as iio
import numpy as np

import data_contracts as dc
from data_contracts import read_manifest
from nacr_core import report

from .common import frames

VIEWS = "views.json"
STAGE_OF = {"crr": "LocalizeQueries", "npr": "RefinePoses"}  # where each method's poses are


def ranked_views(errors: dict[str, float]) -> list[tuple[str, str]]:
    """(label, frame_id) of the best, median and worst queries by an error (a failed query,
    NaN, counts as worst), each query once."""
    order = sorted(errors, key=lambda f: (np.nan_to_num(errors[f], nan=np.inf), f))
    picks = {"best": 0, "median": (len(order) - 1) // 2, "worst": len(order) - 1}
    seen, out = set(), []
    for label, i in picks.items():
        if order and order[i] not in seen:
            seen.add(order[i])
            out.append((label, order[i]))
    return out


def write_views(out_dir: Path, picks, images: dict[str, dict[str, np.ndarray]]) -> None:
    """PNGs under out_dir/views/ and their index, views.json: per pick its label, frame id
    and {caption: file}. `images`: frame_id -> {caption: RGB uint8}."""
    (out_dir / "views").mkdir()
    index = []
    for label, fid in picks:
        files = {}
        for k, (caption, rgb) in enumerate(images[fid].items()):
            name = f"views/{label}-{k}.png"
            iio.imwrite(out_dir / name, rgb)
            files[caption] = name
        index.append({"label": label, "frame_id": fid, "images": files})
    (out_dir / VIEWS).write_text(json.dumps(index, indent=2))


def upstream_manifests(scene_dir: Path, upstream: dict[str, str]) -> dict[str, tuple[Path, dict]]:
    """Stage -> (its artifact dir, its manifest), for every stage upstream of `upstream`
    (stage -> version), followed through each manifest's own upstream."""
    seen, todo = {}, sorted(upstream.items())
    while todo:
        stage, version = todo.pop()
        if stage in seen:
            continue
        d = scene_dir / stage / version
        m = read_manifest(d / "manifest.json")
        seen[stage] = (d, m)
        todo += sorted(m["upstream"].items())
    return dict(sorted(seen.items()))


def collect(
    eval_dir: Path, version: str, scene_dir: Path, upstream: dict[str, str], meta: dict
) -> report.Run:
    """The report's `Run` of EvaluateScene `version` from its files in eval_dir (its
    metrics.json, errors.parquet and views) and its upstream artifacts (stage -> version)
    under scene_dir."""
    from .localize import read_poses

    ups = upstream_manifests(scene_dir, upstream)
    ing_dir, ing = ups["IngestScene"]
    fs = frames(ing_dir)
    train, test = fs.select("train"), fs.select("test")
    fids = [fs.frame_ids[i] for i in test]
    rows = {f: {"frame_id": f} for f in fids}
    for r in dc.read_table(eval_dir / "errors.parquet", dc.ERRORS).to_pylist():
        q = rows[r["frame_id"]]
        m = r["method"]
        q.update({f"{m}_{k}": r[k] for k in ("status", "rot_deg", "trans", "trans_rel")})
    poses = {m: read_poses(ups[st][0] / "poses.parquet") for m, st in STAGE_OF.items()}
    estimates = {
        m: np.array(
            [p[f].centre if p[f].centre is not None else [np.nan] * 3 for f in fids], float
        ).reshape(-1, 3)
        for m, p in poses.items()
    }
    for f, p in poses["npr"].items():
        if f in rows:
            rows[f].update(
                npr_anchors=p.row["anchors"], npr_inliers=p.row["inliers"], npr_note=p.row["note"]
            )
    views = [
        report.View(
            v["label"],
            v["frame_id"],
            {k: iio.imread(eval_dir / name) for k, name in v["images"].items()},
        )
        for v in json.loads((eval_dir / VIEWS).read_text())
    ]
    logs = {
        stage: dc.read_table(d / "train_log.parquet", dc.TRAIN_LOG).to_pylist()
        for stage, (d, _) in ups.items()
        if (d / "train_log.parquet").is_file()
    }
    stages = [
        {
            "stage": s,
            "version": m["version"],
            "duration_s": m["duration_s"],
            "figures": m["figures"],
        }
        for s, (_, m) in ups.items()
    ]
    return report.Run(
        scene=scene_dir.name,
        version=version,
        meta=meta,
        metrics=json.loads((eval_dir / "metrics.json").read_text()),
        metric=bool(ing["figures"].get("metric")),
        queries=[rows[f] for f in fids],
        gt_centres=fs.centres_N3[test],
        estimates=estimates,
        mapping_centres=fs.centres_N3[train],
        up=-fs.R_N33[train][:, :, 1].mean(0),
        views=views,
        stages=stages,
        logs=logs,
    )


def meta_of(manifest: dict) -> dict:
    """The headline's date, commit, preset and machine from an EvaluateScene manifest."""
    return {
        "date": manifest["finished"][:10],
        "commit": manifest.get("commit"),
        "preset": manifest["parameters"].get("preset"),
        "machine": manifest.get("machine"),
    }


def run_of(eval_dir: Path) -> report.Run:
    """The `Run` of a complete EvaluateScene version dir (<root>/<scene>/EvaluateScene/<v>)."""
    m = read_manifest(eval_dir / "manifest.json")
    return collect(eval_dir, m["version"], eval_dir.parent.parent, m["upstream"], meta_of(m))
