"""``DetectorModule``: the LightningModule around :class:`~oyster.models.network.Detector`.

It owns what the network does not: turning the sparse batch into the network's input on the
device, target assignment,
the losses, the optimiser, decoding, validation metrics and the checkpoint checks. The batch it
consumes is the data pipeline's typed :class:`~oyster.data.batch.SweepBatch` (``docs/detector.md``,
:mod:`oyster.data.batch`); Lightning's default transfer moves it (``SweepBatch.to``), so no batch
hook is overridden, and every step densifies it with :meth:`DetectorModule.prepare_batch`.

* ``training_step``: focal (positive + negative parts) + ``rgiou_weight`` × mean RGIoU over the
  positives.
* ``validation_step`` / ``test_step``: the same losses on the batch's pseudo-labels (when it has
  any), and :class:`oyster.metrics.DetectionMetrics` of the decoded detections against the ground
  truth ``gt`` (frames without ground truth are skipped; ground truth never reaches training).
* ``predict_step``: one :class:`oyster.Boxes` (with ``score``) per frame, in batch order; the
  :class:`~oyster.models.prediction_writer.PredictionWriter` callback stores them.

Hyper-parameters are saved as plain Python values (no pickled objects), so checkpoints load with
``torch.load(weights_only=True)``, Lightning's default (:func:`load_detector`); a checkpoint of
another architecture raises a :class:`~oyster.ConfigError` naming both architectures.

The grid and network come from config values through :mod:`oyster.models.build`, the checkpoint
check from :mod:`oyster.models.checkpoint`; ``coerce_grid`` and ``check_architecture`` are
re-exported here.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any, Literal

import lightning as L
import numpy as np
import torch
from lightning.pytorch.utilities import rank_zero_info

from oyster.data.batch import PointsBatch, SweepBatch
from oyster.data.voxelize import VoxelGrid
from oyster.errors import ConfigError
from oyster.models.build import _build_network, _plain, coerce_grid, grid_to_dict
from oyster.models.checkpoint import _checkpoint_path, check_architecture
from oyster.models.decode import decode_detections, regression_to_boxes
from oyster.models.grid import OutputGrid
from oyster.models.head import DetectionHead, fill_size_prior
from oyster.models.losses import focal_loss, rgiou_loss
from oyster.models.network import Detector
from oyster.models.occupancy_conv import SparseOccupancy
from oyster.models.targets import Targets, assign_targets
from oyster.structures import Boxes


class DetectorModule(L.LightningModule):
    """Training, evaluation and prediction of the BEV detector.

    Args:
        network: the network: a :class:`Detector` (its ``in_channels`` must equal the grid's
            channels), or a mapping of :class:`Detector` keyword arguments (``in_channels`` is taken
            from ``grid``), or None for the paper's network.
        grid: the voxel grid of the input (linked from ``data.init_args.grid`` by the CLI); sets the
            network's input channels. None → the paper's grid (175 channels).
        lr: AdamW learning rate (0.004).
        weight_decay: AdamW decoupled weight decay (1e-4).
        lr_decay_epochs: epochs at which the learning rate is multiplied by ``lr_decay_factor``
            (None: constant, the paper's PandaSet setting; ``[20]`` for AV2).
        lr_decay_factor: the step decay factor (0.1).
        focal_alpha: focal-loss alpha (0.5).
        focal_gamma: focal-loss gamma (2.0).
        rgiou_weight: weight of the mean RGIoU loss over positives (1.0; the paper sums the two).
        pos_iou: aligned IoU above which pixels are positive candidates (0.5).
        ignore_iou: lower end of the ignore band when no pixel beats ``pos_iou`` (0.3).
        pre_max: detections kept by score before NMS (1000).
        nms_iou: rotated-NMS IoU threshold (0.1).
        post_max: detections kept after NMS (100).
        target_seed: seed of the random positive choice of target assignment.
        metrics: keyword arguments of :class:`oyster.metrics.DetectionMetrics` (default: its
            defaults, evaluated over the batch grid's region).
        channels_last: keep the network's weights and the dense input in ``torch.channels_last``
            memory layout (NHWC), which cuDNN's fastest convolutions want, above all with
            ``trainer.precision: bf16-mixed`` on a GPU. The numbers are the same up to the
            convolutions' rounding. Off by default; on a CPU with the sparse input it saves the
            layout copies around oneDNN's convolutions (a training step of the synthetic preset:
            0.87-0.90 of the time, ``docs/detector.md``), so ``configs/synthetic.yaml`` sets it.

        sparse_input: feed the network the occupied voxels
            (:class:`~oyster.models.occupancy_conv.SparseOccupancy`) instead of the dense tensor,
            so its first convolution costs per occupied voxel, not per grid cell (exact up to
            float32 summation order). None (the default): on CPU, where it makes a training step
            2x faster, when the network accepts it (``accepts_sparse_occupancy``; the built-in one
            does); dense on CUDA, where cuDNN's dense convolution is fast and deterministic.
        size_prior: the box size an untrained network predicts. ``labels`` (the default): the
            median length and width (longer side as length) of the training targets, set when a
            fit starts on weights that have no prior yet (fresh ones: not a resumed or fine-tuned
            network); ``none``: 1 m × 1 m, the zero bias (the behaviour before 2026-12-24). See
            :mod:`oyster.models.head` and ``docs/detector.md``.

    Mixed precision is the trainer's: ``trainer.precision: bf16-mixed`` runs the network under
    bf16 autocast; the losses and the box decoding are computed in float32 whatever the network's
    output dtype.
    """

    def __init__(
        self,
        network: Detector | dict[str, Any] | None = None,
        grid: VoxelGrid | None = None,
        lr: float = 0.004,
        weight_decay: float = 1e-4,
        lr_decay_epochs: list[int] | None = None,
        lr_decay_factor: float = 0.1,
        focal_alpha: float = 0.5,
        focal_gamma: float = 2.0,
        rgiou_weight: float = 1.0,
        pos_iou: float = 0.5,
        ignore_iou: float = 0.3,
        pre_max: int = 1000,
        nms_iou: float = 0.1,
        post_max: int = 100,
        target_seed: int = 0,
        metrics: dict[str, Any] | None = None,
        channels_last: bool = False,
        sparse_input: bool | None = None,
        size_prior: Literal["labels", "none"] = "labels",
    ) -> None:
        super().__init__()
        self.grid = coerce_grid(grid)
        self.network = _build_network(network, self.grid.channels)
        self.channels_last = bool(channels_last)
        if self.channels_last:
            self.network.to(memory_format=torch.channels_last)
        if sparse_input and not getattr(self.network, "accepts_sparse_occupancy", False):
            raise ConfigError(
                f"model.sparse_input is true but the network {type(self.network).__name__} does "
                "not take a SparseOccupancy input (it has no accepts_sparse_occupancy = True); "
                "leave model.sparse_input unset")
        self.sparse_input = None if sparse_input is None else bool(sparse_input)
        if lr <= 0 or weight_decay < 0:
            raise ConfigError(f"model.lr must be > 0 and model.weight_decay >= 0, got {lr}, "
                              f"{weight_decay}")
        if not 0.0 <= ignore_iou <= pos_iou <= 1.0:
            raise ConfigError(f"model: need 0 <= ignore_iou <= pos_iou <= 1, got {ignore_iou}, "
                              f"{pos_iou}")
        if size_prior not in ("labels", "none"):
            raise ConfigError(f"model.size_prior must be 'labels' or 'none', got {size_prior!r}")
        self.size_prior = size_prior
        self.lr = float(lr)
        self.weight_decay = float(weight_decay)
        self.lr_decay_epochs = sorted(int(e) for e in lr_decay_epochs) if lr_decay_epochs else None
        self.lr_decay_factor = float(lr_decay_factor)
        self.focal_alpha = float(focal_alpha)
        self.focal_gamma = float(focal_gamma)
        self.rgiou_weight = float(rgiou_weight)
        self.pos_iou = float(pos_iou)
        self.ignore_iou = float(ignore_iou)
        self.pre_max = int(pre_max)
        self.nms_iou = float(nms_iou)
        self.post_max = int(post_max)
        self.target_seed = int(target_seed)
        self.metrics_kwargs = dict(metrics or {})
        self._generator: torch.Generator | None = None
        self._metrics: dict[str, Any] = {}
        # Plain values only: the checkpoint must load with weights_only=True.
        self.save_hyperparameters(
            {
                "network": _plain(self.network.config),
                "grid": grid_to_dict(self.grid),
                "lr": self.lr,
                "weight_decay": self.weight_decay,
                "lr_decay_epochs": self.lr_decay_epochs,
                "lr_decay_factor": self.lr_decay_factor,
                "focal_alpha": self.focal_alpha,
                "focal_gamma": self.focal_gamma,
                "rgiou_weight": self.rgiou_weight,
                "pos_iou": self.pos_iou,
                "ignore_iou": self.ignore_iou,
                "pre_max": self.pre_max,
                "nms_iou": self.nms_iou,
                "post_max": self.post_max,
                "target_seed": self.target_seed,
                "metrics": _plain(self.metrics_kwargs),
                "channels_last": self.channels_last,
                "sparse_input": self.sparse_input,
                "size_prior": self.size_prior,
            }
        )

    # -- forward and batch plumbing ------------------------------------------------------------
    def forward(self, bev: torch.Tensor | SparseOccupancy) -> tuple[torch.Tensor, torch.Tensor]:
        """``(B, C, H, W)`` BEV (dense, or a ``SparseOccupancy``) →
        ``(cls (B, 1, H/4, W/4), reg (B, 6, H/4, W/4))``."""
        return self.network(bev)

    def uses_sparse_input(self, device: torch.device) -> bool:
        """Whether a batch on ``device`` reaches the network as a ``SparseOccupancy``."""
        if self.sparse_input is not None:
            return self.sparse_input
        return device.type == "cpu" and getattr(self.network, "accepts_sparse_occupancy", False)

    def prepare_batch(self, batch: SweepBatch | PointsBatch) -> SweepBatch:
        """The batch with its network input ``bev`` on the batch's device.

        ``bev`` is the :class:`~oyster.models.occupancy_conv.SparseOccupancy` of
        ``batch.voxels`` when :meth:`uses_sparse_input`, else ``(B, C, H, W) float32``:
        ``batch.voxels`` densified (``oyster.data.voxelize.densify``; the dense full-range tensor
        is ~180 MB per sample, so it is only ever built on the device), in channels-last layout
        when ``channels_last``. A :class:`PointsBatch` (the data module's device path, when its
        hook did not run: a bare loop over a loader) is voxelised first. A batch that already has
        ``bev`` is returned as is. Raises ``ConfigError`` when the batch's grid has another
        channel count than the network.
        """
        if isinstance(batch, PointsBatch):
            batch = batch.voxelize()
        if not isinstance(batch, SweepBatch):
            raise TypeError(f"DetectorModule expects an oyster.data.batch.SweepBatch, got "
                            f"{type(batch).__name__} (collate samples with "
                            "oyster.data.batch.collate)")
        if batch.bev is not None:
            return batch
        grid = batch.grid
        if grid.channels != self.network.in_channels:
            raise ConfigError(
                f"the batch's voxel grid has {grid.channels} channels ({grid.num_sweeps} "
                f"sweeps × {grid.height_bins} height bins) but the network expects "
                f"{self.network.in_channels}; set model.init_args.grid to data.init_args.grid"
            )
        occupancy = SparseOccupancy(batch.voxels, batch.batch_size, grid)
        if self.uses_sparse_input(batch.voxels.device):
            return dataclasses.replace(batch, bev=occupancy)
        return dataclasses.replace(batch, bev=occupancy.dense(channels_last=self.channels_last))

    def output_grid(self, grid: VoxelGrid) -> OutputGrid:
        """The output pixel grid of ``grid`` (the network predicts at 4× down)."""
        return OutputGrid.from_voxel_grid(grid, stride=self.network.output_stride)

    @property
    def generator(self) -> torch.Generator:
        """The CPU generator of target assignment (seeded with ``target_seed + global_rank``)."""
        if self._generator is None:
            self._generator = torch.Generator().manual_seed(self.target_seed + self.global_rank)
        return self._generator

    # -- losses --------------------------------------------------------------------------------
    def compute_losses(
        self, cls: torch.Tensor, reg: torch.Tensor, batch: SweepBatch
    ) -> tuple[dict[str, torch.Tensor], Targets]:
        """Losses of a batch: ``{"loss", "focal_pos", "focal_neg", "rgiou", "num_pos"}``."""
        out_grid = self.output_grid(batch.grid)
        if cls.shape[-2:] != (out_grid.rows, out_grid.cols):
            raise RuntimeError(f"output {tuple(cls.shape)} does not match the grid {out_grid}")
        targets = assign_targets(
            batch.boxes, batch.ignore, out_grid, self.generator, self.pos_iou,
            self.ignore_iou,
        )
        pos_loss, neg_loss = focal_loss(
            cls[:, 0], targets.labels, alpha=self.focal_alpha, gamma=self.focal_gamma
        )
        num_pos = targets.num_positives
        if num_pos:
            b, i, j = targets.pos_index.unbind(1)
            # float32 box maths even under mixed precision (half has ~6 cm steps at 80 m).
            centers = out_grid.centers(device=reg.device)[i, j]
            pred = regression_to_boxes(reg.permute(0, 2, 3, 1)[b, i, j].float(), centers)
            box_loss = rgiou_loss(pred, targets.pos_boxes).mean()
        else:
            box_loss = reg.sum() * 0.0  # keeps every parameter in the graph (DDP needs that)
        total = pos_loss + neg_loss + self.rgiou_weight * box_loss
        losses = {
            "loss": total,
            "focal_pos": pos_loss.detach(),
            "focal_neg": neg_loss.detach(),
            "rgiou": box_loss.detach(),
            "num_pos": torch.tensor(float(num_pos), device=total.device),
        }
        return losses, targets

    def teardown(self, stage: str) -> None:
        """In a worker started by a spawn/fork launcher (``strategy="ddp_spawn"``), destroy the
        process group: the worker exits right after this last hook, and gloo's threads still
        running at interpreter shutdown made a finished stage abort with SIGABRT ("terminate
        called without an active exception"; seen in CI). Other launchers keep the group (the
        ``oyster`` commands close it when the process ends)."""
        trainer = self._trainer
        try:
            from lightning.pytorch.strategies.launchers.multiprocessing import (
                _MultiProcessingLauncher,
            )
        except ImportError:  # pragma: no cover - another Lightning layout
            return
        launcher = getattr(getattr(trainer, "strategy", None), "launcher", None)
        if isinstance(launcher, _MultiProcessingLauncher):
            import torch.distributed as dist

            if dist.is_available() and dist.is_initialized():
                dist.destroy_process_group()

    def on_fit_start(self) -> None:
        # Lightning has converted the BatchNorms by now (trainer.sync_batchnorm under DDP);
        # PyTorch's SyncBatchNorm refuses CPU tensors with a message that names neither.
        if self.device.type == "cpu" and any(
                isinstance(m, torch.nn.SyncBatchNorm) for m in self.modules()):
            raise ConfigError(
                "trainer.sync_batchnorm is true but this fit runs on CPU, and PyTorch's "
                "SyncBatchNorm runs on GPUs only: pass --trainer.sync_batchnorm false for CPU "
                "DDP (the GPU configs configs/pandaset.yaml and configs/av2.yaml set it true)")

    def on_train_start(self) -> None:
        # After the checkpoint restore and the loaders' set-up: a resumed or fine-tuned network
        # brings its own prior in the state dict and is left alone.
        heads = [m for m in self.network.modules()
                 if isinstance(m, DetectionHead) and not m.has_size_prior]
        if not heads:
            return
        size = self._median_training_size() if self.size_prior == "labels" else None
        for head in heads:
            if size is not None:
                head.set_size_prior(*size)
            else:  # training starts from the biases as they are: they are its prior
                head.record_size_prior()

    def _median_training_size(self) -> tuple[float, float] | None:
        """Median length and width (metres) of the training dataset's target boxes, or None
        when the dataset cannot say (no ``target_sizes``) or has no boxes."""
        dataset = getattr(self.trainer.train_dataloader, "dataset", None)
        if not hasattr(dataset, "target_sizes"):
            return None
        sizes = dataset.target_sizes()
        sizes = sizes[np.isfinite(sizes).all(axis=1) & (sizes > 0).all(axis=1)]
        if len(sizes) == 0:
            return None
        # Medians: robust to the fragments and merged clusters among pseudo-labels.
        length, width = (float(v) for v in np.median(sizes, axis=0))
        rank_zero_info(f"oyster: size prior {length:.2f} m x {width:.2f} m (median of "
                       f"{len(sizes)} training boxes)")
        return length, width

    def training_step(self, batch: SweepBatch | PointsBatch, batch_idx: int) -> torch.Tensor:
        batch = self.prepare_batch(batch)
        cls, reg = self(batch.bev)
        losses, _ = self.compute_losses(cls, reg, batch)
        if self._trainer is not None:  # also usable bare (benchmarks, tests)
            bs = batch.batch_size
            self.log("train/loss", losses["loss"], prog_bar=True, batch_size=bs)
            self.log_dict(
                {f"train/{k}": v for k, v in losses.items() if k != "loss"}, batch_size=bs
            )
        return losses["loss"]

    # -- evaluation ----------------------------------------------------------------------------
    def detect(self, cls: torch.Tensor, reg: torch.Tensor, grid: VoxelGrid) -> list[Boxes]:
        """Decoded detections (top ``pre_max``, NMS, top ``post_max``), one ``Boxes`` per frame."""
        dets = decode_detections(
            cls, reg, self.output_grid(grid), pre_max=self.pre_max, iou_threshold=self.nms_iou,
            post_max=self.post_max,
        )
        return [Boxes.from_bev(b, score=s.clamp(0.0, 1.0)) for b, s in dets]

    def _metric(self, stage: str, grid: VoxelGrid) -> Any:
        if stage not in self._metrics:
            from oyster.metrics import DetectionMetrics

            kwargs = {"region": grid.region, **self.metrics_kwargs}
            # Kept out of the module tree (not a child): no metric state in checkpoints.
            self._metrics[stage] = DetectionMetrics(**kwargs).to(self.device)
        return self._metrics[stage]

    def _eval_step(self, batch: SweepBatch | PointsBatch, stage: str) -> None:
        batch = self.prepare_batch(batch)
        cls, reg = self(batch.bev)
        bs = batch.batch_size
        if any(len(b) for b in batch.boxes):
            losses, _ = self.compute_losses(cls, reg, batch)
            self.log_dict({f"{stage}/{k}": v for k, v in losses.items()}, batch_size=bs)
        gt = batch.gt or [None] * bs
        have = [i for i, g in enumerate(gt) if g is not None]
        if not have:
            return
        dets = self.detect(cls, reg, batch.grid)
        metric = self._metric(stage, batch.grid)
        metric.update([dets[i] for i in have], [gt[i] for i in have])

    def _eval_epoch_end(self, stage: str) -> None:
        metric = self._metrics.get(stage)
        if metric is None or not metric.update_called:
            return
        # Under DDP every rank must call compute (it syncs); ranks without ground truth still do.
        values = {f"{stage}/{k}": v.float() for k, v in metric.compute().items()}
        self.log_dict(values, sync_dist=False)
        metric.reset()

    def validation_step(self, batch: SweepBatch | PointsBatch, batch_idx: int) -> None:
        self._eval_step(batch, "val")

    def on_validation_epoch_end(self) -> None:
        self._eval_epoch_end("val")

    def test_step(self, batch: SweepBatch | PointsBatch, batch_idx: int) -> None:
        self._eval_step(batch, "test")

    def on_test_epoch_end(self) -> None:
        self._eval_epoch_end("test")

    def predict_step(
        self, batch: SweepBatch | PointsBatch, batch_idx: int, dataloader_idx: int = 0
    ) -> list[Boxes]:
        """One ``Boxes`` (``score`` column, at most ``post_max`` boxes) per frame of the batch, in
        the order of ``batch.meta``."""
        batch = self.prepare_batch(batch)
        cls, reg = self(batch.bev)
        return self.detect(cls, reg, batch.grid)

    # -- optimisation --------------------------------------------------------------------------
    def configure_optimizers(self) -> Any:
        optimizer = torch.optim.AdamW(self.parameters(), lr=self.lr, weight_decay=self.weight_decay)
        if not self.lr_decay_epochs:
            return optimizer
        scheduler = torch.optim.lr_scheduler.MultiStepLR(
            optimizer, milestones=self.lr_decay_epochs, gamma=self.lr_decay_factor
        )
        return {
            "optimizer": optimizer,
            "lr_scheduler": {"scheduler": scheduler, "interval": "epoch"},
        }

    # -- checkpoints ---------------------------------------------------------------------------
    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        # The target generator's state (a uint8 tensor), so a resumed run draws the same positives.
        checkpoint["oyster_target_generator"] = self.generator.get_state()

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        state = checkpoint.get("state_dict")
        if isinstance(state, dict):  # checkpoints from before the size prior
            for name, module in self.network.named_modules():
                if isinstance(module, DetectionHead):
                    fill_size_prior(state, f"network.{name}." if name else "network.")
        check_architecture(self, checkpoint, _checkpoint_path(self))
        state = checkpoint.get("oyster_target_generator")
        if isinstance(state, torch.Tensor):
            self.generator.set_state(state)


def load_detector(path: str, map_location: Any = None) -> DetectorModule:
    """Load a :class:`DetectorModule` checkpoint with ``weights_only=True``.

    Raises ``ConfigError`` naming ``path`` if the file is missing or not a checkpoint of this class.
    """
    try:
        return DetectorModule.load_from_checkpoint(path, map_location=map_location,
                                                   weights_only=True)
    except FileNotFoundError:
        raise ConfigError(f"checkpoint {path} does not exist") from None
    except ConfigError as exc:
        raise ConfigError(str(exc).replace("<checkpoint>", str(path))) from exc
    except (RuntimeError, KeyError, TypeError, ValueError) as exc:
        raise ConfigError(f"checkpoint {path} is not a DetectorModule checkpoint: {exc}") from exc


__all__: Sequence[str] = ["DetectorModule", "load_detector", "check_architecture", "coerce_grid"]
