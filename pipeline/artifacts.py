"""Reading the artifact tree: versions of a stage, their status, and what depends on what."""

from __future__ import annotations

import fcntl
import json
from dataclasses import dataclass
from pathlib import Path


@dataclass
class Version:
    stage: str
    version: str
    path: Path
    status: str  # complete | running | failed
    manifest: dict | None

    @property
    def finished(self) -> str:
        return (self.manifest or {}).get("finished", "")

    def size_bytes(self) -> int:
        return sum(p.stat().st_size for p in self.path.rglob("*") if p.is_file())


def _lock_held(stage_dir: Path) -> bool:
    lock = stage_dir / ".lock"
    if not lock.exists():
        return False
    with open(lock, "a") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return True
        fcntl.flock(f, fcntl.LOCK_UN)
        return False


def versions(scene_dir: Path, stage: str) -> list[Version]:
    """Every version of a stage, newest first: complete ones, plus in-progress or abandoned
    temporary builds (running while the stage lock is held, failed otherwise)."""
    d = scene_dir / stage
    if not d.is_dir():
        return []
    out = []
    busy = _lock_held(d)
    for p in sorted(d.iterdir()):
        if p.name in ("latest", ".lock") or p.name.startswith((".latest", ".broken")):
            continue
        if p.name.startswith(".tmp-"):
            out.append(
                Version(stage, p.name.split("-")[1], p, "running" if busy else "failed", None)
            )
            continue
        try:
            manifest = json.loads((p / "manifest.json").read_text())
        except (OSError, json.JSONDecodeError):
            manifest = None
        out.append(Version(stage, p.name, p, "complete" if manifest else "failed", manifest))
    return sorted(out, key=lambda v: (v.status == "running", v.finished), reverse=True)


def stages(scene_dir: Path) -> list[str]:
    return sorted(p.name for p in scene_dir.iterdir() if p.is_dir()) if scene_dir.is_dir() else []


def latest(scene_dir: Path, stage: str) -> str | None:
    link = scene_dir / stage / "latest"
    return link.resolve().name if link.is_symlink() and link.resolve().exists() else None
