"""The scene report: one self-contained HTML page from a `Run` (an EvaluateScene's figures).

Plots are matplotlib figures inlined as SVG (text drawn as paths), images are PNG data URIs and
the one script (sorting the query table) is inline, so the page needs nothing but itself. The
headline compares each figure with the product's targets (`GOALS`).
"""

from __future__ import annotations

import base64
import html
import io
import json
import re
from dataclasses import dataclass, field

import numpy as np

METHODS = {"crr": "CRR", "npr": "CRR + NPR"}
COLOURS = {"crr": "#1f77b4", "npr": "#d62728"}

# Targets a map is judged by: median rotation and translation (5 cm where the scene is
# metric, else 1% of the scene scale), recall at 5 cm / 5 deg (or 5% / 5 deg) and seconds a
# query for each method.
GOALS = {
    "median_rot_deg": 1.0,
    "median_trans": 0.05,
    "median_trans_rel": 0.01,
    "recall": 0.9,
    "seconds_per_query": {"crr": 0.2, "npr": 0.5},
}


@dataclass
class View:
    """One query shown as images: `images` maps a caption ("query", "CRR", "CRR + NPR") to
    an RGB uint8 array."""

    label: str
    frame_id: str
    images: dict[str, np.ndarray]


@dataclass
class Run:
    """What a report shows of one EvaluateScene version."""

    scene: str
    version: str
    meta: dict
    """date, commit, preset, machine (strings; absent ones print as "unknown")."""
    metrics: dict
    """metrics.json: per method a summary (`metrics.summarise`), and scene_scale."""
    metric: bool
    queries: list[dict]
    """Per query: frame_id and, per method m, m_status, m_rot_deg, m_trans (None where it
    failed) and m_trans_rel, and npr_anchors, npr_inliers, npr_note."""
    gt_centres: np.ndarray
    estimates: dict[str, np.ndarray]
    """method -> (Q, 3) estimated centres in `queries` order (NaN where failed)."""
    mapping_centres: np.ndarray
    up: np.ndarray
    """The scene's up direction (the mapping cameras' mean up), for the top-down view."""
    views: list[View] = field(default_factory=list)
    stages: list[dict] = field(default_factory=list)
    """Per upstream stage: stage, version, duration_s, figures."""
    logs: dict[str, list[dict]] = field(default_factory=dict)
    """Stage -> its train_log rows (step, metric, value)."""


# ----------------------------------------------------------------------------- figures
def headline(run: Run) -> list[dict]:
    """The headline figures: per method its median rotation and translation, its recall and
    its seconds a query, each with the goal and whether it is met."""
    t_key = "median_trans" if run.metric else "median_trans_rel"
    r_key = "recall_5cm_5deg" if run.metric else "recall_5pct_5deg"
    out = []
    for m in METHODS:
        s = run.metrics.get(m, {})
        for key, goal, at_most in (
            ("median_rot_deg", GOALS["median_rot_deg"], True),
            (t_key, GOALS[t_key], True),
            (r_key, GOALS["recall"], False),
            ("seconds_per_query", GOALS["seconds_per_query"][m], True),
        ):
            v = s.get(key)
            ok = v is not None and (v <= goal if at_most else v >= goal)
            out.append(
                {"method": m, "key": key, "value": v, "goal": goal, "at_most": at_most, "ok": ok}
            )
    return out


def _fmt(key: str, v, metric: bool) -> str:
    if v is None:
        return "—"
    if key == "median_rot_deg" or key.endswith("rot_deg"):
        return f"{v:.3g}°"
    if key in ("median_trans", "trans"):
        return f"{v * 100:.3g} cm" if metric else f"{v:.3g} (scene units)"
    if key.endswith("_rel") or key.startswith("recall"):
        return f"{v * 100:.3g}%"
    if key == "seconds_per_query":
        return f"{v:.3g} s"
    return f"{v:.4g}" if isinstance(v, float) else str(v)


_LABELS = {
    "median_rot_deg": "median rotation",
    "median_trans": "median translation",
    "median_trans_rel": "median translation / scene scale",
    "recall_5cm_5deg": "recall 5 cm / 5°",
    "recall_5pct_5deg": "recall 5% / 5°",
    "seconds_per_query": "seconds a query",
}


