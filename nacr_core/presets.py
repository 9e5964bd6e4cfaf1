"""Named presets: per-component overrides merged over each config dataclass's defaults.

`cpu` is sized for a 2-core machine (minutes per scene); `paper` follows the paper and
Nerfacto's defaults (GPU). Both run the same code.
"""

from __future__ import annotations

from dataclasses import field, fields

KEYED_WHEN_SET = "keyed_when_set"


def option(default):
    """A config field that enters version keys only when set to something other than
    `default`: an option added at a default that behaves as before keeps every map's
    version (and so its seed and figures), where an ordinary field re-keys them all."""
    return field(default=default, metadata={KEYED_WHEN_SET: True})


# The `cpu` comments name the section of docs/EXPERIMENTS.md with each setting's measurement.
PRESETS: dict[str, dict[str, dict]] = {
    "cpu": {
        # the regressor sees 128 px images (Regressor at 128 px); the NeRF and NPR 384 px
        # ones (Two resolutions)
        "ingest": {"long_side": 128, "nerf_long_side": 384},
        "demo": {"width": 192, "height": 144},
        # a third of each step's rays on triangulated keypoints, at full weight: NPR lifts
        # exactly such keypoints with this depth (Sparse depth); a small opacity weight and
        # a learned background colour clear floaters in front of an object's plain backdrop,
        # and the appearance codes are held near their mean, which held-out views render
        # with (Held-out NeRF error); past 320 mapping images the steps grow with their
        # square root (Scaling)
        "nerf": {
            "steps": 2500,
            "steps_frames": 320,
            "rays_per_batch": 768,
            "depth_rays": 512,
            "depth_weight": 1.0,
            "opacity_weight": 0.003,
            "learned_background": True,
            "appearance_spread": 0.003,
        },
        # novel views between neighbouring mapping poses, not turned away from the capture
        # as the paper's rule turns them (Scene coordinates, seed ensembles and views between
        # mapping poses)
        "novel_views": {"synthetic_proportion": 0.5, "placement": "between"},
        # the backbone in bfloat16 where the device runs it natively (AMX / AVX512-BF16 or
        # CUDA), float32 elsewhere, where emulated bfloat16 is 10x slower (bfloat16)
        "regressor": {"patch": 8, "width": 96, "bf16": "auto"},
        # views turned about their camera centres by up to 0.22 of the field of view (10 deg at
        # 45 deg): new orientations from real pixels (Turned views); each stage ends with a
        # quarter of unturned steps (Turns off for the last quarter)
        # at 128 px and 512 patches a step, 4400 steps take the time that 2500 took at 192 px
        # and 1024 patches, and fit 1.7-3.6x closer (Regressor at 128 px); drawn from 12 images
        # a step, their gradient is less correlated than from 6, and the queries' translation
        # comes 1.7x closer on fox and temple_ring (Images a step); at twice the learning
        # rate fox's queries come within 1 deg at every seed (Stage 1 learning rate); a rate
        # that rises over the first 5% of the steps keeps temple_ring off the plateau that
        # some seeds stayed on (Stage 1 warmup)
        "stage1": {
            "steps": 4400,
            "lr": 1e-3,
            "warmup": 0.05,
            "patches_per_step": 512,
            "real_per_step": 8,
            "synthetic_per_step": 4,
            "turn": 0.22,
            "turn_until": 0.75,
        },
        # The paper's 1e-6 moves nothing in a few hundred CPU steps; 2e-5 does.
        "stage2": {
            "steps": 300,
            "lr": 2e-5,
            "mu": 0.1,
            "patches_per_step": 512,
            "turn": 0.22,
            "turn_until": 0.75,
        },
        # PnP inliers within 1 px: a lifted point whose NeRF depth is a few per cent off
        # reprojects 1-4 px wrong and pulls the pose (NPR threshold); anchor keypoints lifted
        # only where one of the 4 nearest mapping frames confirms the depth or, where those
        # lie within a tenth of the anchor's depth (a dense capture), one of the 4 nearest
        # beyond a fifth of it (Anchor verification, Verifying frames at a baseline,
        # Scaling); the 6 mapping frames nearest the estimate as anchors (NPR anchors); their
        # verified keypoints triangulated where 1 px fixes the depth to 3% (Triangulated
        # anchor points); no render rounds, and retrieval only where the nearest anchors'
        # joint PnP keeps fewer than 100 inliers (Anchor index and render rounds), among the
        # 128 frames most like the query by their bags of visual words (Scaling)
        "refine": {
            "max_error_px": 1.0,
            "anchor_verify_px": 0.5,
            "anchor_verify_frames": 4,
            "anchor_verify_baseline": 0.1,
            "anchor_verify_beyond": 0.2,
            "anchors": 6,
            "anchor_triangulate": 0.03,
            "iterations": 0,
            "retrieve_below": 100,
            "retrieval_shortlist": 128,
        },
    },
    "paper": {
        "ingest": {"long_side": 504},
        "demo": {"width": 504, "height": 378},
        "nerf": {
            "levels": 16,
            "log2_table_size": 19,
            "max_resolution": 2048,
            "hidden": 64,
            "appearance_dim": 32,
            "proposal_levels": 5,
            "proposal_log2_table_size": 17,
            "proposal_samples": (256, 96),
            "nerf_samples": 48,
            "steps": 30000,
            "rays_per_batch": 4096,
            "lr": 1e-2,
            "chunk": 16384,
        },
        "novel_views": {"synthetic_proportion": 1.0},
        # DA3 ViT-S/B backbone: pass --backbone-weights /path/to/da3-small.safetensors
        "regressor": {"backbone": "da3", "patch": 14, "width": 256, "hidden": 512},
        "stage1": {
            "steps": 40000,
            "lr": 1e-4,
            "patches_per_step": 5120,
            "real_per_step": 8,
            "synthetic_per_step": 4,
        },
        "stage2": {
            "steps": 20000,
            "lr": 1e-6,
            "mu": 0.1,
            "patches_per_step": 5120,
            "real_per_step": 8,
            "synthetic_per_step": 4,
            "render_patches": 512,
            "render_rays": 4,
        },
    },
    # Seconds-scale settings for tests and smoke runs; not for real maps.
    "tiny": {
        "ingest": {"long_side": 64},
        "demo": {"width": 64, "height": 48, "frames_per_sequence": 10, "query_frames": 4},
        "nerf": {
            "levels": 4,
            "log2_table_size": 10,
            "max_resolution": 64,
            "hidden": 16,
            "proposal_levels": 2,
            "proposal_log2_table_size": 8,
            "proposal_max_resolution": (32, 64),
            "proposal_samples": (16, 8),
            "nerf_samples": 8,
            "steps": 30,
            "rays_per_batch": 256,
            "log_every": 10,
            "eval_rays": 256,
        },
        "novel_views": {"synthetic_proportion": 0.3},
        "quality": {"max_attempts": 2, "max_see_through": 0.01},  # the hole test runs in tests
        "regressor": {"patch": 8, "width": 16, "hidden": 32, "mappers": 2},
        "stage1": {
            "steps": 20,
            "patches_per_step": 128,
            "log_every": 10,
            "real_per_step": 2,
            "synthetic_per_step": 1,
        },
        "stage2": {
            "steps": 5,
            "mu": 0.1,
            "patches_per_step": 64,
            "render_patches": 8,
            "render_rays": 2,
            "log_every": 5,
            "real_per_step": 2,
            "synthetic_per_step": 1,
        },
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
