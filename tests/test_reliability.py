"""Issue 15 (reliability): what happens when things go wrong. One test per item, named after it.

Each test drives the real code path (most through ``oyster.cli.main``) and fails without the fix:
a killed overwrite, a command writing onto its own input, an empty config, overlapping metric
buckets, an empty ``gt.parquet``, an output folder that cannot be written, a label store made
another way, stale export files, file modes, and two misleading messages.
"""

from __future__ import annotations

import errno
import json
import os
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path
from typing import Literal

import numpy as np
import pytest
import torch
import yaml

from oyster.atomic import atomic_write, atomic_write_text, replacing_dir
from oyster.cli import main
from oyster.data.sources.folder import FolderSource, write_log
from oyster.data.sources.synthetic import SyntheticSource
from oyster.errors import DataError, OutputError
from oyster.labelstore import LabelStore
from oyster.metrics import DetectionMetrics, IoUAveragePrecision, IoURecall
from oyster.outputs import check_not_input, check_output_dir, check_output_file
from oyster.structures import Boxes

#: A small, fast synthetic world (coarse azimuth, short range): a frame in a few milliseconds.
FAST = {"azimuth_step_deg": 2.0, "max_range": 40.0}


def synthetic_config(path: Path, num_logs: int = 2, frames: int = 3, **options) -> str:
    """Write an experiment config of the synthetic source; returns its path."""
    cfg = {"data": {"init_args": {"source": {"name": "synthetic", "options": {
        "num_logs": num_logs, "frames_per_log": frames, **FAST, **options}}}}}
    path.write_text(yaml.safe_dump(cfg))
    return str(path)


def folder_config(path: Path, root: Path) -> str:
    path.write_text(yaml.safe_dump({"data": {"init_args": {"source": {
        "name": "folder", "root": str(root)}}}}))
    return str(path)


def one_line_error(capsys, command: str) -> str:
    """The error a failed command printed: one line ``oyster COMMAND: error: ...`` on stderr (and
    no traceback; progress bars may share stderr)."""
    err = capsys.readouterr().err
    assert "Traceback" not in err, err
    lines = [x for x in err.replace("\r", "\n").split("\n") if "error:" in x]
    assert len(lines) == 1 and lines[0].startswith(f"oyster {command}: error: "), err
    return lines[0]


def tree(root: Path) -> dict[str, bytes]:
    """Every file under ``root`` (relative path -> bytes)."""
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file()}


def small_store(root: Path, logs=("synth-000", "synth-001"), frames: int = 3) -> LabelStore:
    """A label store with one box per frame for the synthetic source's first logs."""
    store = LabelStore(root)
    src = SyntheticSource(num_logs=len(logs), frames_per_log=frames, **FAST)
    for log in logs:
        boxes = [Boxes.from_bev([[10.0 + i, 0.0, 4.0, 2.0, 0.0]], score=[0.8])
                 for i in range(frames)]
        store.write(log, boxes, timestamps_ns=src.timestamps(log), round=0, source="dbscan")
    return store


# ------------------------------------------------------------------------------------ item 1


def _log_arrays(root: Path, log_id: str) -> dict[str, np.ndarray]:
    """Everything a reader sees of one log: timestamps, poses, every frame's points and GT."""
    src = FolderSource(str(root))
    out = {"ts": src.timestamps(log_id), "poses": src.poses(log_id)}
    for f in src.frames(log_id):
        out[f"points{f.index}"] = f.points
        out[f"gt{f.index}"] = f.gt.bev if f.gt is not None else np.zeros((0, 5))
    return out


