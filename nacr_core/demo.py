"""The built-in `demo` scene: a procedural textured room rendered by exact ray casting.

A 4 x 3 x 2.5 m room (x in [-2, 2], y in [-1.5, 1.5], z in [0, 2.5], z up) with textured walls,
floor, ceiling, three boxes and two spheres. Handheld-like mapping sequences and a separate query
sequence move through the free middle of the room; the query sequence can be lit differently.
Written in ACE layout, so the ordinary reader ingests it. Deterministic from the seed.
"""

from __future__ import annotations

import fcntl
import json
import logging
import os
import re
import shutil
import uuid
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from . import geometry as geo

log = logging.getLogger("nacr")

ROOM_MIN = np.array([-2.0, -1.5, 0.0])
ROOM_MAX = np.array([2.0, 1.5, 2.5])
# Axis-aligned boxes (min, max) standing on the floor near the walls, and spheres (centre, r).
BOXES = [
    (np.array([-1.9, -1.4, 0.0]), np.array([-1.2, -0.6, 0.9])),
    (np.array([1.1, 0.7, 0.0]), np.array([1.9, 1.4, 1.3])),
    (np.array([0.2, -1.45, 0.0]), np.array([1.0, -1.0, 0.6])),
]
SPHERES = [(np.array([-1.4, 1.0, 0.5]), 0.45), (np.array([1.5, -0.8, 1.6]), 0.3)]
N_SURFACES = 6 + len(BOXES) + len(SPHERES)


@dataclass(frozen=True)
class DemoConfig:
    width: int = 192
    """Generated image width in pixels (the preset's working resolution or larger)."""
    height: int = 144
    """Generated image height in pixels."""
    mapping_sequences: int = 2
    """Number of mapping sequences (ACE train split)."""
    frames_per_sequence: int = 40
    """Frames per mapping sequence."""
    query_frames: int = 12
    """Frames in the query sequence (ACE test split)."""
    lighting_change: float = 0.15
    """Relative brightness/tint change of the query sequence (0 = same lighting)."""
    seed: int = 0
    """Seed of the textures and trajectories."""
    mapping_factor: int = 1
    """N for `demo_xN`: each mapping sequence N times as dense along the same path, with the
    same queries (the demo's)."""


def factor_of(scene: str) -> int | None:
    """N where `scene` names the built-in demo with N times its mapping frames (`demo` and
    `demo_x1`: 1, `demo_x16`: 16), else None."""
    m = re.fullmatch(r"demo(?:_x([1-9][0-9]*))?", scene, flags=re.IGNORECASE)
    return None if m is None else int(m.group(1) or 1)


def _texture_params(seed: int):
    rng = np.random.default_rng(seed)
    base = rng.uniform(0.25, 0.75, size=(N_SURFACES, 3))
    # Wave lengths from a few metres down to ~10 cm: blobs at many scales for feature matching.
    freqs = rng.normal(size=(N_SURFACES, 12, 3)) * np.geomspace(1.5, 40.0, 12)[None, :, None]
    phases = rng.uniform(0, 2 * np.pi, size=(N_SURFACES, 12))
    amps = rng.uniform(0.04, 0.14, size=(N_SURFACES, 12, 3))
    checker = rng.uniform(0.25, 0.6, size=N_SURFACES)
    return base, freqs, phases, amps, checker


def surface_colour(points_N3: np.ndarray, surface_N: np.ndarray, seed: int) -> np.ndarray:
    """Texture colour (RGB in [0, 1]) of surface `surface_N` at world points."""
    base, freqs, phases, amps, checker = _texture_params(seed)
    f, ph, a = freqs[surface_N], phases[surface_N], amps[surface_N]
    waves = np.sin(np.einsum("nkj,nj->nk", f, points_N3) + ph)  # (N, 12)
    col = base[surface_N] + np.einsum("nk,nkc->nc", waves, a)
    cells = np.floor(points_N3 / checker[surface_N, None]).sum(1)
    col = col * np.where(cells % 2 == 0, 1.0, 0.7)[:, None]
    return np.clip(col, 0.0, 1.0)


