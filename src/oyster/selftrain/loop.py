"""``SelfTrainingLoop``: seed labels → (track, filter, refine, retrain, predict) × rounds.

A plain Python driver that runs Lightning stages in sequence, a **fresh Trainer per stage** (one
Trainer re-used across ``fit`` calls is unreliable). Each round ``k`` is a fixed list of steps:

====================  ==========================================================================
``round_0/seed``      the seed labeler over the training logs → ``round_0/labels`` (and over the
                      validation logs → ``round_0/seed_val``, scored as the raw-labeler baseline)
``round_k/refine``    tracking both ways, short-tracklet filtering, long-tracklet refinement per
                      the schedule (and the PP-score filter for MODEST) → ``round_k/targets``
``round_k/fit``       train on ``targets`` (round 0: the initial range; later: the full grid) with
                      ray dropping; epoch checkpoints make a killed fit resume at its last epoch
``round_k/predict``   detect on the training logs over the full range, keep score ≥ 0.4 →
                      ``round_{k+1}/labels``
``round_k/eval``      detect on the validation logs → ``round_k/val_detections``; metrics of the
                      detector (val) and of ``round_k/labels`` (train) → ``round_k/metrics.json``;
                      BEV pictures → ``round_k/bev``
``round_{N+1}/eval``  metrics of the final labels
``report``            ``report.md`` / ``report.csv`` / ``recall_vs_round.png`` (always rewritten)
====================  ==========================================================================

Every step is seeded from the run seed (``seed_everything`` of the config), the round index and the
step, so a resumed run computes exactly what an uninterrupted one would (on CPU).

Under DDP (``trainer.strategy: ddp``, ``trainer.devices: N``) every process runs this driver; the
fit, predict and detector-eval steps run in all of them, everything else on rank 0 alone
(:mod:`oyster.selftrain.ranks`).
"""

from __future__ import annotations

import copy
import os
import signal
import time
import zlib
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
from lightning.pytorch.callbacks import Callback

from oyster.errors import ConfigError, DataError
from oyster.geometry import points_in_boxes
from oyster.selftrain.ranks import (
    ProcessRank,
    StepFollower,
    clear_failure,
    obviously_single,
    trainer_rank,
    write_failure,
)
from oyster.selftrain.settings import SelfTrainSettings, coerce_settings
from oyster.selftrain.state import RunDir, atomic_write_json, remove
from oyster.structures import Boxes, Region

# Test hook: ``OYSTER_SELFTRAIN_KILL_AT=round_1/fit/epoch_0`` SIGKILLs the process at that point
# (after the named step or epoch checkpoint is durable), to test resumption with a real kill.
KILL_ENV = "OYSTER_SELFTRAIN_KILL_AT"

Hook = Callable[[str], None]


# -- config resolution ------------------------------------------------------------------------
def _cli_kwargs() -> dict[str, Any]:
    from oyster.data.datamodule import OysterDataModule
    from oyster.models.detector import DetectorModule

    # The same construction as oyster.lightning_cli.cli (so `selftrain` reads `fit`'s config),
    # without the config-saving callback: the run directory keeps the one config.yaml.
    return dict(
        model_class=DetectorModule,
        datamodule_class=OysterDataModule,
        subclass_mode_model=True,
        subclass_mode_data=True,
        run=False,
        auto_configure_optimizers=False,
        trainer_defaults={"accelerator": "auto"},
        save_config_callback=None,
        parser_kwargs={"parser_mode": "yaml"},
    )


def _quiet_cli(cls: type, args: Mapping[str, Any]) -> Any:
    import warnings

    with warnings.catch_warnings():
        # LightningCLI warns when a program given `args` also has command-line arguments (ours
        # are the selftrain options); and DetectorModule overrides the batch transfer hooks.
        warnings.filterwarnings("ignore", message=".*LightningCLI's args parameter.*")
        warnings.filterwarnings("ignore", message=".*You have overridden `(transfer_batch_to_"
                                "device|on_after_batch_transfer)`.*")
        return cls(args=dict(args), **_cli_kwargs())


