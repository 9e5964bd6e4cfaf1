"""The anchor index: every mapping frame's real keypoints lifted to 3D by the NeRF's depth at
the frame's known pose, checked once per map so that NPR only matches against it.

Per frame: keypoints and descriptors of the real image; the NeRF's depth rendered at those
keypoints only; a self-check (the frame's lifted keypoints must recover its nearest other
frame's known pose); optionally verification by the neighbouring frames (a lifted point must
reproject onto the keypoint it matches there) and triangulation along the keypoint's ray from
those matches. A NeRF whose depth is wrong at a frame fails the self-check there, and that
frame is not used as an anchor. With a gate looser than the verification's bound
(`anchor_gate_px`), matches that the NeRF's depth only roughly explains are triangulated too,
and the triangulated point, not the NeRF's, must then reproject onto every match."""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from . import geometry as geo
from . import work
from .matching import Features, extract, match, reprojects_within, retrieval_votes, solve

INDEX_FIELDS = (
    "matcher",
    "ratio",
    "sift_contrast",
    "xfeat_top_k",
    "min_cossim",
    "min_match_conf",
    "min_inliers",
    "max_error_px",
    "min_accumulation",
    "max_depth_step",
    "anchor_max_rot_deg",
    "anchor_max_trans_rel",
    "anchor_verify_px",
    "anchor_verify_frames",
    "anchor_verify_baseline",
    "anchor_verify_beyond",
    "anchor_triangulate",
    "anchor_gate_px",
)
"""The RefineConfig fields an index depends on (and its artifact version keys on)."""


@dataclass
class Anchor:
    """A mapping frame's keypoints uv (N, 2), descriptors (N, D) and each keypoint's world
    point (N, 3) (NaN where it is not used: unreliable depth, or not verified)."""

    uv_N2: np.ndarray
    desc_ND: np.ndarray
    X_N3: np.ndarray

    @property
    def features(self) -> Features:
        return Features(self.uv_N2, self.desc_ND)


