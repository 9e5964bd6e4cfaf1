"""NPR refinement. First the query is matched to the anchor index's mapping frames nearest its
estimate (and, where their pose is weak, to those retrieval finds), whose keypoints the NeRF's
depth lifted to 3D, and one PnP (pycolmap's LO-RANSAC + refinement) solves all their matches.
Then, where the config asks for rounds, render RGB + depth at the pose, match the query to the
render, lift the render's keypoints with the rendered depth, and PnP again, while the pose
renders closer to the query."""

from __future__ import annotations

import time
from collections import defaultdict
from contextlib import contextmanager
from dataclasses import dataclass, field

import cv2
import numpy as np

from data_contracts import NPR_STEPS

from . import presets
from .anchors import Anchor, AnchorIndex, anchor_correspondences, lift
from .matching import extract, match, solve, support

MATCHERS = ("sift", "xfeat", "xfeat-lighterglue")


@dataclass(frozen=True)
class RefineConfig:
    iterations: int = 3
    """Render-match-PnP rounds at most (`cpu`: 0, the anchors alone)
    (docs/EXPERIMENTS.md: Anchor index and render rounds)."""
    matcher: str = "sift"
    """Keypoints and matching of NPR and its anchor index: `sift` (SIFT, Lowe's ratio test),
    `xfeat` (XFeat's pretrained keypoints, mutual nearest neighbours) or `xfeat-lighterglue`
    (XFeat's keypoints matched by LighterGlue)
    (docs/EXPERIMENTS.md: Anchor index and render rounds)."""
    xfeat_top_k: int = 2048
    """`xfeat`: keypoints kept per image, strongest first."""
    min_cossim: float = 0.82
    """`xfeat`: cosine similarity a mutual nearest neighbour must exceed (XFeat's default)."""
    min_match_conf: float = 0.1
    """`xfeat-lighterglue`: LighterGlue's match confidence to keep a match (its default)."""
    ratio: float = 0.8
    """Lowe ratio-test threshold."""
    sift_contrast: float = 0.02
    """SIFT's contrast threshold (OpenCV's default: 0.04): more keypoints on low-contrast
    surfaces
    (docs/EXPERIMENTS.md: NPR settings)."""
    min_inliers: int = 12
    """Fewer PnP inliers than this keeps the previous pose."""
    max_error_px: float = 4.0
    """RANSAC reprojection threshold in pixels (`cpu`: 1.0)
    (docs/EXPERIMENTS.md: NPR settings)."""
    min_accumulation: float = 0.9
    """Rendered opacity below which a keypoint's depth is not trusted."""
    max_depth_step: float = 0.05
    """A keypoint whose 3x3 depth neighbourhood spans more than this fraction of its depth
    (max / min - 1) sits on a depth edge, where a lifted point may land on either surface,
    and is not lifted (0: off)
    (docs/EXPERIMENTS.md: NPR settings)."""
    anchors: int = 2
    """Mapping frames nearest the estimate matched in the first round (0: renders only;
    `cpu`: 6)
    (docs/EXPERIMENTS.md: NPR anchors)."""
    retrieval: int = 2
    """Mapping frames with the most matches to the query, matched as anchors too (0:
    off): they hold where the estimate is too far off for its nearest frames to see what the
    query sees (a CRR pose turned around)."""
    retrieval_shortlist: int = 0
    """Retrieval matches only the frames whose bags of visual words are most like the
    query's, this many, where the map holds more (0: every frame; `cpu`: 128): a map of
    thousands of frames then costs a retrieval what one of a few hundred does
    (docs/EXPERIMENTS.md: Scaling)."""
    retrieve_below: int = 1_000_000
    """Retrieval's frames are matched only where the joint PnP of the frames nearest the
    estimate has fewer inliers than this (the default: always; `cpu`: 100); a query whose
    CRR pose is right keeps retrieval's cost, a match against every mapping frame, off its
    bill (docs/EXPERIMENTS.md: Anchor index and render rounds)."""
    joint_anchors: bool = True
    """Solve every render round's PnP jointly with the anchors' 2D-3D matches, so the rounds
    against renders keep the real-to-real matches
    (docs/EXPERIMENTS.md: NPR anchors)."""
    anchor_max_rot_deg: float = 1.5
    """An anchor is trusted only if its rendered depth recovers a neighbouring mapping frame's
    known pose to within this rotation error..."""
    anchor_max_trans_rel: float = 0.03
    """...and this translation error over the scene scale."""
    anchor_verify_px: float = 0.0
    """An anchor keypoint is lifted only where its NeRF point reprojects within this many
    pixels of the keypoint it matches (SIFT, ratio test) in one of the `anchor_verify_frames`
    mapping frames nearest the anchor, at their known poses (0: every keypoint with reliable
    depth is lifted; `cpu`: 0.5). Drops the tail of the NeRF's depth error
    (docs/EXPERIMENTS.md: Anchor verification)."""
    anchor_verify_frames: int = 2
    """Mapping frames that verify an anchor's keypoints (at least 1 is used)."""
    anchor_verify_baseline: float = 0.0
    """Where all of an anchor's `anchor_verify_frames` nearest frames lie closer to it than
    this fraction of its median keypoint depth, the verifying frames are the nearest beyond
    that instead (0: always the nearest; `cpu`: 0.1). In a capture that dense no verifying
    frame sees a keypoint from far enough away: half a pixel there admits depth errors of
    several per cent, and no depth is triangulated
    (docs/EXPERIMENTS.md: Verifying frames at a baseline)."""
    anchor_verify_beyond: float = 0.0
    """Where `anchor_verify_baseline` finds a capture dense, the verifying frames are the
    nearest beyond this fraction of the anchor's median keypoint depth (0: beyond
    `anchor_verify_baseline` itself; `cpu`: 0.2), so that a dense capture's points are
    triangulated from more parallax than its sparser neighbours give
    (docs/EXPERIMENTS.md: Scaling)."""
    anchor_triangulate: float = 0.0
    """> 0: move each verified anchor keypoint along its ray to the depth that its matches in
    the verifying frames give at their known poses (`depth_along_rays`), where one pixel
    there moves that depth by at most this fraction; the NeRF's depth stays elsewhere (0:
    off; `cpu`: 0.03)
    (docs/EXPERIMENTS.md: Triangulated anchor points)."""

    anchor_gate_px: float = presets.option(0.0)
    """> `anchor_verify_px` (with `anchor_triangulate`): the matches in the verifying frames
    whose NeRF point reprojects within this looser bound are triangulated too, and a keypoint
    whose triangulated point reprojects within `anchor_verify_px` in every frame that matched
    it is kept, so that a NeRF depth a little off still yields an anchor point from the
    matches; a keypoint that triangulation cannot fix still needs its NeRF point within
    `anchor_verify_px` (0: the gate is `anchor_verify_px`)
    (docs/EXPERIMENTS.md: Held-out NeRF error, a looser gate for the anchors)."""

    def __post_init__(self):
        if self.matcher not in MATCHERS:
            raise ValueError(f"matcher {self.matcher!r}: known are {', '.join(MATCHERS)}")


