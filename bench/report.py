"""The scene report as a person sees it: each scene evaluated (built where absent), its
report.html opened in headless Chromium by `pipeline.report.check_in_browser` (the browser
test's own check) and the desktop view saved as <out>/report-<scene>.png. Prints per scene
what the check found: console errors, requests leaving the file, scroll width against the
window, and the drawn share of each plot.

    python -m bench.report [--scenes demo] [--preset cpu] [--out bench-artifacts]
"""

from __future__ import annotations

import json

from bench.run import present, run_scene, scene_parser
from pipeline.report import check_in_browser, problems


def main(argv=None) -> list[dict]:
    ap = scene_parser(__doc__)
    ap.set_defaults(scenes=["demo"])
    args = ap.parse_args(argv)
    rows = []
    for scene in present(args.scenes):
        run_scene(scene, args.preset, args.out)
        page = args.out / "artifacts" / scene / "EvaluateScene" / "latest" / "report.html"
        shot = args.out / f"report-{scene}.png"
        check = check_in_browser(page, shot)
        row = {
            "bench": "report",
            "scene": scene,
            "page": str(page.resolve()),
            "screenshot": str(shot),
            "page_bytes": page.stat().st_size,
            "problems": problems(check),
            **{
                f"{name}_{b['name']}_drawn": b["drawn"]
                for name, c in check.items()
                for b in c["plots"]
            },
            **{f"{name}_scroll_width": c["scroll_width"] for name, c in check.items()},
        }
        rows.append(row)
        print(json.dumps(row), flush=True)
    return rows


if __name__ == "__main__":
    main()
