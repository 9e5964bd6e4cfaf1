"""Schemas and validators for every table and the manifest that the pipeline writes.

Every Parquet table goes through :func:`write_table` / :func:`read_table`, which check the exact
column set and types, nulls, finite floats, unit quaternions / ray directions and allowed enum
values. A violation raises :class:`ContractError` naming the file, the column, the first bad row
and the rule. Refer to columns through the constants here, not literals.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

UNIT_TOL = 1e-4
SPLITS = ("train", "test", "synthetic")
QUAT = ("qw", "qx", "qy", "qz")
CENTRE = ("tx", "ty", "tz")
RAY_D = ("dx", "dy", "dz")
RAY_M = ("mx", "my", "mz")


class ContractError(ValueError):
    """A table or manifest broke its contract."""


@dataclass(frozen=True)
class Contract:
    name: str
    schema: pa.Schema
    unit_norm: tuple[tuple[str, ...], ...] = ()
    """Column groups whose row vectors must have unit norm (rows where all are non-null)."""
    enums: dict[str, tuple[str, ...]] = field(default_factory=dict)
    """Allowed values of string columns."""

    @property
    def columns(self) -> list[str]:
        return self.schema.names


def _f64(*names: str, nullable: bool = False) -> list[pa.Field]:
    return [pa.field(n, pa.float64(), nullable=nullable) for n in names]


_POSE = _f64(*QUAT, *CENTRE)
_POSE_NULLABLE = _f64(*QUAT, *CENTRE, nullable=True)

FRAMES = Contract(
    "frames",
    pa.schema(
        [
            pa.field("frame_id", pa.string(), nullable=False),
            pa.field("split", pa.string(), nullable=False),
            pa.field("image_path", pa.string(), nullable=False),
            # The image at the NeRF resolution (ingest's nerf_long_side); null: image_path.
            pa.field("nerf_image_path", pa.string(), nullable=True),
            pa.field("width", pa.int32(), nullable=False),
            pa.field("height", pa.int32(), nullable=False),
            *_f64("fx", "fy", "cx", "cy"),
            *_POSE,
            # Index of the image's own appearance embedding (real frames), null for synthetic ones.
            pa.field("appearance_id", pa.int32(), nullable=True),
            # Appearance code a synthetic view was rendered with; null for real frames.
            pa.field("appearance_code", pa.list_(pa.float32()), nullable=True),
        ]
    ),
    unit_norm=(QUAT,),
    enums={"split": SPLITS},
)

# New query images (IngestQueries): a camera, no pose.
QUERIES = Contract(
    "queries",
    pa.schema(
        [
            pa.field("frame_id", pa.string(), nullable=False),
            pa.field("image_path", pa.string(), nullable=False),
            # The image at the NeRF resolution (ingest's nerf_long_side); null: image_path.
            pa.field("nerf_image_path", pa.string(), nullable=True),
            pa.field("width", pa.int32(), nullable=False),
            pa.field("height", pa.int32(), nullable=False),
            *_f64("fx", "fy", "cx", "cy"),
        ]
    ),
)

RAYS = Contract(
    "rays",
    pa.schema(
        [
            pa.field("frame_id", pa.string(), nullable=False),
            *_f64("patch_u", "patch_v"),
            *_f64(*RAY_D, *RAY_M),
            *_f64("c_d", "c_m"),
        ]
    ),
    unit_norm=(RAY_D,),
)

POSE_STATUS = ("ok", "failed", "refined", "kept_unrefined")
NPR_STEPS = ("features", "matching", "pnp", "render")
POSES = Contract(
    "poses",
    pa.schema(
        [
            pa.field("frame_id", pa.string(), nullable=False),
            pa.field("status", pa.string(), nullable=False),
            *_POSE_NULLABLE,
            pa.field("inliers", pa.int32(), nullable=False),
            pa.field("matches", pa.int32(), nullable=True),
            pa.field("mean_confidence", pa.float64(), nullable=True),
            pa.field("seconds", pa.float64(), nullable=False),
            pa.field("note", pa.string(), nullable=True),
            # NPR's seconds in its steps (features, matching, PnP, whole-image renders), how
            # many renders it made and how many anchors' matches its PnP solved; null for
            # CRR's poses.
            *_f64(*(f"seconds_{s}" for s in NPR_STEPS), nullable=True),
            pa.field("renders", pa.int32(), nullable=True),
            pa.field("anchors", pa.int32(), nullable=True),
        ]
    ),
    unit_norm=(QUAT,),
    enums={"status": POSE_STATUS},
)

QUALITY = Contract(
    "quality",
    pa.schema(
        [
            pa.field("frame_id", pa.string(), nullable=False),
            pa.field("slot", pa.int32(), nullable=False),
            pa.field("attempt", pa.int32(), nullable=False),
            pa.field("brisque", pa.float64(), nullable=False),
            pa.field("kept", pa.bool_(), nullable=False),
        ]
    ),
)

SEE_THROUGH = Contract(
    "see_through",
    pa.schema(
        [
            pa.field("frame_id", pa.string(), nullable=False),
            pa.field("see_through", pa.float64(), nullable=False),
        ]
    ),
)

REFERENCES = Contract(
    "references",
    pa.schema(
        [
            pa.field("frame_id", pa.string(), nullable=False),
            pa.field("members", pa.int32(), nullable=False),  # mapping poses in its cluster
            *_POSE,
        ]
    ),
    unit_norm=(QUAT,),
)

# The anchor index (BuildAnchorIndex): one row per mapping frame...
ANCHOR_FRAMES = Contract(
    "anchor_frames",
    pa.schema(
        [
            pa.field("frame_id", pa.string(), nullable=False),
            *_POSE,
            # The self-check: the frame's lifted keypoints recover its nearest other frame's
            # pose to this rotation (deg) and translation over the scene scale; null where
            # that PnP failed. `trusted`: within the bounds, used as an anchor.
            *_f64("check_rot_deg", "check_trans_rel", nullable=True),
            pa.field("trusted", pa.bool_(), nullable=False),
        ]
    ),
    unit_norm=(QUAT,),
)

# ...and one per keypoint, in frame order; row i's descriptor is row i of descriptors.npy.
ANCHOR_POINTS = Contract(
    "anchor_points",
    pa.schema(
        [
            pa.field("frame_id", pa.string(), nullable=False),
            *_f64("u", "v"),
            # The world point NPR uses; null where it is not used (the flags say why).
            *_f64("x", "y", "z", nullable=True),
            pa.field("depth_ok", pa.bool_(), nullable=False),  # the NeRF's depth is reliable
            pa.field("verified", pa.bool_(), nullable=False),  # confirmed by neighbouring frames
            pa.field("triangulated", pa.bool_(), nullable=False),  # moved to the matches' depth
        ]
    ),
)

METHODS = ("crr", "npr")
ERRORS = Contract(
    "errors",
    pa.schema(
        [
            pa.field("frame_id", pa.string(), nullable=False),
            pa.field("method", pa.string(), nullable=False),
            pa.field("status", pa.string(), nullable=False),
            *_f64("rot_deg", "trans", "trans_rel", "trans_along", nullable=True),
        ]
    ),
    enums={"method": METHODS, "status": POSE_STATUS},
)

TRAIN_LOG = Contract(
    "train_log",
    pa.schema(
        [
            pa.field("step", pa.int64(), nullable=False),
            pa.field("seconds", pa.float64(), nullable=False),
            pa.field("metric", pa.string(), nullable=False),
            pa.field("value", pa.float64(), nullable=False),
        ]
    ),
)

CONTRACTS = {
    c.name: c
    for c in (
        FRAMES,
        QUERIES,
        RAYS,
        POSES,
        QUALITY,
        SEE_THROUGH,
        REFERENCES,
        ANCHOR_FRAMES,
        ANCHOR_POINTS,
        ERRORS,
        TRAIN_LOG,
    )
}


# ----------------------------------------------------------------------------- validation
def validate(table: pa.Table, contract: Contract, path: str | os.PathLike) -> None:
    """Raise ContractError (naming path, column, first bad row, rule) if `table` breaks it."""
    where = f"{path} ({contract.name})"
    have, want = table.schema.names, contract.schema.names
    if set(have) != set(want):
        missing = [c for c in want if c not in have]
        extra = [c for c in have if c not in want]
        raise ContractError(f"{where}: column set differs: missing {missing}, unexpected {extra}")
    for f in contract.schema:
        col = table.column(f.name)
        if not col.type.equals(f.type):
            raise ContractError(
                f"{where}: column '{f.name}' has type {col.type}, expected {f.type}"
            )
        if not f.nullable and col.null_count:
            row = _first(np.asarray(col.is_null()))
            raise ContractError(f"{where}: column '{f.name}' row {row}: null in a non-null column")
        if pa.types.is_floating(f.type) or (
            pa.types.is_list(f.type) and pa.types.is_floating(f.type.value_type)
        ):
            _check_finite(col, f, where)
        if f.name in contract.enums:
            vals = np.asarray(col.to_pylist(), dtype=object)
            bad = ~np.isin(vals, contract.enums[f.name])
            if bad.any():
                row = _first(bad)
                raise ContractError(
                    f"{where}: column '{f.name}' row {row}: value {vals[row]!r} not in "
                    f"{list(contract.enums[f.name])}"
                )
    for group in contract.unit_norm:
        M = np.stack(
            [table.column(c).to_numpy(zero_copy_only=False).astype(np.float64) for c in group],
            axis=1,
        )
        present = np.all(np.isfinite(M), axis=1)
        bad = present & (np.abs(np.linalg.norm(M, axis=1) - 1) > UNIT_TOL)
        if bad.any():
            row = _first(bad)
            raise ContractError(
                f"{where}: columns {list(group)} (column '{group[0]}') row {row}: norm "
                f"{np.linalg.norm(M[row]):.6f} is not 1 within {UNIT_TOL}"
            )


def _check_finite(col: pa.ChunkedArray, f: pa.Field, where: str) -> None:
    if pa.types.is_list(f.type):
        for i, v in enumerate(col.to_pylist()):
            if v is not None and not np.all(np.isfinite(v)):
                raise ContractError(f"{where}: column '{f.name}' row {i}: non-finite value")
        return
    a = col.to_numpy(zero_copy_only=False).astype(np.float64)
    valid = ~np.asarray(col.is_null())
    bad = valid & ~np.isfinite(a)
    if bad.any():
        row = _first(bad)
        raise ContractError(f"{where}: column '{f.name}' row {row}: non-finite value {a[row]}")


def _first(mask: np.ndarray) -> int:
    return int(np.flatnonzero(mask)[0])


def build_table(columns: dict, contract: Contract) -> pa.Table:
    """Build a table in the contract's schema (column order and types) from column lists."""
    missing = [c for c in contract.columns if c not in columns]
    extra = [c for c in columns if c not in contract.columns]
    if missing or extra:
        raise ContractError(f"{contract.name}: missing columns {missing}, unexpected {extra}")
    arrays = [pa.array(_plain(columns[f.name]), type=f.type) for f in contract.schema]
    return pa.Table.from_arrays(arrays, schema=contract.schema)


