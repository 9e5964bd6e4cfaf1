"""Resumable training loops: every few steps a loop writes what its next step depends on
(weights, optimiser and schedule, random generators, log rows), and a rerun of the same
artifact version continues from there with the same result as an uninterrupted run."""

from __future__ import annotations

import os
from pathlib import Path

import torch


def interval(steps: int) -> int:
    """Steps between checkpoints: a quarter of the loop, at most 250 (a few minutes at
    `cpu`)."""
    return max(1, min(250, steps // 4))


def save(path: Path | None, step: int, **state) -> None:
    """Write the state after `step` atomically (a crash mid-write leaves the previous one)."""
    if path is None:
        return
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save({"step": step, **state}, tmp)
    os.replace(tmp, path)


def load(path: Path | None) -> dict | None:
    """The saved state, or None where there is none."""
    if path is None or not Path(path).is_file():
        return None
    return torch.load(path, map_location="cpu", weights_only=True)
