"""LabelStore: round trips, empty frames, column presence, schema/corruption errors, atomicity."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from oyster.errors import DataError
from oyster.labelstore import METADATA_KEY, SCHEMA, SCHEMA_VERSION, LabelStore
from oyster.structures import Boxes


def _boxes(n: int, seed: int, **extra) -> Boxes:
    rng = np.random.default_rng(seed)
    bev = np.column_stack(
        [rng.uniform(0, 80, n), rng.uniform(-40, 40, n), rng.uniform(1, 5, n),
         rng.uniform(0.5, 2, n), rng.uniform(-np.pi, np.pi, n)]
    )
    return Boxes.from_bev(bev, **extra)


def test_round_trip_with_empty_frames_and_all_columns(tmp_path):
    store = LabelStore(tmp_path / "round_0")
    full = dict(
        score=[0.9, 0.5, 1.0], z=[0.8, 0.9, 1.0], h=[1.5, 1.6, 1.7], track_id=[3, -1, 7],
        consistency=[0.1, 0.2, 0.3], ignore=[True, False, True], label=["car", "ped", ""],
    )
    frames = [_boxes(3, 0, **full), Boxes.empty(), _boxes(3, 1, **full), Boxes.empty()]
    store.write("log_a", frames, timestamps_ns=[10, 20, 30, 40], round=0, source="dbscan")
    back = store.read("log_a")
    assert len(back) == 4
    assert back[0] == frames[0] and back[2] == frames[2]
    assert len(back[1]) == 0 and len(back[3]) == 0
    # Empty frames carry the same columns as the others (so concatenation is uniform).
    assert back[1].columns == frames[0].columns
    assert back[0].label.tolist() == ["car", "ped", ""]
    assert back[0].track_id.dtype == np.int64 and back[0].ignore.dtype == np.bool_
    assert store.logs() == ["log_a"] and store.has("log_a") and not store.has("log_b")
    meta = store.metadata("log_a")
    assert meta["schema_version"] == SCHEMA_VERSION and meta["num_frames"] == 4
    assert meta["timestamps_ns"] == [10, 20, 30, 40]


def test_absent_columns_stay_absent_and_are_null_on_disk(tmp_path):
    store = LabelStore(tmp_path)
    frames = [_boxes(2, 0, score=[1.0, 1.0]), _boxes(1, 1)]
    store.write("x", frames)
    back = store.read("x")
    assert back[0].columns == ["x", "y", "l", "w", "yaw", "score"]
    # A column present in some frames only is filled with its default in the others (score 1.0).
    assert back[1].score.tolist() == [1.0]
    df = pd.read_parquet(store.path("x"))
    assert list(df.columns) == SCHEMA.names
    assert df["z"].isna().all() and df["track_id"].isna().all() and df["round"].isna().all()
    assert df["frame"].tolist() == [0, 0, 1] and (df["log_id"] == "x").all()
    np.testing.assert_array_equal(df["x"].to_numpy(np.float32),
                                  np.concatenate([frames[0].x, frames[1].x]))


def test_all_empty_log_and_zero_frames(tmp_path):
    store = LabelStore(tmp_path)
    store.write("empty", [Boxes.empty(), Boxes.empty(), Boxes.empty()])
    back = store.read("empty")
    assert [len(b) for b in back] == [0, 0, 0]
    store.write("none", [])
    assert store.read("none") == []


def test_custom_frame_indices_are_returned_in_frame_order(tmp_path):
    store = LabelStore(tmp_path)
    b5, b2 = _boxes(2, 5), _boxes(1, 2)
    store.write("l", [b5, Boxes.empty(), b2], frame_indices=[5, 9, 2], timestamps_ns=[50, 90, 20])
    back = store.read("l")
    assert [len(b) for b in back] == [1, 2, 0]
    assert back[0] == b2 and back[1] == b5
    meta = store.metadata("l")
    assert meta["frame_indices"] == [2, 5, 9] and meta["timestamps_ns"] == [20, 50, 90]
    df = store.read_table("l").to_pandas()
    assert df["frame"].tolist() == [2, 5, 5]
    assert df["timestamp_ns"].tolist() == [20, 50, 50]


def test_overwrite_replaces_and_leaves_no_temp_files(tmp_path):
    store = LabelStore(tmp_path)
    store.write("l", [_boxes(4, 0)])
    store.write("l", [_boxes(1, 1)])
    assert len(store.read("l")[0]) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["l.parquet"]


def test_failed_write_keeps_the_old_file(tmp_path, monkeypatch):
    store = LabelStore(tmp_path)
    store.write("l", [_boxes(2, 0)])

    def boom(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(pq, "write_table", boom)
    with pytest.raises(OSError):
        store.write("l", [_boxes(5, 1)])
    monkeypatch.undo()
    assert len(store.read("l")[0]) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["l.parquet"]


def test_newer_schema_is_a_clear_error(tmp_path):
    store = LabelStore(tmp_path)
    store.write("l", [_boxes(1, 0)])
    table = pq.read_table(store.path("l"))
    meta = json.loads(table.schema.metadata[METADATA_KEY])
    meta["schema_version"] = SCHEMA_VERSION + 1
    pq.write_table(table.replace_schema_metadata({METADATA_KEY: json.dumps(meta)}),
                   store.path("l"))
    with pytest.raises(DataError, match=r"l\.parquet.*schema version 2, newer"):
        store.read("l")


def test_foreign_parquet_and_corrupt_file_and_missing_log(tmp_path):
    store = LabelStore(tmp_path)
    pq.write_table(pa.table({"a": [1, 2]}), tmp_path / "foreign.parquet")
    with pytest.raises(DataError, match="not an oyster label file"):
        store.read("foreign")
    (tmp_path / "bad.parquet").write_bytes(b"PAR1 this is not parquet")
    with pytest.raises(DataError, match=r"bad\.parquet"):
        store.read("bad")
    with pytest.raises(DataError, match="no labels for log 'missing'"):
        store.read("missing")


def test_bad_inputs(tmp_path):
    store = LabelStore(tmp_path)
    with pytest.raises(DataError, match="invalid log id"):
        store.write("a/b", [])
    with pytest.raises(DataError, match="timestamps_ns must be 2 integers"):
        store.write("l", [Boxes.empty(), Boxes.empty()], timestamps_ns=[1])
    with pytest.raises(DataError, match="distinct"):
        store.write("l", [Boxes.empty(), Boxes.empty()], frame_indices=[1, 1])
    with pytest.raises(DataError, match=r"frames_boxes\[0\]"):
        store.write("l", [np.zeros((1, 5))])
    assert store.logs() == []
    assert LabelStore(tmp_path / "nope").logs() == []


def test_info_is_the_metadata_as_typed_fields(tmp_path):
    from oyster.labelstore import LogInfo

    store = LabelStore(tmp_path)
    b = Boxes.from_bev(np.array([[1.0, 2.0, 4.0, 2.0, 0.1]]), score=[0.5])
    store.write("log", [b, Boxes.empty()], timestamps_ns=[10, 20], frame_indices=[3, 7],
                round=2, source="detector")
    info = store.info("log")
    assert isinstance(info, LogInfo)
    assert info.num_frames == 2 and info.round == 2 and info.source == "detector"
    assert info.frame_indices.dtype == np.int64 and info.frame_indices.tolist() == [3, 7]
    assert info.timestamps_ns.tolist() == [10, 20] and "score" in info.columns
    store.write("bare", [b])
    assert store.info("bare").timestamps_ns is None and store.info("bare").round is None
