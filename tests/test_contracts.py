import json

import numpy as np
import pytest

import data_contracts as dc


def frames_columns(n=3):
    return {
        "frame_id": [f"f{i}" for i in range(n)],
        "split": ["train"] * n,
        "image_path": [f"images/{i}.png" for i in range(n)],
        "nerf_image_path": [None] * n,
        "width": [64] * n,
        "height": [48] * n,
        "fx": [50.0] * n,
        "fy": [50.0] * n,
        "cx": [32.0] * n,
        "cy": [24.0] * n,
        "qw": [1.0] * n,
        "qx": [0.0] * n,
        "qy": [0.0] * n,
        "qz": [0.0] * n,
        "tx": [0.0] * n,
        "ty": [1.0] * n,
        "tz": [2.0] * n,
        "appearance_id": list(range(n)),
        "appearance_code": [None] * n,
    }


def test_round_trip(tmp_path):
    path = dc.write_table(frames_columns(), dc.FRAMES, tmp_path / "frames.parquet")
    t = dc.read_table(path, dc.FRAMES)
    assert t.column("ty").to_pylist() == [1.0, 1.0, 1.0]
    assert t.schema.equals(dc.FRAMES.schema)


@pytest.mark.parametrize(
    "column,value,rule",
    [
        ("qw", 0.5, "norm"),
        ("tx", float("nan"), "non-finite"),
        ("split", "validation", "not in"),
        ("frame_id", None, "null"),
    ],
)
def test_each_rule_names_file_column_and_row(tmp_path, column, value, rule):
    cols = frames_columns()
    cols[column][1] = value
    path = tmp_path / "frames.parquet"
    with pytest.raises(dc.ContractError) as e:
        dc.write_table(cols, dc.FRAMES, path)
    msg = str(e.value)
    assert str(path) in msg and f"'{column}'" in msg and "row 1" in msg and rule in msg
    assert not path.exists()


def test_wrong_type_and_missing_column(tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    t = dc.build_table(frames_columns(), dc.FRAMES)
    t = t.set_column(t.schema.get_field_index("width"), "width", pa.array([64.0, 64.0, 64.0]))
    path = tmp_path / "frames.parquet"
    pq.write_table(t, path)
    with pytest.raises(dc.ContractError, match=r"frames.parquet.*'width'.*type double"):
        dc.read_table(path, dc.FRAMES)
    pq.write_table(t.drop(["width"]), path)
    with pytest.raises(dc.ContractError, match=r"missing \['width'\]"):
        dc.read_table(path, dc.FRAMES)


def test_ray_directions_must_be_unit(tmp_path):
    cols = {
        "frame_id": ["a", "b"],
        "patch_u": [4.0, 12.0],
        "patch_v": [4.0, 4.0],
        "dx": [1.0, 0.9],
        "dy": [0.0, 0.0],
        "dz": [0.0, 0.0],
        "mx": [0.0, 0.0],
        "my": [0.0, 0.0],
        "mz": [0.0, 0.0],
        "c_d": [1.0, 1.0],
        "c_m": [1.0, 1.0],
    }
    with pytest.raises(dc.ContractError, match=r"'dx'.*row 1.*norm"):
        dc.write_table(cols, dc.RAYS, tmp_path / "rays.parquet")


def test_failed_pose_rows_may_be_null_but_not_nan_in_required(tmp_path):
    cols = {
        "frame_id": ["q"],
        "status": ["failed"],
        **{k: [None] for k in (*dc.QUAT, *dc.CENTRE)},
        "inliers": [0],
        "matches": [None],
        "mean_confidence": [None],
        "seconds": [0.1],
        "note": ["too few rays"],
        **{f"seconds_{s}": [None] for s in dc.NPR_STEPS},
        "renders": [None],
        "anchors": [None],
    }
    dc.write_table(cols, dc.POSES, tmp_path / "poses.parquet")
    cols["seconds"] = [np.nan]
    with pytest.raises(dc.ContractError, match="'seconds'"):
        dc.write_table(cols, dc.POSES, tmp_path / "poses2.parquet")


def test_truncated_file_is_reported(tmp_path):
    path = dc.write_table(frames_columns(), dc.FRAMES, tmp_path / "frames.parquet")
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(dc.ContractError, match="not a readable Parquet"):
        dc.read_table(path, dc.FRAMES)


def test_manifest_validation(tmp_path):
    path = tmp_path / "manifest.json"
    path.write_text(json.dumps({"stage": "X"}))
    with pytest.raises(dc.ContractError, match="manifest field 'scene' is missing"):
        dc.read_manifest(path)
