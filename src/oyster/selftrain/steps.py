"""The steps of self-training, as plain functions of their inputs.

:class:`~oyster.selftrain.loop.SelfTrainingLoop` (``oyster selftrain``) runs them in order over a
run directory, :class:`~oyster.selftrain.callback.SelfTrainingCallback` runs the seed and refine
steps inside a user's ``trainer.fit``, and the ``oyster label`` / ``oyster refine`` commands run
the seed and refine steps alone: one implementation each.

=============================  ===============================================================
:func:`seed_labels`            a labeler over logs → a label store (round 0's labels)
:func:`refine_log_labels`      one log of a store: canonical sides, MODEST's persistence filter,
                               tracking both ways, short-tracklet filter, long-tracklet refinement
:func:`refine_labels`          the same over logs → another store
:func:`fit_round`              train one round's detector (fresh Trainer; resumable by epoch)
:func:`predict_round`          detect on a split with a checkpoint → a label store
:func:`complete_store`         give every log of a split a file (empty frames where none)
=============================  ===============================================================

Every step is seeded by :func:`step_seed` from the run seed, the round and the step name only, so
a resumed run computes exactly what an uninterrupted one would (on CPU).
"""

from __future__ import annotations

import copy
import math
import os
import sys
import zlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from oyster.errors import DataError
from oyster.labelers.base import Labeler, label_log
from oyster.selftrain.config import instantiate_cli, set_path
from oyster.structures import Boxes, Region

StepKind = Literal["seed", "refine", "fit", "predict", "eval"]
STEP_KINDS: tuple[str, ...] = ("seed", "refine", "fit", "predict", "eval")


@dataclass(frozen=True)
class StepName:
    """One step of a run: its round and kind; ``str()`` is the name kept in ``state.json``
    (``"round_2/fit"``)."""

    round: int
    kind: StepKind

    def __str__(self) -> str:
        return f"round_{self.round}/{self.kind}"

    @classmethod
    def parse(cls, name: str) -> StepName:
        """``"round_2/fit"`` → ``StepName(2, "fit")`` (also accepts ``round_1/fit/epoch_0``)."""
        head, _, rest = str(name).partition("/")
        kind = rest.split("/")[0]
        if not head.startswith("round_") or not head[6:].isdigit() or kind not in STEP_KINDS:
            raise DataError(f"not a self-training step name: {name!r} (expected round_K/KIND, "
                            f"KIND one of {list(STEP_KINDS)})")
        return cls(int(head[6:]), kind)  # type: ignore[arg-type]


def step_seed(base: int, round_index: int, step: str) -> int:
    """The seed of one step: a function of the run seed, the round and the step name only."""
    return int(np.random.SeedSequence([int(base) & 0xFFFFFFFF, int(round_index),
                                       zlib.crc32(step.encode())]).generate_state(1)[0] >> 1)


def initial_region(grid_region: Region, initial_range: float | None) -> Region:
    """Round 0's training region: x in [x0, x0 + X], |y| <= X / 2, within the grid's region."""
    if initial_range is None:
        return grid_region
    r = float(initial_range)
    x_max = min(grid_region.x_max, grid_region.x_min + r)
    y_min, y_max = max(grid_region.y_min, -r / 2), min(grid_region.y_max, r / 2)
    return Region(grid_region.x_min, x_max, y_min, y_max)


# -- seed -------------------------------------------------------------------------------------
def seed_labels(labeler: Labeler, source: Any, log_ids: Sequence[str],
                store_dir: str | os.PathLike[str], name: str, round_index: int = 0,
                progress: bool = True, params: Mapping[str, Any] | None = None) -> int:
    """Label every frame of ``log_ids`` with ``labeler`` into the label store at ``store_dir``.

    Args:
        labeler: a :class:`~oyster.labelers.base.Labeler` (e.g. ``LABELERS.build("dbscan")``).
        source: the data source.
        log_ids: the logs to label (each file is written atomically, log by log).
        store_dir: the label store folder.
        name: recorded as the store's ``source`` (the labeler's registered name).
        round_index: recorded as the store's ``round``.
        progress: progress bars per log.
        params: recorded as the store's ``params`` (the labeler's arguments), or None.

    Returns:
        the number of boxes written.
    """
    from oyster.labelstore import LabelStore

    store = LabelStore(store_dir)
    total = 0
    for log_id in log_ids:
        boxes = label_log(labeler, source, log_id, progress=progress)
        store.write(log_id, boxes, timestamps_ns=source.timestamps(log_id),
                    frame_indices=list(range(len(boxes))), round=round_index, source=name,
                    params=params)
        total += sum(len(b) for b in boxes)
    return total