def _parse_only_cli(args: Mapping[str, Any]) -> Any:
    from oyster.lightning_cli import OysterCLI

    class _ParseOnly(OysterCLI):
        def instantiate_classes(self) -> None:  # resolve defaults, build nothing
            pass

    return _quiet_cli(_ParseOnly, args)


def _instantiate_cli(args: Mapping[str, Any]) -> Any:
    from oyster.lightning_cli import OysterCLI

    return _quiet_cli(OysterCLI, args)


def resolve_config(config: Mapping[str, Any]) -> tuple[dict[str, Any], SelfTrainSettings]:
    """The fully resolved fit config (every default filled in) and the ``selftrain`` settings.

    ``config`` is a LightningCLI config mapping (``model``, ``data``, ``trainer``,
    ``seed_everything``) with an optional top-level ``selftrain`` mapping. The labeler's
    parameters follow :func:`~oyster.selftrain.settings.labeler_params_for` (the preset of the
    data source's name, e.g. AV2's ground percentile 30, under the section's
    ``labeler_params``), as ``oyster label`` does.
    """
    import yaml

    from oyster.selftrain.settings import labeler_params_for

    cfg = copy.deepcopy(dict(config))
    settings = coerce_settings(cfg.pop("selftrain", None))
    try:
        parsed = _parse_only_cli(cfg)
    except SystemExit as exc:  # jsonargparse reports config errors by exiting
        raise ConfigError(f"selftrain: invalid fit config (the parser's message is above; exit "
                          f"status {exc.code})") from None
    fit = yaml.safe_load(parsed.parser.dump(parsed.config))
    if not isinstance(fit.get("seed_everything"), int) or isinstance(fit["seed_everything"], bool):
        # Reproducible resumption needs a fixed run seed.
        fit["seed_everything"] = 0
    params = labeler_params_for({**fit, "selftrain": settings.to_dict()}, settings.labeler)
    if params != settings.labeler_params:
        settings = settings.replace(labeler_params=params)
    return fit, settings


def full_config(fit: Mapping[str, Any], settings: SelfTrainSettings) -> dict[str, Any]:
    return {**copy.deepcopy(dict(fit)), "selftrain": settings.to_dict()}


def step_seed(base: int, round_index: int, step: str) -> int:
    """The seed of one step: a function of the run seed, the round and the step name only."""
    return int(np.random.SeedSequence([int(base) & 0xFFFFFFFF, int(round_index),
                                       zlib.crc32(step.encode())]).generate_state(1)[0] >> 1)


def _set(cfg: dict[str, Any], dotted: str, value: Any) -> None:
    node = cfg
    keys = dotted.split(".")
    for k in keys[:-1]:
        if not isinstance(node.get(k), dict):
            node[k] = {}
        node = node[k]
    node[keys[-1]] = value


def _get(cfg: Mapping[str, Any], dotted: str, default: Any = None) -> Any:
    node: Any = cfg
    for k in dotted.split("."):
        if not isinstance(node, Mapping) or k not in node:
            return default
        node = node[k]
    return node


def _round_of(step: str) -> int:
    """``"round_2/fit"`` → 2."""
    return int(step.split("/")[0].split("_")[1])


def initial_region(grid_region: Region, initial_range: float | None) -> Region:
    """Round 0's training region: x in [x0, x0 + X], |y| <= X / 2, within the grid's region."""
    if initial_range is None:
        return grid_region
    r = float(initial_range)
    x_max = min(grid_region.x_max, grid_region.x_min + r)
    y_min, y_max = max(grid_region.y_min, -r / 2), min(grid_region.y_max, r / 2)
    return Region(grid_region.x_min, x_max, y_min, y_max)


