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
                      ``round_{k+1}/labels`` (with ``ignore_from``, also the band below, ignored)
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
import shutil
import signal
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from oyster.errors import ConfigError, DataError
from oyster.selftrain import steps
from oyster.selftrain.config import full_config, get_path, instantiate_cli, resolve_config
from oyster.selftrain.ranks import (
    ProcessRank,
    StepFollower,
    clear_failure,
    obviously_single,
    trainer_rank,
    write_failure,
)
from oyster.selftrain.seed_reuse import seed_inputs, seed_label_donor
from oyster.selftrain.settings import SelfTrainSettings
from oyster.selftrain.state import RunDir, atomic_write_json, remove
from oyster.selftrain.steps import StepName
from oyster.structures import Region

# Test hook: ``OYSTER_SELFTRAIN_KILL_AT=round_1/fit/epoch_0`` SIGKILLs the process at that point
# (after the named step or epoch checkpoint is durable), to test resumption with a real kill.
KILL_ENV = "OYSTER_SELFTRAIN_KILL_AT"

Hook = Callable[[str], None]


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
        overrides: ``oyster fit``-style options on top of the config (``["--selftrain.q", "4",
            "--trainer.devices", "2"]``), checked by the same parser.
        cache_dir: where results that change no number are kept between steps and runs (the
            PP scores of :mod:`oyster.labelers.score_cache`); default ``run_dir/cache``.
            ``oyster experiments`` gives every run of a suite the same one.
        seed_labels_from: other run directories (or one) whose seed labels to copy instead of
            labelling again: the first whose ``round_0/seed`` is complete and that labelled the
            same data with the same labeler and parameters
            (:func:`oyster.selftrain.seed_reuse.seed_inputs`); none such: this run labels.
            ``oyster experiments`` passes the suite's earlier runs: seed labels do not depend on
            the run seed, and the ablation's runs share one labeler.
    """

    def __init__(
        self,
        config: Mapping[str, Any],
        run_dir: str | os.PathLike[str],
        settings: SelfTrainSettings | Mapping[str, Any] | None = None,
        force_new_round: bool = False,
        hook: Hook | None = None,
        overrides: Sequence[str] = (),
        cache_dir: str | os.PathLike[str] | None = None,
        seed_labels_from: str | os.PathLike[str] | Sequence[str | os.PathLike[str]] = (),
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
        self.fit_config, self.settings = resolve_config(base, overrides)
        self.config = full_config(self.fit_config, self.settings)
        self.run_dir = RunDir(run_dir)
        self.force_new_round = force_new_round
        self.hook = hook
        self.cache_dir = Path(cache_dir) if cache_dir is not None else self.run_dir.root / "cache"
        self.seed_labels_from = ([Path(seed_labels_from)]
                                 if isinstance(seed_labels_from, (str, os.PathLike))
                                 else [Path(p) for p in seed_labels_from])
        self.seed = int(self.fit_config["seed_everything"])
        self._source: Any = None
        self._gt: Any = None
        self.grid_region = Region.coerce(get_path(self.fit_config, "data.init_args.grid.region"))
        splits = get_path(self.fit_config, "data.init_args.splits")
        self.train_split = get_path(self.fit_config, "data.init_args.train_split")
        self.val_split = get_path(self.fit_config, "data.init_args.val_split")
        if self.train_split is None:
            raise ConfigError("selftrain needs data.init_args.train_split (the logs to label)")
        self._splits = splits
        self._rank: ProcessRank | None = None  # determined by process_rank()

    # -- bookkeeping -----------------------------------------------------------------------
    def steps(self) -> list[tuple[str, Callable[[], None]]]:
        """Every step of the run, in order: ``(name, function)``."""
        out: list[tuple[str, Callable[[], None]]] = [(str(StepName(0, "seed")), self.seed_step)]
        for k in range(self.settings.rounds + 1):
            out += [
                (str(StepName(k, "refine")), lambda k=k: self.refine_step(k)),
                (str(StepName(k, "fit")), lambda k=k: self.fit_step(k)),
                (str(StepName(k, "predict")), lambda k=k: self.predict_step(k)),
                (str(StepName(k, "eval")), lambda k=k: self.eval_step(k)),
            ]
        n = self.settings.rounds + 1
        out.append((str(StepName(n, "eval")), lambda: self.eval_step(n, detector=False)))
        return out

    def collective(self, step: str) -> bool:
        """Whether ``step`` runs a Trainer stage in every process (fit, predict, the detector
        half of eval) rather than on rank 0 alone."""
        name = StepName.parse(step)
        return name.kind in ("fit", "predict") or (name.kind == "eval"
                                                    and name.round <= self.settings.rounds)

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
                self._rank = trainer_rank(instantiate_cli(self.round_config(0, "fit")).trainer)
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
                remove(rd.partial_checkpoint(StepName.parse(first).round).parent)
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
        self.warn_without_validation()
        for name, func in steps:
            if rd.done(name):
                missing = self.missing_outputs(name)
                if not missing:
                    continue
                print(f"oyster selftrain: warning: {name} is recorded complete but its output "
                      f"{str(missing[0])!r} is missing"
                      f"{f' (and {len(missing) - 1} more)' if len(missing) > 1 else ''}: "
                      "redoing the step", file=sys.stderr)
                rd.unmark(name)
            k = StepName.parse(name).round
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
            # Rank 0 redoes a recorded step whose output has gone (missing_outputs): so do we.
            if follower.done(name) and not (self.collective(name) and self.missing_outputs(name)):
                continue
            if self.collective(name):
                func()
            follower.wait_done(name)
        return []

    def missing_outputs(self, step: str) -> list[Path]:
        """The outputs of ``step`` that are not on disk (``[]``: all there).

        A step is recorded complete only once its outputs are in place, so a missing one was
        deleted since (by hand, a cleanup script): the step must be redone rather than skipped.
        A label store counts as present when every log of its split has a file.
        """
        from oyster.labelstore import LabelStore

        name = StepName.parse(step)
        k, rd = name.round, self.run_dir
        stores: list[tuple[Path, str | None]] = []
        files: list[Path] = []
        if name.kind == "seed":
            stores += [(rd.labels(0), self.train_split), (rd.round_dir(0) / "seed_val",
                                                          self.val_split)]
        elif name.kind == "refine":
            stores.append((rd.targets(k), self.train_split))
        elif name.kind == "fit":
            files.append(rd.checkpoint(k))
        elif name.kind == "predict":
            stores.append((rd.labels(k + 1), self.train_split))
        elif name.kind == "eval":
            files.append(rd.metrics(k))
            if k <= self.settings.rounds:
                stores.append((rd.round_dir(k) / "val_detections", self.val_split))
        missing = [p for p in files if not p.is_file()]
        for root, split in stores:
            logs = self.split_logs(split)
            if not logs:
                continue
            store = LabelStore(root)
            missing += [store.path(log) for log in logs if not store.has(log)]
        return missing

    def warn_without_validation(self) -> None:
        """Warn on stderr, before any work, when the validation split is empty or missing: the
        run then trains every round but reports no detector metric."""
        if self.split_logs(self.val_split):
            return
        what = ("no data.init_args.val_split is set" if self.val_split is None
                else f"the validation split {self.val_split!r} has no logs")
        print(f"oyster selftrain: warning: {what}: the run trains every round but reports no "
              "detector metric (set data.init_args.val_split to a split of logs with ground "
              "truth)", file=sys.stderr)

    # -- data access -----------------------------------------------------------------------
    @property
    def source(self) -> Any:
        if self._source is None:
            from oyster.data.sources import SourceSpec, build_source

            spec = SourceSpec.coerce(get_path(self.fit_config, "data.init_args.source"))
            self._source = build_source(spec)
        return self._source

    @property
    def gt(self) -> Any:
        if self._gt is None:
            from oyster.groundtruth import EvaluatedGroundTruth
            from oyster.selftrain.evaluate import GroundTruthCache

            rule = EvaluatedGroundTruth.coerce(
                get_path(self.fit_config, "data.init_args.evaluated_gt"))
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

    # -- steps (bodies in oyster.selftrain.steps) --------------------------------------------
    def seed_step(self) -> None:
        """``round_0/seed``: the seed labeler over the training logs → ``round_0/labels``, and
        over the validation logs → ``round_0/seed_val``."""
        from oyster.registry import LABELERS

        s = self.settings
        rd = self.run_dir
        outputs = [(split, final) for split, final in (
            (self.train_split, rd.labels(0)), (self.val_split, rd.round_dir(0) / "seed_val"))
            if self.split_logs(split)]
        donor = self.seed_label_donor([final for _, final in outputs])
        if donor is not None:
            print(f"oyster selftrain: round_0/seed: the seed labels of {str(donor)!r} (same "
                  "data, labeler and parameters)")
            for _, final in outputs:
                with rd.staged(0, final) as tmp:
                    shutil.copytree(donor / final.relative_to(rd.root), tmp, dirs_exist_ok=True)
            return
        labeler = LABELERS.build(s.labeler, **s.labeler_params)
        if getattr(labeler, "score_cache", False) is None:  # pp_score: keep the scores
            labeler.score_cache = self.score_cache()
        for split, final in outputs:
            with rd.staged(0, final) as tmp:
                steps.seed_labels(labeler, self.source, self.split_logs(split), tmp,
                                  name=s.labeler)

    def score_cache(self) -> Any:
        """The run's PP-score cache (:class:`oyster.labelers.score_cache.ScoreCache`) under
        ``cache_dir``, keyed by the data source's config too."""
        from oyster.labelers.score_cache import ScoreCache

        return ScoreCache(self.cache_dir / "pp_scores",
                          context={"source": seed_inputs(self.config)["source"]})

    def seed_label_donor(self, outputs: Sequence[Path]) -> Path | None:
        """The first of ``seed_labels_from`` that can give this run its seed labels
        (:func:`oyster.selftrain.seed_reuse.seed_label_donor`), or None."""
        return seed_label_donor(self.seed_labels_from, self.run_dir.root, self.config, outputs)

    def refine_options(self, k: int) -> steps.RefineOptions:
        """What round ``k``'s refine step does, from the settings and the schedule."""
        s = self.settings
        return steps.RefineOptions(
            canonical=s.canonical_boxes, persistence=s.persistence_filter and k >= 1,
            labeler_params=dict(s.labeler_params), persistence_threshold=s.persistence_threshold,
            score_cache=self.score_cache() if s.persistence_filter and k >= 1 else None,
            tracking=s.tracking, tracker=s.tracker, tracker_params=dict(s.tracker_params),
            fill_missed=s.fill_missed,
            short_filter=s.short_filter, long_refine=s.refine_long(k), q=s.q,
            percentile=s.percentile, refiners=list(s.refiners))

    def refine_step(self, k: int) -> None:
        """``round_k/refine``: ``round_k/labels`` → ``round_k/targets``."""
        rd = self.run_dir
        with rd.staged(k, rd.targets(k)) as tmp:
            steps.refine_labels(self.source, rd.labels(k), tmp, self.split_logs(self.train_split),
                                self.refine_options(k), round_index=k)

    def round_config(self, k: int, step: str) -> dict[str, Any]:
        """The fit config of round ``k``'s ``step`` (``steps.round_config``)."""
        return steps.round_config(self.fit_config, self.seed, k, step, self.run_dir.round_dir(k))

    def fit_step(self, k: int) -> None:
        """``round_k/fit``: train on ``round_k/targets`` (round 0: the initial range)."""
        s = self.settings
        rd = self.run_dir
        region = (steps.initial_region(self.grid_region, s.initial_range) if k == 0
                  else None)
        init_from = rd.checkpoint(k - 1) if k > 0 and s.init == "finetune" else None
        steps.fit_round(self.round_config(k, "fit"), rd.targets(k), rd.partial_checkpoint(k),
                        rd.checkpoint(k), region, self.grid_region, ray_drop=s.ray_drop,
                        init_from=init_from,
                        on_epoch=lambda e: self._checkpoint(f"round_{k}/fit/epoch_{e}"))

    def _predict(self, k: int, step: str, split: str, final: Path, threshold: float,
                 label_round: int, ignore_from: float | None = None) -> None:
        """Detect on ``split`` with round ``k``'s detector → the label store ``final``.

        Collective: under DDP every rank writes the files of its own logs into one staging
        folder, and rank 0 moves it into place once all have written."""
        out = self.run_dir.shared_stage(k, final)
        steps.predict_round(self.round_config(k, step), self.run_dir.checkpoint(k), out, split,
                            threshold, label_round, ignore_from)
        if self.rank.is_zero:
            self.complete_store(out, split, label_round)
            self.run_dir.commit(out, final)

    def complete_store(self, out: Path, split: str, label_round: int) -> None:
        """Give every log of ``split`` a file in the store at ``out``
        (:func:`~oyster.selftrain.steps.complete_store`)."""
        steps.complete_store(out, self.source, self.split_logs(split), label_round)

    def predict_step(self, k: int) -> None:
        """``round_k/predict``: detect on the training logs → ``round_{k+1}/labels``."""
        self._predict(k, "predict", self.train_split, self.run_dir.labels(k + 1),
                      self.settings.score_threshold, k + 1, self.settings.ignore_from)

    def eval_step(self, k: int, detector: bool = True) -> None:
        """``round_k/eval``: the detector on the validation logs, metrics of the round's labels,
        pictures → ``round_k/metrics.json``."""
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
                    str(rd.round_dir(k) / "val_detections"), val_logs, self.gt, self.grid_region,
                    box_errors=True)
        if k == 0 and val_logs and has_val_gt and (rd.round_dir(0) / "seed_val").is_dir():
            metrics["seed_val"] = evaluate_store(str(rd.round_dir(0) / "seed_val"), val_logs,
                                                 self.gt, self.grid_region, box_errors=True)
        if s.eval_labels and self.gt.has_gt(train_logs):
            metrics["labels_train"] = evaluate_store(str(rd.labels(k)), train_logs, self.gt,
                                                     self.grid_region, box_errors=True)
            if detector and rd.targets(k).is_dir():
                metrics["targets_train"] = evaluate_store(str(rd.targets(k)), train_logs,
                                                          self.gt, self.grid_region,
                                                          box_errors=True)
        if s.bev_pictures > 0:
            with rd.staged(k, rd.round_dir(k) / "bev") as tmp:
                self._pictures(k, tmp, detector)
        atomic_write_json(rd.metrics(k), metrics)

    def _pictures(self, k: int, out: Path, detector: bool) -> None:
        """BEV pictures of round ``k``: the first validation log's detections, the first
        training log's labels (:func:`~oyster.selftrain.evaluate.round_pictures`)."""
        from oyster.selftrain.evaluate import round_pictures

        rd = self.run_dir
        jobs: list[tuple[str, str, Path]] = []
        val_logs = self.split_logs(self.val_split)
        train_logs = self.split_logs(self.train_split)
        if detector and val_logs:
            jobs.append(("val detections", val_logs[0], rd.round_dir(k) / "val_detections"))
        if train_logs:
            jobs.append(("labels", train_logs[0], rd.labels(k)))
        round_pictures(out, jobs, self.source, k, self.settings.bev_pictures,
                       self.grid_region, self.settings.score_threshold)
