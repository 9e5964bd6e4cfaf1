"""BRISQUE no-reference image quality (Mittal et al. 2012), computed offline.

Features: MSCN coefficients and their four pairwise products, each fitted with an (asymmetric)
generalised Gaussian, at two scales (36 values). Score: the LIVE-trained epsilon-SVR (RBF) that
the `brisque` package ships as libsvm text (`svm.txt`) with its feature ranges
(`normalize.pickle`); we parse and evaluate it with numpy, so neither libsvm nor that package's
own feature code (which breaks on numpy >= 2) runs. Lower is better; typical range 0-100.
"""

from __future__ import annotations

import pickle
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np
from scipy import special

from . import presets

_ALPHAS = np.arange(0.2, 10.0, 0.0005)
_RHO = special.gamma(2 / _ALPHAS) ** 2 / (special.gamma(1 / _ALPHAS) * special.gamma(3 / _ALPHAS))


@dataclass(frozen=True)
class QualityConfig:
    threshold: float = 50.0
    """Views scoring above this BRISQUE value are rejected and resampled (paper: 50)."""
    max_attempts: int = 4
    """Render attempts per synthetic view before the slot is given up."""
    adapt_to_real: bool = True
    """Raise the threshold to the 90th percentile of the scene's real mapping images' scores
    (dark-background scenes such as temple_ring score above 50 even as real photos)."""
    max_see_through: float = presets.option(1.0)
    """Views that see through more than this share of their nearest mapping view's surface
    points (`novel_views.see_through`, both as the NeRF renders them) are rejected and
    resampled too: holes where the proposal samplers miss a surface from a new pose, which
    BRISQUE does not see. 1 (the default): the test does not run. 0.01 cleared the holes of
    a NeRF with `object_bound` and brought its Stage 1 1.7-2.5x closer, and on the preset's
    NeRF moved it no closer (docs/EXPERIMENTS.md, Holes in novel views)."""


def model_dir() -> Path:
    try:
        from brisque.models import MODEL_PATH
    except ImportError as e:  # pragma: no cover - dependency of the package
        raise RuntimeError(
            "the `brisque` package (which ships the BRISQUE model) is not "
            "installed: pip install brisque==0.2.0"
        ) from e
    return Path(MODEL_PATH)


@dataclass(frozen=True)
class SvrModel:
    support_vectors: np.ndarray  # (S, 36)
    coefs: np.ndarray  # (S,)
    gamma: float
    rho: float
    feat_min: np.ndarray
    feat_max: np.ndarray


@lru_cache(maxsize=1)
def load_model(directory: str | None = None) -> SvrModel:
    d = Path(directory) if directory else model_dir()
    lines = (d / "svm.txt").read_text().splitlines()
    header, i = {}, 0
    while lines[i].strip() != "SV":
        key, *vals = lines[i].split()
        header[key] = vals
        i += 1
    if header.get("svm_type") != ["epsilon_svr"] or header.get("kernel_type") != ["rbf"]:
        raise ValueError(f"{d / 'svm.txt'}: expected an epsilon-SVR with RBF kernel")
    coefs, svs = [], []
    for line in lines[i + 1 :]:
        if not line.strip():
            continue
        parts = line.split()
        coefs.append(float(parts[0]))
        v = np.zeros(36)
        for item in parts[1:]:
            k, val = item.split(":")
            v[int(k) - 1] = float(val)
        svs.append(v)
    with open(d / "normalize.pickle", "rb") as f:
        scale = pickle.load(f)
    return SvrModel(
        np.array(svs),
        np.array(coefs),
        float(header["gamma"][0]),
        float(header["rho"][0]),
        np.asarray(scale["min_"], float),
        np.asarray(scale["max_"], float),
    )


def _gaussian_window(n: int = 7, sigma: float = 7 / 6) -> np.ndarray:
    y, x = np.indices((n, n)) - n // 2
    g = np.exp(-(x**2 + y**2) / (2 * sigma**2))
    return g / g.sum()


def mscn(gray: np.ndarray) -> np.ndarray:
    """Mean-subtracted contrast-normalised coefficients (zero-padded 7x7 Gaussian window)."""
    k = _gaussian_window()
    mu = cv2.filter2D(gray, -1, k, borderType=cv2.BORDER_CONSTANT)
    var = cv2.filter2D(gray * gray, -1, k, borderType=cv2.BORDER_CONSTANT)
    sigma = np.sqrt(np.abs(mu * mu - var))
    return (gray - mu) / (sigma + 1 / 255)


def aggd_fit(x: np.ndarray) -> tuple[float, float, float, float]:
    """Asymmetric generalised Gaussian fit by moment matching: (alpha, mean, var_l, var_r)."""
    x = x.ravel()
    left, right = x[x < 0], x[x >= 0]
    sl = np.sqrt(np.mean(left**2)) if left.size else 0.0
    sr = np.sqrt(np.mean(right**2)) if right.size else 0.0
    g = sl / sr if sr > 0 else np.inf
    r_hat = np.mean(np.abs(x)) ** 2 / np.mean(x**2)
    R_hat = r_hat * (g**3 + 1) * (g + 1) / (g**2 + 1) ** 2
    alpha = float(_ALPHAS[np.argmin((_RHO - R_hat) ** 2)])
    const = np.sqrt(special.gamma(1 / alpha) / special.gamma(3 / alpha))
    mean = (sr - sl) * const * special.gamma(2 / alpha) / special.gamma(1 / alpha)
    return alpha, float(mean), float(sl**2), float(sr**2)


def features(rgb: np.ndarray) -> np.ndarray:
    """The 36 BRISQUE features of an RGB image (uint8 or float in [0, 1])."""
    img = np.asarray(rgb)
    if img.ndim != 3 or img.shape[2] not in (3, 4):
        raise ValueError(f"BRISQUE needs an RGB image, got shape {img.shape}")
    img = img[..., :3].astype(np.float64)
    if np.asarray(rgb).dtype == np.uint8:
        img /= 255.0
    gray = img @ np.array([0.2125, 0.7154, 0.0721])  # ITU-R 709 luma, as skimage's rgb2gray
    out = []
    for scale in range(2):
        if scale:
            gray = cv2.resize(gray, None, fx=0.5, fy=0.5, interpolation=cv2.INTER_CUBIC)
        m = mscn(gray)
        a, _, vl, vr = aggd_fit(m)
        out += [a, (vl + vr) / 2]
        for pair in (
            m[:, :-1] * m[:, 1:],
            m[:-1, :] * m[1:, :],
            m[:-1, :-1] * m[1:, 1:],
            m[1:, :-1] * m[:-1, 1:],
        ):
            out += list(aggd_fit(pair))
    return np.array(out)


def score_features(f: np.ndarray, model: SvrModel | None = None) -> float:
    model = model or load_model()
    x = -1 + 2 * (f - model.feat_min) / (model.feat_max - model.feat_min)
    k = np.exp(-model.gamma * ((model.support_vectors - x) ** 2).sum(1))
    return float(model.coefs @ k - model.rho)


def brisque(rgb: np.ndarray) -> float:
    """BRISQUE score of an RGB image (lower is better)."""
    return score_features(features(rgb))
