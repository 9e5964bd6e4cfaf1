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


def save(path: Path | None, step: int, model, opt, sched, **state) -> None:
    """Write the loop's state after `step` atomically (a crash mid-write leaves the previous
    one): the model, optimiser, schedule and torch's global generator, plus the loop's own
    `state` (its generators, log rows)."""
    if path is None:
        return
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    common = {
        "model": model.state_dict(),
        "opt": opt.state_dict(),
        "sched": sched.state_dict(),
        "torch_rng": torch.get_rng_state(),
    }
    torch.save({"step": step, **common, **state}, tmp)
    os.replace(tmp, path)


def load(path: Path | None) -> dict | None:
    """The saved state, or None where there is none."""
    if path is None or not Path(path).is_file():
        return None
    return torch.load(path, map_location="cpu", weights_only=True)


def resume(path: Path | None, model, opt, sched) -> dict | None:
    """Restore the model, optimiser, schedule and torch's global generator from `path`;
    returns the saved state (for the loop's own parts and its step), or None."""
    saved = load(path)
    if saved is not None:
        model.load_state_dict(saved["model"])
        opt.load_state_dict(saved["opt"])
        sched.load_state_dict(saved["sched"])
        torch.set_rng_state(saved["torch_rng"])
    return saved