def cast(origins_N3: np.ndarray, dirs_N3: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact first hit of rays inside the room: (distance t_N, surface index_N)."""
    o, d = np.asarray(origins_N3, float), np.asarray(dirs_N3, float)
    n = len(o)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        # Room (from inside): exit distance along each axis; surfaces 0..5 = -x,+x,-y,+y,-z,+z.
        t_lo, t_hi = (ROOM_MIN - o) * inv, (ROOM_MAX - o) * inv
        t_exit = np.where(d > 0, t_hi, t_lo)
        t_exit = np.where(np.isfinite(t_exit) & (t_exit > 0), t_exit, np.inf)
        axis = np.argmin(t_exit, axis=1)
        t = t_exit[np.arange(n), axis]
        surf = 2 * axis + (d[np.arange(n), axis] > 0)
        for k, (bmin, bmax) in enumerate(BOXES):
            a, b = (bmin - o) * inv, (bmax - o) * inv
            tn, tf = np.minimum(a, b).max(1), np.maximum(a, b).min(1)
            hit = (tn <= tf) & (tn > 1e-9) & (tn < t)
            t, surf = np.where(hit, tn, t), np.where(hit, 6 + k, surf)
    for k, (c, r) in enumerate(SPHERES):
        oc = o - c
        b = (oc * d).sum(1)
        disc = b * b - ((oc * oc).sum(1) - r * r)
        tn = -b - np.sqrt(np.maximum(disc, 0))
        hit = (disc > 0) & (tn > 1e-9) & (tn < t)
        t, surf = np.where(hit, tn, t), np.where(hit, 6 + len(BOXES) + k, surf)
    return t, surf


def render(K_33, R_wfc_33, centre_3, width, height, seed, gain_3=(1.0, 1.0, 1.0)):
    """RGB float image of the room seen by a pinhole camera (one ray per pixel centre)."""
    o, d = geo.pixel_rays(K_33, R_wfc_33, centre_3, width, height)
    t, surf = cast(o, d)
    col = surface_colour(o + t[:, None] * d, surf, seed) * np.asarray(gain_3)
    return np.clip(col, 0, 1).reshape(height, width, 3)


def look_at(centre_3, target_3, up_3=(0.0, 0.0, 1.0)) -> np.ndarray:
    """world_from_cam rotation of an OpenCV camera at centre looking at target (y down)."""
    z = np.asarray(target_3, float) - centre_3
    z /= np.linalg.norm(z)
    x = np.cross(z, up_3)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)


def trajectory(rng: np.random.Generator, n: int, phase: float, radius: float, height: float):
    """A handheld-like loop: centres on a wobbly ellipse, looking outwards at the walls."""
    s = np.linspace(0, 2 * np.pi, n, endpoint=False) + phase
    wob = rng.normal(scale=0.03, size=(n, 3)).cumsum(0) * 0.3
    centres = (
        np.stack([radius * 1.3 * np.cos(s), radius * np.sin(s), height + 0.15 * np.sin(3 * s)], 1)
        + wob
    )
    out = []
    for i, c in enumerate(centres):
        yaw = s[i] + 0.6 * np.sin(2 * s[i]) + rng.normal(scale=0.05)
        target = c + np.array([np.cos(yaw), np.sin(yaw), rng.normal(scale=0.15) - 0.1])
        R = look_at(c, target) @ geo.rotation_from_axis_angle([0, 0, rng.normal(scale=0.05)])
        out.append((R, c))
    return out


def intrinsics(config: DemoConfig) -> np.ndarray:
    f = 0.9 * config.width
    return geo.intrinsics_matrix(f, f, config.width / 2, config.height / 2)


def view(config: DemoConfig, R_wfc_33, centre_3, size_wh=None, gain_3=(1.0, 1.0, 1.0)):
    """uint8 RGB of the room from any pose, as the scene's files hold its frames (rendered at
    the generated size and rounded). `size_wh`: then shrunk as ingest shrinks a frame to its
    working size (area interpolation): the exact image of a pose the capture lacks, to probe
    a regressor with (`bench.fit --probe`)."""
    img = render(
        intrinsics(config), R_wfc_33, centre_3, config.width, config.height, config.seed, gain_3
    )
    img = (img * 255).round().astype(np.uint8)
    if size_wh is None or tuple(size_wh) == (config.width, config.height):
        return img
    return cv2.resize(img, tuple(int(x) for x in size_wh), interpolation=cv2.INTER_AREA)


def query_gain(config: DemoConfig) -> tuple[float, float, float]:
    """The RGB gain of the query sequence's lighting."""
    lc = config.lighting_change
    return (1 - lc, 1 - lc / 2, 1 + lc / 2)