# ----------------------------------------------------------------------------- plots
def _svg(fig) -> str:
    import matplotlib

    buf = io.StringIO()
    with matplotlib.rc_context({"svg.hashsalt": "nacr", "svg.fonttype": "path"}):
        fig.savefig(buf, format="svg", bbox_inches="tight", metadata={"Date": None})
    text = buf.getvalue()
    # the RDF block names matplotlib and Dublin Core by URL; the page needs none of it
    return re.sub(r"<metadata>.*?</metadata>", "", text[text.index("<svg") :], flags=re.S)


def _figure(w: float, h: float):
    from matplotlib.figure import Figure

    return Figure(figsize=(w, h), dpi=96, layout="constrained")


def _cdf_axis(ax, series: dict[str, np.ndarray], thresholds, xlabel: str, styles=None) -> None:
    """Empirical CDFs of errors (failed queries, NaN, keep the curve below 1), log x where
    the errors span more than a decade, and the recall thresholds as dashed lines."""
    finite = np.concatenate([v[np.isfinite(v)] for v in series.values()] + [np.array(thresholds)])
    positive = finite[finite > 0]
    lo = positive.min() / 2 if len(positive) else 1e-3
    log = len(positive) > 1 and positive.max() / positive.min() > 10
    for name, v in series.items():
        x = np.sort(np.maximum(v[np.isfinite(v)], lo))
        y = np.arange(1, len(x) + 1) / max(len(v), 1)
        style = (styles or {}).get(name, {})
        ax.step(np.r_[lo, x], np.r_[0, y], where="post", label=name, lw=2, **style)
    for t in thresholds:
        ax.axvline(t, color="0.4", ls="--", lw=1)
        ax.annotate(
            f"{t:g}",
            (t, 1.02),
            xycoords=("data", "axes fraction"),
            ha="center",
            fontsize=8,
            color="0.3",
        )
    if log:
        ax.set_xscale("log")
    ax.set_ylim(0, 1.05)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("fraction of queries")
    ax.grid(True, which="major", alpha=0.4)
    ax.grid(True, which="minor", alpha=0.15)
    ax.legend(loc="best", fontsize=8)  # where the curves leave room


def _errors(run: Run, method: str, key: str) -> np.ndarray:
    return np.array(
        [np.nan if q[f"{method}_{key}"] is None else q[f"{method}_{key}"] for q in run.queries],
        float,
    )


def plot_cdfs(run: Run, other: Run | None = None) -> str:
    """Rotation and translation error CDFs of both methods (and of `other`'s, dashed)."""
    t_unit = "cm" if run.metric else "% of the scene scale"
    t_thresholds = [5.0] if run.metric else [2.0, 5.0]
    fig = _figure(8.4, 3.2)
    ax_r, ax_t = fig.subplots(1, 2)
    for ax, key, scale, thresholds, label in (
        (ax_r, "rot_deg", 1.0, [2.0, 5.0], "rotation error (°)"),
        (ax_t, _trans_key(run), 100.0, t_thresholds, f"translation error ({t_unit})"),
    ):
        series, styles = {}, {}
        for r, tag, ls in ((run, "", "-"), (other, f" ({other.version})" if other else "", "--")):
            if r is None:
                continue
            for m, name in METHODS.items():
                series[name + tag] = _errors(r, m, key) * scale
                styles[name + tag] = {"color": COLOURS[m], "ls": ls}
        _cdf_axis(ax, series, thresholds, label, styles)
    return _svg(fig)


