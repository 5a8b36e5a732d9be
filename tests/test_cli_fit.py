"""``oyster fit`` → ``validate`` → ``predict`` through the real CLI on configs/smoke.yaml."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from oyster.cli import main
from oyster.data.sources import build_source
from oyster.labelstore import LabelStore

SMOKE = Path(__file__).resolve().parents[1] / "configs" / "smoke.yaml"


@pytest.fixture(autouse=True)
def _one_thread_and_quiet():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny convolutions: one thread beats two contended ones by far
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*(does not have many workers|"
                                "LeafSpec|litlogger|args parameter is intended).*")
        yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def labels(tmp_path_factory) -> Path:
    """A label store holding the smoke source's ground truth (stand-in for seed labels)."""
    root = tmp_path_factory.mktemp("labels")
    spec = yaml.safe_load(SMOKE.read_text())["data"]["init_args"]["source"]
    source = build_source(spec)
    store = LabelStore(root)
    for log in source.log_ids():
        frames = list(source.frames(log))
        store.write(log, [f.gt for f in frames], [f.timestamp_ns for f in frames], round=0)
    return root


def test_fit_validate_predict(labels: Path, tmp_path: Path, capsys) -> None:
    run = tmp_path / "run"
    common = ["--config", str(SMOKE), "--trainer.default_root_dir", str(run)]
    assert main(["fit", *common, "--data.init_args.labels", str(labels)]) == 0
    ckpts = sorted(run.rglob("*.ckpt"))
    assert len(ckpts) == 1
    assert (run / "config.yaml").is_file()  # LightningCLI saves the resolved config
    raw = torch.load(ckpts[0], weights_only=True)
    assert raw["hyper_parameters"]["network"]["in_channels"] == 70  # 2 sweeps x 35 bins, linked
    assert raw["hyper_parameters"]["grid"]["bev_step"] == 0.3125

    assert main(["validate", *common, "--ckpt_path", str(ckpts[0])]) == 0
    printed = capsys.readouterr().out
    assert "val/ap@iou0.5" in printed  # Lightning's table of logged metrics
    assert "val metrics (percent):" in printed and "| detector |" in printed  # the paper's row

    out = tmp_path / "round_1"
    assert main(["predict", *common, "--ckpt_path", str(ckpts[0]),
                 "--prediction.output_dir", str(out), "--prediction.score_threshold", "0.0",
                 "--prediction.round", "1"]) == 0
    store = LabelStore(out)
    assert store.logs() == ["synth-000"]  # the predict split defaults to the training split
    frames = store.read("synth-000")
    assert len(frames) == 4 and all(0 < len(b) <= 100 for b in frames)
    assert all(b.score is not None and (b.score >= 0).all() for b in frames)
    assert store.metadata("synth-000")["round"] == 1
    assert "wrote" in capsys.readouterr().out

    # With an ignore band the same boxes come out, those below the threshold flagged ignore.
    scores = np.concatenate([b.score for b in frames])
    cut = float(np.median(scores))
    band = tmp_path / "band"
    assert main(["predict", *common, "--ckpt_path", str(ckpts[0]),
                 "--prediction.output_dir", str(band), "--prediction.score_threshold", str(cut),
                 "--prediction.ignore_from", "0.0"]) == 0
    for plain, flagged in zip(frames, LabelStore(band).read("synth-000"), strict=True):
        np.testing.assert_array_equal(flagged.bev, plain.bev)
        np.testing.assert_array_equal(flagged.ignore, plain.score < cut)
    assert 0 < sum(int(b.ignore.sum()) for b in LabelStore(band).read("synth-000")) < len(scores)


def test_fit_without_labels_is_a_clear_error(tmp_path: Path, capsys) -> None:
    rc = main(["fit", "--config", str(SMOKE), "--trainer.default_root_dir", str(tmp_path)])
    assert rc == 1
    assert "data.labels is required" in capsys.readouterr().err


def test_predict_refuses_a_config_of_another_architecture(labels: Path, tmp_path: Path,
                                                          capsys) -> None:
    # The checkpoint's network and grid must be the configured ones (issue 15, item 17): another
    # network would be replaced by the trained one without a word; the error names the key.
    run = tmp_path / "run"
    common = ["--config", str(SMOKE), "--trainer.default_root_dir", str(run),
              "--trainer.max_epochs", "1", "--trainer.limit_val_batches", "0"]
    assert main(["fit", *common, "--data.init_args.labels", str(labels)]) == 0
    (ckpt,) = run.rglob("*.ckpt")
    out = tmp_path / "pred"
    assert main(["predict", *common, "--ckpt_path", str(ckpt), "--prediction.output_dir", str(out),
                 "--model.init_args.network.init_args.fpn_channels", "24"]) == 1
    assert "fpn_channels: checkpoint 32, configured 24" in capsys.readouterr().err
    assert not out.exists()
    assert main(["predict", *common, "--ckpt_path", str(ckpt), "--prediction.output_dir",
                 str(out)]) == 0
    assert LabelStore(out).logs() == ["synth-000"]


def test_fit_on_the_device_data_path(labels: Path, tmp_path: Path) -> None:
    # data.init_args.device_transforms: workers only read; stacking and voxelising run on the
    # batch's device (the CPU here). Same seed, same batches: the same weights as the CPU path.
    weights = []
    for device_path in ("false", "true"):
        run = tmp_path / f"run-{device_path}"
        assert main(["fit", "--config", str(SMOKE), "--trainer.default_root_dir", str(run),
                     "--data.init_args.labels", str(labels), "--trainer.max_epochs", "1",
                     "--trainer.limit_val_batches", "0",
                     "--data.init_args.device_transforms", device_path]) == 0
        (ckpt,) = run.rglob("*.ckpt")
        weights.append(torch.load(ckpt, weights_only=True)["state_dict"])
    for k, v in weights[0].items():
        assert torch.equal(v, weights[1][k]), k