# -- refine -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class RefineOptions:
    """What the refine step does to one log's pseudo-labels, in this order.

    Args:
        canonical: first give every box ``l >= w`` (:meth:`oyster.Boxes.canonical`).
        persistence: MODEST's persistence filter (:func:`oyster.labelers.persistence
            .persistence_filter`) with ``labeler_params`` and ``persistence_threshold``.
        score_cache: the filter's PP-score cache (:class:`oyster.labelers.score_cache
            .ScoreCache`, shared with the seed labeler); None = none. Changes no number.
        tracking: track both ways (``tracker`` and its ``tracker_params``, a ``TRACKERS`` name)
            and fill ``track_id`` / ``consistency``; False leaves the boxes untracked.
        fill_missed: with tracking, add the boxes the forward tracklets extrapolated where a
            detection was missed (:func:`oyster.tracking.filled_in_boxes`) before the refiners,
            so they are filtered and refined like the others.
        short_filter: mark boxes with m̃ < ``q`` as ignored (``REFINERS["short_track_filter"]``).
        long_refine: resize long tracklets to their ``percentile`` size, corner-aligned
            (``REFINERS["long_track_refine"]``).
        refiners: more ``REFINERS`` after those two, each ``{name, params}``.
    """

    canonical: bool = False
    persistence: bool = False
    labeler_params: Mapping[str, Any] = field(default_factory=dict)
    persistence_threshold: float | None = None
    score_cache: Any = None
    tracking: bool = True
    tracker: str = "greedy"
    tracker_params: Mapping[str, Any] = field(default_factory=dict)
    fill_missed: bool = False
    short_filter: bool = True
    long_refine: bool = True
    q: float = 6.0
    percentile: float = 100.0
    refiners: Sequence[Mapping[str, Any]] = ()

    def chain(self) -> list[Any]:
        """The refiners to apply after tracking, built through ``REFINERS``: the short-tracklet
        filter, the long-tracklet refinement (as switched on), then ``refiners`` in order."""
        from oyster.registry import REFINERS

        out = []
        if self.short_filter:
            out.append(REFINERS.build("short_track_filter", q=self.q))
        if self.long_refine:
            out.append(REFINERS.build("long_track_refine", percentile=self.percentile,
                                      min_consistency=self.q))
        for item in self.refiners:
            out.append(REFINERS.build(item["name"], **dict(item.get("params") or {})))
        return out


@dataclass
class RefinedLog:
    """The refine step's result for one log.

    Attributes:
        boxes: ``F`` ``Boxes``, one per labelled frame.
        frames: ``(F,) int64`` the frames' indices in the source's log.
        poses: ``(F, 4, 4) float64`` their ``world_from_ego``.
        tracks: the tracker's tracks (``oyster.tracking.track_log``), None without tracking.
        info: the input store's record of the log (:class:`~oyster.labelstore.LogInfo`).
        held: per frame, the input's boxes that were already flagged ``ignore`` (e.g. the
            detector's outputs below the label threshold, ``selftrain.ignore_from``): set aside
            before tracking and appended, unchanged, after the refiners; None once appended.
    """

    boxes: list[Boxes]
    frames: np.ndarray
    poses: np.ndarray
    tracks: Any
    info: Any
    held: list[Boxes] | None = None


def min_frames_for_kept(q: float) -> int:
    """The fewest frames a log needs for any of its boxes to reach m̃ >= ``q``.

    A box's consistency is the length of its tracklet *before* it joined (in the longer of the
    two directions), so a log of ``T`` frames gives at most m̃ = T - 1: with fewer than
    ``ceil(q) + 1`` frames the short-tracklet filter ignores every box.
    """
    return max(int(math.ceil(q)), 0) + 1