def _plain(values):
    if isinstance(values, np.ndarray) and values.dtype.kind == "f":
        # NaN stands for "missing" only in nullable columns; validation catches the rest.
        return pa.array(values, from_pandas=True)
    return values


def write_table(columns_or_table, contract: Contract, path: str | os.PathLike) -> Path:
    """Validate, then write atomically (temporary file + rename)."""
    path = Path(path)
    table = (
        columns_or_table
        if isinstance(columns_or_table, pa.Table)
        else build_table(columns_or_table, contract)
    )
    validate(table, contract, path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    pq.write_table(table, tmp)
    os.replace(tmp, path)
    return path


def read_table(path: str | os.PathLike, contract: Contract) -> pa.Table:
    """Read a Parquet table and validate it against its contract."""
    path = Path(path)
    if not path.is_file():
        raise ContractError(f"{path}: {contract.name} table does not exist")
    try:
        table = pq.read_table(path)
    except (pa.ArrowInvalid, OSError) as e:
        raise ContractError(f"{path}: not a readable Parquet file ({e})") from e
    validate(table, contract, path)
    return table


# ----------------------------------------------------------------------------- manifest
MANIFEST_FIELDS = {
    "stage": str,
    "scene": str,
    "version": str,
    "parameters": dict,
    "upstream": dict,
    "code_version": int,
    "started": str,
    "finished": str,
    "duration_s": float,
    "host": str,
    "packages": dict,
    "figures": dict,
    "files": dict,
}


def validate_manifest(manifest: dict, path: str | os.PathLike) -> None:
    for key, typ in MANIFEST_FIELDS.items():
        if key not in manifest:
            raise ContractError(f"{path}: manifest field '{key}' is missing")
        if not isinstance(manifest[key], typ) or (typ is int and isinstance(manifest[key], bool)):
            raise ContractError(
                f"{path}: manifest field '{key}' is {type(manifest[key]).__name__}, "
                f"expected {typ.__name__}"
            )
    for name, value in manifest["figures"].items():
        if isinstance(value, float) and not np.isfinite(value):
            raise ContractError(f"{path}: manifest figure '{name}' is not finite ({value})")


def read_manifest(path: str | os.PathLike) -> dict:
    path = Path(path)
    try:
        manifest = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ContractError(f"{path}: unreadable manifest ({e})") from e
    validate_manifest(manifest, path)
    return manifest
