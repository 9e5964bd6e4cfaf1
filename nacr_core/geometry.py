"""Camera geometry: transforms, quaternions, Plücker rays, pose from rays, pose errors.

Conventions (DESIGN.md): OpenCV camera axes, pixel centres at +0.5, transforms named by
direction. ``world_from_cam`` is (R_33, c_3): a camera-frame vector v maps to R v + c, and c is
the camera centre. A ray is Plücker (d, m) with unit world direction d and moment m = c x d.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


# ----------------------------------------------------------------------------- transforms
def make_4x4(R_33: np.ndarray, t_3: np.ndarray) -> np.ndarray:
    T_44 = np.eye(4)
    T_44[:3, :3] = R_33
    T_44[:3, 3] = t_3
    return T_44


def invert_rt(R_33: np.ndarray, t_3: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) of A_from_B -> (R, t) of B_from_A."""
    return R_33.T, -R_33.T @ t_3


def quat_from_rotation(R_N33: np.ndarray) -> np.ndarray:
    """Rotation matrices -> unit quaternions (qw, qx, qy, qz) with qw >= 0. Shape (..., 4)."""
    R = np.asarray(R_N33, dtype=np.float64)
    flat = R.reshape(-1, 3, 3)
    # Shepperd: pick the largest of 4 candidate denominators per matrix for stability.
    tr = np.trace(flat, axis1=1, axis2=2)
    diag = np.stack([tr, flat[:, 0, 0], flat[:, 1, 1], flat[:, 2, 2]], axis=1)
    k = np.argmax(diag, axis=1)
    q = np.empty((flat.shape[0], 4))
    for i, Ri in enumerate(flat):
        if k[i] == 0:
            s = np.sqrt(1.0 + tr[i]) * 2
            q[i] = [
                0.25 * s,
                (Ri[2, 1] - Ri[1, 2]) / s,
                (Ri[0, 2] - Ri[2, 0]) / s,
                (Ri[1, 0] - Ri[0, 1]) / s,
            ]
        elif k[i] == 1:
            s = np.sqrt(1.0 + Ri[0, 0] - Ri[1, 1] - Ri[2, 2]) * 2
            q[i] = [
                (Ri[2, 1] - Ri[1, 2]) / s,
                0.25 * s,
                (Ri[0, 1] + Ri[1, 0]) / s,
                (Ri[0, 2] + Ri[2, 0]) / s,
            ]
        elif k[i] == 2:
            s = np.sqrt(1.0 + Ri[1, 1] - Ri[0, 0] - Ri[2, 2]) * 2
            q[i] = [
                (Ri[0, 2] - Ri[2, 0]) / s,
                (Ri[0, 1] + Ri[1, 0]) / s,
                0.25 * s,
                (Ri[1, 2] + Ri[2, 1]) / s,
            ]
        else:
            s = np.sqrt(1.0 + Ri[2, 2] - Ri[0, 0] - Ri[1, 1]) * 2
            q[i] = [
                (Ri[1, 0] - Ri[0, 1]) / s,
                (Ri[0, 2] + Ri[2, 0]) / s,
                (Ri[1, 2] + Ri[2, 1]) / s,
                0.25 * s,
            ]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    return q.reshape(R.shape[:-2] + (4,))


def rotation_from_quat(q_N4: np.ndarray) -> np.ndarray:
    """Quaternions (qw, qx, qy, qz), normalised first, -> rotation matrices (..., 3, 3)."""
    q = np.asarray(q_N4, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    R = np.stack(
        [
            1 - 2 * (y * y + z * z),
            2 * (x * y - w * z),
            2 * (x * z + w * y),
            2 * (x * y + w * z),
            1 - 2 * (x * x + z * z),
            2 * (y * z - w * x),
            2 * (x * z - w * y),
            2 * (y * z + w * x),
            1 - 2 * (x * x + y * y),
        ],
        axis=-1,
    )
    return R.reshape(q.shape[:-1] + (3, 3))


def rotation_from_axis_angle(axis_angle_3: np.ndarray) -> np.ndarray:
    """Rodrigues: rotation vector (radians) -> 3x3 matrix."""
    v = np.asarray(axis_angle_3, dtype=np.float64)
    theta = np.linalg.norm(v)
    if theta < 1e-12:
        return np.eye(3) + skew(v)
    k = skew(v / theta)
    return np.eye(3) + np.sin(theta) * k + (1 - np.cos(theta)) * k @ k


def axis_angle_from_rotation(R_33: np.ndarray) -> np.ndarray:
    """3x3 rotation -> rotation vector (radians, angle in [0, pi]); inverse of Rodrigues."""
    w, *v = quat_from_rotation(R_33).reshape(4)
    n = np.linalg.norm(v)
    if n < 1e-12:
        return np.zeros(3)
    return np.asarray(v) / n * 2 * np.arctan2(n, w)


def skew(v_3: np.ndarray) -> np.ndarray:
    x, y, z = v_3
    return np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]], dtype=np.float64)