@dataclass
class Refinement:
    R_world_from_cam_33: np.ndarray
    centre_3: np.ndarray
    refined: bool
    inliers: int
    matches: int
    seconds: float
    note: str | None = None
    steps: dict = field(default_factory=dict)
    """Seconds spent per step (`STEPS`) and the number of whole-image renders (`renders`)."""
    anchors: int = 0
    """Anchors whose own PnP solved, and whose matches the joint PnP used."""


STEPS = NPR_STEPS  # the poses table's seconds_<step> columns


class _Clock:
    """Seconds per step, accumulated over a query's refinement."""

    def __init__(self):
        self.seconds = defaultdict(float)
        self.renders = 0

    @contextmanager
    def __call__(self, step: str):
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[step] += time.perf_counter() - t0

    def steps(self) -> dict:
        return {**{k: self.seconds.get(k, 0.0) for k in STEPS}, "renders": self.renders}


def photometric_score(query_rgb: np.ndarray, render_rgb01: np.ndarray) -> float:
    """Normalised cross-correlation of the grey query and render (higher is better)."""
    q = cv2.cvtColor(query_rgb, cv2.COLOR_RGB2GRAY).astype(np.float64)
    r = cv2.cvtColor(
        (np.clip(render_rgb01, 0, 1) * 255).astype(np.uint8), cv2.COLOR_RGB2GRAY
    ).astype(np.float64)
    q, r = q - q.mean(), r - r.mean()
    return float((q * r).sum() / max(np.sqrt((q * q).sum() * (r * r).sum()), 1e-9))


