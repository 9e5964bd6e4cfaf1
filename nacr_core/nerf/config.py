"""The NeRF's settings."""

from __future__ import annotations

import logging
from dataclasses import dataclass

from .. import presets

log = logging.getLogger("nacr")


@dataclass(frozen=True)
class NerfConfig:
    levels: int = 8
    """Hash-grid levels of the radiance field."""
    features_per_level: int = 2
    """Features stored per hash-table entry."""
    log2_table_size: int = 14
    """log2 of the entries per level's hash table."""
    base_resolution: int = 16
    """Coarsest grid resolution (cells per unit of the contracted [0, 1] cube)."""
    max_resolution: int = 512
    """Finest grid resolution."""
    hidden: int = 64
    """Width of the density and colour MLPs."""
    geo_features: int = 15
    """Geometry features passed from the density MLP to the colour MLP."""
    appearance_dim: int = 16
    """Per-image appearance embedding size."""
    sh_degree: int = presets.option(3)
    """Degree of the spherical harmonics of the view direction that the colour MLP sees, 0-3
    ((degree + 1)^2 values; 0: one constant, a colour that does not depend on the view)."""
    proposal_levels: int = 4
    """Hash-grid levels of each proposal network."""
    proposal_log2_table_size: int = 12
    """log2 table size of each proposal network."""
    proposal_max_resolution: tuple[int, int] = (128, 256)
    """Finest resolution of the two proposal networks."""
    proposal_samples: tuple[int, int] = (32, 16)
    """Samples per ray for the first and the second proposal network."""
    nerf_samples: int = 24
    """Samples per ray for the radiance field."""
    near: float = 0.05
    """Near plane in normalised scene units."""
    far: float = 200.0
    """Far plane in normalised scene units (contraction makes far space finite)."""
    camera_radius: float = 0.5
    """Normalisation of scene-centric captures: camera centres are scaled to lie within this
    radius of their centroid."""
    object_camera_radius: float = 1.5
    """Normalisation of object-centric captures (see `normalisation`): the cameras' radius
    about the content's centre (0 turns the object-centric case off)."""
    steps: int = 2000
    """Optimisation steps (for up to `steps_frames` mapping images; see `steps_for`)."""
    steps_frames: int = 0
    """Above this many mapping images the steps grow with the square root of the images
    (`steps_for`); 0: fixed steps."""
    rays_per_batch: int = 1024
    """Rays per step."""
    lr: float = 1e-2
    """Adam learning rate (decayed exponentially to lr / 10 over the run)."""
    interlevel_weight: float = 1.0
    """Weight of the proposal interlevel loss."""
    distortion_weight: float = 0.002
    """Weight of the distortion loss."""
    chunk: int = 4096
    """Rays per chunk when rendering images (bounds memory)."""
    log_every: int = 100
    """Steps between progress lines / log rows."""
    eval_rays: int = 4096
    """Held-out rays rendered for the PSNR figure in the log."""
    depth_weight: float = 0.1
    """Weight of the sparse depth loss (`depth_loss`) on rays through keypoints triangulated
    from the mapping images at their known poses (0: off)."""
    depth_tolerance: float = presets.option(0.0)
    """Relative depth error the sparse depth loss leaves unpenalised: a triangulated depth is
    only as exact as its keypoints, and within that the loss need not pull the ray's
    termination against what the colours ask."""
    depth_rays: int = 256
    """Sparse-depth rays per step."""
    opacity_weight: float = 0.0
    """Weight of the mean accumulated opacity of the colour rays, in object-centric captures
    (`normalisation` `object`) only: where a pixel's colour is as well explained by what an
    empty ray renders (black, or the `learned_background`), it pushes the density away
    (floaters in front of a backdrop). A scene-centric capture's rays all end on content
    (0: off)."""
    learned_background: bool = False
    """In object-centric captures only (as `opacity_weight`): what a ray's remaining
    transmittance (1 - opacity) shows is one learned RGB colour instead of black, so that a
    plain backdrop of any colour (a white sheet, a grey wall) is explained by empty space
    rather than by floaters in front of the object."""
    grid_decay: float = 0.0
    """Weight of the hash grids' normalised weight decay (`HashEncoding.decay`, summed over
    the field's and the proposals' grids; 0: off)."""
    appearance_spread: float = 0.0
    """Weight of the appearance codes' spread (`SceneNerf.appearance_spread`: their mean
    squared distance from the mean code; 0: off), so that images differ in code only as far
    as their colours need and the mean code renders what they share."""
    backdrop_weight: float = presets.option(0.0)
    """In object-centric captures with a learned background only: weight of the mean
    accumulated opacity of the colour rays whose pixel shows the background's colour (each
    channel within `backdrop_tolerance`). Density there is seen against a backdrop it
    matches and costs no colour, so it stays as floaters that other views see in front of
    the object. The weight rises from 0 over the first half of the fit (0: off)."""
    backdrop_tolerance: float = presets.option(0.03)
    """How close to the background's colour a pixel must be (0-1 per channel) for
    `backdrop_weight`."""
    object_bound: float = presets.option(0.0)
    """In object-centric captures only: the field and the proposals have no density beyond
    this many times the content's radius (the 99th percentile of the triangulated points'
    distances from the origin, which `normalisation` puts at their median). What lies
    beyond is the backdrop, which the background colour (or black) shows; a floater between
    a camera and the object then has nowhere to sit (0: unbounded)."""
    depth_min_angle_deg: float = 2.0
    """Triangulated points seen with less baseline than this do not supervise depth."""

    def steps_for(self, images: int) -> int:
        """The steps of a fit on `images` mapping images: `steps` up to `steps_frames`
        images, then `steps` x sqrt(images / steps_frames). A capture that holds more
        images of the same content needs more of its rays seen, but not in proportion: its
        views overlap more as they grow."""
        if self.steps_frames <= 0 or images <= self.steps_frames:
            return self.steps
        return int(round(self.steps * (images / self.steps_frames) ** 0.5))


# ----------------------------------------------------------------------------- hash grid
