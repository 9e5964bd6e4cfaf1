"""NPR refinement: render RGB + depth with the scene NeRF at the estimate, match the query to
the render (SIFT + ratio test), lift the render's keypoints to 3D with the rendered depth, and
solve PnP with pycolmap's LO-RANSAC + refinement; iterate while the pose renders closer to the
query. The first round also matches the query to the real mapping frames nearest the estimate
(anchors), lifted by the NeRF's depth at their poses."""

from __future__ import annotations

import time
from dataclasses import dataclass

import cv2
import numpy as np

from . import geometry as geo


@dataclass(frozen=True)
class RefineConfig:
    iterations: int = 3
    """Render-match-PnP rounds at most."""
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
    `cpu`: 4)
    (docs/EXPERIMENTS.md: NPR anchors)."""
    retrieval: int = 2
    """Mapping frames with the most SIFT matches to the query, matched as anchors too (0:
    off): they hold where the estimate is too far off for its nearest frames to see what the
    query sees (a CRR pose turned around)."""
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
    anchor_triangulate: float = 0.0
    """> 0: move each verified anchor keypoint along its ray to the depth that its matches in
    the verifying frames give at their known poses (`depth_along_rays`), where one pixel
    there moves that depth by at most this fraction; the NeRF's depth stays elsewhere (0:
    off; `cpu`: 0.03)
    (docs/EXPERIMENTS.md: Triangulated anchor points)."""


@dataclass
class Refinement:
    R_world_from_cam_33: np.ndarray
    centre_3: np.ndarray
    refined: bool
    inliers: int
    matches: int
    seconds: float
    note: str | None = None


_SIFT: dict[float, cv2.SIFT] = {}


def features(rgb: np.ndarray, contrast: float = 0.04) -> tuple[np.ndarray, np.ndarray]:
    """SIFT keypoints uv (N, 2) (pixel centres at +0.5, OpenCV's at integers) and
    descriptors (N, 128) of an RGB uint8 image; `contrast`: SIFT's contrast threshold
    (OpenCV's default 0.04)."""
    if contrast not in _SIFT:
        _SIFT[contrast] = cv2.SIFT_create(contrastThreshold=contrast)
    kp, desc = _SIFT[contrast].detectAndCompute(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), None)
    uv = np.array([k.pt for k in kp], dtype=np.float64).reshape(-1, 2) + 0.5
    return uv, desc if desc is not None else np.zeros((0, 128), np.float32)


def ratio_pairs(desc_a: np.ndarray, desc_b: np.ndarray, ratio: float) -> np.ndarray:
    """Index pairs (i in a, j in b) (M, 2) passing Lowe's ratio test."""
    if len(desc_a) < 2 or len(desc_b) < 2:
        return np.zeros((0, 2), int)
    pairs = cv2.BFMatcher(cv2.NORM_L2).knnMatch(desc_a, desc_b, k=2)
    good = [
        (p[0].queryIdx, p[0].trainIdx)
        for p in pairs
        if len(p) == 2 and p[0].distance < ratio * p[1].distance
    ]
    return np.array(good, int).reshape(-1, 2)


def pnp(uv_N2, X_N3, K_33, width, height, max_error_px):
    import pycolmap

    cam = pycolmap.Camera(
        model="PINHOLE",
        width=int(width),
        height=int(height),
        params=[K_33[0, 0], K_33[1, 1], K_33[0, 2], K_33[1, 2]],
    )
    opts = pycolmap.AbsolutePoseEstimationOptions()
    opts.ransac.max_error = max_error_px
    opts.ransac.random_seed = 0  # pycolmap's default (-1) seeds each call anew: not reproducible
    res = pycolmap.estimate_and_refine_absolute_pose(uv_N2, X_N3, cam, opts)
    if res is None:
        return None
    cfw = res["cam_from_world"]
    R_cw, t_cw = np.asarray(cfw.rotation.matrix()), np.asarray(cfw.translation)
    R, c = geo.invert_rt(R_cw, t_cw)
    return R, c, int(res["num_inliers"])


def photometric_score(query_rgb: np.ndarray, render_rgb01: np.ndarray) -> float:
    """Normalised cross-correlation of the grey query and render (higher is better)."""
    q = cv2.cvtColor(query_rgb, cv2.COLOR_RGB2GRAY).astype(np.float64)
    r = cv2.cvtColor(
        (np.clip(render_rgb01, 0, 1) * 255).astype(np.uint8), cv2.COLOR_RGB2GRAY
    ).astype(np.float64)
    q, r = q - q.mean(), r - r.mean()
    return float((q * r).sum() / max(np.sqrt((q * q).sum() * (r * r).sum()), 1e-9))


def reprojects_within(uv_N2, X_N3, K_33, R_wfc_33, centre_3, max_error_px: float):
    """(N,) bool: the 2D-3D matches the pose reprojects within max_error_px (points in front)."""
    P = geo.projection_matrix(K_33, R_wfc_33, centre_3)
    err, z = geo.reprojection_errors(P, X_N3, uv_N2)
    return (z > 0) & (err <= max_error_px)


def support(uv_N2, X_N3, K_33, R_wfc_33, centre_3, max_error_px: float) -> int:
    """How many 2D-3D matches the pose reprojects within max_error_px (points in front)."""
    return int(reprojects_within(uv_N2, X_N3, K_33, R_wfc_33, centre_3, max_error_px).sum())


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


def correspondences(query_feats, src_rgb, src_depth, src_acc, src_K_33, src_R, src_c, config):
    """2D-3D matches of the query (its `features`) to a source view with known depth (a
    render at the estimate): ratio-test SIFT matches whose source keypoint is lifted to 3D.
    Returns (query uv (M, 2), world points (M, 3), SIFT matches, note)."""
    none = np.zeros((0, 2)), np.zeros((0, 3))
    s_all, s_desc = features(src_rgb, config.sift_contrast)
    pairs = ratio_pairs(query_feats[1], s_desc, config.ratio)
    q_uv, s_uv = query_feats[0][pairs[:, 0]], s_all[pairs[:, 1]]
    n = len(q_uv)
    if n < config.min_inliers:
        return *none, n, f"{n} matches (< {config.min_inliers})"
    good, X = lift(s_uv, src_depth, src_acc, src_K_33, src_R, src_c, config)
    if good.sum() < config.min_inliers:
        return *none, n, f"{int(good.sum())} matches with reliable depth"
    return q_uv[good], X, n, None


def solve(q_uv, X, K_33, width, height, config):
    """PnP on 2D-3D matches: (R, c, inliers, note); R is None when it fails."""
    if len(q_uv) < config.min_inliers:
        return None, None, 0, f"{len(q_uv)} matches with reliable depth"
    res = pnp(q_uv, X, K_33, width, height, config.max_error_px)
    if res is None or res[2] < config.min_inliers:
        return None, None, 0, f"PnP found {0 if res is None else res[2]} inliers"
    return (*res, None)


@dataclass
class Anchor:
    """A mapping frame near the estimate: its real image's SIFT keypoints and descriptors, and
    each keypoint's world point from the NeRF's depth at the frame's known pose (NaN where the
    keypoint is not lifted: unreliable depth, or it failed `anchor_verify_px`)."""

    uv_N2: np.ndarray
    desc_ND: np.ndarray
    X_N3: np.ndarray


def anchor_correspondences(query_feats, anchor: Anchor, ratio: float):
    """2D-3D matches of the query (its `features`) to an anchor's lifted keypoints: (query uv
    (M, 2), world points (M, 3), SIFT matches)."""
    pairs = ratio_pairs(query_feats[1], anchor.desc_ND, ratio)
    X = anchor.X_N3[pairs[:, 1]]
    keep = np.isfinite(X).all(1)
    return query_feats[0][pairs[keep, 0]], X[keep], len(pairs)


def verifying_matches(uv_N2, desc_ND, X_N3, views, ratio: float, max_px: float) -> list:
    """For each of `views` ((uv, desc, K, R_wfc, centre) of frames at known poses): (keypoint
    indices, their matched uv there) of the keypoints whose world point reprojects within
    max_px of the keypoint it matches there; a keypoint without a world point (NaN) never
    does."""
    out = []
    for v_uv, v_desc, K, R, c in views:
        pairs = ratio_pairs(desc_ND, v_desc, ratio)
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


def nearest_frames(R_wfc_33, centre_3, R_N33, centres_N3, scale: float, k: int) -> np.ndarray:
    """Indices of the k mapping poses nearest the estimate: centre distance over the scene
    scale plus the angle between viewing directions in radians."""
    dist = np.linalg.norm(centres_N3 - centre_3, axis=1) / max(scale, 1e-9)
    cosang = np.clip(R_N33[:, :, 2] @ R_wfc_33[:, 2], -1, 1)
    return np.argsort(dist + np.arccos(cosang))[:k]


class AnchorBank:
    """The mapping frames as anchors: each frame's real image with the NeRF's depth at its
    known pose, rendered once when first needed and self-checked: the anchor must recover the
    known pose of its nearest other mapping frame (rotation and relative translation within
    the config's bounds). A NeRF whose depth is wrong there recovers the wrong pose, and the
    anchor is not used. `view(j)`: mapping frame j's RGB image and intrinsics."""

    def __init__(self, nerf, view, R_N33, centres_N3, config: RefineConfig, log=None):
        self.nerf, self.view, self.config, self.log = nerf, view, config, log
        self.R, self.c = R_N33, centres_N3
        self.scale = geo.scene_scale(centres_N3)
        self._cache: dict[int, Anchor | None] = {}
        self._frames: dict[int, tuple] = {}  # j -> (uv, desc, K, width, height)
        self.checks: dict[int, tuple[float, float]] = {}

    def trusted(self) -> list[Anchor]:
        return [a for a in self._cache.values() if a is not None]

    def near(self, R_wfc_33, centre_3, retrieved=()) -> list[Anchor]:
        """The trusted anchors among the mapping frames nearest the estimate and the frames
        `retrieved` (indices from `retrieve`)."""
        idx = nearest_frames(R_wfc_33, centre_3, self.R, self.c, self.scale, self.config.anchors)
        idx = list(dict.fromkeys(int(j) for j in [*idx, *retrieved]))  # once each, nearest first
        return [a for a in (self.get(j) for j in idx) if a is not None]

    def retrieve(self, query_feats) -> list[int]:
        """The `config.retrieval` mapping frames with the most ratio-test SIFT matches to the
        query's `features` (at `config.sift_contrast`)."""
        if self.config.retrieval <= 0:
            return []
        desc = query_feats[1]
        votes = np.array(
            [
                len(ratio_pairs(desc, self.features(j)[1], self.config.ratio))
                for j in range(len(self.R))
            ]
        )
        return [int(j) for j in np.argsort(-votes, kind="stable")[: self.config.retrieval]]

    def _frame(self, j: int) -> tuple:
        """Mapping frame j's SIFT keypoints, descriptors, intrinsics, width and height, from
        one read of its image."""
        if j not in self._frames:
            img, K = self.view(j)
            uv, desc = features(img, self.config.sift_contrast)
            self._frames[j] = uv, desc, K, img.shape[1], img.shape[0]
        return self._frames[j]

    def features(self, j: int) -> tuple[np.ndarray, np.ndarray]:
        """Mapping frame j's SIFT keypoints and descriptors."""
        return self._frame(j)[:2]

    def camera(self, j: int) -> tuple[np.ndarray, int, int]:
        """Mapping frame j's intrinsics, width and height."""
        return self._frame(j)[2:]

    def get(self, j: int) -> Anchor | None:
        if j not in self._cache:
            uv, desc = self.features(j)
            K, w, h = self.camera(j)
            _, depth, acc = self.nerf.render_image(
                K, self.R[j], self.c[j], w, h, mask=keypoint_mask(uv, w, h)
            )
            good, X_good = lift(uv, depth, acc, K, self.R[j], self.c[j], self.config)
            X = np.full((len(uv), 3), np.nan)
            X[good] = X_good
            n_verify = max(1, self.config.anchor_verify_frames)
            near = nearest_frames(self.R[j], self.c[j], self.R, self.c, self.scale, 1 + n_verify)
            near = near[1:]  # the nearest is the frame itself
            k = int(near[0])
            q_uv, q_X, _ = anchor_correspondences(
                self.features(k), Anchor(uv, desc, X), self.config.ratio
            )
            R, c, _, _ = solve(q_uv, q_X, *self.camera(k), self.config)
            rot = np.inf if R is None else geo.rotation_error_deg(R, self.R[k])
            tr = np.inf if R is None else geo.translation_error(c, self.c[k]) / self.scale
            ok = rot <= self.config.anchor_max_rot_deg and tr <= self.config.anchor_max_trans_rel
            if ok and self.config.anchor_verify_px > 0:
                views = [
                    (*self.features(int(i)), self.camera(int(i))[0], self.R[i], self.c[i])
                    for i in near
                ]
                hits = verifying_matches(uv, desc, X, views, self.config.ratio,
                                         self.config.anchor_verify_px)  # fmt: skip
                ver = confirmed(len(uv), hits)
                if self.config.anchor_triangulate > 0:
                    rays = geo.cam_directions(uv, K) @ self.R[j].T
                    t0 = np.linalg.norm(X - self.c[j], axis=1)
                    t = depth_along_rays(self.c[j], rays, t0, hits, views,
                                         self.config.anchor_triangulate)  # fmt: skip
                    move = ver & np.isfinite(t)
                    X[move] = self.c[j] + rays[move] * t[move, None]
                X[~ver] = np.nan
            self._cache[j] = Anchor(uv, desc, X) if ok else None
            self.checks[j] = (rot, tr)
            if self.log:
                self.log(f"anchor {j}: self-check {rot:.2f} deg, {tr:.4f} of scale -> "
                         + ("trusted" if ok else "not used"))  # fmt: skip
        return self._cache[j]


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
    query's `features` at `config.sift_contrast`, where the caller has them already."""
    t0 = time.time()
    h, w = query_rgb.shape[:2]
    R, c, inliers = R_wfc_33, centre_3, 0
    refined, n_matches, note = False, 0, None
    fixed = np.zeros((0, 2)), np.zeros((0, 3))
    if query_feats is None:
        query_feats = features(query_rgb, config.sift_contrast)
    solved = []  # (query uv, world points) of each anchor whose own PnP solves
    for a in anchors:
        q_uv, X, n = anchor_correspondences(query_feats, a, config.ratio)
        n_matches = max(n_matches, n)
        if solve(q_uv, X, K_33, w, h, config)[0] is not None:
            solved.append((q_uv, X))
    if solved:
        # one PnP on all of them: each anchor sees a few walls, and one anchor's pose is as
        # ill-conditioned as its matches are clustered (docs/EXPERIMENTS.md: Joint anchors)
        q_uv, X = (np.concatenate(m) for m in zip(*solved))
        Ra, ca, inl, _ = solve(q_uv, X, K_33, w, h, config)
        if Ra is not None and inl > support(q_uv, X, K_33, R, c, config.max_error_px):
            R, c, inliers, refined = Ra, ca, inl, True
            if config.joint_anchors:  # the anchors' matches, kept for the render rounds
                fixed = q_uv, X
    # rendered only at the pose the rounds start from (the estimate's render is not needed
    # where an anchor's pose replaces it)
    rgb, depth, acc = nerf.render_image(K_33, R, c, w, h, appearance)
    score = photometric_score(query_rgb, rgb)
    for _ in range(config.iterations):
        render = (np.clip(rgb, 0, 1) * 255).round().astype(np.uint8)
        q_uv, X, n, why = correspondences(query_feats, render, depth, acc, K_33, R, c, config)
        n_matches = max(n_matches, n)
        if why:
            note = why
            break
        Rn, cn, inl, note = solve(
            np.concatenate([q_uv, fixed[0]]), np.concatenate([X, fixed[1]]), K_33, w, h, config
        )
        if Rn is None:
            break
        out = nerf.render_image(K_33, Rn, cn, w, h, appearance)
        s = photometric_score(query_rgb, out[0])
        if s <= score:
            note = "PnP pose renders worse than the pose it would replace"
            break
        R, c, inliers, score, refined = Rn, cn, inl, s, True
        rgb, depth, acc = out
    note = None if refined else note
    return Refinement(R, c, refined, inliers, n_matches, time.time() - t0, note)


def lost(ref: Refinement | None, start: int | None) -> bool:
    """Whether `refine_query`'s result leaves the query without a pose: nothing to refine,
    or a retrieved start (CRR failed) that did not refine."""
    return ref is None or (start is not None and not ref.refined)


def refine_query(
    nerf, bank: AnchorBank, query_rgb, K_33, R_wfc_33, centre_3, config, appearance=None
):
    """`refine` of one query with the bank's anchors for it. Without an estimate (R None: CRR
    failed) it starts from the mapping frame that retrieval puts first. Returns (Refinement,
    that frame's index or None); (None, None) when there is no estimate and nothing to
    retrieve. From a retrieved start only a refined pose is a pose: the caller must not report
    the start frame's own pose as the query's."""
    feats = features(query_rgb, config.sift_contrast)
    start, found = None, bank.retrieve(feats)
    if R_wfc_33 is None:
        if not found:
            return None, None
        start = found[0]
        R_wfc_33, centre_3 = bank.R[start], bank.c[start]
    anchors = bank.near(R_wfc_33, centre_3, found)
    ref = refine(nerf, query_rgb, K_33, R_wfc_33, centre_3, config, appearance, anchors, feats)
    return ref, start
