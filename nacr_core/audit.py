"""Pose audit at ingest: does each image agree with its given pose?

A posed image pair fixes its epipolar geometry; SIFT matches between neighbouring frames that
lie on their epipolar lines (Sampson error) confirm both images' orientation. A frame whose
matches fit only once its image is turned by 180 degrees was stored upside down relative to
its calibration (a repackaged dataset: 16 of temple_ring's 47 images, the 32-47 half of the
ring that the gantry shot with its arm flipped over). Such an image poisons everything fitted
to it, so ingest turns it back (exact: a lossless pixel permutation) and says which."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import geometry as geo
from .matching import features, ratio_pairs


@dataclass(frozen=True)
class AuditConfig:
    neighbours: int = 4
    """Posed frames nearest each frame (centre distance over scene scale + viewing angle)
    that it is matched with."""
    long_side: int = 384
    """Resolution of the audit's images: their longer side in pixels (never above the
    source)."""
    max_sampson_px: float = 2.0
    """A match agrees with the poses when its Sampson error is below this, in pixels at
    `long_side`."""
    min_matches: int = 20
    """A pair with fewer ratio-test SIFT matches says nothing."""
    min_agreement: float = 0.5
    """A pair votes when one orientation of its two images makes at least this fraction of
    its matches agree and every other makes at most half as many."""
    min_baseline: float = 0.01
    """Pairs whose centres are closer than this fraction of the scene scale are skipped (no
    epipolar geometry without a baseline)."""


def fundamental(K_a_33, R_a_33, c_a_3, K_b_33, R_b_33, c_b_3) -> np.ndarray:
    """F with x_b^T F x_a = 0 for pixels (homogeneous, +0.5 centres) of world_from_cam
    poses a and b."""
    R_ba = R_b_33.T @ R_a_33  # b_from_a rotation
    t_ba = R_b_33.T @ (c_a_3 - c_b_3)
    return np.linalg.inv(K_b_33).T @ geo.skew(t_ba) @ R_ba @ np.linalg.inv(K_a_33)


def sampson_errors(F_33, uv_a_N2, uv_b_N2) -> np.ndarray:
    """First-order geometric distance (pixels) of each match from the epipolar geometry F."""
    xa = np.concatenate([uv_a_N2, np.ones((len(uv_a_N2), 1))], 1)
    xb = np.concatenate([uv_b_N2, np.ones((len(uv_b_N2), 1))], 1)
    Fa, Fb = xa @ F_33.T, xb @ F_33
    num = (xb * Fa).sum(1)
    den = Fa[:, 0] ** 2 + Fa[:, 1] ** 2 + Fb[:, 0] ** 2 + Fb[:, 1] ** 2
    return np.abs(num) / np.sqrt(np.maximum(den, 1e-300))


def rotate_uv_180(uv_N2, width: int, height: int) -> np.ndarray:
    """Where pixel positions (+0.5 centres) land when the image turns by 180 degrees."""
    return np.array([width, height], np.float64) - uv_N2


@dataclass
class OrientationAudit:
    rotate_180_N: np.ndarray
    """Frames whose image agrees with its pose only when turned by 180 degrees."""
    verified_N: np.ndarray
    """Frames linked by agreeing pairs to a pair that tells the orientation apart; the others
    (too few matches, no baseline, ambiguous) are kept as stored."""
    pairs: int
    """Pairs with enough matches to be scored."""


def _pair_agreement(uv_a, uv_b, size_a, size_b, F_33, max_px) -> np.ndarray:
    """(2, 2): fraction of matches within max_px of the epipolar geometry with image a as
    stored (row 0) or turned (row 1), and likewise b (columns)."""
    agree = np.zeros((2, 2))
    for oa in (0, 1):
        for ob in (0, 1):
            pa = rotate_uv_180(uv_a, *size_a) if oa else uv_a
            pb = rotate_uv_180(uv_b, *size_b) if ob else uv_b
            agree[oa, ob] = (sampson_errors(F_33, pa, pb) < max_px).mean()
    return agree


def audit_orientation(images, K_N33, R_N33, centres_N3, config: AuditConfig) -> OrientationAudit:
    """Which of the posed images `images` (RGB uint8, intrinsics K at their size) are stored
    turned by 180 degrees relative to their poses.

    Every neighbouring pair is scored under the four orientations of its two images (the
    keypoints turned, the matches kept: SIFT is rotation invariant). Where the orientations
    that agree are both-as-stored and both-turned (motion across the image: its epipolar
    lines map onto themselves), the pair only says its frames share an orientation; where
    one orientation agrees and the others do not, it also says which. Frames linked by such
    pairs form groups of known relative orientation, and each group takes the orientation
    its telling pairs vote for."""
    n = len(images)
    feats = [features(im) for im in images]
    near = geo.PoseNeighbours(R_N33, centres_N3)
    edges: list[list[tuple[int, int]]] = [[] for _ in range(n)]  # (other frame, parity)
    votes: list[tuple[int, int]] = []  # (frame, orientation)
    done, pairs = set(), 0
    k = min(config.neighbours + 1, n)
    for a in range(n):
        for b in map(int, near.nearest(R_N33[a], centres_N3[a], k)):
            if b == a or (min(a, b), max(a, b)) in done:
                continue
            done.add((min(a, b), max(a, b)))
            if np.linalg.norm(centres_N3[a] - centres_N3[b]) < config.min_baseline * near.scale:
                continue
            mt = ratio_pairs(feats[a][1], feats[b][1], 0.8)
            if len(mt) < config.min_matches:
                continue
            pairs += 1
            F = fundamental(K_N33[a], R_N33[a], centres_N3[a], K_N33[b], R_N33[b], centres_N3[b])
            (ha, wa), (hb, wb) = images[a].shape[:2], images[b].shape[:2]
            agree = _pair_agreement(
                feats[a][0][mt[:, 0]],
                feats[b][0][mt[:, 1]],
                (wa, ha),
                (wb, hb),
                F,
                config.max_sampson_px,
            )
            good = agree >= config.min_agreement
            worst_good = agree[good].min() if good.any() else 0.0
            if not good.any() or agree[~good].max(initial=0) > worst_good / 2:
                continue  # nothing clear
            if good.sum() == 1:
                oa, ob = np.argwhere(good)[0]
                votes += [(a, int(oa)), (b, int(ob))]
                parity = int(oa ^ ob)
            elif good[0, 0] and good[1, 1] and good.sum() == 2:
                parity = 0
            elif good[0, 1] and good[1, 0] and good.sum() == 2:
                parity = 1
            else:
                continue
            edges[a].append((b, parity))
            edges[b].append((a, parity))
    # groups of known relative orientation (breadth first; the first path found sets parity)
    group, parity_N = np.full(n, -1), np.zeros(n, int)
    for root in range(n):
        if group[root] >= 0:
            continue
        group[root], todo = root, [root]
        while todo:
            i = todo.pop()
            for j, p in edges[i]:
                if group[j] < 0:
                    group[j], parity_N[j] = root, parity_N[i] ^ p
                    todo.append(j)
    tally: dict[int, np.ndarray] = {}
    for i, o in votes:  # a vote for frame i is a vote for its group's root, through parity
        tally.setdefault(int(group[i]), np.zeros(2, int))[o ^ parity_N[i]] += 1
    root_turned = {g: bool(t[1] > t[0]) for g, t in tally.items() if t[0] != t[1]}
    verified = np.array([int(g) in root_turned for g in group])
    turned = np.array([root_turned.get(int(g), False) ^ bool(p) for g, p in zip(group, parity_N)])
    return OrientationAudit(turned & verified, verified, pairs)