def is_rotation(R_33: np.ndarray, tol: float = 1e-4) -> bool:
    R = np.asarray(R_33, dtype=np.float64)
    return bool(
        np.all(np.isfinite(R))
        and np.abs(R @ R.T - np.eye(3)).max() < tol
        and abs(np.linalg.det(R) - 1) < tol
    )


def nearest_rotation(M_33: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(M_33)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


# ----------------------------------------------------------------------------- rays
def intrinsics_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=np.float64)


def patch_centres(width: int, height: int, patch: int) -> np.ndarray:
    """Pixel coordinates (u, v) of the centres of a patch grid, row-major. Shape (N, 2).

    Pixel centres are at +0.5, so the centre of the patch covering pixels [0, p) is p / 2.
    """
    nu, nv = width // patch, height // patch
    u = (np.arange(nu) + 0.5) * patch
    v = (np.arange(nv) + 0.5) * patch
    uu, vv = np.meshgrid(u, v)
    return np.stack([uu.ravel(), vv.ravel()], axis=1)


def cam_directions(uv_N2: np.ndarray, K_33: np.ndarray) -> np.ndarray:
    """Unit camera-frame directions through pixel coordinates (u, v)."""
    uv1 = np.concatenate([uv_N2, np.ones((len(uv_N2), 1))], axis=1)
    d = uv1 @ np.linalg.inv(K_33).T
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def pixel_rays(K_33, R_wfc_33, centre_3, width, height) -> tuple[np.ndarray, np.ndarray]:
    """World origins and unit directions (H*W, 3) through every pixel centre (row-major)."""
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    uv = np.stack([u.ravel(), v.ravel()], 1)
    d = cam_directions(uv, K_33) @ np.asarray(R_wfc_33).T
    return np.broadcast_to(np.asarray(centre_3, float), d.shape).copy(), d


def projection_matrix(K_33, R_wfc_33, centre_3) -> np.ndarray:
    """The 3x4 camera matrix K [R_cw | t_cw] of a camera given world-from-camera R and centre."""
    R_cw, t_cw = invert_rt(R_wfc_33, centre_3)
    return K_33 @ np.concatenate([R_cw, t_cw[:, None]], 1)


def reprojection_errors(P_34, X_N3, uv_N2) -> tuple[np.ndarray, np.ndarray]:
    """Pixel distances of the projected points from uv (N,) and the points' depths (N,);
    points at or behind the camera (depth <= 0) have meaningless distances."""
    x = np.concatenate([X_N3, np.ones((len(X_N3), 1))], 1) @ P_34.T
    return np.linalg.norm(x[:, :2] / x[:, 2:] - uv_N2, axis=1), x[:, 2]


