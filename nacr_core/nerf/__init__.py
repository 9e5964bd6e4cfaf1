"""A Nerfacto-class scene NeRF in pure PyTorch (CPU and CUDA alike).

Components: multiresolution hash-grid encoding (`encoding`), small density and colour MLPs,
spherical-harmonics direction encoding, per-image appearance embeddings, scene contraction
for unbounded scenes, two proposal networks with resampling (`model`, `sampling`), and the
depth, interlevel and distortion losses (`sampling`); the normalisation and the fit loop
(`fit`). The scene normalisation (world -> unit box) is stored with the model: callers pass
and receive world-frame rays and depths only.
"""

from .config import NerfConfig
from .encoding import HashEncoding, contract, sh_encoding
from .fit import (
    RaySampler,
    TrainingViews,
    content_bound,
    fit,
    keypoint_depth_error,
    normalisation,
    psnr,
)
from .model import ProposalNet, SceneNerf
from .sampling import depth_loss, distortion_loss, interlevel_loss, median_depth, volume_weights

__all__ = [
    "NerfConfig",
    "HashEncoding",
    "contract",
    "sh_encoding",
    "RaySampler",
    "TrainingViews",
    "content_bound",
    "fit",
    "keypoint_depth_error",
    "normalisation",
    "psnr",
    "ProposalNet",
    "SceneNerf",
    "depth_loss",
    "distortion_loss",
    "interlevel_loss",
    "median_depth",
    "volume_weights",
]