def _same(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> bool:
    return a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


def test_item1_simulate_overwrite_replaces_each_log_whole_or_not_at_all(tmp_path, capsys):
    out = tmp_path / "D"
    assert main(["simulate", "--out", str(out), "--logs", "1", "--frames", "3",
                 "--options", json.dumps(FAST)]) == 0
    old = _log_arrays(out, "synth-000")
    new_source = SyntheticSource(num_logs=1, frames_per_log=3, seed=5, **FAST)
    seen_midway = []

    def killed_after_two_frames():
        for f in new_source.frames("synth-000"):
            if f.index == 2:
                # What a `kill -9` here would leave on disk: the old log, exactly as it was, and
                # no other log (the new frames are in a hidden staging folder readers skip).
                seen_midway.append(_same(_log_arrays(out, "synth-000"), old))
                assert FolderSource(str(out)).log_ids() == ["synth-000"]
                assert any(p.name.startswith(".synth-000.tmp-") for p in out.iterdir())
                raise KeyboardInterrupt  # the interrupted run
            yield f

    with pytest.raises(KeyboardInterrupt):
        write_log(out, "synth-000", killed_after_two_frames())
    assert seen_midway == [True]
    assert _same(_log_arrays(out, "synth-000"), old)
    assert [p.name for p in out.iterdir()] == ["synth-000"]  # the staging folder is gone

    # A killed run cannot clean up: its staging folder is skipped and the next write removes it.
    (out / ".synth-000.tmp-killed" / "points").mkdir(parents=True)
    (out / ".synth-000.tmp-killed" / "poses.parquet").write_bytes(b"half")
    assert FolderSource(str(out)).log_ids() == ["synth-000"]
    assert main(["simulate", "--out", str(out), "--logs", "1", "--frames", "3", "--seed", "5",
                 "--overwrite", "true", "--options", json.dumps(FAST)]) == 0
    assert [p.name for p in out.iterdir()] == ["synth-000"]
    got = _log_arrays(out, "synth-000")
    assert not _same(got, old)
    src = SyntheticSource(num_logs=1, frames_per_log=3, seed=5, **FAST)
    assert np.array_equal(got["poses"], src.poses("synth-000"))
    assert all(np.array_equal(got[f"points{i}"], src.frame("synth-000", i).points)
               for i in range(3))


@pytest.mark.slow
def test_item1_simulate_overwrite_killed_by_sigkill(tmp_path):
    """The issue's reproduction: overwrite 4 logs x 20 frames with another seed, kill -9 after
    3 s; every log must then read as entirely the old or entirely the new one."""
    out, ref = tmp_path / "D", tmp_path / "ref"
    cmd = [sys.executable, "-m", "oyster.cli", "simulate", "--logs", "4", "--frames", "20"]
    subprocess.run([*cmd, "--out", str(out)], check=True, capture_output=True)
    subprocess.run([*cmd, "--out", str(ref), "--seed", "5"], check=True, capture_output=True)
    old = {x: _log_arrays(out, x) for x in FolderSource(str(out)).log_ids()}
    new = {x: _log_arrays(ref, x) for x in old}
    proc = subprocess.Popen([*cmd, "--out", str(out), "--seed", "5", "--overwrite", "true"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    time.sleep(3.0)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    logs = FolderSource(str(out)).log_ids()
    assert logs == sorted(old)
    kinds = []
    for x in logs:
        got = _log_arrays(out, x)
        kinds.append("old" if _same(got, old[x]) else "new" if _same(got, new[x]) else "mixed")
    assert "mixed" not in kinds, kinds


# ------------------------------------------------------------------------------------ item 2


def test_item2_commands_refuse_to_write_onto_their_input(tmp_path, capsys):
    cfg = synthetic_config(tmp_path / "c.yaml")
    store = small_store(tmp_path / "S")
    before = tree(store.root)
    s = str(store.root)
    cases = [
        ("refine", ["--labels", s, "--out", s, "--config", cfg]),
        ("refine", ["--labels", s, "--out", s + "/./", "--config", cfg]),  # same path, spelt
        ("export", ["--labels", s, "--format", "kitti", "--out", s]),
        ("export", ["--labels", s, "--format", "av2", "--out", str(tmp_path)]),  # holds S
    ]
    for command, argv in cases:
        assert main([command, *argv]) == 1
        err = one_line_error(capsys, command)
        assert "--out" in err and "--labels" in err and s in err
    link = tmp_path / "link"
    link.symlink_to(store.root)
    with pytest.raises(OutputError, match="is the input --labels"):
        check_not_input("oyster refine", {"--labels": s}, {"--out": str(link)})
    assert main(["evaluate", "--labels", s, "--out", s, "--config", cfg]) == 1
    one_line_error(capsys, "evaluate")
    assert tree(store.root) == before  # nothing read was touched
    check_not_input("oyster refine", {"--labels": s}, {"--out": str(tmp_path / "S2"),
                                                        "--picture": None})


# ------------------------------------------------------------------------------------ item 4


@pytest.mark.parametrize("text", ["", "# only a comment\n", "- a list\n", "just a string\n"])
def test_item4_empty_or_non_mapping_config_is_an_error(tmp_path, capsys, text):
    cfg = tmp_path / "empty.yaml"
    cfg.write_text(text)
    out = tmp_path / "labels"
    assert main(["label", "--config", str(cfg), "--out", str(out)]) == 1
    err = one_line_error(capsys, "label")
    assert "'" + str(cfg) + "'" in err and ("empty" in err or "mapping" in err)
    assert not out.exists()  # it did not label the built-in synthetic world


# ------------------------------------------------------------------------------------ item 5


def _box(x: float, y: float = 0.0) -> list[float]:
    return [x, y, 4.0, 2.0, 0.0]


def test_item5_overlapping_buckets_are_evaluated_each_on_its_own():
    # The example: GT at x = 10 found, x = 50 missed.
    m = IoURecall(thresholds=(0.5,), buckets=((0, 30), (0, 80)))
    m.update([{"boxes": np.array([_box(10)]), "scores": np.array([0.9])}],
             [{"boxes": np.array([_box(10), _box(50)])}])
    r = {k: float(v) for k, v in m.compute().items()}
    assert r == {"recall@iou0.5": 0.5, "recall@iou0.5/0-30m": 1.0, "recall@iou0.5/0-80m": 0.5}
    assert m.num_gt.tolist() == [2, 1, 2]
    assert m.in_bucket("iou", (0, 80)).tolist() == [[True]]

    # Against an independent reference: each bucket alone in its own metric, random frames,
    # nested, overlapping and disjoint buckets, the far edge x = 80 included.
    rng = np.random.default_rng(0)
    preds, targets = [], []
    for _ in range(12):
        gt = np.column_stack([rng.uniform(0, 80, 6), rng.uniform(-20, 20, 6),
                              rng.uniform(3, 5, 6), rng.uniform(1.5, 2.5, 6),
                              rng.uniform(-3, 3, 6)])
        gt[0, 0] = 80.0
        det = gt[rng.random(6) < 0.7] + rng.normal(0, 0.3, (1, 5)) * [1, 1, 0, 0, 0.1]
        fp = np.column_stack([rng.uniform(0, 80, 3), rng.uniform(-20, 20, 3),
                              np.full(3, 4.0), np.full(3, 2.0), np.zeros(3)])
        det = np.concatenate([det, fp])
        preds.append({"boxes": det, "scores": rng.random(len(det))})
        targets.append({"boxes": gt})
    buckets = ((0, 30), (0, 80), (20, 60), (60, 80), (0, 40))
    together = DetectionMetrics(buckets=buckets)
    together.update(preds, targets)
    got = {k: float(v) for k, v in together.compute().items()}
    hi = max(b[1] for b in buckets)
    for b in buckets:
        alone = DetectionMetrics(buckets=(b, (b[1], hi + 1.0)) if b[1] < hi else (b,))
        alone.update(preds, targets)
        want = {k: float(v) for k, v in alone.compute().items() if k.endswith(f"/{b[0]}-{b[1]}m")}
        assert want and all(got[k] == pytest.approx(v, nan_ok=True) for k, v in want.items()), b
    # The state stays small and DDP-friendly: one (R, T) bit mask per criterion ("cat").
    _, outcome, mask = together.records("iou")
    assert mask.shape == outcome.shape and mask.dtype == torch.int8
    assert together._reductions["iou_bucket"].__name__ == "dim_zero_cat"
    many = IoURecall(buckets=[(0, 80)] + [(8 * i, 8 * i + 8) for i in range(9)])
    many.update(preds, targets)
    assert many.records("iou")[2].dtype == torch.int32  # 10 bits
    assert float(many.compute()["recall@iou0.5/0-80m"]) == got["recall@iou0.5/0-80m"]


# ------------------------------------------------------------------------------------ item 6


def test_item6_empty_gt_parquet_is_legal(tmp_path, capsys):
    root = tmp_path / "E"
    no_actors = {**FAST, "vehicle_density": 0, "pedestrian_density": 0, "cyclist_density": 0}
    assert main(["simulate", "--out", str(root), "--logs", "1", "--frames", "2",
                 "--options", json.dumps(no_actors)]) == 0
    import pyarrow.parquet as pq

    assert pq.read_table(root / "synth-000" / "gt.parquet").num_rows == 0
    src = FolderSource(str(root))
    f = src.frame("synth-000", 1)
    assert f.gt is not None and len(f.gt) == 0 and f.meta["gt_num_points"].shape == (0,)
    cfg = folder_config(tmp_path / "e.yaml", root)
    assert main(["show", "--config", cfg, "--out", str(tmp_path / "e.png")]) == 0
    assert main(["label", "--config", cfg, "--out", str(tmp_path / "L")]) == 0
    assert LabelStore(tmp_path / "L").logs() == ["synth-000"]
    assert main(["check", "--config", cfg, "--no-progress"]) in (0, 1)  # reads the GT, no crash
    assert "IndexError" not in capsys.readouterr().err


@pytest.mark.slow
def test_item6_validate_on_an_empty_gt_parquet(tmp_path):
    root = tmp_path / "E"
    no_actors = {"vehicle_density": 0, "pedestrian_density": 0, "cyclist_density": 0,
                 "azimuth_step_deg": 1.0, "max_range": 40.0}
    assert main(["simulate", "--out", str(root), "--logs", "2", "--frames", "4",
                 "--options", json.dumps(no_actors)]) == 0
    cfg = yaml.safe_load((Path(__file__).parents[1] / "configs" / "smoke.yaml").read_text())
    cfg["data"]["init_args"]["source"] = {"name": "folder", "root": str(root)}
    cfg["trainer"]["default_root_dir"] = str(tmp_path / "runs")
    path = tmp_path / "v.yaml"
    path.write_text(yaml.safe_dump(cfg))
    assert main(["validate", "--config", str(path)]) == 0


# ------------------------------------------------------------------------------------ item 8


def test_item8_output_that_cannot_be_written_is_a_one_line_error(tmp_path, capsys, monkeypatch):
    cfg = synthetic_config(tmp_path / "c.yaml")
    store = str(small_store(tmp_path / "S").root)
    a_file = tmp_path / "file.txt"
    a_file.write_text("x")
    clustered = []
    import oyster.selftrain.steps as steps

    monkeypatch.setattr(steps, "label_log", lambda *a, **k: clustered.append(a) or [])
    under_a_file = str(a_file / "sub")
    cases = [
        ("label", ["--config", cfg, "--out", str(a_file)], str(a_file)),
        ("label", ["--config", cfg, "--out", under_a_file], str(a_file)),
        ("refine", ["--labels", store, "--config", cfg, "--out", str(a_file)], str(a_file)),
        ("refine", ["--labels", store, "--config", cfg, "--picture", under_a_file + ".png"],
         str(a_file)),
        ("show", ["--out", str(tmp_path)], str(tmp_path)),
        ("show", ["--out", under_a_file + ".png"], str(a_file)),
        ("export", ["--labels", store, "--format", "kitti", "--out", str(a_file)], str(a_file)),
        ("simulate", ["--out", str(a_file), "--logs", "1", "--frames", "1"], str(a_file)),
        ("simulate", ["--out", under_a_file, "--logs", "1", "--frames", "1"], str(a_file)),
        ("selftrain", ["--config", cfg, "--run_dir", str(a_file)], str(a_file)),
        ("evaluate", ["--labels", store, "--config", cfg, "--out", str(tmp_path)], str(tmp_path)),
    ]
    for command, argv, named in cases:
        assert main([command, *argv]) == 1, command
        assert named in one_line_error(capsys, command)
    assert clustered == []  # label refused before clustering any log

    # No permission (os.access is the check; as root a chmod would not stop us, so fake it).
    real_access = os.access
    monkeypatch.setattr(os, "access", lambda p, mode: False if Path(p) == tmp_path
                        else real_access(p, mode))
    assert main(["label", "--config", cfg, "--out", str(tmp_path / "new")]) == 1
    assert "no permission to write in" in one_line_error(capsys, "label")
    monkeypatch.setattr(os, "access", real_access)

    # A full disk, seen before any work ...
    real_statvfs = os.statvfs

    def full(path):
        st = real_statvfs(path)
        return os.statvfs_result((st.f_bsize, st.f_frsize, st.f_blocks, 0, 0, *st[5:]))

    monkeypatch.setattr(os, "statvfs", full)
    assert main(["label", "--config", cfg, "--out", str(tmp_path / "new")]) == 1
    assert "no space left on the device" in one_line_error(capsys, "label")
    with pytest.raises(OutputError, match="--run_dir .*no space left"):
        check_output_dir(tmp_path / "new", "--run_dir", "oyster selftrain")
    monkeypatch.setattr(os, "statvfs", real_statvfs)
    assert clustered == [] and not (tmp_path / "new").exists()

    # ... or filling up mid-run: the one conversion in oyster.cli.main names the file.
    import pyarrow.parquet as pq

    monkeypatch.setattr(steps, "label_log", lambda labeler, source, log_id, **k: [
        Boxes.empty() for _ in range(source.num_frames(log_id))])

    def disk_full(*args, **kwargs):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(pq, "write_table", disk_full)
    out = tmp_path / "L"
    assert main(["label", "--config", cfg, "--out", str(out)]) == 1
    err = one_line_error(capsys, "label")
    assert str(out / "synth-000.parquet") in err and "No space left on device" in err
    assert [p.name for p in out.iterdir()] == []  # no temporary file left behind


@pytest.mark.skipif(not hasattr(os, "geteuid") or os.geteuid() == 0,
                    reason="root may write into a read-only folder")
def test_item8_read_only_folder(tmp_path, capsys):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        assert main(["simulate", "--out", str(ro / "D"), "--logs", "1", "--frames", "1"]) == 1
        assert "no permission" in one_line_error(capsys, "simulate")
        with pytest.raises(PermissionError):
            atomic_write_text(ro / "x.txt", "x")
    finally:
        ro.chmod(0o700)


def test_item8_os_errors_name_the_path(tmp_path, capsys, monkeypatch):
    # A tool failing with a bare OSError: one line naming the path and the reason.
    import oyster.cli as cli

    def tool(out: str) -> None:
        """Fails like a read-only disk."""
        raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), out)

    monkeypatch.setattr(cli, "_load", lambda target: tool)
    assert main(["show", "--out", "/x/y.png"]) == 1
    assert one_line_error(capsys, "show") == "oyster show: error: '/x/y.png': Permission denied"
    # An OSError without a file name (ENOSPC from a write) names the file atomic_write wrote.
    def no_space(f):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    with pytest.raises(OSError) as info:
        atomic_write(tmp_path / "a.bin", no_space)
    assert info.value.filename == str(tmp_path / "a.bin") and list(tmp_path.iterdir()) == []
    (tmp_path / "x").write_text("")
    with pytest.raises(OutputError, match="is a file, not a folder"):
        check_output_file(tmp_path / "x" / "y.png", "--out")


# ----------------------------------------------------------------------------------- item 14


def test_item14_label_refuses_a_store_made_with_another_labeler_or_parameters(tmp_path, capsys):
    cfg = synthetic_config(tmp_path / "c.yaml", num_logs=1, frames=2)
    out = tmp_path / "round_0"
    label = ["label", "--config", cfg, "--out", str(out)]
    assert main(label) == 0
    store = LabelStore(out)
    info = store.info("synth-000")
    assert info.source == "dbscan" and info.params["eps"] == 0.4  # the full arguments
    assert main([*label, "--params", '{"eps": 0.4}']) == 0  # the default, spelt out: same labels
    assert "1 skipped" in capsys.readouterr().out
    before = store.path("synth-000").read_bytes()

    assert main([*label, "--params", '{"eps": 0.6}']) == 1
    err = one_line_error(capsys, "label")
    assert "eps=0.4 (now 0.6)" in err and "--overwrite" in err
    assert main([*label, "--labeler", "pp_score"]) == 1
    err = one_line_error(capsys, "label")
    assert "'dbscan'" in err and "'pp_score'" in err
    assert store.path("synth-000").read_bytes() == before  # nothing was replaced

    assert main([*label, "--params", '{"eps": 0.6}', "--overwrite", "true"]) == 0
    assert store.info("synth-000").params["eps"] == 0.6
    # A file written before the store recorded params: its labeler's name is all we can check.
    boxes = store.read("synth-000")
    store.write("synth-000", boxes, timestamps_ns=store.info("synth-000").timestamps_ns,
                round=0, source="dbscan")
    assert store.info("synth-000").params is None
    assert main(label) == 0 and "1 skipped" in capsys.readouterr().out
    with pytest.raises(DataError, match="JSON"):
        store.write("x", [Boxes.empty()], params={"f": object()})


# ----------------------------------------------------------------------------------- item 15


def test_item15_export_replaces_out_whole_and_checks_its_options(tmp_path, capsys, monkeypatch):
    store = small_store(tmp_path / "S")
    s, out = str(store.root), tmp_path / "E"
    export = ["export", "--labels", s, "--format", "kitti", "--out", str(out)]
    assert main(export) == 0
    assert sorted(p.name for p in out.iterdir()) == [".oyster-export.json", "synth-000",
                                                      "synth-001"]
    assert main([*export, "--logs", "synth-001"]) == 0
    assert sorted(p.name for p in out.iterdir()) == [".oyster-export.json", "synth-001"]
    assert json.loads((out / ".oyster-export.json").read_text())["log_ids"] == ["synth-001"]

    # An export that fails midway leaves the earlier one as it was.
    before = tree(out)
    import oyster.export.kitti as kitti

    real = kitti.export_kitti_log

    def fails_on_the_second(log, *args, **kwargs):
        if log.log_id == "synth-001":
            raise KeyboardInterrupt
        return real(log, *args, **kwargs)

    monkeypatch.setattr(kitti, "export_kitti_log", fails_on_the_second)
    with pytest.raises(KeyboardInterrupt):
        main(export)
    monkeypatch.setattr(kitti, "export_kitti_log", real)
    assert tree(out) == before and [p.name for p in tmp_path.iterdir() if p.name[0] == "."] == []

    # A folder of other files is never deleted.
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "thesis.tex").write_text("precious")
    assert main(["export", "--labels", s, "--format", "kitti", "--out", str(mine)]) == 1
    assert "thesis.tex" in one_line_error(capsys, "export")
    assert (mine / "thesis.tex").read_text() == "precious"

    av2 = ["export", "--labels", s, "--format", "av2", "--out", str(tmp_path / "A")]
    assert main([*av2, "--count_points", "true"]) == 1
    assert "--count_points true needs --config" in one_line_error(capsys, "export")
    for bad in ("2", "-0.1"):
        assert main([*av2, "--min_score", bad]) == 1
        assert "--min_score must be in [0, 1]" in one_line_error(capsys, "export")
    assert not (tmp_path / "A").exists()
    assert main(av2) == 0  # no --config: no counts asked for, no error