# -- the loop ---------------------------------------------------------------------------------
class SelfTrainingLoop:
    """Self-training over one run directory; :meth:`run` does (or resumes) every step.

    Args:
        config: the fit config as a mapping (``oyster.config.load_config(path)``), optionally with
            a ``selftrain:`` section.
        run_dir: the run directory (created; an existing one is resumed).
        settings: overrides of the ``selftrain`` section (a mapping of its keys, or settings).
        force_new_round: accept a changed config on resume; it applies from the first
            incomplete step on.
        hook: called with each checkpoint label (``"round_1/fit/epoch_0"``, ``"round_0/seed"``…)
            once that point is durable; tests raise from it to simulate a crash.
    """

    def __init__(
        self,
        config: Mapping[str, Any],
        run_dir: str | os.PathLike[str],
        settings: SelfTrainSettings | Mapping[str, Any] | None = None,
        force_new_round: bool = False,
        hook: Hook | None = None,
    ) -> None:
        base = copy.deepcopy(dict(config))
        if settings is not None:
            section = dict(base.get("selftrain") or {})
            extra = (settings.to_dict() if isinstance(settings, SelfTrainSettings)
                     else dict(settings))
            # labeler_params merge key by key: the command's (a preset, --set) over the config's
            own, more = section.get("labeler_params"), extra.get("labeler_params")
            if isinstance(own, Mapping) and isinstance(more, Mapping):
                extra["labeler_params"] = {**own, **more}
            section.update(extra)
            base["selftrain"] = section
        self.fit_config, self.settings = resolve_config(base)
        self.config = full_config(self.fit_config, self.settings)
        self.run_dir = RunDir(run_dir)
        self.force_new_round = force_new_round
        self.hook = hook
        self.seed = int(self.fit_config["seed_everything"])
        self._source: Any = None
        self._gt: Any = None
        self.grid_region = Region.coerce(_get(self.fit_config, "data.init_args.grid.region"))
        splits = _get(self.fit_config, "data.init_args.splits")
        self.train_split = _get(self.fit_config, "data.init_args.train_split")
        self.val_split = _get(self.fit_config, "data.init_args.val_split")
        if self.train_split is None:
            raise ConfigError("selftrain needs data.init_args.train_split (the logs to label)")
        self._splits = splits
        self._rank: ProcessRank | None = None  # determined by process_rank()

    # -- bookkeeping -----------------------------------------------------------------------
    def steps(self) -> list[tuple[str, Callable[[], None]]]:
        """Every step of the run, in order: ``(name, function)``."""
        out: list[tuple[str, Callable[[], None]]] = [("round_0/seed", self._seed_step)]
        for k in range(self.settings.rounds + 1):
            out += [
                (f"round_{k}/refine", lambda k=k: self._refine_step(k)),
                (f"round_{k}/fit", lambda k=k: self._fit_step(k)),
                (f"round_{k}/predict", lambda k=k: self._predict_step(k)),
                (f"round_{k}/eval", lambda k=k: self._eval_step(k)),
            ]
        n = self.settings.rounds + 1
        out.append((f"round_{n}/eval", lambda: self._eval_step(n, detector=False)))
        return out

    def collective(self, step: str) -> bool:
        """Whether ``step`` runs a Trainer stage in every process (fit, predict, the detector
        half of eval) rather than on rank 0 alone."""
        what = step.split("/")[1]
        return what in ("fit", "predict") or (what == "eval"
                                               and _round_of(step) <= self.settings.rounds)

    @property
    def rank(self) -> ProcessRank:
        """This process's rank once :meth:`run` (or :meth:`process_rank`) has determined it;
        rank 0 of 1 before."""
        return self._rank if self._rank is not None else ProcessRank()

    def process_rank(self) -> ProcessRank:
        """This process's rank and the number of processes (determined once)."""
        if self._rank is None:
            trainer = self.fit_config.get("trainer") or {}
            if obviously_single(trainer, os.environ):
                self._rank = ProcessRank()
            else:
                # Lightning knows the rank (launcher variables, SLURM, torchrun) once a Trainer
                # exists, before it launches anything.
                self._rank = trainer_rank(_instantiate_cli(self._round_config(0, "fit")).trainer)
        return self._rank

    def as_callback(self, epochs_per_round: int) -> Any:
        """This loop's steps as a Lightning callback for one ``trainer.fit``
        (:class:`~oyster.selftrain.callback.SelfTrainingCallback`)."""
        from oyster.selftrain.callback import SelfTrainingCallback

        return SelfTrainingCallback(self, epochs_per_round)

    def _checkpoint(self, label: str) -> None:
        if not self.rank.is_zero:
            return
        if self.hook is not None:
            self.hook(label)
        if os.environ.get(KILL_ENV) == label:
            os.kill(os.getpid(), signal.SIGKILL)

    def run(self) -> list[dict[str, Any]]:
        """Run (or resume) every step, then write the report; returns the report's rows
        (:func:`oyster.selftrain.report.run_rows`; on ranks > 0 of a DDP run, ``[]``)."""
        steps = self.steps()
        if self.process_rank().is_zero:
            return self._lead(steps)
        return self._follow(steps)

    def _lead(self, steps: list[tuple[str, Callable[[], None]]]) -> list[dict[str, Any]]:
        """Rank 0 (or the only process): every step, the bookkeeping and the report."""
        import yaml

        config_yaml = yaml.safe_dump(self.config, sort_keys=False)
        rd = self.run_dir
        if rd.exists:
            first = next((name for name, _ in steps if not rd.done(name)), None)
            changed = rd.check_config(self.config, config_yaml, self.force_new_round, first)
            if changed and first is not None:
                # The first incomplete step restarts under the new config: drop its partial fit.
                remove(rd.partial_checkpoint(_round_of(first)).parent)
                print(f"oyster selftrain: config changed ({', '.join(changed[:10])}); "
                      f"continuing from {first}")
        else:
            # A run killed while creating its directory may have left only config.yaml.
            leftovers = [p for p in rd.root.iterdir() if not p.name.startswith(
                ("config.yaml", ".config.yaml", ".state.json"))] if rd.root.exists() else []
            if leftovers:
                raise DataError(f"run directory {str(rd.root)!r} exists, is not empty and has no "
                                "state.json: not a self-training run; choose another --run_dir")
            rd.initialise(self.config, config_yaml)
        clear_failure(rd.root)
        for k in rd.round_indices():  # leftovers of an interrupted attempt
            rd.clean_unfinished(k)
        for name, func in steps:
            if rd.done(name):
                continue
            k = _round_of(name)
            print(f"oyster selftrain: {name}")
            start = time.perf_counter()
            try:
                func()
            except BaseException as exc:
                if self.rank.world_size > 1:
                    write_failure(rd.root, name, exc)  # the other ranks stop waiting
                raise
            # Cleaned before the step is recorded: once it is, the other ranks go on to the next
            # step and may write into this round's staging folders.
            rd.clean_unfinished(k)
            rd.mark_done(name, seconds=time.perf_counter() - start,
                         processes=self.rank.world_size if self.collective(name) else None)
            self._checkpoint(name)
        from oyster.selftrain.report import write_run_report

        return write_run_report(rd.root, self.settings)

    def _follow(self, steps: list[tuple[str, Callable[[], None]]]) -> list[dict[str, Any]]:
        """A rank > 0: take part in the collective steps, wait for rank 0 after every step."""
        follower = StepFollower(self.run_dir)
        follower.wait_started()
        for name, func in steps:
            if follower.done(name):
                continue
            if self.collective(name):
                func()
            follower.wait_done(name)
        return []

    # -- data access -----------------------------------------------------------------------
    @property
    def source(self) -> Any:
        if self._source is None:
            from oyster.data.sources import SourceSpec, build_source

            spec = SourceSpec.coerce(_get(self.fit_config, "data.init_args.source"))
            self._source = build_source(spec)
        return self._source

    @property
    def gt(self) -> Any:
        if self._gt is None:
            from oyster.groundtruth import EvaluatedGroundTruth
            from oyster.selftrain.evaluate import GroundTruthCache

            rule = EvaluatedGroundTruth.coerce(_get(self.fit_config, "data.init_args.evaluated_gt"))
            self._gt = GroundTruthCache(self.source, rule)
        return self._gt

    def split_logs(self, split: str | None) -> list[str]:
        if split is None:
            return []
        if self._splits is None:
            return list(self.source.log_ids())
        if split not in self._splits:
            raise ConfigError(f"data.init_args.splits has no split {split!r}; splits: "
                              f"{sorted(self._splits)}")
        return list(self._splits[split])

    # -- steps -----------------------------------------------------------------------------
    def _seed_step(self) -> None:
        from oyster.labelstore import LabelStore
        from oyster.registry import LABELERS

        s = self.settings
        try:
            labeler = LABELERS.build(s.labeler, **s.labeler_params)
        except TypeError as exc:
            raise ConfigError(f"selftrain.labeler_params for {s.labeler!r}: {exc}") from exc
        rd = self.run_dir
        for split, final in ((self.train_split, rd.labels(0)),
                             (self.val_split, rd.round_dir(0) / "seed_val")):
            logs = self.split_logs(split)
            if not logs:
                continue
            with rd.staged(0, final) as tmp:
                store = LabelStore(tmp)
                for log_id in logs:
                    boxes = label_log(labeler, self.source, log_id)
                    store.write(log_id, boxes, timestamps_ns=self.source.timestamps(log_id),
                                round=0, source=s.labeler)

    def _refine_step(self, k: int) -> None:
        from oyster.labelstore import LabelStore

        s = self.settings
        rd = self.run_dir
        src = LabelStore(rd.labels(k))
        long_refine = s.refine_long(k)
        with rd.staged(k, rd.targets(k)) as tmp:
            dest = LabelStore(tmp)
            for log_id in self.split_logs(self.train_split):
                if not src.has(log_id):
                    raise DataError(f"{src.root}: no labels for training log {log_id!r}")
                meta = src.metadata(log_id)
                boxes = src.read(log_id)
                frames = np.asarray(meta["frame_indices"], dtype=np.int64)
                if s.canonical_boxes:
                    boxes = [canonical_boxes(b) for b in boxes]
                if s.persistence_filter and k >= 1:
                    boxes = persistence_filter(self.source, log_id, frames, boxes,
                                               s.labeler_params, s.persistence_threshold)
                if s.tracking:
                    from oyster.refine import refine_log

                    poses = np.asarray(self.source.poses(log_id), dtype=np.float64)[frames]
                    boxes = refine_log(boxes, poses, tracker=s.tracker,
                                       short_filter=s.short_filter, long_refine=long_refine,
                                       q=s.q, percentile=s.percentile, log_id=log_id)
                dest.write(log_id, boxes, timestamps_ns=meta.get("timestamps_ns"),
                           frame_indices=frames, round=k,
                           source=f"{meta.get('source') or 'labels'}+refine")

    def _round_config(self, k: int, step: str) -> dict[str, Any]:
        cfg = copy.deepcopy(self.fit_config)
        seed = step_seed(self.seed, k, step)
        cfg["seed_everything"] = seed
        _set(cfg, "data.init_args.seed", seed)
        _set(cfg, "model.init_args.target_seed", seed)
        _set(cfg, "trainer.enable_checkpointing", False)
        _set(cfg, "trainer.logger", False)
        _set(cfg, "trainer.default_root_dir", str(self.run_dir.round_dir(k)))
        return cfg

    def _fit_step(self, k: int) -> None:
        import torch

        s = self.settings
        rd = self.run_dir
        cfg = self._round_config(k, "fit")
        _set(cfg, "data.init_args.labels", str(rd.targets(k)))
        # No validation inside the fit: the eval step scores every round on the validation logs
        # once, after training (validating each epoch would cost a full pass per epoch).
        _set(cfg, "trainer.limit_val_batches", 0)
        _set(cfg, "trainer.num_sanity_val_steps", 0)
        if s.ray_drop is not None:
            _set(cfg, "data.init_args.ray_drop.enabled", bool(s.ray_drop))
        region = initial_region(self.grid_region, s.initial_range) if k == 0 else None
        _set(cfg, "data.init_args.train_region",
             None if region is None or region == self.grid_region else
             {"x_min": region.x_min, "x_max": region.x_max, "y_min": region.y_min,
              "y_max": region.y_max})
        cli = _instantiate_cli(cfg)
        model, dm, trainer = cli.model, cli.datamodule, cli.trainer
        partial = rd.partial_checkpoint(k)
        ckpt_path = str(partial) if partial.is_file() else None
        if ckpt_path is None and k > 0 and s.init == "finetune":
            state = torch.load(rd.checkpoint(k - 1), map_location="cpu", weights_only=True)
            model.load_state_dict(state["state_dict"])
        trainer.callbacks.append(EpochCheckpoint(partial, lambda e: self._checkpoint(
            f"round_{k}/fit/epoch_{e}")))
        trainer.fit(model, datamodule=dm, ckpt_path=ckpt_path)
        final = rd.checkpoint(k)
        final.parent.mkdir(parents=True, exist_ok=True)
        tmp = final.with_name(f".{final.name}.tmp")
        trainer.save_checkpoint(tmp)  # under DDP: rank 0 writes, every rank waits for it
        if trainer.is_global_zero:
            os.replace(tmp, final)
            remove(partial.parent)

    def _predict(self, k: int, step: str, split: str, final: Path, threshold: float,
                 label_round: int) -> None:
        """Detect on ``split`` with round ``k``'s detector → the label store ``final``.

        Collective: under DDP every rank writes the files of its own logs into one staging
        folder, and rank 0 moves it into place once all have written."""
        import torch

        out = self.run_dir.shared_stage(k, final)
        cfg = self._round_config(k, step)
        _set(cfg, "data.init_args.labels", None)
        _set(cfg, "data.init_args.predict_split", split)
        _set(cfg, "prediction.output_dir", str(out))
        _set(cfg, "prediction.score_threshold", float(threshold))
        _set(cfg, "prediction.round", label_round)
        _set(cfg, "prediction.source", "detector")
        cli = _instantiate_cli(cfg)
        state = torch.load(self.run_dir.checkpoint(k), map_location="cpu", weights_only=True)
        cli.model.load_state_dict(state["state_dict"])
        # Under DDP each rank writes the files of its own logs; the writer's teardown waits
        # until every rank's files exist.
        cli.trainer.predict(cli.model, datamodule=cli.datamodule, return_predictions=False)
        if self.rank.is_zero:
            self.complete_store(out, split, label_round)
            self.run_dir.commit(out, final)

    def complete_store(self, out: Path, split: str, label_round: int) -> None:
        """Give every log of ``split`` a file in the store at ``out`` (empty frames for a log
        the predictor wrote nothing for: a missing file would read as "no labels")."""
        from oyster.labelstore import LabelStore

        store = LabelStore(out)
        for log_id in self.split_logs(split):
            if not store.has(log_id):
                n = self.source.num_frames(log_id)
                store.write(log_id, [Boxes.empty()] * n,
                            timestamps_ns=self.source.timestamps(log_id), round=label_round,
                            source="detector")

    def _predict_step(self, k: int) -> None:
        self._predict(k, "predict", self.train_split, self.run_dir.labels(k + 1),
                      self.settings.score_threshold, k + 1)

    def _eval_step(self, k: int, detector: bool = True) -> None:
        from oyster.selftrain.evaluate import evaluate_store

        rd = self.run_dir
        s = self.settings
        metrics: dict[str, Any] = {"round": k}
        val_logs = self.split_logs(self.val_split)
        train_logs = self.split_logs(self.train_split)
        if detector and val_logs:  # collective: every rank predicts its share
            self._predict(k, "eval", self.val_split, rd.round_dir(k) / "val_detections", 0.0, k)
        if not self.rank.is_zero:
            return  # the metrics and pictures are rank 0's
        has_val_gt = self.gt.has_gt(val_logs)
        if detector and val_logs:
            if has_val_gt:
                metrics["detector_val"] = evaluate_store(
                    str(rd.round_dir(k) / "val_detections"), val_logs, self.gt, self.grid_region)
        if k == 0 and val_logs and has_val_gt and (rd.round_dir(0) / "seed_val").is_dir():
            metrics["seed_val"] = evaluate_store(str(rd.round_dir(0) / "seed_val"), val_logs,
                                                 self.gt, self.grid_region)
        if s.eval_labels and self.gt.has_gt(train_logs):
            metrics["labels_train"] = evaluate_store(str(rd.labels(k)), train_logs, self.gt,
                                                     self.grid_region)
            if detector and rd.targets(k).is_dir():
                metrics["targets_train"] = evaluate_store(str(rd.targets(k)), train_logs,
                                                          self.gt, self.grid_region)
        if s.bev_pictures > 0:
            with rd.staged(k, rd.round_dir(k) / "bev") as tmp:
                self._pictures(k, tmp, detector)
        atomic_write_json(rd.metrics(k), metrics)

    def _pictures(self, k: int, out: Path, detector: bool) -> None:
        from oyster.labelstore import LabelStore
        from oyster.viz import bev_figure, save_figure

        rd = self.run_dir
        n = self.settings.bev_pictures
        jobs: list[tuple[str, str, Path]] = []
        val_logs = self.split_logs(self.val_split)
        train_logs = self.split_logs(self.train_split)
        if detector and val_logs:
            jobs.append(("val detections", val_logs[0], rd.round_dir(k) / "val_detections"))
        if train_logs:
            jobs.append(("labels", train_logs[0], rd.labels(k)))
        for what, log_id, store_dir in jobs:
            store = LabelStore(store_dir)
            if not store.has(log_id):
                continue
            indices = [int(i) for i in store.metadata(log_id)["frame_indices"]]
            per_frame = dict(zip(indices, store.read(log_id), strict=True))
            picks = np.unique(np.linspace(0, len(indices) - 1, n).round().astype(int))
            for p in picks:
                i = indices[int(p)]
                frame = self.source.frame(log_id, i)
                dets = per_frame[i]
                if what == "val detections" and len(dets):
                    dets = dets[dets.score >= self.settings.score_threshold]
                fig = bev_figure(frame.points, detections=dets, ground_truth=frame.gt,
                                 region=self.grid_region,
                                 title=f"round {k} {what}: {log_id} frame {i}")
                save_figure(fig, out / f"{what.replace(' ', '_')}_{log_id}_{i:04d}.png", dpi=80)