def correspondences(query_feats, src_rgb, src_depth, src_acc, src_K_33, src_R, src_c, config):
    """2D-3D matches of the query (its keypoints and descriptors) to a source view with known
    depth (a render at the estimate): the matches whose source keypoint is lifted to 3D.
    Returns (query uv (M, 2), world points (M, 3), matches, note)."""
    none = np.zeros((0, 2)), np.zeros((0, 3))
    src = extract(src_rgb, config)
    pairs = match(query_feats, src, config)
    q_uv, s_uv = query_feats.uv[pairs[:, 0]], src.uv[pairs[:, 1]]
    n = len(q_uv)
    if n < config.min_inliers:
        return *none, n, f"{n} matches (< {config.min_inliers})"
    good, X = lift(s_uv, src_depth, src_acc, src_K_33, src_R, src_c, config)
    if good.sum() < config.min_inliers:
        return *none, n, f"{int(good.sum())} matches with reliable depth"
    return q_uv[good], X, n, None


def refine(
    nerf,
    query_rgb: np.ndarray,
    K_33: np.ndarray,
    R_wfc_33: np.ndarray,
    centre_3: np.ndarray,
    config: RefineConfig,
    appearance=None,
    anchors: list[Anchor] = (),
    query_feats=None,
    clock: _Clock | None = None,
    more_anchors=None,
) -> Refinement:
    """Render-match-PnP rounds from the estimate. A round's pose replaces the current one
    only when it renders closer to the query (NCC); otherwise refinement stops.

    With `anchors` (mapping frames near the estimate), the first round also solves PnP
    against each anchor's real image lifted by its rendered depth: real-to-real matches
    survive estimates too far off for the render at the estimate to match, and the rounds
    that follow refine that pose against renders. The matches of every anchor whose own PnP
    solves are solved together, and that pose replaces the estimate when it explains more of
    them than the estimate does (`support`): a geometric test, since a weak NeRF's render can
    correlate better with the query at a wrong pose than at the true one (temple_ring at
    `cpu`: NCC 0.20 at a CRR pose 3 deg off, -0.004 at the true pose). `query_feats`: the
    query's keypoints and descriptors (`matching.extract`), where the caller has them.
    `more_anchors()`: further anchors (retrieval's), matched too where the joint pose of
    `anchors` has fewer than `config.retrieve_below` inliers."""
    t0, clock = time.time(), clock or _Clock()
    h, w = query_rgb.shape[:2]
    R, c, inliers = R_wfc_33, centre_3, 0
    refined, n_matches, note = False, 0, None
    fixed = np.zeros((0, 2)), np.zeros((0, 3))
    if query_feats is None:
        with clock("features"):
            query_feats = extract(query_rgb, config)
    solved = []  # (query uv, world points) of each anchor whose own PnP solves

    def match_anchors(group):
        nonlocal n_matches
        for a in group:
            with clock("matching"):
                q_uv, X, n = anchor_correspondences(query_feats, a, config)
            n_matches = max(n_matches, n)
            with clock("pnp"):
                if solve(q_uv, X, K_33, w, h, config)[0] is not None:
                    solved.append((q_uv, X))

    def joint():
        """One PnP on every solved anchor's matches: each anchor sees a few walls, and one
        anchor's pose is as ill-conditioned as its matches are clustered
        (docs/EXPERIMENTS.md: Joint anchors)."""
        if not solved:
            return None, None, 0, None
        q_uv, X = (np.concatenate(m) for m in zip(*solved))
        with clock("pnp"):
            return (*solve(q_uv, X, K_33, w, h, config)[:3], (q_uv, X))

    match_anchors(anchors)
    Ra, ca, inl, matches = joint()
    if more_anchors is not None and inl < config.retrieve_below:
        with clock("matching"):
            extra = [a for a in more_anchors() if all(a is not b for b in anchors)]
        if extra:
            match_anchors(extra)
            Ra, ca, inl, matches = joint()
    if not solved:
        note = f"no PnP solved on any of {len(anchors)} anchors" if anchors else "no anchors"
    elif Ra is not None and inl > support(*matches, K_33, R, c, config.max_error_px):
        R, c, inliers, refined = Ra, ca, inl, True
        if config.joint_anchors:  # the anchors' matches, kept for the render rounds
            fixed = matches
    else:
        note = "the anchors' joint pose explains no more of their matches than the estimate"

    def render(R_, c_):
        with clock("render"):
            clock.renders += 1
            out = nerf.render_image(K_33, R_, c_, w, h, appearance)
            return out, photometric_score(query_rgb, out[0])

    # rendered only at the pose the rounds start from (the estimate's render is not needed
    # where an anchor's pose replaces it), and only where there are rounds
    (rgb, depth, acc), score = render(R, c) if config.iterations > 0 else ((None,) * 3, None)
    for _ in range(config.iterations):
        img = (np.clip(rgb, 0, 1) * 255).round().astype(np.uint8)
        with clock("matching"):
            q_uv, X, n, why = correspondences(query_feats, img, depth, acc, K_33, R, c, config)
        n_matches = max(n_matches, n)
        if why:
            note = why
            break
        with clock("pnp"):
            q_all, X_all = np.concatenate([q_uv, fixed[0]]), np.concatenate([X, fixed[1]])
            Rn, cn, inl, note = solve(q_all, X_all, K_33, w, h, config)
        if Rn is None:
            break
        out, s = render(Rn, cn)
        if s <= score:
            note = "PnP pose renders worse than the pose it would replace"
            break
        R, c, inliers, score, refined = Rn, cn, inl, s, True
        rgb, depth, acc = out
    note = None if refined else note
    seconds = time.time() - t0
    return Refinement(R, c, refined, inliers, n_matches, seconds, note, clock.steps(), len(solved))