def more_queries(config: DemoConfig, n: int, seed: int = 0):
    """n (R_world_from_cam, centre, uint8 RGB) queries that the scene's files lack: along a
    path of the query sequence's kind (a random stream of their own), lit as the queries, to
    measure localisation on more than the scene's few (`bench.npr --more-queries`)."""
    rng = np.random.default_rng([config.seed + 1, 1_000_003, seed])
    path = trajectory(rng, n, phase=0.35 + rng.uniform(0, 2 * np.pi), radius=0.6, height=1.3)
    return [(R, c, view(config, R, c, gain_3=query_gain(config))) for R, c in path]


def config_of(root: Path) -> DemoConfig | None:
    """The config the demo scene under `root` was generated with (None: not a demo scene)."""
    f = Path(root) / "demo.json"
    return DemoConfig(**json.loads(f.read_text())) if f.is_file() else None


def generated_with(root: Path, config: DemoConfig) -> bool:
    """Whether `root` holds the demo scene generated with `config`."""
    return config_of(root) == config


def generate(root: Path, config: DemoConfig) -> Path:
    """Write the demo scene in ACE layout under `root` (atomically) and return it. A demo
    generated there with another config (e.g. another preset's size) is replaced. Concurrent
    callers (two pipeline runs starting at once) generate it once: the others wait on a lock
    beside `root` and then find it in place."""
    root = Path(root)
    if generated_with(root, config):
        return root
    root.parent.mkdir(parents=True, exist_ok=True)
    with open(root.with_name(f".{root.name}.lock"), "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes or the holder dies
        if not generated_with(root, config):
            _generate(root, config)
    return root


def _generate(root: Path, config: DemoConfig) -> None:
    if (root / "demo.json").is_file():
        log.info("demo: %s holds another config's scene; regenerating it", root)
    rng = np.random.default_rng(config.seed + 1)
    K = intrinsics(config)

    def mapping(rng, frames):
        return [
            trajectory(rng, frames, phase=i * 0.7, radius=0.5 + 0.2 * i, height=1.2 + 0.2 * i)
            for i in range(config.mapping_sequences)
        ]

    # the queries are drawn after the demo's own mapping sequences, and a denser demo's
    # mapping sequences from a stream of their own, so every demo_xN has the same queries
    paths = mapping(rng, config.frames_per_sequence)
    queries = trajectory(rng, config.query_frames, phase=0.35, radius=0.6, height=1.3)
    if config.mapping_factor > 1:
        dense = np.random.default_rng([config.seed + 1, config.mapping_factor])
        paths = mapping(dense, config.frames_per_sequence * config.mapping_factor)
    seqs = [("train", f"seq{i + 1}", p, (1.0, 1.0, 1.0)) for i, p in enumerate(paths)]
    seqs.append(("test", "seq9", queries, query_gain(config)))
    tmp = root.with_name(f".{root.name}.tmp-{uuid.uuid4().hex[:6]}")
    old = root.with_name(f".{root.name}.old-{uuid.uuid4().hex[:6]}")
    for split, _, _, _ in seqs:
        for sub in ("rgb", "poses", "calibration"):
            (tmp / split / sub).mkdir(parents=True, exist_ok=True)
    try:
        for split, seq, traj, gain in seqs:
            for i, (R, c) in enumerate(traj):
                stem = f"{seq}-frame-{i:06d}"
                cv2.imwrite(
                    str(tmp / split / "rgb" / f"{stem}.color.png"),
                    cv2.cvtColor(view(config, R, c, gain_3=gain), cv2.COLOR_RGB2BGR),
                )
                np.savetxt(tmp / split / "poses" / f"{stem}.pose.txt", geo.make_4x4(R, c))
                np.savetxt(tmp / split / "calibration" / f"{stem}.calibration.txt", K)
            log.info("demo: rendered %s/%s (%d frames)", split, seq, len(traj))
        (tmp / "demo.json").write_text(json.dumps(asdict(config), indent=2))
        if root.is_dir():
            os.rename(root, old)  # the other config's scene, removed once ours is in place
        os.rename(tmp, root)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
        shutil.rmtree(old, ignore_errors=True)
