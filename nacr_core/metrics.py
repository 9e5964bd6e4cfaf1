"""Pose errors, summary metrics and the self-contained HTML scene report."""

from __future__ import annotations

import base64
import html
import io
import json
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


# ----------------------------------------------------------------------------- report
def _svg_cdf(series: dict[str, np.ndarray], xlabel: str, width=360, height=220) -> str:
    finite = np.concatenate([v[np.isfinite(v)] for v in series.values()] + [np.zeros(1)])
    xmax = float(np.quantile(finite, 0.95) * 1.2) or 1.0
    colours = ["#1f77b4", "#d62728", "#2ca02c"]
    parts = [
        f'<svg width="{width}" height="{height}" xmlns="http://www.w3.org/2000/svg">',
        f'<rect x="40" y="10" width="{width - 50}" height="{height - 50}" fill="none" '
        'stroke="#888"/>',
    ]
    for k, (name, v) in enumerate(series.items()):
        v = np.sort(np.where(np.isfinite(v), v, np.inf))
        pts = []
        for i, x in enumerate(v):
            px = 40 + min(x / xmax, 1) * (width - 50)
            py = 10 + (height - 50) * (1 - (i + 1) / len(v))
            pts.append(f"{px:.1f},{py:.1f}")
        parts.append(
            f'<polyline fill="none" stroke="{colours[k % 3]}" stroke-width="2" '
            f'points="40,{height - 40} {" ".join(pts)}"/>'
        )
        parts.append(
            f'<text x="{50 + 90 * k}" y="25" fill="{colours[k % 3]}" '
            f'font-size="12">{html.escape(name)}</text>'
        )
    parts.append(
        f'<text x="40" y="{height - 22}" font-size="11">0</text>'
        f'<text x="{width - 60}" y="{height - 22}" font-size="11">{xmax:.3g}</text>'
        f'<text x="{width / 2 - 40}" y="{height - 5}" font-size="12">'
        f"{html.escape(xlabel)}</text></svg>"
    )
    return "".join(parts)


def _svg_topdown(tracks: dict[str, np.ndarray], mapping: np.ndarray, size=360) -> str:
    allp = np.concatenate([mapping] + [t for t in tracks.values() if len(t)])
    allp = allp[np.isfinite(allp).all(1)]
    # top-down: the two axes of largest spread
    ax = np.argsort(allp.std(0))[::-1][:2]
    lo, hi = allp[:, ax].min(0), allp[:, ax].max(0)
    span = max((hi - lo).max(), 1e-9)

    def xy(p):
        q = (p[ax] - lo) / span
        return 10 + q[0] * (size - 20), size - 10 - q[1] * (size - 20)

    parts = [f'<svg width="{size}" height="{size}" xmlns="http://www.w3.org/2000/svg">']
    for p in mapping:
        x, y = xy(p)
        parts.append(f'<circle cx="{x:.1f}" cy="{y:.1f}" r="1.5" fill="#bbb"/>')
    colours = {"ground truth": "#000", "crr": "#1f77b4", "npr": "#d62728"}
    for name, t in tracks.items():
        for p in t:
            if np.isfinite(p).all():
                x, y = xy(p)
                parts.append(
                    f'<circle cx="{x:.1f}" cy="{y:.1f}" r="3" fill="none" '
                    f'stroke="{colours.get(name, "#2ca02c")}"/>'
                )
    parts.append(
        '<text x="10" y="14" font-size="11">grey: mapping, black: ground truth, '
        "blue: CRR, red: CRR+NPR</text></svg>"
    )
    return "".join(parts)


def _png_b64(rgb: np.ndarray) -> str:
    import imageio.v3 as iio

    buf = io.BytesIO()
    iio.imwrite(buf, rgb, extension=".png")
    return base64.b64encode(buf.getvalue()).decode()


def write_report(
    path,
    scene: str,
    metrics: dict,
    errors: dict[str, PoseErrors],
    tracks: dict[str, np.ndarray],
    mapping_centres: np.ndarray,
    pairs: list[tuple[str, np.ndarray, np.ndarray]],
    stages: list[dict],
) -> None:
    """One self-contained HTML page: metrics, error CDFs, top-down trajectories, a few
    query/render pairs, per-stage timings and headline figures, and every query's errors."""
    e = html.escape
    rows = []
    for name, m in metrics.items():
        rows.append(
            f"<tr><th>{e(name)}</th>"
            + "".join(
                f"<td>{v:.4g}</td>" if isinstance(v, float) else f"<td>{e(str(v))}</td>"
                for v in m.values()
            )
            + "</tr>"
        )
    head = "".join(f"<th>{e(k)}</th>" for k in next(iter(metrics.values())))
    q_rows = []
    names = list(errors)
    for i, fid in enumerate(errors[names[0]].frame_ids):
        cells = "".join(
            f"<td>{errors[n].rot_deg[i]:.3f}</td><td>{errors[n].trans[i]:.4f}</td>" for n in names
        )
        q_rows.append(f"<tr><td>{e(fid)}</td>{cells}</tr>")
    q_head = "".join(f"<th>{e(n)} rot (deg)</th><th>{e(n)} trans</th>" for n in names)
    imgs = "".join(
        f'<figure><img src="data:image/png;base64,{_png_b64(q)}"/>'
        f'<img src="data:image/png;base64,{_png_b64(r)}"/><figcaption>{e(fid)}: query | '
        f"render at CRR+NPR estimate</figcaption></figure>"
        for fid, q, r in pairs
    )
    st = "".join(
        f"<tr><td>{e(s['stage'])}</td><td>{e(s['version'])}</td>"
        f"<td>{s['duration_s']:.1f}</td><td>{e(json.dumps(s['figures']))}</td></tr>"
        for s in stages
    )
    page = f"""<!doctype html><html><head><meta charset="utf-8"><title>NaCR report: {e(scene)}
</title><style>body{{font-family:sans-serif;margin:2em}}table{{border-collapse:collapse}}
td,th{{border:1px solid #ccc;padding:3px 6px;font-size:13px}}img{{margin:2px}}
figure{{display:inline-block}}</style></head><body>
<h1>NaCR localization report: {e(scene)}</h1>
<h2>Metrics</h2><table><tr><th>method</th>{head}</tr>{"".join(rows)}</table>
<h2>Error CDFs</h2>
{_svg_cdf({n: errors[n].rot_deg for n in names}, "rotation error (deg)")}
{_svg_cdf({n: errors[n].trans for n in names}, "translation error (scene units)")}
<h2>Trajectory (top-down)</h2>{_svg_topdown(tracks, mapping_centres)}
<h2>Queries and renders</h2>{imgs}
<h2>Map stages</h2><table><tr><th>stage</th><th>version</th><th>seconds</th><th>figures</th>
</tr>{st}</table>
<h2>Every query</h2><table><tr><th>query</th>{q_head}</tr>{"".join(q_rows)}</table>
</body></html>"""
    with open(path, "w") as f:
        f.write(page)