# -- pieces ---------------------------------------------------------------------------------
def label_log(labeler: Any, source: Any, log_id: str) -> list[Boxes]:
    """Seed boxes of every frame of one log.

    A labeler with a ``label_log(source, log_id)`` method (one that needs several frames, such as
    PP-score) labels the whole log at once; otherwise it is called on each frame.
    """
    from tqdm import tqdm

    if hasattr(labeler, "label_log"):
        import inspect

        # A whole-log labeler shows its own progress bar when it can (pp_score: ~1 s a frame).
        if "progress" in inspect.signature(labeler.label_log).parameters:
            return list(labeler.label_log(source, log_id, progress=True))
        return list(labeler.label_log(source, log_id))
    n = source.num_frames(log_id)
    return [labeler(source.frame(log_id, i))
            for i in tqdm(range(n), desc=f"seed labels {log_id}", unit="frame", leave=False)]


def persistence_filter(source: Any, log_id: str, frames: np.ndarray, boxes: list[Boxes],
                       labeler_params: Mapping[str, Any],
                       threshold: float | None = None) -> list[Boxes]:
    """MODEST's filter: drop boxes whose points are persistent (median PP score > threshold).

    The PP scores are the ``pp_score`` labeler's (same window, radius and ground removal, from
    ``labeler_params``); ``threshold`` defaults to its ``max_cluster_score`` (0.7), the same cut
    that drops persistent clusters from its seed labels. Boxes without points are kept.

    Args:
        frames: ``(T,)`` frame indices of ``boxes`` (one ``Boxes`` per frame, ego frame).
    """
    from oyster.labelers.pp_score import PPScoreLabeler

    params = {k: v for k, v in labeler_params.items()
              if k in PPScoreLabeler.__init__.__code__.co_varnames}
    pp = PPScoreLabeler(**params)
    cut = pp.max_cluster_score if threshold is None else float(threshold)
    n = source.num_frames(log_id)
    cache: dict[int, tuple[np.ndarray, Any, np.ndarray]] = {}

    def prepared(i: int) -> tuple[np.ndarray, Any, np.ndarray]:
        if i not in cache:
            f = source.frame(log_id, i)
            cache[i] = (*pp.non_ground(f), f.pose)
            for old in [j for j in cache if j < i - pp.window]:
                del cache[old]
        return cache[i]

    from tqdm import tqdm

    out = []
    for i, b in tqdm(list(zip(frames.tolist(), boxes, strict=True)),
                     desc=f"persistence filter {log_id}", unit="frame", leave=False):
        if not len(b):
            out.append(b)
            continue
        window = pp.window_indices(int(i), list(range(n)))
        pts, _, pose = prepared(int(i))
        context = [prepared(j) for j in window if j != i]
        scores = pp.scores(pts, pose, context) if context else np.zeros(len(pts))
        inside = points_in_boxes(pts[:, :2], b.bev)  # (M, B) bool (oyster.geometry)
        counts = inside.sum(axis=0)
        # Median of each box's point scores: NaN outside the box, nanmedian per column.
        vals = np.where(inside, scores[:, None], np.nan)
        med = np.zeros(len(b))
        has = counts > 0
        if has.any():
            med[has] = np.nanmedian(vals[:, has], axis=0)
        out.append(b[med <= cut])
    return out


