"""docs/byod.md: its conversion script, run as written on a generated raw log, read back by the
``folder`` source and labelled by ``dbscan``."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from oyster.data.sources import SyntheticSource, build_source
from oyster.registry import LABELERS

DOC = Path(__file__).resolve().parents[1] / "docs" / "byod.md"
HEIGHT = 1.8  # the synthetic sensor's mounting height


def doc_script() -> str:
    """The first ```python block of docs/byod.md (the conversion script)."""
    blocks = re.findall(r"```python\n(.*?)```", DOC.read_text(), flags=re.S)
    assert blocks, "docs/byod.md has no python block"
    return blocks[0]


@pytest.fixture(scope="module")
def converted(tmp_path_factory):
    """A raw log (sensor-frame .bin scans, poses.txt, times.txt) made from synthetic frames,
    converted by the doc's script; returns the frames, the folder root and the log id."""
    tmp = tmp_path_factory.mktemp("byod")
    src = SyntheticSource(num_logs=1, frames_per_log=3, seed=4, azimuth_step_deg=0.6)
    frames = list(src.frames("synth-000"))
    raw = tmp / "raw"
    (raw / "scans").mkdir(parents=True)
    ego_from_sensor = np.eye(4)
    ego_from_sensor[2, 3] = HEIGHT
    rng = np.random.default_rng(0)
    rows = []
    for f in frames:
        xyz = f.points.astype(np.float64) - [0.0, 0.0, HEIGHT]  # ego -> sensor frame
        xyzi = np.concatenate([xyz, rng.uniform(0, 1, (len(xyz), 1))], axis=1)
        xyzi.astype(np.float32).tofile(raw / "scans" / f"{f.index:010d}.bin")
        rows.append((f.pose @ ego_from_sensor)[:3].reshape(12))
    np.savetxt(raw / "poses.txt", np.array(rows), fmt="%.17g")
    np.savetxt(raw / "times.txt", np.array([f.timestamp_ns for f in frames]), fmt="%d")
    script = tmp / "to_oyster.py"
    script.write_text(doc_script())
    root = tmp / "oyster"
    subprocess.run([sys.executable, str(script), str(raw), str(root), "my-drive", str(HEIGHT)],
                   check=True, capture_output=True, timeout=120)
    return frames, root, "my-drive"


def test_the_doc_script_is_about_20_lines():
    code = [ln for ln in doc_script().splitlines() if ln.strip()]
    assert len(code) <= 30


def test_script_output_reads_back_through_the_folder_source(converted):
    frames, root, log = converted
    src = build_source({"name": "folder", "root": str(root)})
    assert src.log_ids() == [log] and src.num_frames(log) == len(frames)
    assert src.timestamps(log).tolist() == [f.timestamp_ns for f in frames]
    np.testing.assert_allclose(src.poses(log), np.stack([f.pose for f in frames]), atol=1e-9)
    for f in frames:
        g = src.frame(log, f.index)
        np.testing.assert_allclose(g.points, f.points, atol=1e-5)
        assert (g.beam == -1).all() and g.gt is None


def test_dbscan_labels_the_converted_frame_like_the_original(converted):
    frames, root, log = converted
    src = build_source({"name": "folder", "root": str(root)})
    labeler = LABELERS.build("dbscan")
    got = labeler(src.frame(log, 1))
    want = labeler(frames[1])
    assert len(got) >= 5
    assert len(got) == len(want)
    np.testing.assert_allclose(got.bev, want.bev, atol=1e-3)
    # seed boxes sit on real objects: some are within 1 m of a ground-truth centre
    gt = frames[1].gt.centers
    d = np.linalg.norm(got.centers[:, None, :] - gt[None, :, :], axis=2).min(axis=1)
    assert (d < 1.0).sum() >= 2


def test_the_doc_gt_example_writes_a_readable_gt_parquet(converted, tmp_path):
    """The ``write_gt`` example of docs/byod.md, run on a copy of the converted log."""
    import shutil
    import textwrap

    _, root, log = converted
    blocks = [b for b in re.findall(r"```python\n(.*?)```", DOC.read_text(), flags=re.S)
              if "write_gt(" in b]
    assert len(blocks) == 1, "docs/byod.md should show one write_gt example"
    copy = tmp_path / "oyster"
    shutil.copytree(root, copy)
    exec(compile(textwrap.dedent(blocks[0]), "byod.md", "exec"),  # noqa: S102 - our own doc
         {"root": copy, "log_id": log})
    src = build_source({"name": "folder", "root": str(copy)})
    f0, f2 = src.frame(log, 0), src.frame(log, 2)
    assert list(f0.gt.label) == ["vehicle"] and f0.gt.track_id.tolist() == [7]
    assert f0.gt.h[0] == np.float32(1.6) and len(f2.gt) == 0
    assert f0.meta["gt_num_points"].shape == (1,)  # counted from the frame's points
