"""Pose errors and summary metrics."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import geometry as geo


@dataclass
class PoseErrors:
    frame_ids: list[str]
    rot_deg: np.ndarray
    """Rotation error per query, degrees (NaN for a failed query)."""
    trans: np.ndarray
    """Centre distance per query, scene units (NaN for a failed query)."""
    trans_along: np.ndarray | None = None
    """The part of that distance along the query's true viewing axis, scene units: the
    centre's depth error. Rays of a narrow field of view fix it worst (docs/EXPERIMENTS.md:
    Translation along the viewing axis)."""


def pose_errors(frame_ids, R_est, c_est, R_gt, c_gt) -> PoseErrors:
    rot, tr, along = [], [], []
    for Re, ce, Rg, cg in zip(R_est, c_est, R_gt, c_gt):
        if Re is None or ce is None:
            rot.append(np.nan)
            tr.append(np.nan)
            along.append(np.nan)
        else:
            rot.append(geo.rotation_error_deg(Re, Rg))
            tr.append(geo.translation_error(ce, cg))
            along.append(abs(float((np.asarray(ce) - cg) @ np.asarray(Rg)[:, 2])))
    return PoseErrors(list(frame_ids), np.array(rot), np.array(tr), np.array(along))


def summarise(err: PoseErrors, scale: float, metric: bool, seconds_per_query: float) -> dict:
    """Medians and recalls. A failed query counts as infinitely wrong (in the medians too)."""
    rot = np.where(np.isfinite(err.rot_deg), err.rot_deg, np.inf)
    tr = np.where(np.isfinite(err.trans), err.trans, np.inf)
    rel = tr / scale
    along = err.trans_along if err.trans_along is not None else np.full(len(tr), np.nan)
    along_rel = np.where(np.isfinite(along), along, np.inf) / scale

    def recall(t_lim, r_lim, values):
        return float(np.mean((values <= t_lim) & (rot <= r_lim))) if len(rot) else 0.0

    out = {
        "queries": len(rot),
        "median_rot_deg": float(np.median(rot)) if len(rot) else None,
        "median_trans": float(np.median(tr)) if len(tr) else None,
        "median_trans_rel": float(np.median(rel)) if len(rel) else None,
        "median_trans_along_rel": float(np.median(along_rel)) if len(rel) else None,
        "recall_2pct_2deg": recall(0.02, 2, rel),
        "recall_5pct_5deg": recall(0.05, 5, rel),
        "seconds_per_query": float(seconds_per_query),
    }
    if metric:
        out.update(
            {
                "recall_5cm_5deg": recall(0.05, 5, tr),
                "recall_10cm_5deg": recall(0.10, 5, tr),
                "recall_50cm_5deg": recall(0.50, 5, tr),
            }
        )
    return {k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in out.items()}


def evaluate(fids, statuses, R_est, c_est, seconds, R_gt, c_gt, scale: float, metric: bool):
    """One method's poses (None where a query failed) against the truth: the per-query
    errors and their summary (`summarise`), with each status's count and, where some queries
    were kept unrefined (NPR), the summary over the refined ones alone (`refined_only`)."""
    e = pose_errors(fids, R_est, c_est, R_gt, c_gt)
    summary = summarise(e, scale, metric, float(np.mean(seconds)) if len(fids) else 0.0)
    statuses = list(statuses)
    summary["status_counts"] = {s: statuses.count(s) for s in sorted(set(statuses))}
    if "kept_unrefined" in statuses:
        refined = [j for j, s in enumerate(statuses) if s == "refined"]
        sub = PoseErrors(
            [fids[j] for j in refined],
            e.rot_deg[refined],
            e.trans[refined],
            e.trans_along[refined],
        )
        summary["refined_only"] = summarise(sub, scale, metric, summary["seconds_per_query"])
    return e, summary


def error_columns(errors: dict[str, PoseErrors], statuses: dict[str, list], scale: float):
    """The errors table's columns: a row per query and method, None where it failed."""
    cols = {
        k: []
        for k in ("frame_id", "method", "status", "rot_deg", "trans", "trans_rel", "trans_along")
    }
    for method, e in errors.items():
        for j, f in enumerate(e.frame_ids):
            cols["frame_id"].append(f)
            cols["method"].append(method)
            cols["status"].append(statuses[method][j])
            for k, v in (
                ("rot_deg", e.rot_deg[j]),
                ("trans", e.trans[j]),
                ("trans_rel", e.trans[j] / scale),
                ("trans_along", e.trans_along[j]),
            ):
                cols[k].append(float(v) if np.isfinite(v) else None)
    return cols