# ----------------------------------------------------------------------------------- item 18


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


@pytest.mark.parametrize(("umask", "file_mode", "dir_mode"),
                         [(0o022, 0o644, 0o755), (0o077, 0o600, 0o700), (0o002, 0o664, 0o775)])
def test_item18_written_files_respect_the_umask(tmp_path, umask, file_mode, dir_mode):
    old = os.umask(umask)
    try:
        assert _mode(atomic_write_text(tmp_path / "report.json", "{}")) == file_mode
        store = LabelStore(tmp_path / "S")
        assert _mode(store.write("log", [Boxes.empty()])) == file_mode
        with replacing_dir(tmp_path / "export") as staged:
            atomic_write_text(staged / "a.txt", "a")
        assert _mode(tmp_path / "export") == dir_mode
        assert _mode(tmp_path / "export" / "a.txt") == file_mode
        frames = SyntheticSource(num_logs=1, frames_per_log=1, **FAST).frames("synth-000")
        log = write_log(tmp_path / "D", "synth-000", frames)
        assert _mode(log) == dir_mode and _mode(log / "points") == dir_mode
        assert {_mode(p) for p in log.rglob("*") if p.is_file()} == {file_mode}
        from oyster.selftrain.state import RunDir

        run = RunDir(tmp_path / "run")
        with run.staged(0, tmp_path / "run" / "round_0" / "labels") as staged:
            assert _mode(staged) == dir_mode
    finally:
        os.umask(old)