def log_poses(source: Any, log_id: str, frames: np.ndarray, labels: str) -> np.ndarray:
    """``(F, 4, 4)`` poses of a label file's frames (its frame indices into the source's log)."""
    try:
        poses = np.asarray(source.poses(log_id), dtype=np.float64)
    except DataError as exc:
        raise DataError(f"labels {labels!r}, log {log_id!r}: no poses in the config's source: "
                        f"{exc}") from exc
    if len(frames) and (frames.min() < 0 or frames.max() >= len(poses)):
        raise DataError(
            f"labels {labels!r}, log {log_id!r}: frame indices {int(frames.min())}.."
            f"{int(frames.max())} but the source has {len(poses)} poses for this log"
        )
    return poses[frames]


def refine_log_labels(source: Any, store: Any, log_id: str, options: RefineOptions) -> RefinedLog:
    """Refine one log of the label store ``store`` (a :class:`~oyster.labelstore.LabelStore`).

    Warns on stderr when the short-tracklet filter is on and the log has too few frames for any
    box to be kept (:func:`min_frames_for_kept`).
    """
    prepared = _prepare_log(source, store, log_id, options)
    return _finish_log(log_id, prepared, _track([prepared], [log_id], options)[0], options)


def _track(prepared: Sequence[RefinedLog], log_ids: Sequence[str], options: RefineOptions
           ) -> list[Any]:
    """The logs' tracks, all in one lock-step run (:func:`oyster.tracking.track_logs`); None
    for each without tracking."""
    if not options.tracking:
        return [None] * len(prepared)
    from oyster.tracking import track_logs

    return track_logs([(p.boxes, p.poses) for p in prepared], options.tracker,
                      log_ids=list(log_ids), **dict(options.tracker_params))


def _prepare_log(source: Any, store: Any, log_id: str, options: RefineOptions) -> RefinedLog:
    """A log's labels read and checked against ``source``, before tracking: canonical sides and
    MODEST's persistence filter applied as ``options`` say (``tracks`` still None)."""
    if not store.has(log_id):
        raise DataError(f"{store.root}: no labels for log {log_id!r}")
    info = store.check_source(log_id, source, complete=False)
    boxes, held = split_ignored(store.read(log_id))
    frames = info.frame_indices
    poses = log_poses(source, log_id, frames, str(store.root))
    if options.canonical:
        boxes = [b.canonical() for b in boxes]
    if options.persistence:
        from oyster.labelers.persistence import persistence_filter

        boxes = persistence_filter(source, log_id, frames, boxes, options.labeler_params,
                                   options.persistence_threshold, options.score_cache)
    return RefinedLog(list(boxes), frames, poses, None, info, held)


def split_ignored(frames_boxes: Sequence[Boxes]) -> tuple[list[Boxes], list[Boxes]]:
    """Each frame's boxes split into (not ignored, ignored), by the ``ignore`` column.

    Boxes flagged ``ignore`` on input are regions, not labels: tracking them would let them
    extend or break the tracklets of the real labels, and the refiners would resize them."""
    kept, held = [], []
    for b in frames_boxes:
        flags = np.asarray(b.get("ignore", np.zeros(len(b), bool)), bool)
        kept.append(b[~flags])
        held.append(b[flags])
    return kept, held


def _finish_log(log_id: str, prepared: RefinedLog, tracks: Any, options: RefineOptions
                ) -> RefinedLog:
    """The refine step after tracking: ``tracks`` (None without tracking) attached, missed
    detections filled in, the refiners, and the too-few-frames warning."""
    boxes = prepared.boxes
    if tracks is not None:
        from oyster.tracking import attach_tracks

        boxes = attach_tracks(boxes, tracks)
        if options.fill_missed:
            from oyster.tracking import with_filled_in

            boxes = with_filled_in(boxes, tracks, prepared.poses)
        for refiner in options.chain():
            boxes = refiner(boxes)
        if (options.short_filter and len(boxes) < min_frames_for_kept(options.q)
                and any(len(b) for b in boxes)):
            from tqdm import tqdm

            tqdm.write(f"oyster refine: warning: log {log_id!r} has {len(boxes)} labelled "
                       f"frame(s), fewer than the {min_frames_for_kept(options.q)} a tracklet "
                       f"needs to reach m̃ >= q = {options.q:g}: every box of this log is marked "
                       "ignored (label more frames, lower q or switch the short filter off)",
                       file=sys.stderr)
    if prepared.held is not None:
        boxes = [Boxes.concatenate([b, h]) if len(h) else b
                 for b, h in zip(boxes, prepared.held, strict=True)]
    return RefinedLog(list(boxes), prepared.frames, prepared.poses, tracks, prepared.info)


