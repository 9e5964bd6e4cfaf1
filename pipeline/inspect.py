"""Inspect a scene's artifacts (works while a run is in progress).

    python -m pipeline.inspect SCENE [STAGE] [--table NAME] [--rows N]

Without --table: every stage's versions with status (complete, running, failed), headline
figures, duration, size and (for one STAGE) the parameters. With --table NAME: the schema, the
first rows of NAME.parquet in the stage's latest version, and whether it keeps its contract
(exit status 1 where it does not).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import pyarrow.parquet as pq

import data_contracts as dc
from tasks.base import settings

from .artifacts import latest, stages, versions


def _fmt_bytes(n: int) -> str:
    for unit in ("B", "KB", "MB", "GB"):
        if n < 1024:
            return f"{n:.0f} {unit}"
        n /= 1024
    return f"{n:.1f} TB"


def describe(scene_dir: Path, stage: str | None, out=sys.stdout) -> None:
    names = [stage] if stage else stages(scene_dir)
    if not names:
        print(f"{scene_dir}: no artifacts yet", file=out)
    for st in names:
        vs = versions(scene_dir, st)
        print(f"{st}  ({len(vs)} version(s), latest: {latest(scene_dir, st) or '-'})", file=out)
        for v in vs:
            m = v.manifest or {}
            figs = ", ".join(
                f"{k}={val:.4g}" if isinstance(val, float) else f"{k}={val}"
                for k, val in m.get("figures", {}).items()
                if not isinstance(val, (list, dict))
            )
            dur = f"{m['duration_s']:.1f} s" if "duration_s" in m else "-"
            print(
                f"  {v.version}  {v.status:8s}  {dur:>9s}  {_fmt_bytes(v.size_bytes()):>8s}"
                f"  {figs}",
                file=out,
            )
            if stage and m:
                print("    parameters: " + json.dumps(m.get("parameters", {})), file=out)
                print("    upstream:   " + json.dumps(m.get("upstream", {})), file=out)
                for k, val in m.get("figures", {}).items():  # e.g. IngestScene's rotated_180
                    if isinstance(val, list):
                        print(f"    {k}: " + (", ".join(map(str, val)) or "(none)"), file=out)


def show_table(scene_dir: Path, stage: str, name: str, rows: int, out=sys.stdout) -> int:
    ver = latest(scene_dir, stage)
    if ver is None:
        print(f"{scene_dir / stage}: no complete version", file=out)
        return 1
    path = scene_dir / stage / ver / f"{name}.parquet"
    if not path.is_file():
        have = sorted(p.stem for p in (scene_dir / stage / ver).glob("*.parquet"))
        print(f"{path}: no such table; tables here: {have}", file=out)
        return 1
    table = pq.read_table(path)
    print(f"{path}  ({table.num_rows} rows)", file=out)
    print(table.schema, file=out)
    contract = dc.CONTRACTS.get(name)
    if contract is not None:
        try:
            dc.validate(table, contract, path)
            print(f"contract '{contract.name}': valid", file=out)
        except dc.ContractError as e:
            print(f"contract '{contract.name}' broken: {e}", file=out)
            return 1
    print(
        table.slice(0, rows).to_pandas().to_string()
        if _has_pandas()
        else "\n".join(str(r) for r in table.slice(0, rows).to_pylist()),
        file=out,
    )
    return 0


def _has_pandas() -> bool:
    try:
        import pandas  # noqa: F401
    except ImportError:
        return False
    return True


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("scene")
    ap.add_argument("stage", nargs="?")
    ap.add_argument("--table", help="print schema and head of this Parquet table")
    ap.add_argument("--rows", type=int, default=10)
    ap.add_argument("--artifact-root", default=None, help="default: [nacr] artifact_root")
    args = ap.parse_args(argv)
    scene_dir = Path(args.artifact_root or settings()["artifact_root"]) / args.scene
    if args.table:
        if not args.stage:
            ap.error("--table needs a STAGE")
        return show_table(scene_dir, args.stage, args.table, args.rows)
    describe(scene_dir, args.stage)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
