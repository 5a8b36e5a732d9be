"""What a self-training run does: :class:`SelfTrainSettings`, and the paper's presets.

The detector, data and trainer come from the same LightningCLI config as ``oyster fit``; these
settings add the loop around it. They live under the config's top-level ``selftrain:`` key (or come
from ``--preset`` / command-line flags), and are checked like every other config value: unknown keys
and wrong types are :class:`~oyster.ConfigError`.

Rounds are counted as in the paper: round 0 is the initial training on the seed labels
(bootstrapping), rounds 1..``rounds`` are the *self-training* rounds after it. PandaSet's main
result uses ``rounds=3`` with long-tracklet refinement only in the last round; AV2's uses
``rounds=2`` with refinement in every round.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

from oyster.errors import ConfigError

LongRefineSchedule = Literal["every", "last", "never"]
InitMode = Literal["finetune", "scratch"]


@dataclass(frozen=True)
class SelfTrainSettings:
    """The self-training loop's own settings (everything else is the ``fit`` config).

    Args:
        rounds: self-training rounds after the initial training (round 0). 0 = initial training
            only (the "+ init-train" baselines, ablations M1-M4).
        labeler: registered seed labeler (``LABELERS``): ``dbscan`` or ``pp_score``.
        labeler_params: keyword arguments of the labeler (paper defaults when empty).
        initial_range: the initial training range X in metres (the ablations' "ITR"): round 0
            trains on x in [x0, x0 + X], |y| <= X / 2 (the paper's near range for X = 40),
            intersected with the grid's region. None = the grid's full region (M1).
        ray_drop: ray dropping while training (every round). None = as ``data.ray_drop`` says.
        tracking: track the pseudo-labels (both directions) before training. False skips
            tracking, short-tracklet filtering and refinement (the DBSCAN + self-train and MODEST
            baselines train on thresholded outputs directly).
        short_filter: ignore boxes with temporal consistency m̃ < ``q`` (SRef).
        long_refine: long-tracklet refinement schedule over rounds 1..``rounds`` (LRef):
            ``every`` round, the ``last`` one only, or ``never``. Round 0 never refines (the
            paper's schedules; the seed boxes are clustering boxes).
        q: temporal consistency threshold (6).
        percentile: size percentile r of long-tracklet refinement (100 PandaSet, 95 AV2).
        tracker: registered tracker (``TRACKERS``: ``greedy``, the paper's, or ``hungarian``).
        tracker_params: keyword arguments of the tracker (its defaults, the paper's, when empty).
        fill_missed: add the boxes the forward tracklets extrapolated over missed detections to
            the pseudo-labels before filtering and refining (the paper's "with unsupervised
            tracking, we fill in missed detections", Fig. 3). Off by default: the paper's
            equations refine the existing labels; ``docs/selftrain.md`` has the measurement.
        refiners: more registered refiners (``REFINERS``) run after the short-tracklet filter
            and the long-tracklet refinement, in order, each ``{name: NAME, params: {...}}``:
            a refiner takes one log's ``Boxes`` per frame (with ``track_id`` and
            ``consistency``) and returns them (:class:`oyster.protocols.Refiner`).
        score_threshold: detector outputs scoring at least this become the next round's labels
            (0.4, after NMS).
        ignore_from: None (the default, the paper) or a score below ``score_threshold``: the
            next round's labels also hold the outputs scoring in ``[ignore_from,
            score_threshold)``, flagged ``ignore``. They take no part in tracking or refinement,
            and training treats their pixels as neither positive nor negative, instead of as
            background. Not the paper's; ``docs/selftrain.md`` has the measurement.
        canonical_boxes: before tracking, write every box with ``l >= w`` (swap the sides and
            turn the heading by 90° where ``l < w``: the same rectangle). The detector regresses
            ``(l, w, yaw)`` freely and many of its boxes come out with ``l < w``. The long-tracklet
            refinement no longer depends on it: it puts a track's boxes in one shared set of axes
            first (``oyster.refine.track_sides``). Off by default.
        init: ``finetune`` (round k starts from round k-1's weights, new optimiser; the
            default) or ``scratch`` (fresh weights every round, each with its own labels' size
            prior). Before the detector's size prior fresh weights removed the round 1-2 loss
            and ended lower after the long refinement; with it both lose in rounds 1-2
            (``docs/selftrain.md``).
        persistence_filter: drop pseudo-labels of rounds >= 1 whose points are persistent
            (PP-score filter of MODEST); needs the ``pp_score`` labeler's persistence scores.
        persistence_threshold: boxes whose points' PP scores have their 20th percentile (the
            labeler's ``persistence_percentile``, MODEST's rule) above this are dropped; None =
            the ``pp_score`` labeler's ``max_cluster_score`` (0.7).
        eval_labels: evaluate each round's pseudo-labels against the ground truth of the training
            logs (when the source has ground truth).
        bev_pictures: BEV pictures per round (val frames with detections and ground truth).
    """

    rounds: int = 3
    labeler: str = "dbscan"
    labeler_params: dict[str, Any] = field(default_factory=dict)
    initial_range: float | None = 40.0
    ray_drop: bool | None = True
    tracking: bool = True
    short_filter: bool = True
    long_refine: LongRefineSchedule = "last"
    q: float = 6.0
    percentile: float = 100.0
    tracker: str = "greedy"
    tracker_params: dict[str, Any] = field(default_factory=dict)
    fill_missed: bool = False
    refiners: list[dict[str, Any]] = field(default_factory=list)
    score_threshold: float = 0.4
    ignore_from: float | None = None
    canonical_boxes: bool = False
    init: InitMode = "finetune"
    persistence_filter: bool = False
    persistence_threshold: float | None = None
    eval_labels: bool = True
    bev_pictures: int = 2

    def __post_init__(self) -> None:
        if self.rounds < 0:
            raise ConfigError(f"selftrain.rounds must be >= 0, got {self.rounds}")
        if self.long_refine not in ("every", "last", "never"):
            raise ConfigError("selftrain.long_refine must be 'every', 'last' or 'never', got "
                              f"{self.long_refine!r}")
        if self.init not in ("finetune", "scratch"):
            raise ConfigError(f"selftrain.init must be 'finetune' or 'scratch', got {self.init!r}")
        if not 0.0 <= self.score_threshold <= 1.0:
            raise ConfigError(f"selftrain.score_threshold must be in [0, 1], got "
                              f"{self.score_threshold}")
        if self.ignore_from is not None and not 0.0 <= self.ignore_from <= self.score_threshold:
            raise ConfigError(f"selftrain.ignore_from must be in [0, score_threshold = "
                              f"{self.score_threshold:g}] or null, got {self.ignore_from}")
        if self.initial_range is not None and self.initial_range <= 0:
            raise ConfigError(f"selftrain.initial_range must be > 0 (metres) or null, got "
                              f"{self.initial_range}")
        if not 0.0 <= self.percentile <= 100.0:
            raise ConfigError(f"selftrain.percentile must be in [0, 100], got {self.percentile}")
        for i, item in enumerate(self.refiners):
            if (not isinstance(item, Mapping) or not isinstance(item.get("name"), str)
                    or set(item) - {"name", "params"}
                    or not isinstance(item.get("params", {}), Mapping)):
                raise ConfigError(f"selftrain.refiners[{i}] must be {{name: REFINER, params: "
                                  f"{{...}}}}, got {item!r}")

    # -- schedule ------------------------------------------------------------------------------
    def refine_long(self, round_index: int) -> bool:
        """Whether round ``round_index``'s training labels get long-tracklet refinement."""
        if not self.tracking or round_index == 0 or self.long_refine == "never":
            return False
        return self.long_refine == "every" or round_index == self.rounds

    def replace(self, **changes: Any) -> SelfTrainSettings:
        return coerce_settings({**self.to_dict(), **changes})

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


_FIELDS = {f.name: f for f in dataclasses.fields(SelfTrainSettings)}


def coerce_settings(value: SelfTrainSettings | Mapping[str, Any] | None,
                    where: str = "selftrain") -> SelfTrainSettings:
    """Settings from a mapping, checked by the same jsonargparse schema as the config file's
    ``selftrain:`` section: unknown keys and wrong types raise ``ConfigError`` naming the key."""
    if value is None:
        return SelfTrainSettings()
    if isinstance(value, SelfTrainSettings):
        return value
    if not isinstance(value, Mapping):
        raise ConfigError(f"config key {where!r} must be a mapping, got {value!r}")
    _check_keys_and_strings(value, where)
    from jsonargparse import ArgumentParser

    parser = ArgumentParser(exit_on_error=False)
    parser.add_class_arguments(SelfTrainSettings, where, instantiate=False)
    try:
        ns = parser.parse_object({where: dict(value)})
    except argparse.ArgumentError as exc:  # what jsonargparse raises for a bad key or value
        raise ConfigError(f"config key {where!r}: {_first_line(exc)}") from None
    return SelfTrainSettings(**ns[where].as_dict())


def _check_keys_and_strings(value: Mapping[str, Any], where: str) -> None:
    """What the schema's parser lets through but a config mapping should not have: an unknown key
    (named with the closest known one) and a string where the setting is a number or a bool (a
    quoted ``rounds: "3"`` in YAML; on the command line every value is text, so this applies to
    mappings only)."""
    import difflib
    import typing

    unknown = sorted(set(value) - set(_FIELDS))
    if unknown:
        hints = [f"{k!r} (did you mean {c[0]!r}?)" if (c := difflib.get_close_matches(
            k, list(_FIELDS), n=1)) else repr(k) for k in unknown]
        raise ConfigError(f"config key {where!r}: unknown key(s) {', '.join(hints)}; known keys: "
                          f"{', '.join(_FIELDS)}")
    hints = typing.get_type_hints(SelfTrainSettings)
    for key, raw in value.items():
        allowed = typing.get_args(hints[key]) or (hints[key],)
        if isinstance(raw, str) and str not in allowed and typing.get_origin(hints[key]) is not \
                typing.Literal:
            raise ConfigError(f"config key '{where}.{key}': expected a {hints[key]}, got the "
                              f"string {raw!r}")


def _first_line(exc: BaseException) -> str:
    """jsonargparse's message without its indented detail lines, unknown keys named first."""
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    return " ".join(lines[:2]) if lines else type(exc).__name__


# Presets: the paper's schedules. Each round fine-tunes the previous round's detector (the default
# ``init: finetune``: the best final round over 3 seeds, docs/selftrain.md); ``init: scratch``,
# which removes the rounds 1-2 loss, is one flag away.
PRESETS: dict[str, dict[str, Any]] = {
    # PandaSet: 3 self-training rounds, long refinement in the last only, r = 100 %.
    "pandaset": {"rounds": 3, "long_refine": "last", "percentile": 100.0, "q": 6.0},
    # AV2: 2 self-training rounds, refinement in every round, r = 95 %, ground percentile 30.
    "av2": {"rounds": 2, "long_refine": "every", "percentile": 95.0, "q": 6.0,
            "labeler_params": {"ground_percentile": 30.0}},
    # The synthetic default follows PandaSet's schedule (its simulated sensor is a Pandar64).
    "synthetic": {"rounds": 3, "long_refine": "last", "percentile": 100.0, "q": 6.0},
}


def preset(name: str) -> dict[str, Any]:
    """The settings mapping of a preset (``pandaset``, ``av2``, ``synthetic``)."""
    if name not in PRESETS:
        raise ConfigError(f"unknown selftrain preset {name!r}; presets: {', '.join(PRESETS)}")
    return dict(PRESETS[name])


def labeler_params_for(
    config: Mapping[str, Any] | str | os.PathLike[str],
    labeler: str = "dbscan",
    params: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """The keyword arguments to build ``labeler`` with for the experiment ``config``.

    The one rule every command that labels follows (``oyster label``, ``oyster selftrain``), later
    sources winning key by key:

    1. the preset of the config's source name (``data.init_args.source.name``; e.g. ``av2`` gives
       ``ground_percentile: 30``), keeping only the arguments ``labeler`` accepts;
    2. the config's own ``selftrain.labeler_params``, when ``labeler`` is the config's
       ``selftrain.labeler`` (default ``dbscan``): they are that labeler's arguments;
    3. ``params``, the command's own (``oyster label --params``), passed as given.

    Args:
        config: an experiment config (mapping, or the YAML file's path).
        labeler: the registered labeler name (``LABELERS``) about to be built.
        params: the command's parameters, or None.

    Returns:
        a new dict of constructor arguments.
    """
    import inspect

    from oyster.config import load_config, source_spec
    from oyster.registry import LABELERS

    cfg = load_config(config) if isinstance(config, (str, os.PathLike)) else config
    factory = LABELERS.get(labeler)  # a clear error on an unknown name
    try:
        sig = inspect.signature(factory)
        takes_any = any(p.kind is p.VAR_KEYWORD for p in sig.parameters.values())
        accepted = set(sig.parameters)
    except (TypeError, ValueError):  # no signature to read: pass everything
        takes_any, accepted = True, set()
    out: dict[str, Any] = {}
    from_preset = PRESETS.get(source_spec(cfg).name, {}).get("labeler_params", {})
    out.update({k: v for k, v in from_preset.items() if takes_any or k in accepted})
    section = cfg.get("selftrain") if isinstance(cfg, Mapping) else None
    if section is not None:
        if not isinstance(section, Mapping):
            raise ConfigError(f"config key 'selftrain' must be a mapping, got {section!r}")
        own = section.get("labeler_params")
        if own is not None and not isinstance(own, Mapping):
            raise ConfigError(f"config key 'selftrain.labeler_params': expected a mapping of "
                              f"labeler arguments, got {own!r}")
        if own and section.get("labeler", _FIELDS["labeler"].default) == labeler:
            out.update(own)
    if params is not None:
        if not isinstance(params, Mapping):
            raise ConfigError(f"labeler params must be a mapping, got {params!r}")
        out.update(params)
    return out
