"""Retention: remove old artifact versions, never one that `latest` or a kept version needs.

    python -m pipeline.gc --keep N [--dry-run] [--scene NAME] [--remove-broken]

Per scene and stage the N newest complete versions and the one `latest` names are kept, plus
(transitively) every upstream version they were built from. Abandoned temporary builds
(`.tmp-*` of a stage nobody holds the lock of) and their training checkpoints (`.ckpt-*`)
go too. Quarantined `.broken-*` copies are
evidence of a corrupted artifact and stay unless `--remove-broken` is given. A path that
cannot be removed is reported and the exit status is 1.
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

from tasks.base import settings

from .artifacts import _lock_held, latest, stages, versions


def plan(
    artifact_root: Path, keep: int, scene: str | None = None, remove_broken: bool = False
) -> list[Path]:
    """Paths that retention would remove."""
    remove: list[Path] = []
    scenes = (
        [artifact_root / scene]
        if scene
        else sorted(p for p in artifact_root.iterdir() if p.is_dir())
        if artifact_root.is_dir()
        else []
    )
    for sd in scenes:
        by_stage = {
            st: [v for v in versions(sd, st) if v.status == "complete"] for st in stages(sd)
        }
        kept: set[tuple[str, str]] = set()
        todo = []
        for st, vs in by_stage.items():
            todo += [(st, v.version) for v in vs[:keep]]
            if latest(sd, st):
                todo.append((st, latest(sd, st)))
        index = {(v.stage, v.version): v for vs in by_stage.values() for v in vs}
        while todo:
            key = todo.pop()
            if key in kept:
                continue
            kept.add(key)
            v = index.get(key)
            if v is not None:
                todo += list((v.manifest or {}).get("upstream", {}).items())
        for st, vs in by_stage.items():
            remove += [v.path for v in vs if (st, v.version) not in kept]
            stage_dir = sd / st
            prefixes = (".tmp-", ".ckpt-") + ((".broken-",) if remove_broken else ())
            if not _lock_held(stage_dir):
                remove += sorted(p for p in stage_dir.iterdir() if p.name.startswith(prefixes))
    return remove


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--keep", type=int, required=True, help="newest versions kept per stage")
    ap.add_argument("--dry-run", action="store_true", help="print what would be removed")
    ap.add_argument("--scene", default=None, help="only this scene")
    ap.add_argument("--artifact-root", default=None, help="default: [nacr] artifact_root")
    ap.add_argument("--remove-broken", action="store_true", help="remove .broken-* copies too")
    args = ap.parse_args(argv)
    if args.keep < 1:
        ap.error("--keep must be at least 1")
    root = Path(args.artifact_root or settings()["artifact_root"])
    paths = plan(root, args.keep, args.scene, args.remove_broken)
    failed = []
    for p in paths:
        print(("would remove " if args.dry_run else "removing ") + str(p))
        if not args.dry_run:
            try:
                shutil.rmtree(p)
            except OSError as e:
                print(f"could not remove {p}: {e}")
                failed.append(p)
    if args.dry_run:
        print(f"{len(paths)} path(s) to remove")
    else:
        print(f"{len(paths) - len(failed)} path(s) removed, {len(failed)} could not be")
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
