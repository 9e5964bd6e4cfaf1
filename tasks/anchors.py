"""BuildAnchorIndex: NPR's anchor index of the mapping frames, once per map."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

import data_contracts as dc
from nacr_core import anchors, nerf, presets, refine
from nacr_core import geometry as geo

from .base import ArtifactTask, jsonable, log
from .common import frames
from .ingest import IngestScene
from .nerf import FitNerf


def index_config(preset: str) -> dict:
    """The preset's RefineConfig fields that the anchor index depends on."""
    keyed = jsonable(presets.resolve(preset, "refine", refine.RefineConfig))
    fields = {f.name for f in dataclasses.fields(refine.RefineConfig)}
    # options left at their defaults key nothing; a name that is no field fails (KeyError)
    return {k: keyed[k] for k in anchors.INDEX_FIELDS if k in keyed or k not in fields}


class BuildAnchorIndex(ArtifactTask):
    """Every mapping frame's keypoints lifted by the NeRF's depth at its pose, self-checked,
    verified and triangulated (`nacr_core.anchors`): anchor_frames.parquet,
    anchor_points.parquet and descriptors.npy."""

    CODE_VERSION = 2
    resources = {"gpu": 1}

    def requires(self):
        return {
            "IngestScene": IngestScene(scene=self.scene, preset=self.preset),
            "FitNerf": FitNerf(scene=self.scene, preset=self.preset),
        }

    def config(self):
        return index_config(self.preset_name)

    def build(self, out_dir: Path) -> dict:
        fs = frames(self.upstream_dir("IngestScene"))
        train = fs.select("train")
        model = nerf.SceneNerf.load(self.upstream_dir("FitNerf") / "nerf.pt", self.torch_device)
        cfg = presets.resolve(self.preset_name, "refine", refine.RefineConfig)
        index = anchors.build_index(
            model,
            lambda j: fs.nerf_view(train[j]),
            fs.R_N33[train],
            fs.centres_N3[train],
            cfg,
            log.info,
        )
        write_index(index, [fs.frame_ids[i] for i in train], out_dir)
        return {
            "matcher": index.matcher,
            "frames": len(train),
            "trusted": int(index.trusted.sum()),
            "keypoints": sum(len(a.uv_N2) for a in index.frames),
            "points": index.points,
            "check_median_deg": float(np.median(index.checks[:, 0])) if len(train) else None,
        }


def write_index(index: anchors.AnchorIndex, frame_ids: list[str], out_dir: Path) -> None:
    """The index as anchor_frames.parquet, anchor_points.parquet (frame by frame, in the
    order of `frame_ids`), descriptors.npy (row i: point row i's) and matcher.txt."""
    fcols = {k: [] for k in dc.ANCHOR_FRAMES.columns}
    pcols = {k: [] for k in dc.ANCHOR_POINTS.columns}
    for j, fid in enumerate(frame_ids):
        a, q = index.frames[j], geo.quat_from_rotation(index.R_N33[j])
        for k, v in (*zip(dc.QUAT, q), *zip(dc.CENTRE, index.centres_N3[j])):
            fcols[k].append(float(v))
        fcols["frame_id"].append(fid)
        fcols["trusted"].append(bool(index.trusted[j]))
        for k, v in zip(("check_rot_deg", "check_trans_rel"), index.checks[j]):
            fcols[k].append(float(v) if np.isfinite(v) else None)
        pcols["frame_id"] += [fid] * len(a.uv_N2)
        for k, col in (("u", a.uv_N2[:, 0]), ("v", a.uv_N2[:, 1]), *zip("xyz", a.X_N3.T)):
            pcols[k].append(col)
        for k, col in zip(("depth_ok", "verified", "triangulated"), index.flags[j].T):
            pcols[k] += col.tolist()
    for k in ("u", "v", "x", "y", "z"):
        pcols[k] = np.concatenate(pcols[k]) if pcols[k] else np.zeros(0)
    dc.write_table(fcols, dc.ANCHOR_FRAMES, out_dir / "anchor_frames.parquet")
    dc.write_table(pcols, dc.ANCHOR_POINTS, out_dir / "anchor_points.parquet")
    np.save(out_dir / "descriptors.npy", _descriptor_array([a.desc_ND for a in index.frames]))
    (out_dir / "matcher.txt").write_text(index.matcher + "\n")


def _descriptor_array(desc: list[np.ndarray]) -> np.ndarray:
    """All frames' descriptors stacked; SIFT's (whole numbers 0-255 in float32) as uint8."""
    d = np.concatenate(desc) if desc else np.zeros((0, 128), np.float32)
    small = d.size == 0 or (d.min() >= 0 and d.max() <= 255 and np.array_equal(d, d.round()))
    return d.astype(np.uint8) if small else d


def read_index(artifact_dir: Path) -> tuple[anchors.AnchorIndex, list[str]]:
    """The anchor index BuildAnchorIndex wrote and its frames' ids; a descriptor file that
    does not match the point table raises ContractError naming it."""
    ft = dc.read_table(artifact_dir / "anchor_frames.parquet", dc.ANCHOR_FRAMES).to_pydict()
    pt = dc.read_table(artifact_dir / "anchor_points.parquet", dc.ANCHOR_POINTS).to_pydict()
    path = artifact_dir / "descriptors.npy"
    try:
        desc = np.load(path).astype(np.float32)
    except (OSError, ValueError) as e:
        raise dc.ContractError(f"{path}: unreadable descriptor array ({e})") from e
    if desc.ndim != 2 or len(desc) != len(pt["frame_id"]):
        raise dc.ContractError(
            f"{path}: {desc.shape} descriptors for {len(pt['frame_id'])} keypoints"
        )
    matcher = (artifact_dir / "matcher.txt").read_text().strip()
    fid = np.array(pt["frame_id"], dtype=object)
    uv = np.stack([pt["u"], pt["v"]], 1).astype(np.float64)
    X = np.array([pt[k] for k in "xyz"], dtype=np.float64).T.reshape(-1, 3)  # None -> NaN
    flags = np.stack([pt[k] for k in ("depth_ok", "verified", "triangulated")], 1).astype(bool)
    rows = {}  # frame id -> its rows (written frame by frame)
    if len(fid):
        edges = np.flatnonzero(np.r_[True, fid[1:] != fid[:-1], True])
        rows = {fid[s]: slice(s, e) for s, e in zip(edges[:-1], edges[1:])}
    frames_, flags_ = [], []
    for f in ft["frame_id"]:
        sel = rows.get(f, slice(0, 0))
        frames_.append(anchors.Anchor(uv[sel], desc[sel], X[sel]))
        flags_.append(flags[sel])
    R = np.array(
        [geo.rotation_from_quat([ft[k][i] for k in dc.QUAT]) for i in range(len(ft["frame_id"]))]
    ).reshape(-1, 3, 3)
    c = np.array([ft[k] for k in dc.CENTRE], dtype=np.float64).T.reshape(-1, 3)
    checks = np.array([ft["check_rot_deg"], ft["check_trans_rel"]], dtype=np.float64).T
    checks = np.nan_to_num(checks.reshape(-1, 2), nan=np.inf)
    trusted = np.array(ft["trusted"], bool)
    index = anchors.AnchorIndex(matcher, R, c, frames_, trusted, checks, flags_)
    return index, list(ft["frame_id"])
