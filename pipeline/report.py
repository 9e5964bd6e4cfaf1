"""Rebuild a scene's report from its artifacts, without rerunning any stage.

    python -m pipeline.report SCENE [--version V] [--compare OTHER] [--out FILE]
                              [--artifact-root DIR] [--check] [--screenshot PNG]

V: an EvaluateScene version (default: the latest). --compare OTHER puts another
EvaluateScene version's figures beside V's (what last night's remap changed). The page goes
to FILE (default: SCENE-V.html, or SCENE-V-vs-OTHER.html, in the current folder); the
artifact itself is never rewritten. --check opens the page in headless Chromium at a desktop
and a phone width and prints what `check_in_browser` finds (exit status 1 on a console error,
a request leaving the file or a horizontal scroll); --screenshot saves the desktop view.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import shutil
import sys
from pathlib import Path

import numpy as np

from nacr_core import report
from tasks.base import settings
from tasks.report import run_of

from .artifacts import latest, versions

WIDTHS = {"desktop": 1280, "phone": 390}
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


def eval_dir(scene_dir: Path, version: str | None) -> Path:
    """An EvaluateScene version's dir (default: the latest); a clear error where there is
    none or it is not complete."""
    stage = scene_dir / "EvaluateScene"
    version = version or latest(scene_dir, "EvaluateScene")
    if version is None:
        raise SystemExit(f"{stage}: no complete EvaluateScene version; run EvaluateScene first")
    known = {v.version: v.status for v in versions(scene_dir, "EvaluateScene")}
    if known.get(version) != "complete":
        have = ", ".join(v for v, s in sorted(known.items()) if s == "complete") or "none"
        raise SystemExit(f"{stage / version}: not a complete version (complete: {have})")
    return stage / version


def chromium() -> str:
    """The Chromium binary: NACR_CHROMIUM, else `chromium` on the PATH."""
    path = os.environ.get("NACR_CHROMIUM") or shutil.which("chromium")
    if not path:
        raise FileNotFoundError("no Chromium: install it (Debian: chromium) or set NACR_CHROMIUM")
    return path


def check_in_browser(page: Path, screenshot: Path | None = None) -> dict:
    """Open `page` in headless Chromium at each of `WIDTHS`: per width the console errors,
    the requests that left the file (anything but file: and data: URLs), the page's scroll
    width against the window's, and each plot's box (figure.plot, page pixels) with the share
    of its pixels that are drawn (not the background) in a full-page screenshot. The desktop
    screenshot goes to `screenshot` where given."""
    from playwright.sync_api import sync_playwright

    out = {}
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=chromium(), args=CHROMIUM_ARGS)
        try:
            for name, width in WIDTHS.items():
                tab = browser.new_page(viewport={"width": width, "height": 900})
                errors, requests = [], []
                tab.on("console", lambda m, e=errors: e.append(m.text) if m.type == "error" else 0)
                tab.on("pageerror", lambda exc, e=errors: e.append(str(exc)))
                tab.on(
                    "request",
                    lambda r, q=requests: (
                        q.append(r.url) if not r.url.startswith(("file:", "data:")) else 0
                    ),
                )
                tab.goto(page.resolve().as_uri(), wait_until="load")
                png = tab.screenshot(full_page=True)
                if screenshot is not None and name == "desktop":
                    screenshot.write_bytes(png)
                boxes = tab.evaluate(
                    """() => Array.from(document.querySelectorAll('figure.plot')).map(f => {
                        const r = f.getBoundingClientRect();
                        return {name: f.dataset.plot, x: r.left + scrollX, y: r.top + scrollY,
                                w: r.width, h: r.height};
                    })"""
                )
                shot = _decode(png)
                for b in boxes:
                    b["drawn"] = drawn_fraction(shot, b)
                out[name] = {
                    "width": width,
                    "scroll_width": tab.evaluate("document.documentElement.scrollWidth"),
                    "console_errors": errors,
                    "requests": requests,
                    "plots": boxes,
                }
                tab.close()
        finally:
            browser.close()
    return out


def _decode(png: bytes) -> np.ndarray:
    import imageio.v3 as iio

    return iio.imread(io.BytesIO(png))[..., :3]


def drawn_fraction(shot: np.ndarray, box: dict) -> float:
    """The share of a box's pixels in a screenshot that differ from the page's white."""
    x0, y0 = int(box["x"]), int(box["y"])
    crop = shot[y0 : y0 + int(box["h"]), x0 : x0 + int(box["w"])]
    if crop.size == 0:
        return 0.0
    return float(np.mean(np.abs(crop.astype(int) - 255).max(-1) > 24))


def problems(check: dict) -> list[str]:
    """What a `check_in_browser` result says is wrong with the page."""
    out = []
    for name, c in check.items():
        out += [f"{name}: console error: {e}" for e in c["console_errors"]]
        out += [f"{name}: request left the file: {u}" for u in c["requests"]]
        if c["scroll_width"] > c["width"]:
            out.append(f"{name}: scrolls sideways ({c['scroll_width']} px in {c['width']} px)")
        out += [f"{name}: plot {b['name']} is blank" for b in c["plots"] if b["drawn"] < 0.01]
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("scene")
    ap.add_argument("--version", help="EvaluateScene version; default: the latest")
    ap.add_argument("--compare", metavar="OTHER", help="another EvaluateScene version to show")
    ap.add_argument("--out", type=Path, help="the page to write")
    ap.add_argument("--artifact-root", default=None, help="default: [nacr] artifact_root")
    ap.add_argument("--check", action="store_true", help="open it in headless Chromium")
    ap.add_argument("--screenshot", type=Path, help="with --check: save the desktop view")
    args = ap.parse_args(argv)
    scene_dir = Path(args.artifact_root or settings()["artifact_root"]) / args.scene
    this = eval_dir(scene_dir, args.version)
    run = run_of(this)
    other = run_of(eval_dir(scene_dir, args.compare)) if args.compare else None
    name = f"{args.scene}-{this.name}" + (f"-vs-{args.compare}" if other else "")
    out = args.out or Path(f"{name}.html")
    tmp = out.with_name(out.name + ".tmp")
    report.write(tmp, run, other)
    os.replace(tmp, out)
    print(out)
    if args.check:
        check = check_in_browser(out, args.screenshot)
        print(json.dumps(check, indent=2))
        bad = problems(check)
        for p in bad:
            print(p, file=sys.stderr)
        return 1 if bad else 0
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