#: Logs tracked together by :func:`refine_labels` (:func:`oyster.tracking.track_logs`: one set
#: of vectorised tracker steps for all of them; bounded so memory stays a few logs' labels).
LOGS_PER_TRACKING_BATCH = 16


def refine_labels(source: Any, labels: str | os.PathLike[str], out: str | os.PathLike[str] | None,
                  log_ids: Sequence[str], options: RefineOptions, round_index: int | None = None,
                  on_log: Callable[[str, RefinedLog], None] | None = None,
                  progress: bool = False) -> None:
    """Refine ``log_ids`` of the store ``labels`` into the store ``out`` (None: write nothing).

    The logs are tracked :data:`LOGS_PER_TRACKING_BATCH` at a time in lock-step
    (:func:`oyster.tracking.track_logs`), which gives each log exactly what
    :func:`refine_log_labels` gives it alone.

    Args:
        round_index: the output's recorded ``round`` (None keeps each input file's).
        on_log: called with each log's result after it is written (pictures, summaries).
        progress: a progress bar over the logs.
    """
    from tqdm import tqdm

    from oyster.labelstore import LabelStore

    src = LabelStore(labels)
    dest = None if out is None else LabelStore(out)
    log_ids = list(log_ids)
    # closed on an error too, so that the error message starts on a line of its own
    with tqdm(total=len(log_ids), desc="refine", unit="log", disable=not progress) as bar:
        for start in range(0, len(log_ids), LOGS_PER_TRACKING_BATCH):
            batch = log_ids[start:start + LOGS_PER_TRACKING_BATCH]
            prepared = [_prepare_log(source, src, log_id, options) for log_id in batch]
            tracks = _track(prepared, batch, options)
            for log_id, prep, trk in zip(batch, prepared, tracks, strict=True):
                result = _finish_log(log_id, prep, trk, options)
                if dest is not None:
                    name = result.info.source
                    dest.write(log_id, result.boxes, timestamps_ns=result.info.timestamps_ns,
                               frame_indices=result.frames,
                               round=result.info.round if round_index is None else round_index,
                               source=f"{name}+refine" if name else "refine")
                if on_log is not None:
                    on_log(log_id, result)
                bar.update(1)


# -- fit and predict --------------------------------------------------------------------------
def round_config(fit_config: Mapping[str, Any], run_seed: int, round_index: int, step: str,
                 root_dir: str | os.PathLike[str]) -> dict[str, Any]:
    """The fit config of one step: seeded by :func:`step_seed`, no Lightning checkpointing or
    logger (the run directory keeps the state), Lightning's files under ``root_dir``."""
    cfg = copy.deepcopy(dict(fit_config))
    seed = step_seed(run_seed, round_index, step)
    cfg["seed_everything"] = seed
    set_path(cfg, "data.init_args.seed", seed)
    set_path(cfg, "model.init_args.target_seed", seed)
    set_path(cfg, "trainer.enable_checkpointing", False)
    set_path(cfg, "trainer.logger", False)
    set_path(cfg, "trainer.default_root_dir", str(root_dir))
    return cfg