def _plane(up: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two horizontal axes (perpendicular to `up`), the first along the points' widest
    horizontal spread."""
    up = up / np.linalg.norm(up)
    flat = points - np.outer(points @ up, up)
    flat = flat - flat.mean(0)
    _, _, vt = np.linalg.svd(flat, full_matrices=False)
    a = vt[0] - (vt[0] @ up) * up
    a /= np.linalg.norm(a)
    return a, np.cross(up, a)


def _nice(length: float) -> float:
    """The largest 1, 2 or 5 x 10^k not above `length`."""
    k = 10 ** np.floor(np.log10(length))
    return max(m * k for m in (1, 2, 5) if m * k <= length)


def plot_trajectories(run: Run) -> str:
    """Top-down and side views: the mapping cameras as a line, the true query centres, and
    each estimate joined to its truth; a scale bar in scene units (metres where metric)."""
    from matplotlib.collections import LineCollection
    from mpl_toolkits.axes_grid1.anchored_artists import AnchoredSizeBar

    up = run.up / np.linalg.norm(run.up)
    a, b = _plane(up, run.mapping_centres)
    fig = _figure(8.4, 4.0)
    axes = fig.subplots(1, 2)
    for ax, (u, v), title in ((axes[0], (a, b), "top-down"), (axes[1], (a, up), "side")):

        def proj(p, u=u, v=v):
            return np.stack([p @ u, p @ v], -1)

        ax.plot(*proj(run.mapping_centres).T, color="0.7", lw=1, label="mapping cameras")
        gt = proj(run.gt_centres)
        for m, name in METHODS.items():
            est = proj(run.estimates[m])
            ok = np.isfinite(est).all(1)
            ax.add_collection(
                LineCollection(np.stack([gt[ok], est[ok]], 1), colors=COLOURS[m], lw=1, alpha=0.8)
            )
            ax.scatter(*est[ok].T, s=14, color=COLOURS[m], marker="x", label=name, zorder=3)
        ax.scatter(*gt.T, s=12, color="black", label="ground truth", zorder=4)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(title, fontsize=10)
        ax.set_xticks([])
        ax.set_yticks([])
        span = np.ptp(np.r_[proj(run.mapping_centres), gt], 0).max()
        bar = _nice(span / 4) if span > 0 else 1.0
        unit = " m" if run.metric else " (scene units)"
        ax.add_artist(
            AnchoredSizeBar(
                ax.transData,
                bar,
                f"{bar:g}{unit}",
                "lower right",
                frameon=False,
                size_vertical=0,
                fontproperties={"size": 8},
            )
        )
    # one legend for both views, below them, where it hides no camera
    fig.legend(
        *axes[0].get_legend_handles_labels(), loc="outside lower center", ncols=4, fontsize=8
    )
    return _svg(fig)


def plot_curves(logs: dict[str, list[dict]]) -> str | None:
    """Each stage's training curves: its loss and, on a second axis, PSNR (FitNerf) or the
    ray direction error (the regressor's stages)."""
    shown = {s: rows for s, rows in logs.items() if rows}
    if not shown:
        return None
    fig = _figure(8.4, 2.8 * len(shown))
    axes = np.atleast_1d(fig.subplots(len(shown), 1))
    for ax, (stage, rows) in zip(axes, shown.items()):
        series: dict[str, list] = {}
        for r in rows:
            series.setdefault(r["metric"], []).append((r["step"], r["value"]))
        losses = [k for k in series if k.startswith("loss")]
        right = [k for k in series if k not in losses]
        for k in losses:
            ax.plot(*np.array(series[k]).T, lw=1.5, label=k)
        ax.set_ylabel("loss")
        ax.set_xlabel("step")
        ax.set_title(stage, fontsize=10, loc="left")
        ax.grid(True, alpha=0.4)
        handles, labels = ax.get_legend_handles_labels()
        if right:
            ax2 = ax.twinx()
            for i, k in enumerate(right):
                ax2.plot(
                    *np.array(series[k]).T,
                    lw=1.5,
                    ls="--",
                    marker=".",
                    color=f"C{len(losses) + i}",
                    label=k,
                )
            ax2.set_ylabel("PSNR (dB)" if any("psnr" in k for k in right) else ", ".join(right))
            h2, l2 = ax2.get_legend_handles_labels()
            handles, labels = handles + h2, labels + l2
        # above the plot, right of the title, where it hides no curve
        ax.legend(
            handles,
            labels,
            fontsize=8,
            loc="lower right",
            bbox_to_anchor=(1, 1),
            ncols=len(labels),
            frameon=False,
            borderaxespad=0.2,
        )
    return _svg(fig)


def plot_stage_times(stages: list[dict]) -> str | None:
    if not stages:
        return None
    fig = _figure(8.4, 0.3 * len(stages) + 0.8)
    ax = fig.subplots()
    names = [s["stage"] for s in stages]
    ax.barh(names, [s["duration_s"] for s in stages], color="#4c72b0")
    ax.invert_yaxis()
    ax.set_xlabel("seconds")
    ax.grid(True, axis="x", alpha=0.4)
    return _svg(fig)


# ----------------------------------------------------------------------------- page
def _png(rgb: np.ndarray) -> str:
    import imageio.v3 as iio

    buf = io.BytesIO()
    iio.imwrite(buf, np.asarray(rgb, np.uint8), extension=".png")
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode()


def _plot(title: str, svg: str | None, name: str) -> str:
    return (
        ""
        if svg is None
        else (
            f'<h2>{html.escape(title)}</h2><figure class="plot" data-plot="{name}">{svg}</figure>'
        )
    )


def _headline_html(run: Run) -> str:
    e = html.escape
    meta = " · ".join(
        f"{k} <b>{e(str(run.meta.get(k) or 'unknown'))}</b>"
        for k in ("date", "commit", "preset", "machine")
    )
    rows = {m: [] for m in METHODS}
    for h in headline(run):
        cls = "ok" if h["ok"] else "miss"
        rel = "≤" if h["at_most"] else "≥"
        value = "" if h["value"] is None else repr(float(h["value"]))
        rows[h["method"]].append(
            f'<div class="fig {cls}" data-method="{h["method"]}" data-key="{h["key"]}" '
            f'data-value="{value}"><span class="what">{_LABELS[h["key"]]}</span>'
            f'<span class="val">{_fmt(h["key"], h["value"], run.metric)}</span>'
            f'<span class="goal">goal {rel} {_fmt(h["key"], h["goal"], run.metric)}</span></div>'
        )
    cells = "".join(
        f'<h3>{METHODS[m]}</h3><div class="headline">{"".join(r)}</div>' for m, r in rows.items()
    )
    return f'<p class="meta">{meta}</p>{cells}'


def _compare_html(run: Run, other: Run) -> str:
    e = html.escape
    rows = []
    for h, o in zip(headline(run), headline(other)):
        a, b = o["value"], h["value"]
        change = "—" if a is None or b is None else f"{b - a:+.3g}"
        rows.append(
            f"<tr><td>{METHODS[h['method']]}: {_LABELS[h['key']]}</td>"
            f'<td data-version="{e(other.version)}">{_fmt(h["key"], a, run.metric)}</td>'
            f'<td data-version="{e(run.version)}">{_fmt(h["key"], b, run.metric)}</td>'
            f"<td>{change}</td></tr>"
        )
    return (
        f'<h2>Against version {e(other.version)}</h2><div class="scroll"><table><tr><th>figure'
        f"</th><th>{e(other.version)} ({e(str(other.meta.get('date') or 'unknown'))})</th>"
        f"<th>{e(run.version)} (this)</th><th>change</th></tr>{''.join(rows)}</table></div>"
    )


def _views_html(run: Run) -> str:
    e = html.escape
    by_id = {q["frame_id"]: q for q in run.queries}
    out = []
    for v in run.views:
        q = by_id.get(v.frame_id, {})
        t = _trans_key(run)
        caption = "; ".join(
            f"{name}: {_fmt('rot_deg', q.get(f'{m}_rot_deg'), run.metric)}, "
            f"{_fmt(t, q.get(f'{m}_{t}'), run.metric)} ({q.get(f'{m}_status', '?')})"
            for m, name in METHODS.items()
        )
        imgs = "".join(
            f'<figure><img src="{_png(rgb)}" alt="{e(k)}"><figcaption>{e(k)}</figcaption></figure>'
            for k, rgb in v.images.items()
        )
        out.append(
            f'<section class="view"><h3>{e(v.label)}: {e(v.frame_id)}</h3>'
            f'<div class="row">{imgs}</div><p>{e(caption)}</p></section>'
        )
    return "".join(out)


def _trans_key(run: Run) -> str:
    """Translations in metres where the scene is metric, else over the scene scale."""
    return "trans" if run.metric else "trans_rel"


def _queries_html(run: Run) -> str:
    e = html.escape
    t = _trans_key(run)
    cols = [("query", "frame_id", None)]
    for m, name in METHODS.items():
        cols += [
            (f"{name} status", f"{m}_status", None),
            (f"{name} rotation", f"{m}_rot_deg", "rot_deg"),
            (f"{name} translation", f"{m}_{t}", t),
        ]
    cols += [
        ("anchors", "npr_anchors", None),
        ("inliers", "npr_inliers", None),
        ("NPR note", "npr_note", None),
    ]
    head = "".join(f"<th>{e(c)}</th>" for c, _, _ in cols)
    body = []
    for q in run.queries:
        cells = []
        for _, key, fmt in cols:
            v = q.get(key)
            sort = "" if not isinstance(v, (int, float)) else f' data-sort="{v!r}"'
            text = _fmt(fmt, v, run.metric) if fmt else ("—" if v is None else str(v))
            cells.append(f"<td{sort}>{e(text)}</td>")
        body.append(f"<tr>{''.join(cells)}</tr>")
    return (
        f'<div class="scroll"><table class="sortable"><thead><tr>{head}</tr></thead>'
        f"<tbody>{''.join(body)}</tbody></table></div>"
    )


def _stages_html(stages: list[dict]) -> str:
    e = html.escape
    rows = []
    for s in stages:
        figs = "".join(
            f"<li>{e(k)} = {e(_fmt(k, v, False) if isinstance(v, float) else json.dumps(v))}</li>"
            for k, v in s["figures"].items()
        )
        rows.append(
            f"<tr><td>{e(s['stage'])}</td><td>{e(s['version'])}</td>"
            f"<td>{s['duration_s']:.1f}</td><td><ul>{figs}</ul></td></tr>"
        )
    return (
        '<div class="scroll"><table><tr><th>stage</th><th>version</th><th>seconds</th>'
        f"<th>figures</th></tr>{''.join(rows)}</table></div>"
    )


_STYLE = """
body{font-family:system-ui,sans-serif;margin:0 auto;padding:1em;max-width:1200px;color:#222}
h1{font-size:1.5em}h2{font-size:1.2em;margin-top:1.6em}
.meta{color:#444}.headline{display:grid;grid-template-columns:repeat(auto-fit,minmax(170px,1fr));
gap:8px}.fig{border-radius:6px;padding:8px;display:flex;flex-direction:column}
.fig .val{font-size:1.5em;font-weight:bold}.fig .goal,.fig .what{font-size:.85em}
.ok{background:#dff3e1;border:1px solid #3c9a4a}.miss{background:#fbe1e1;border:1px solid #c0392b}
figure{margin:0}figure.plot svg{width:100%;height:auto;max-width:100%}
.scroll{overflow-x:auto;max-width:100%}table{border-collapse:collapse}
td,th{border:1px solid #ccc;padding:3px 6px;font-size:13px;vertical-align:top}
th{background:#f3f3f3}table.sortable th{cursor:pointer}ul{margin:0;padding-left:1.1em}
.row{display:flex;flex-wrap:wrap;gap:6px}.row figure{width:min(32%,400px)}
.row img{width:100%;height:auto;image-rendering:pixelated}.view h3{font-size:1em}
"""

_SORT = """
document.querySelectorAll('table.sortable').forEach(function (t) {
  t.querySelectorAll('th').forEach(function (th, i) {
    th.addEventListener('click', function () {
      var body = t.tBodies[0], rows = Array.from(body.rows);
      var up = th.dataset.dir !== 'up'; th.dataset.dir = up ? 'up' : 'down';
      function key(r) { var c = r.cells[i]; return c.dataset.sort !== undefined
        ? parseFloat(c.dataset.sort) : c.textContent; }
      rows.sort(function (a, b) { var x = key(a), y = key(b);
        return (x < y ? -1 : x > y ? 1 : 0) * (up ? 1 : -1); });
      rows.forEach(function (r) { body.appendChild(r); });
    });
  });
});
"""


def page(run: Run, other: Run | None = None) -> str:
    """The whole page; with `other` (another version of the same scene), its figures beside
    this run's."""
    e = html.escape
    parts = [
        f"<h1>NaCR localization report: {e(run.scene)}</h1>",
        f'<p class="meta">EvaluateScene version <b>{e(run.version)}</b>, '
        f"{len(run.queries)} queries</p>",
        _headline_html(run),
        _compare_html(run, other) if other is not None else "",
        _plot("Error distributions", plot_cdfs(run, other), "cdf"),
        _plot("Camera centres", plot_trajectories(run), "trajectory"),
        "<h2>Queries: best, median and worst</h2>",
        _views_html(run),
        "<h2>Every query</h2><p>Click a column to sort.</p>",
        _queries_html(run),
        _plot("Training curves", plot_curves(run.logs), "curves"),
        _plot("Map stage times", plot_stage_times(run.stages), "stages"),
        "<h2>Map stages</h2>",
        _stages_html(run.stages),
    ]
    return (
        '<!doctype html><html lang="en"><head><meta charset="utf-8">'
        '<meta name="viewport" content="width=device-width, initial-scale=1">'
        f"<title>NaCR report: {e(run.scene)}</title><style>{_STYLE}</style></head><body>"
        + "".join(parts)
        + f"<script>{_SORT}</script></body></html>"
    )


def write(path, run: Run, other: Run | None = None) -> None:
    with open(path, "w", encoding="utf-8") as f:
        f.write(page(run, other))