def plucker_rays(
    uv_N2: np.ndarray, K_33: np.ndarray, R_world_from_cam_33: np.ndarray, centre_3: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Plücker rays (d_N3 unit world directions, m_N3 = c x d) through pixels (u, v)."""
    d = cam_directions(uv_N2, K_33) @ R_world_from_cam_33.T
    m = np.cross(np.broadcast_to(centre_3, d.shape), d)
    return d, m


# ----------------------------------------------------------------------------- solvers
def centre_from_rays(
    d_N3: np.ndarray, m_N3: np.ndarray, w_N: np.ndarray | None = None
) -> np.ndarray:
    """Weighted least-squares point nearest to all rays: solves [d]x c = -m.

    With unit d, the normal equations are sum w (I - d d^T) c = sum w (d x m).
    Batched: d (..., N, 3), m (..., N, 3), w (..., N) -> c (..., 3).
    """
    if w_N is None:
        w_N = np.ones(d_N3.shape[:-1])
    eye = np.eye(3)
    A = np.einsum("...n,...nij->...ij", w_N, eye - d_N3[..., :, None] * d_N3[..., None, :])
    b = np.einsum("...n,...ni->...i", w_N, np.cross(d_N3, m_N3))
    A = A + 1e-12 * eye  # degenerate (parallel rays) -> finite answer, caught by RANSAC scoring
    return np.linalg.solve(A, b[..., None])[..., 0]


def rotation_from_directions(
    cam_N3: np.ndarray, world_N3: np.ndarray, w_N: np.ndarray | None = None
) -> np.ndarray:
    """Weighted orthogonal Procrustes: R maximising sum w <world, R cam>. Batched over (...)."""
    if w_N is None:
        w_N = np.ones(cam_N3.shape[:-1])
    M = np.einsum("...n,...ni,...nj->...ij", w_N, world_N3, cam_N3)
    U, _, Vt = np.linalg.svd(M)
    det = np.linalg.det(U @ Vt)
    D = np.ones(U.shape[:-1])
    D[..., 2] = np.sign(det) + (det == 0)
    return (U * D[..., None, :]) @ Vt


def ray_distance(centre_H3: np.ndarray, d_N3: np.ndarray, m_N3: np.ndarray) -> np.ndarray:
    """Distance of each hypothesis centre (H, 3) to each ray (N): ||c x d - m||. Shape (H, N).

    For unit d, ||c x d - m||^2 = |c|^2 - (c.d)^2 - 2 c.(d x m) + |m|^2: two matrix products.
    """
    cd = centre_H3 @ d_N3.T
    sq = (
        (centre_H3**2).sum(1)[:, None]
        - cd**2
        - 2 * centre_H3 @ np.cross(d_N3, m_N3).T
        + (m_N3**2).sum(1)[None]
    )
    return np.sqrt(np.maximum(sq, 0))


@dataclass(frozen=True)
class RansacConfig:
    hypotheses: int = 256
    """Number of minimal-sample hypotheses per solver."""
    centre_threshold: float = 0.02
    """Inlier distance of a ray from the centre, in units of the scene scale (fraction)."""
    angle_threshold_deg: float = 2.0
    """Inlier angle between a predicted world direction and R times its camera direction (deg)."""
    refine_iterations: int = 2
    """Re-estimation rounds on the inlier set after the best hypothesis."""
    joint_iterations: int = 10
    """Gauss-Newton steps of `refine_pose_on_rays` on the rays that are inliers of both
    solvers, after them (0: the two RANSACs' pose as it is)."""


@dataclass
class PoseFromRays:
    R_world_from_cam_33: np.ndarray
    centre_3: np.ndarray
    centre_inliers_N: np.ndarray
    rotation_inliers_N: np.ndarray


def solve_pose(
    cam_dirs_N3: np.ndarray,
    d_N3: np.ndarray,
    m_N3: np.ndarray,
    conf_d_N: np.ndarray,
    conf_m_N: np.ndarray,
    scene_scale: float,
    config: RansacConfig,
    rng: np.random.Generator,
) -> PoseFromRays:
    """World-from-camera pose from predicted Plücker rays by two confidence-weighted RANSACs.

    The centre comes from the moments (2-ray minimal samples), the rotation from the directions
    (2-direction minimal samples). Samples are drawn with probability proportional to the
    confidences and hypotheses are scored by the summed confidence of their inliers.
    """
    n = len(d_N3)
    if n < 3:
        raise ValueError(f"solve_pose needs at least 3 rays, got {n}")
    d = d_N3 / np.linalg.norm(d_N3, axis=1, keepdims=True)
    wd = np.clip(conf_d_N, 1e-12, None)
    wm = np.clip(conf_m_N, 1e-12, None)
    H = config.hypotheses

    # --- centre
    idx = _sample_pairs(rng, wm, H)
    centres = centre_from_rays(d[idx], m_N3[idx])
    thr = config.centre_threshold * scene_scale
    dist = ray_distance(centres, d, m_N3)
    best = np.argmax(((dist < thr) * wm).sum(1))
    c = centres[best]

    def centre_inliers(c):
        return ray_distance(c[None], d, m_N3)[0] < thr

    for _ in range(config.refine_iterations):
        inl_c = centre_inliers(c)
        if inl_c.sum() >= 2:
            c = centre_from_rays(d[inl_c], m_N3[inl_c], wm[inl_c])

    # --- rotation
    idx = _sample_pairs(rng, wd, H)
    Rs = rotation_from_directions(cam_dirs_N3[idx], d[idx])
    cos_thr = np.cos(np.deg2rad(config.angle_threshold_deg))

    def rotation_inliers(R):
        return (cam_dirs_N3 @ R.T * d).sum(1) > cos_thr

    # cos(angle) = d^T R u = <vec(R), vec(d u^T)>: one (H, 9) x (9, N) product
    cosang = Rs.reshape(H, 9) @ (d[:, :, None] * cam_dirs_N3[:, None, :]).reshape(-1, 9).T
    best = np.argmax(((cosang > cos_thr) * wd).sum(1))
    R = Rs[best]
    for _ in range(config.refine_iterations):
        inl_r = rotation_inliers(R)
        if inl_r.sum() >= 2:
            R = rotation_from_directions(cam_dirs_N3[inl_r], d[inl_r], wd[inl_r])
    inl_c, inl_r = centre_inliers(c), rotation_inliers(R)
    both = inl_c & inl_r
    if config.joint_iterations and both.sum() >= 3:
        R, c = refine_pose_on_rays(
            R,
            c,
            cam_dirs_N3[both],
            d[both],
            m_N3[both],
            wd[both],
            wm[both],
            config.joint_iterations,
        )
        inl_c, inl_r = centre_inliers(c), rotation_inliers(R)
    return PoseFromRays(R, c, inl_c, inl_r)


def refine_pose_on_rays(R_33, c_3, cam_N3, d_N3, m_N3, w_d_N, w_m_N, iterations: int):
    """Gauss-Newton over the camera pose on sum w_d |R u - d|^2 + w_m |c x R u - m|^2: the
    rays the pose predicts through its camera directions u against the regressed ones. With
    the confidences as weights this is the pose the rays' likelihood peaks at (L_RC's
    confidences settle at alpha over the squared error, an inverse variance), and unlike the
    two RANSACs it places the centre on the pose's own bundle of directions, whose angles are
    exact, rather than on the regressed ones, whose noise a narrow field of view turns into
    error along the viewing axis. Rotation steps are left-multiplied rotation vectors; a
    step that does not lower the cost ends the iterations."""

    def residuals(R, c):
        v = cam_N3 @ R.T
        return v, np.concatenate([sd * (v - d_N3), sm * (np.cross(c, v) - m_N3)]).ravel()

    sd, sm = np.sqrt(w_d_N)[:, None], np.sqrt(w_m_N)[:, None]
    eye = np.eye(3)
    R, c = R_33, c_3
    v, r = residuals(R, c)
    for _ in range(iterations):
        # d(R u)/d(omega) = -[v]x for R <- exp([omega]x) R, and d(c x v)/dc = -[v]x: the
        # (N, 3, 3) matrices whose column k is e_k x v
        neg_vx = np.cross(eye, v[:, None, :]).transpose(0, 2, 1)
        J = np.concatenate(
            [
                np.concatenate([neg_vx, np.zeros_like(neg_vx)], 2) * sd[..., None],
                np.concatenate([skew(c) @ neg_vx, neg_vx], 2) * sm[..., None],
            ]
        ).reshape(-1, 6)
        step = np.linalg.lstsq(J, -r, rcond=None)[0]
        R_new, c_new = rotation_from_axis_angle(step[:3]) @ R, c + step[3:]
        v_new, r_new = residuals(R_new, c_new)
        if not r_new @ r_new < r @ r:
            break
        R, c, v, r = R_new, c_new, v_new, r_new
    return R, c


def _sample_pairs(rng: np.random.Generator, w_N: np.ndarray, H: int) -> np.ndarray:
    """H pairs of distinct ray indices, drawn with probability proportional to w."""
    p = w_N / w_N.sum()
    a = rng.choice(len(w_N), size=H, p=p)
    b = rng.choice(len(w_N), size=H, p=p)
    clash = a == b
    b[clash] = (b[clash] + 1 + rng.integers(0, len(w_N) - 1, clash.sum())) % len(w_N)
    return np.stack([a, b], axis=1)


# ----------------------------------------------------------------------------- errors
def rotation_error_deg(R_est_33: np.ndarray, R_gt_33: np.ndarray) -> float:
    """Angle of R_est R_gt^T in degrees."""
    cos = (np.trace(R_est_33 @ R_gt_33.T) - 1) / 2
    return float(np.rad2deg(np.arccos(np.clip(cos, -1.0, 1.0))))


def translation_error(c_est_3: np.ndarray, c_gt_3: np.ndarray) -> float:
    """Distance between camera centres, in scene units."""
    return float(np.linalg.norm(np.asarray(c_est_3) - np.asarray(c_gt_3)))


def nearest_poses(R_wfc_33, centre_3, R_N33, centres_N3, scale: float, k: int) -> np.ndarray:
    """Indices of the k poses of (R_N33, centres_N3) nearest a pose: centre distance over the
    scene scale plus the angle between viewing directions in radians. The one "nearest
    frames" rule of NPR's anchors, the index's neighbours, the orientation audit and the
    novel views' placement."""
    dist = np.linalg.norm(centres_N3 - centre_3, axis=1) / max(scale, 1e-9)
    cosang = np.clip(R_N33[:, :, 2] @ R_wfc_33[:, 2], -1, 1)
    return np.argsort(dist + np.arccos(cosang))[:k]


class PoseNeighbours:
    """`nearest_poses` over a fixed set of poses without scanning all of them: a k-d tree of
    the centres finds the `4 k` nearest by centre alone; the k-th best of their distances
    under the rule bounds the centre distance any nearer pose can have, so only the poses in
    that ball are scored. The same indices as `nearest_poses` (up to exact ties), at a cost
    that grows with the ball, not with the number of poses. `scale`: the rule's, by default
    the poses' own `scene_scale`."""

    def __init__(self, R_N33, centres_N3, scale: float | None = None):
        from scipy.spatial import cKDTree

        self.axes_N3 = np.asarray(R_N33)[:, :, 2]
        self.centres_N3 = np.asarray(centres_N3, dtype=np.float64)
        scale = scene_scale(self.centres_N3) if scale is None else scale
        self.scale = max(float(scale), 1e-9)
        self.tree = cKDTree(self.centres_N3)

    def _score(self, idx, R_wfc_33, centre_3):
        dist = np.linalg.norm(self.centres_N3[idx] - centre_3, axis=1) / self.scale
        return dist + np.arccos(np.clip(self.axes_N3[idx] @ R_wfc_33[:, 2], -1, 1))

    def nearest(self, R_wfc_33, centre_3, k: int, min_distance: float = 0.0) -> np.ndarray:
        """The k nearest poses under the rule; with `min_distance` (in the centres' units),
        the k nearest among those whose centres lie at least that far from centre_3 (fewer
        than k that far: the k nearest of all)."""
        n = len(self.centres_N3)
        k = min(k, n)
        if k <= 0:
            return np.zeros(0, int)
        inside = (
            int(self.tree.query_ball_point(centre_3, min_distance, return_length=True))
            if min_distance > 0
            else 0
        )
        if n - inside < k:
            min_distance, inside = 0.0, 0
        _, idx = self.tree.query(centre_3, min(inside + 4 * k, n))
        idx = self._beyond(np.atleast_1d(idx), centre_3, min_distance)
        bound = np.sort(self._score(idx, R_wfc_33, centre_3))[k - 1]
        ball = np.sort(self.tree.query_ball_point(centre_3, bound * self.scale * (1 + 1e-9)))
        ball = self._beyond(ball, centre_3, min_distance)
        return ball[np.argsort(self._score(ball, R_wfc_33, centre_3))[:k]]

    def _beyond(self, idx, centre_3, min_distance: float) -> np.ndarray:
        if min_distance <= 0:
            return idx
        return idx[np.linalg.norm(self.centres_N3[idx] - centre_3, axis=1) >= min_distance]


def scene_scale(centres_N3: np.ndarray) -> float:
    """Median distance of camera centres from their centroid (the scale for relative errors)."""
    c = np.asarray(centres_N3, dtype=np.float64)
    return float(np.median(np.linalg.norm(c - c.mean(0), axis=1)))