def lost(ref: Refinement | None, start: int | None) -> bool:
    """Whether `refine_query`'s result leaves the query without a pose: nothing to refine,
    or a retrieved start (CRR failed) that did not refine."""
    return ref is None or (start is not None and not ref.refined)


def refine_query(
    nerf, index: AnchorIndex, query_rgb, K_33, R_wfc_33, centre_3, config, appearance=None
):
    """`refine` of one query with the index's anchors for it: the `config.anchors` frames
    nearest the estimate and, where their joint pose is weak (`retrieve_below`), the
    `config.retrieval` frames retrieval puts first. Without an estimate (R None: CRR failed)
    it retrieves first and starts from the first retrieved frame. Returns
    (Refinement, that frame's index or None); (None, None) when there is no estimate and
    nothing to retrieve. From a retrieved start only a refined pose is a pose: the caller
    must not report the start frame's own pose as the query's. An index built with another
    matcher than `config.matcher` is refused (ValueError)."""
    if index.matcher != config.matcher:
        raise ValueError(
            f"the anchor index was built with the {index.matcher!r} matcher; "
            f"NPR is set to {config.matcher!r}: rebuild the index"
        )
    t0, clock = time.time(), _Clock()
    with clock("features"):
        feats = extract(query_rgb, config)
    start, more = None, None
    if R_wfc_33 is None:
        with clock("matching"):
            found = index.retrieve(feats, config)
        if not found:
            return None, None
        start = found[0]
        R_wfc_33, centre_3 = index.R_N33[start], index.centres_N3[start]
        anchors = index.near(R_wfc_33, centre_3, config.anchors, found)
    else:
        anchors = index.near(R_wfc_33, centre_3, config.anchors)

        def more():
            return index.near(R_wfc_33, centre_3, 0, index.retrieve(feats, config))

    ref = refine(
        nerf, query_rgb, K_33, R_wfc_33, centre_3, config, appearance, anchors, feats, clock, more
    )
    ref.seconds = time.time() - t0  # the query's features and retrieval included
    return ref, start