# ----------------------------------------------------------------------------------- item 19


def test_item19_missing_poses_parquet_is_named(tmp_path, capsys):
    root = tmp_path / "D"
    write_log(root, "good", SyntheticSource(num_logs=1, frames_per_log=1, **FAST)
              .frames("synth-000"))
    (root / "broken" / "points").mkdir(parents=True)
    want = str(root / "broken" / "poses.parquet")
    src = FolderSource(str(root))
    assert src.log_ids() == ["good"]
    with pytest.raises(DataError, match="poses.parquet: file not found") as info:
        src.frame("broken", 0)
    assert want in str(info.value)
    with pytest.raises(DataError, match="file not found"):
        FolderSource(str(root), logs=["broken"])
    cfg = folder_config(tmp_path / "c.yaml", root)
    assert main(["show", "--config", cfg, "--log", "broken", "--out", str(tmp_path / "x.png")]) == 1
    assert want in one_line_error(capsys, "show")
    raw = yaml.safe_load(Path(cfg).read_text())
    raw["data"]["init_args"]["splits"] = {"train": ["broken"]}
    Path(cfg).write_text(yaml.safe_dump(raw))
    assert main(["label", "--config", cfg, "--out", str(tmp_path / "L")]) == 1
    assert want in one_line_error(capsys, "label")