def lift(uv_N2, depth, acc, K_33, R_wfc_33, centre_3, config):
    """World points of a view's keypoints from its depth map: (kept mask (N,), points (M, 3)).
    A keypoint is kept where its depth is finite and positive, the opacity reaches
    min_accumulation and (max_depth_step) it is not on a depth edge."""
    # bilinear depth at the sub-pixel keypoint (remap's pixel centres are at integers)
    mx, my = (uv_N2[:, 0] - 0.5).astype(np.float32), (uv_N2[:, 1] - 0.5).astype(np.float32)
    d32 = depth.astype(np.float32)
    z = cv2.remap(d32, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    z = z.ravel().astype(np.float64)
    a = cv2.remap(
        acc.astype(np.float32), mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE
    ).ravel()
    good = np.isfinite(z) & (z > 0) & (a >= config.min_accumulation)
    if config.max_depth_step > 0:
        k = np.ones((3, 3), np.uint8)
        step = cv2.dilate(d32, k) / np.maximum(cv2.erode(d32, k), 1e-9) - 1
        px = np.clip(uv_N2.astype(int), 0, [d32.shape[1] - 1, d32.shape[0] - 1])
        good &= step[px[:, 1], px[:, 0]] <= config.max_depth_step
    X = centre_3 + (geo.cam_directions(uv_N2[good], K_33) @ R_wfc_33.T) * z[good, None]
    return good, X


def keypoint_mask(uv_N2, width: int, height: int) -> np.ndarray:
    """(H, W) bool: the pixels `lift` reads for keypoints at uv (each one's 3 x 3 block), so
    a view's depth rendered there alone lifts its keypoints as the whole image would."""
    mask = np.zeros((height, width), np.uint8)
    px = np.clip(uv_N2.astype(int), 0, [width - 1, height - 1])
    mask[px[:, 1], px[:, 0]] = 1
    return cv2.dilate(mask, np.ones((3, 3), np.uint8)).astype(bool)


def anchor_correspondences(query_feats, anchor: Anchor, config):
    """2D-3D matches of the query (its keypoints and descriptors) to an anchor's lifted
    keypoints by the config's matcher: (query uv (M, 2), world points (M, 3), matches)."""
    pairs = match(query_feats, anchor.features, config)
    X = anchor.X_N3[pairs[:, 1]]
    keep = np.isfinite(X).all(1)
    return query_feats.uv[pairs[keep, 0]], X[keep], len(pairs)


def verifying_matches(uv_N2, desc_ND, X_N3, views, config, max_px: float) -> list:
    """For each of `views` ((uv, desc, K, R_wfc, centre) of frames at known poses): (keypoint
    indices, their matched uv there) of the keypoints whose world point reprojects within
    max_px of the keypoint it matches there (the config's matcher); a keypoint without a
    world point (NaN) never does."""
    out = []
    for v_uv, v_desc, K, R, c in views:
        pairs = match(Features(uv_N2, desc_ND), Features(v_uv, v_desc), config)
        pairs = pairs[np.isfinite(X_N3[pairs[:, 0]]).all(1)]
        hit = reprojects_within(v_uv[pairs[:, 1]], X_N3[pairs[:, 0]], K, R, c, max_px)
        out.append((pairs[hit, 0], v_uv[pairs[hit, 1]]))
    return out


def confirmed(n: int, matches) -> np.ndarray:
    """(n,) bool: the keypoints that `verifying_matches` found in at least one view."""
    ok = np.zeros(n, bool)
    for idx, _ in matches:
        ok[idx] = True
    return ok


def within(matches, X_N3, views, max_px: float) -> list:
    """`verifying_matches`' matches whose world point reprojects within max_px there."""
    out = []
    for (idx, m_uv), (_, _, K, R, c) in zip(matches, views):
        ok = reprojects_within(m_uv, X_N3[idx], K, R, c, max_px)
        out.append((idx[ok], m_uv[ok]))
    return out


def confirmed_by_all(matches, X_N3, views, max_px: float) -> np.ndarray:
    """(N,) bool: the keypoints matched in at least one view whose world point (NaN: none)
    reprojects within max_px in every view that matched them."""
    n = len(X_N3)
    seen, ok = np.zeros(n, int), np.zeros(n, int)
    for idx, _ in matches:
        np.add.at(seen, idx, 1)
    for idx, _ in within(matches, X_N3, views, max_px):
        np.add.at(ok, idx, 1)
    return (seen > 0) & (ok == seen)


def depth_along_rays(origin_3, rays_N3, t0_N, matches, views, max_rel: float):
    """(N,) distances t along rays origin + t * ray (unit rays) that best explain each ray's
    `matches` in `views` at their known poses (as `verifying_matches` gives them): one
    Gauss-Newton step of the reprojection error from t0 (the projection equations, each
    view's weighted by its depth at t0), exact for exact matches. NaN where no view sees the
    ray or where one pixel there moves t by more than max_rel of it (too little parallax)."""
    num, den = np.zeros(len(rays_N3)), np.zeros(len(rays_N3))
    for (idx, uv), (_, _, K, R, c) in zip(matches, views):
        P = geo.projection_matrix(K, R, c)
        a = rays_N3[idx] @ P[:, :3].T  # the projection is (b + t a) up to scale
        b = P[:, :3] @ origin_3 + P[:, 3]
        alpha, beta = a[:, :2] - uv * a[:, 2:], b[:2] - uv * b[2]
        w = 1.0 / (b[2] + t0_N[idx] * a[:, 2]) ** 2  # residuals (pixels x depth) to pixels
        np.add.at(num, idx, -w * (alpha * beta).sum(1))
        np.add.at(den, idx, w * (alpha**2).sum(1))
    ok = den > 0
    t, per_px = np.full(len(rays_N3), np.nan), np.full(len(rays_N3), np.inf)
    t[ok], per_px[ok] = num[ok] / den[ok], 1.0 / np.sqrt(den[ok])  # per_px: t moved by 1 px
    t[~((t > 0) & (per_px <= max_rel * t))] = np.nan
    return t


@dataclass
class AnchorIndex:
    """Every mapping frame as an anchor (`frames[j]`, frame j's pose R_N33[j], centres_N3[j]),
    whether it passed its self-check (`trusted`), the check's rotation error in degrees and
    translation error over the scene scale (`checks`, inf where its PnP failed), and per
    keypoint whether its depth was reliable, it was verified and it was triangulated
    (`flags[j]`, (N_j, 3) bool)."""

    matcher: str
    R_N33: np.ndarray
    centres_N3: np.ndarray
    frames: list[Anchor]
    trusted: np.ndarray
    checks: np.ndarray
    flags: list[np.ndarray] = field(default_factory=list)

    @functools.cached_property
    def neighbours(self) -> geo.PoseNeighbours:
        return geo.PoseNeighbours(self.R_N33, self.centres_N3)

    @property
    def points(self) -> int:
        """The keypoints lifted to a world point, over every frame."""
        return sum(int(np.isfinite(a.X_N3).all(1).sum()) for a in self.frames)

    @property
    def scale(self) -> float:
        return self.neighbours.scale

    def near(self, R_wfc_33, centre_3, count: int, retrieved=()) -> list[Anchor]:
        """The trusted anchors among the `count` frames nearest the estimate and the frames
        `retrieved` (indices from `retrieve`), nearest first, each once."""
        idx = self.neighbours.nearest(R_wfc_33, centre_3, count)
        idx = dict.fromkeys(int(j) for j in [*idx, *retrieved])
        return [self.frames[j] for j in idx if self.trusted[j]]

    def retrieve(self, query_feats, config) -> list[int]:
        """The `config.retrieval` frames with the most matches to the query's keypoints,
        among the `config.retrieval_shortlist` frames whose bags of visual words are most
        like the query's where the index holds more frames than that (all of them
        otherwise): the matching then costs the same in a map of any size."""
        if config.retrieval <= 0:
            return []
        candidates = np.arange(len(self.frames))
        if self._shortlists(config):
            words = self.words
            similar = words.frames_NW @ words.bag(query_feats.desc)
            candidates = np.sort(np.argsort(-similar, kind="stable")[: config.retrieval_shortlist])
        counts = retrieval_votes(query_feats, [self.frames[j].features for j in candidates], config)
        return [int(candidates[k]) for k in np.argsort(-counts, kind="stable")[: config.retrieval]]

    @functools.cached_property
    def words(self) -> VisualWords:
        """The index's visual words (`VisualWords.of`), made on first use."""
        return VisualWords.of([a.desc_ND for a in self.frames])

    def prepare(self, config) -> AnchorIndex:
        """Make now what `retrieve` needs under `config` (a large map's visual words: about
        a second at 1,280 frames), so that no query's time includes it."""
        if config.retrieval > 0 and self._shortlists(config):
            self.words  # noqa: B018 (made and cached)
        return self

    def _shortlists(self, config) -> bool:
        """Whether retrieval under `config` ranks the frames by their words first."""
        return 0 < config.retrieval_shortlist < len(self.frames)


@dataclass
class VisualWords:
    """A vocabulary of descriptors (k-means centres, (W, D)), its words' inverse document
    frequencies (W,), and each frame's unit tf-idf bag of words (N, W)."""

    centres_WD: np.ndarray
    idf_W: np.ndarray
    frames_NW: np.ndarray

    @classmethod
    def of(cls, descs, words: int = 256, sample: int = 20_000, iterations: int = 8, seed=0):
        """The vocabulary of frames' descriptors (`descs`, one (N_j, D) array a frame): Lloyd's
        k-means on a seeded sample of them, started from `words` of that sample."""
        every = np.concatenate(descs).astype(np.float32)
        rng = np.random.default_rng(seed)
        x = every[rng.choice(len(every), min(sample, len(every)), replace=False)]
        centres = x[rng.choice(len(x), min(words, len(x)), replace=False)].copy()
        for _ in range(iterations if len(centres) else 0):
            label = nearest_centre(x, centres)
            for w in np.unique(label):
                centres[w] = x[label == w].mean(0)
        counts = np.array([word_counts(d, centres) for d in descs]).reshape(len(descs), -1)
        idf = np.log(len(descs) / np.maximum(np.count_nonzero(counts, axis=0), 1))
        return cls(centres, idf, np.array([tf_idf(c, idf) for c in counts], np.float32))

    def bag(self, desc_ND) -> np.ndarray:
        """Descriptors' unit tf-idf bag of words (W,)."""
        return tf_idf(word_counts(desc_ND, self.centres_WD), self.idf_W)


def word_counts(desc_ND, centres_WD) -> np.ndarray:
    """(W,) how many of the descriptors have each centre nearest."""
    if not len(desc_ND) or not len(centres_WD):
        return np.zeros(len(centres_WD), int)
    return np.bincount(nearest_centre(desc_ND, centres_WD), minlength=len(centres_WD))


def tf_idf(counts_W, idf_W) -> np.ndarray:
    """Word counts weighed by their inverse document frequencies, as a unit vector."""
    v = counts_W * idf_W
    return v / max(float(np.linalg.norm(v)), 1e-12)


def nearest_centre(x_ND, centres_WD) -> np.ndarray:
    """(N,) index of each row's nearest centre (Euclidean)."""
    x = np.asarray(x_ND, np.float32)
    d = (centres_WD**2).sum(1)[None] - 2 * x @ centres_WD.T
    return np.argmin(d, axis=1)


def _self_check(j, feats, R_N33, centres_N3, near, anchor: Anchor, cameras, config):
    """(rotation error deg, translation error over scale) of the pose that frame j's lifted
    keypoints give its nearest other frame, against that frame's known pose."""
    k = int(near.nearest(R_N33[j], centres_N3[j], 2)[1])
    q_uv, q_X, _ = anchor_correspondences(feats[k], anchor, config)
    R, c, _, _ = solve(q_uv, q_X, *cameras[k], config)
    if R is None:
        return np.inf, np.inf
    return geo.rotation_error_deg(R, R_N33[k]), geo.translation_error(c, centres_N3[k]) / near.scale


def _frame_anchor(j, nerf, feats, cameras, R_N33, centres_N3, near, config):
    """Frame j's anchor, its keypoints' flags (depth reliable, verified, triangulated) and its
    self-check (rotation deg, translation over scale); `near`: the frames' PoseNeighbours."""
    (uv, desc), (K, w, h), R, c = feats[j], cameras[j], R_N33[j], centres_N3[j]
    _, depth, acc = nerf.render_image(K, R, c, w, h, mask=keypoint_mask(uv, w, h))
    lifted, X_good = lift(uv, depth, acc, K, R, c, config)
    X = np.full((len(uv), 3), np.nan)
    X[lifted] = X_good
    check = _self_check(j, feats, R_N33, centres_N3, near, Anchor(uv, desc, X), cameras, config)
    verified, moved = lifted.copy(), np.zeros(len(uv), bool)
    if config.anchor_verify_px > 0:
        views = [
            (*feats[i], cameras[i][0], R_N33[i], centres_N3[i])
            for i in _verifying_frames(j, X_good, R, c, near, config)
        ]
        px = config.anchor_verify_px
        gated = config.anchor_gate_px > px
        hits = verifying_matches(uv, desc, X, views, config, config.anchor_gate_px if gated else px)
        verified = confirmed(len(uv), within(hits, X, views, px) if gated else hits)
        if config.anchor_triangulate > 0:
            rays = geo.cam_directions(uv, K) @ R.T
            t0 = np.linalg.norm(X - c, axis=1)
            t = depth_along_rays(c, rays, t0, hits, views, config.anchor_triangulate)
            X_t = c + rays * t[:, None]
            moved = np.isfinite(t) & verified
            if gated:  # also where every view that matched it confirms the triangulated point
                moved |= np.isfinite(t) & confirmed_by_all(hits, X_t, views, px)
            X[moved] = X_t[moved]
            verified |= moved
        X[~verified] = np.nan
    return Anchor(uv, desc, X), np.stack([lifted, verified, moved], 1), check


def _verifying_frames(j, X_M3, R_wfc_33, centre_3, near, config) -> list[int]:
    """The `anchor_verify_frames` frames nearest frame j (at R_wfc_33, centre_3; X_M3: its
    lifted points); where all of them lie closer than `anchor_verify_baseline` times the
    points' median depth, the nearest beyond `anchor_verify_beyond` times it (that distance
    where 0) instead."""
    count = max(1, config.anchor_verify_frames)

    def nearest(min_distance=0.0):
        return [
            int(i) for i in near.nearest(R_wfc_33, centre_3, count + 1, min_distance) if i != j
        ][:count]

    frames = nearest()
    if config.anchor_verify_baseline <= 0 or not len(X_M3):
        return frames
    depth = float(np.median(np.linalg.norm(X_M3 - centre_3, axis=1)))
    baseline = config.anchor_verify_baseline * depth
    if np.all(np.linalg.norm(near.centres_N3[frames] - centre_3, axis=1) < baseline):
        return nearest(max(config.anchor_verify_beyond * depth, baseline))
    return frames


def build_index(nerf, view, R_N33, centres_N3, config, progress=None) -> AnchorIndex:
    """The anchor index of mapping frames at poses R_N33 / centres_N3, whose RGB image and
    intrinsics `view(j)` gives, lifted by `nerf`'s depth; `config`: a RefineConfig (its
    INDEX_FIELDS). `progress(message)` hears of every tenth frame."""
    n, near = len(R_N33), geo.PoseNeighbours(R_N33, centres_N3)
    feats, cameras = [], []
    for j in range(n):
        img, K = view(j)
        feats.append(extract(img, config))
        cameras.append((K, img.shape[1], img.shape[0]))
    frames, flags, checks, t0 = [], [], np.zeros((n, 2)), time.time()
    for j in range(n):
        a, f, checks[j] = _frame_anchor(j, nerf, feats, cameras, R_N33, centres_N3, near, config)
        frames.append(a)
        flags.append(f)
        if progress and ((j + 1) % 10 == 0 or j + 1 == n):
            progress(f"anchor index: {j + 1}/{n} frames {work.elapsed(t0, j + 1, n)}")
    trusted = (checks[:, 0] <= config.anchor_max_rot_deg) & (
        checks[:, 1] <= config.anchor_max_trans_rel
    )
    return AnchorIndex(config.matcher, R_N33, centres_N3, frames, trusted, checks, flags)