def canonical_boxes(boxes: Boxes) -> Boxes:
    """The same rectangles with ``l >= w``: where ``l < w`` the sides swap and yaw turns by 90°."""
    if not len(boxes):
        return boxes
    bev = boxes.bev.astype(np.float64)
    swap = bev[:, 2] < bev[:, 3]
    if not swap.any():
        return boxes
    bev[swap, 2], bev[swap, 3] = bev[swap, 3], bev[swap, 2].copy()
    bev[swap, 4] += np.pi / 2  # wrapped to [-pi, pi) by Boxes
    return boxes.with_bev(bev)


class EpochCheckpoint(Callback):
    """Save the whole training state at the end of every training epoch, atomically, to one path.

    ``trainer.fit(ckpt_path=path)`` then resumes a killed fit at the start of the next epoch.
    """

    def __init__(self, path: Path, on_saved: Callable[[int], None] | None = None) -> None:
        super().__init__()
        self.path = Path(path)
        self.on_saved = on_saved

    def on_train_epoch_end(self, trainer: Any, pl_module: Any) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(f".{self.path.name}.tmp")
        trainer.save_checkpoint(tmp)  # under DDP: rank 0 writes, every rank waits for it
        if not trainer.is_global_zero:
            return
        os.replace(tmp, self.path)
        if self.on_saved is not None:
            self.on_saved(int(trainer.current_epoch))
