"""Named presets: per-component overrides merged over each config dataclass's defaults.

`cpu` is sized for a 2-core machine (minutes per scene); `paper` follows the paper and
Nerfacto's defaults (GPU). Both run the same code.
"""

from __future__ import annotations

from dataclasses import fields

PRESETS: dict[str, dict[str, dict]] = {
    "cpu": {
        "ingest": {"long_side": 192},
        "demo": {"width": 192, "height": 144},
    },
    "paper": {
        "ingest": {"long_side": 504},
        "demo": {"width": 504, "height": 378},
    },
    # Seconds-scale settings for tests and smoke runs; not for real maps.
    "tiny": {
        "ingest": {"long_side": 64},
        "demo": {"width": 64, "height": 48, "frames_per_sequence": 10, "query_frames": 4},
    },
}


def resolve(preset: str, component: str, cls, **overrides):
    """The `component` config of `preset`: cls defaults, then the preset, then overrides."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; known: {sorted(PRESETS)}")
    values = {**PRESETS[preset].get(component, {}), **overrides}
    names = {f.name for f in fields(cls)}
    unknown = sorted(set(values) - names)
    if unknown:
        raise ValueError(f"preset {preset!r}: {cls.__name__} has no fields {unknown}")
    return cls(**values)