def test_item19_metric_update_with_a_single_frame_is_named():
    m = IoUAveragePrecision()
    pred = {"boxes": np.array([_box(10)]), "scores": np.array([0.9])}
    target = {"boxes": np.array([_box(10)])}
    with pytest.raises(DataError, match=r"preds must be a list with one entry per frame, got a "
                                        r"single frame \(a dict"):
        m.update(pred, target)
    with pytest.raises(DataError, match="target must be a list"):
        m.update([pred], Boxes.from_bev([_box(10)]))
    m.update([pred], [target])
    assert float(m.compute()["ap@iou0.5"]) == 1.0


# ----------------------------------------------------------------------------------- item 11


def test_item11_mistyped_component_parameters_are_named(tmp_path, capsys, monkeypatch):
    from oyster.errors import ConfigError
    from oyster.registry import LABELERS, check_arguments

    cfg = synthetic_config(tmp_path / "c.yaml", num_logs=1, frames=2)
    import oyster.selftrain.steps as steps

    clustered = []
    monkeypatch.setattr(steps, "label_log", lambda *a, **k: clustered.append(a) or [])
    out = tmp_path / "L"
    assert main(["label", "--config", cfg, "--out", str(out), "--params", '{"eps": "big"}']) == 1
    err = one_line_error(capsys, "label")
    assert "'eps' must be float" in err and "'big'" in err
    assert clustered == [] and not out.exists()
    sim = ["simulate", "--out", str(tmp_path / "D"), "--logs", "1", "--frames", "1"]
    assert main([*sim, "--options", '{"vehicle_densty": 3}']) == 1
    assert "Did you mean 'vehicle_density'?" in one_line_error(capsys, "simulate")
    assert main([*sim, "--options", '{"vehicle_density": "many"}']) == 1
    assert "'vehicle_density' must be float" in one_line_error(capsys, "simulate")
    assert not (tmp_path / "D").exists()

    # The check itself: ints are floats, bools are not ints, Optional / Literal / lists.
    def f(a: float = 1.0, b: int = 1, c: float | None = None, d: Literal["x", "y"] = "x",
          e: list[int] | None = None, g: bool = False, h: object = None) -> None:
        """A factory."""

    check_arguments(f, {"a": 2, "b": 3, "c": None, "d": "y", "e": [1, 2], "g": True,
                        "h": "anything"}, "f")
    for bad, expected in [({"b": True}, "'b' must be int"), ({"d": "z"}, "'d' must be Literal"),
                          ({"e": [1, "2"]}, "'e' must be list[int] | None"),
                          ({"g": "yes"}, "'g' must be bool")]:
        with pytest.raises(ConfigError, match=expected):
            check_arguments(f, bad, "f")
    with pytest.raises(ConfigError, match="labeler 'dbscan': parameter 'min_samples' must be int"):
        LABELERS.build("dbscan", min_samples=2.5)