def fit_round(cfg: Mapping[str, Any], targets: Path, partial: Path, final: Path,
              train_region: Region | None, grid_region: Region, ray_drop: bool | None = None,
              init_from: Path | None = None,
              on_epoch: Callable[[int], None] | None = None) -> None:
    """Train one round's detector on the label store ``targets`` and save it to ``final``.

    Args:
        cfg: the step's config (:func:`round_config`).
        targets: the training label store.
        partial: the epoch checkpoint: a killed fit resumes from it; removed once ``final`` is
            written.
        final: the round's checkpoint.
        train_region: the training region (None or ``grid_region``: the whole grid).
        grid_region: the voxel grid's region.
        ray_drop: switch the ray-drop augmentation on or off (None: as configured).
        init_from: a checkpoint to fine-tune from when starting afresh (not when resuming).
        on_epoch: called with the epoch index once its checkpoint is durable.
    """
    import torch

    from oyster.models.callbacks import EpochCheckpoint
    from oyster.selftrain.state import remove

    cfg = copy.deepcopy(dict(cfg))
    set_path(cfg, "data.init_args.labels", str(targets))
    # No validation inside the fit: the eval step scores every round on the validation logs
    # once, after training (validating each epoch would cost a full pass per epoch).
    set_path(cfg, "trainer.limit_val_batches", 0)
    set_path(cfg, "trainer.num_sanity_val_steps", 0)
    if ray_drop is not None:
        set_path(cfg, "data.init_args.ray_drop.enabled", bool(ray_drop))
    set_path(cfg, "data.init_args.train_region",
             None if train_region is None or train_region == grid_region else
             {"x_min": train_region.x_min, "x_max": train_region.x_max,
              "y_min": train_region.y_min, "y_max": train_region.y_max})
    cli = instantiate_cli(cfg)
    model, dm, trainer = cli.model, cli.datamodule, cli.trainer
    ckpt_path = str(partial) if usable_partial(partial) else None
    if ckpt_path is None and init_from is not None:
        state = torch.load(init_from, map_location="cpu", weights_only=True)
        model.load_state_dict(state["state_dict"])
    trainer.callbacks.append(EpochCheckpoint(partial, on_epoch))
    trainer.fit(model, datamodule=dm, ckpt_path=ckpt_path)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = final.with_name(f".{final.name}.tmp")
    trainer.save_checkpoint(tmp)  # under DDP: rank 0 writes, every rank waits for it
    if trainer.is_global_zero:
        os.replace(tmp, final)
        remove(partial.parent)


def usable_partial(partial: Path) -> bool:
    """Whether the epoch checkpoint ``partial`` exists and loads (``weights_only=True``).

    One that does not load (truncated by a disk fault, emptied, overwritten) would make every
    rerun crash in the fit: it is removed, with a warning on stderr, and the fit starts afresh.
    """
    from oyster.errors import ConfigError
    from oyster.models.checkpoint import read_checkpoint
    from oyster.selftrain.state import remove

    if not partial.is_file():
        return False
    try:
        read_checkpoint(partial)
    except ConfigError as exc:
        print(f"oyster selftrain: warning: the unfinished fit's epoch checkpoint does not load: "
              f"{exc}; removing it and redoing the fit from its start", file=sys.stderr)
        remove(partial.parent)
        return False
    return True


def predict_round(cfg: Mapping[str, Any], checkpoint: Path, out: Path, split: str,
                  threshold: float, label_round: int, ignore_from: float | None = None) -> None:
    """Detect on ``split`` with the detector at ``checkpoint`` → label store files in ``out``.

    Boxes scoring below ``threshold`` are dropped, except those scoring at least ``ignore_from``
    (when given), which are kept flagged ``ignore``; the files record ``round = label_round`` and
    ``source = "detector"``. Under DDP every rank writes the files of its own logs (the writer's
    teardown waits until every rank's files exist).
    """
    import torch

    cfg = copy.deepcopy(dict(cfg))
    set_path(cfg, "data.init_args.labels", None)
    set_path(cfg, "data.init_args.predict_split", split)
    set_path(cfg, "prediction.output_dir", str(out))
    set_path(cfg, "prediction.score_threshold", float(threshold))
    set_path(cfg, "prediction.ignore_from", None if ignore_from is None else float(ignore_from))
    set_path(cfg, "prediction.round", label_round)
    set_path(cfg, "prediction.source", "detector")
    cli = instantiate_cli(cfg)
    state = torch.load(checkpoint, map_location="cpu", weights_only=True)
    cli.model.load_state_dict(state["state_dict"])
    cli.trainer.predict(cli.model, datamodule=cli.datamodule, return_predictions=False)


def complete_store(store_dir: str | os.PathLike[str], source: Any, log_ids: Sequence[str],
                   label_round: int) -> None:
    """Give every log of ``log_ids`` a file in the store at ``store_dir`` (empty frames for a log
    the predictor wrote nothing for: a missing file would read as "no labels")."""
    from oyster.labelstore import LabelStore

    store = LabelStore(store_dir)
    for log_id in log_ids:
        if not store.has(log_id):
            n = source.num_frames(log_id)
            store.write(log_id, [Boxes.empty()] * n, timestamps_ns=source.timestamps(log_id),
                        round=label_round, source="detector")


__all__ = ["RefineOptions", "RefinedLog", "StepName", "complete_store", "fit_round",
           "initial_region", "log_poses", "min_frames_for_kept", "predict_round",
           "refine_labels", "refine_log_labels", "round_config", "seed_labels", "split_ignored",
           "step_seed", "usable_partial"]