# ------------------------------------------------------------------------- items 10, 16, 19

SMOKE = Path(__file__).resolve().parents[1] / "configs" / "smoke.yaml"


def _selftrain(run_dir: Path, *extra: str) -> list[str]:
    return ["selftrain", "--config", str(SMOKE), "--rounds", "0", "--run_dir", str(run_dir),
            "--selftrain.bev_pictures", "0", *extra]


def test_item10_truncated_partial_checkpoint_is_removed_and_the_fit_redone(tmp_path, capsys):
    from oyster.config import load_config
    from oyster.selftrain.loop import SelfTrainingLoop

    run = tmp_path / "run"

    class Killed(Exception):
        pass

    def stop(label: str) -> None:
        if label == "round_0/fit/epoch_0":
            raise Killed  # killed once the first epoch's checkpoint is durable

    loop = SelfTrainingLoop(load_config(SMOKE), run, settings={"rounds": 0, "bev_pictures": 0},
                            hook=stop)
    with pytest.raises(Killed):
        loop.run()
    partial = run / "round_0" / ".partial" / "last_epoch.ckpt"
    data = partial.read_bytes()
    partial.write_bytes(data[: len(data) // 3])  # a disk fault
    capsys.readouterr()
    assert main(_selftrain(run)) == 0
    err = capsys.readouterr().err
    assert str(partial) in err and "does not load" in err and "from its start" in err
    assert (run / "round_0" / "checkpoints" / "last.ckpt").is_file()
    assert not partial.parent.exists()
    state = json.loads((run / "state.json").read_text())
    assert "round_0/fit" in state["completed"] and "round_1/eval" in state["completed"]


def test_item16_deleted_step_output_is_noticed_and_the_step_redone(tmp_path, capsys):
    run = tmp_path / "run"
    assert main(_selftrain(run)) == 0
    labels = run / "round_1" / "labels"
    before = (labels / "synth-000.parquet").read_bytes()
    (labels / "synth-000.parquet").unlink()
    (run / "round_0" / "metrics.json").unlink()
    capsys.readouterr()
    assert main(_selftrain(run)) == 0
    out = capsys.readouterr()
    assert "round_0/predict is recorded complete but its output" in out.err
    assert str(labels / "synth-000.parquet") in out.err and "redoing" in out.err
    assert "round_0/eval is recorded complete" in out.err
    assert "oyster selftrain: round_0/fit" not in out.out  # the others are still skipped
    assert (labels / "synth-000.parquet").read_bytes() == before  # the same, redone
    assert (run / "round_0" / "metrics.json").is_file()
    capsys.readouterr()
    assert main(_selftrain(run)) == 0
    assert "redoing" not in capsys.readouterr().err  # complete: nothing to redo


def test_item19_empty_validation_split_is_warned_at_the_start(tmp_path, capsys):
    from oyster.config import load_config
    from oyster.selftrain.loop import SelfTrainingLoop

    cfg = load_config(SMOKE)
    cfg["data"]["init_args"]["splits"]["val"] = []
    seen = []

    def stop(label: str) -> None:
        seen.append(capsys.readouterr().err)
        raise KeyboardInterrupt  # after the seed step: the warning came before it

    loop = SelfTrainingLoop(cfg, tmp_path / "run", settings={"rounds": 0}, hook=stop)
    with pytest.raises(KeyboardInterrupt):
        loop.run()
    assert "warning: the validation split 'val' has no logs" in seen[0]
    assert "no detector metric" in seen[0]
    del cfg["data"]["init_args"]["splits"]["val"]
    cfg["data"]["init_args"]["val_split"] = None
    loop = SelfTrainingLoop(cfg, tmp_path / "run2", settings={"rounds": 0}, hook=stop)
    with pytest.raises(KeyboardInterrupt):
        loop.run()
    assert "no data.init_args.val_split is set" in seen[1]


# --------------------------------------------------------------------------- items 9 and 17


@pytest.fixture(scope="module")
def smoke_checkpoint(tmp_path_factory) -> tuple[Path, list[str]]:
    """A one-epoch smoke detector trained on the ground truth; returns it and the options of
    the config it was trained with."""
    from oyster.data.sources.base import build_source

    root = tmp_path_factory.mktemp("ckpt")
    spec = yaml.safe_load(SMOKE.read_text())["data"]["init_args"]["source"]
    source = build_source(spec)
    store = LabelStore(root / "labels")
    for log in source.log_ids():
        frames = list(source.frames(log))
        store.write(log, [f.gt for f in frames], [f.timestamp_ns for f in frames], round=0)
    common = ["--config", str(SMOKE), "--trainer.default_root_dir", str(root / "run"),
              "--trainer.max_epochs", "1", "--trainer.limit_val_batches", "0",
              "--trainer.logger", "false"]
    assert main(["fit", *common, "--data.init_args.labels", str(store.root)]) == 0
    (ckpt,) = (root / "run").rglob("*.ckpt")
    return ckpt, common


def test_item9_bad_checkpoint_is_a_one_line_error_naming_it(smoke_checkpoint, tmp_path, capsys):
    ckpt, common = smoke_checkpoint
    good = ckpt.read_bytes()
    bad = {
        "missing": None,
        "random": np.random.default_rng(0).bytes(4096),
        "text": b"not a checkpoint\n",
        "truncated": good[: len(good) // 2],
        "empty": b"",
    }
    plain = tmp_path / "plain.ckpt"
    torch.save(torch.load(ckpt, weights_only=True)["state_dict"], plain)
    paths = {"plain": plain, "folder": tmp_path}
    for name, data in bad.items():
        paths[name] = tmp_path / f"{name}.ckpt"
        if data is not None:
            paths[name].write_bytes(data)
    capsys.readouterr()
    for stage in ("validate", "predict"):
        for name, path in paths.items():
            extra = ["--prediction.output_dir", str(tmp_path / "P")] if stage == "predict" else []
            assert main([stage, *common, "--ckpt_path", str(path), *extra]) == 1, name
            err = one_line_error(capsys, stage)
            assert f"checkpoint '{path}'" in err, (name, err)
    assert not (tmp_path / "P").exists()
    assert "a plain state dict" in _err_of(["validate", *common, "--ckpt_path", str(plain)],
                                           capsys)
    assert "does not exist" in _err_of(["validate", *common, "--ckpt_path",
                                        str(paths["missing"])], capsys)
    assert main(["validate", *common, "--ckpt_path", str(ckpt)]) == 0  # the good one


def _err_of(argv: list[str], capsys) -> str:
    assert main(argv) == 1
    return one_line_error(capsys, argv[0])


def test_item17_checkpoint_of_another_network_or_grid_is_refused(smoke_checkpoint, tmp_path,
                                                                  capsys):
    ckpt, common = smoke_checkpoint
    base = ["--ckpt_path", str(ckpt), "--prediction.output_dir", str(tmp_path / "P")]
    err = _err_of(["predict", *common, *base,
                   "--model.init_args.network.init_args.stage_widths", "[8, 16, 24]"], capsys)
    assert "another network" in err and "stage_widths: checkpoint [8, 16, 16], configured " \
                                          "[8, 16, 24]" in err and str(ckpt) in err
    err = _err_of(["validate", *common, "--ckpt_path", str(ckpt),
                   "--data.init_args.grid.bev_step", "0.25"], capsys)
    assert "another grid" in err and "bev_step: checkpoint 0.3125, configured 0.25" in err
    err = _err_of(["predict", *common, *base, "--data.init_args.grid.num_sweeps", "3"], capsys)
    assert "num_sweeps" in err
    assert not (tmp_path / "P").exists()


# ----------------------------------------------------------------------------------- item 12


@pytest.mark.parametrize(("section", "key", "value", "expected"), [
    (None, "bogus_key", 1, "unknown key 'bogus_key'"),
    ("data", "batch_sizee", 2, "unknown key 'data.init_args.batch_sizee'"),
    ("data", "batch_size", "two", "data.init_args.batch_size: expected a <class 'int'>, got 'two'"),
])
def test_item12_every_command_validates_its_config_the_same_way(tmp_path, capsys, section, key,
                                                                  value, expected):
    raw = yaml.safe_load(SMOKE.read_text())
    (raw if section is None else raw[section]["init_args"])[key] = value
    cfg = tmp_path / "bad.yaml"
    cfg.write_text(yaml.safe_dump(raw))
    out = tmp_path / "out"
    store = small_store(tmp_path / "store", logs=("synth-000",))
    runs = [("label", ["--out", str(out)]), ("fit", ["--trainer.default_root_dir", str(out)]),
            ("validate", []), ("selftrain", ["--run_dir", str(out)]),
            ("refine", ["--labels", str(store.root), "--out", str(out)]),
            ("evaluate", ["--labels", str(store.root)]),
            ("show", ["--out", str(out / "bev.png")]), ("check", []),
            ("export", ["--labels", str(store.root), "--format", "av2", "--out", str(out)])]
    for command, extra in runs:
        assert main([command, "--config", str(cfg), *extra]) == 1, command
        err = capsys.readouterr().err
        assert "usage:" not in err, (command, err)  # no 60-line dump
        line = [x for x in err.splitlines() if "error:" in x]
        assert len(line) == 1 and line[0].startswith(f"oyster {command}: error: "), err
        assert expected in line[0], (command, line)
        if command == "label":
            assert str(cfg) in line[0]
    assert not out.exists()


# ------------------------------------------------------------------------------------ item 3


def _children(pid: int) -> list[int]:
    """Pids of the live processes whose parent is ``pid`` (Linux /proc)."""
    out = []
    for stat_file in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat_file.read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        if int(fields[1]) == pid and fields[0] != "Z":
            out.append(int(stat_file.parent.name))
    return out


def _alive(pid: int) -> bool:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return False
    return fields[0] != "Z"


@pytest.mark.slow
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM])
def test_item3_label_workers_die_with_the_parent(tmp_path, sig):
    cfg = synthetic_config(tmp_path / "c.yaml", num_logs=6, frames=40,
                           azimuth_step_deg=0.5, max_range=60.0)
    proc = subprocess.Popen([sys.executable, "-m", "oyster.cli", "label", "--config", cfg,
                             "--out", str(tmp_path / "L"), "--workers", "2"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 60
    workers: list[int] = []
    while time.monotonic() < deadline and len(workers) < 2:
        workers = _children(proc.pid)
        time.sleep(0.2)
    assert len(workers) >= 2, "the workers did not start"
    time.sleep(1.0)
    proc.send_signal(sig)
    proc.wait(timeout=30)
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and any(_alive(p) for p in workers):
        time.sleep(0.2)
    assert not any(_alive(p) for p in workers), "orphaned workers"
    store = tmp_path / "L"
    before = sorted(p.name for p in store.iterdir()) if store.exists() else []
    time.sleep(2.0)
    after = sorted(p.name for p in store.iterdir()) if store.exists() else []
    assert before == after  # nothing writes into the store after the command died
    assert not [n for n in after if not n.endswith(".parquet")]  # no temporary file left


# ------------------------------------------------------------------------------------ item 7


def test_item7_a_store_of_another_source_is_refused_where_it_meets_the_source(tmp_path, capsys):
    """fit (the data module's label check) and refine accepted a store whose frames or
    timestamps are not the source's: one check (LabelStore.check_source) refuses it."""
    from oyster.data.datamodule import OysterDataModule
    from oyster.data.voxelize import VoxelGrid

    cfg = synthetic_config(tmp_path / "c.yaml")
    store = LabelStore(tmp_path / "shifted")
    src = SyntheticSource(num_logs=2, frames_per_log=3, **FAST)
    for log in src.log_ids():
        store.write(log, [Boxes.empty()] * 3, timestamps_ns=src.timestamps(log) + 5_000_000_000,
                    round=0, source="dbscan")
    assert main(["refine", "--labels", str(store.root), "--out", str(tmp_path / "r"),
                 "--config", cfg]) == 1
    assert "frame 0: timestamp" in one_line_error(capsys, "refine")
    dm = OysterDataModule({"name": "synthetic", "options": {"num_logs": 2, "frames_per_log": 3,
                                                            **FAST}},
                          labels=str(store.root), splits={"train": ["synth-000"]},
                          val_split=None, test_split=None,
                          grid=VoxelGrid(bev_step=1.25, num_sweeps=1), num_workers=0)
    with pytest.raises(DataError, match="log 'synth-000', frame 0: timestamp"):
        dm.setup("fit")
    # A store with more frames than the source's log: refused too.
    long = LabelStore(tmp_path / "long")
    long.write("synth-000", [Boxes.empty()] * 5, round=0, source="dbscan")
    with pytest.raises(DataError, match="frame 4, but the source's log has 3 frames"):
        long.check_source("synth-000", src, complete=False)
    # The right store passes.
    assert small_store(tmp_path / "ok").check_source("synth-000", src).num_frames == 3
