"""Reading experiment configs: the YAML file, the data source spec and the splits.

Every command that needs data reads it from the same two keys of a LightningCLI config, so
``oyster show --config X`` and ``oyster fit --config X`` always see the same data::

    data:
      class_path: oyster.data.OysterDataModule
      init_args:
        source: {name: synthetic, root: null, options: {num_logs: 8}}
        splits: {train: [synth-000, ...], val: [synth-006, synth-007]}
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from oyster.data.sources.base import Source, SourceSpec, build_source
from oyster.errors import ConfigError
from oyster.groundtruth import EvaluatedGroundTruth


def load_config(path: str | os.PathLike) -> dict[str, Any]:
    """The YAML file at ``path`` as a dict; errors name the file (and line for syntax errors).

    The modules listed under a top-level ``imports:`` key are imported (they register plug-in
    components: labelers, trackers, refiners, sources).
    """
    import yaml

    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file {str(path)!r} not found")
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"config file {str(path)!r}: cannot read ({exc})") from exc
    try:
        cfg = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f", line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or str(exc)
        raise ConfigError(f"config file {str(path)!r}{where}: invalid YAML: {problem}") from exc
    if cfg is None:  # an empty file (or only comments) is a mistake, not "no config"
        raise ConfigError(f"config file {str(path)!r} is empty; expected a mapping of config keys "
                          "(data:, model:, trainer:, ...; see configs/synthetic.yaml), or leave "
                          "out --config for the built-in synthetic world")
    if not isinstance(cfg, dict):
        raise ConfigError(f"config file {str(path)!r}: the top level must be a mapping of config "
                          f"keys (data:, model:, ...), got {type(cfg).__name__}")
    imports = cfg.get("imports")
    if imports is not None:
        # Plug-in components register on import: every command reading this file sees them.
        from oyster.registry import import_modules

        if isinstance(imports, str) or not isinstance(imports, list):
            raise ConfigError(f"config file {str(path)!r}: 'imports' must be a list of module "
                              f"names, got {imports!r}")
        import_modules(imports, f"config file {str(path)!r}, key 'imports'")
    return cfg


def _data_args(cfg: Mapping[str, Any] | str | os.PathLike) -> dict[str, Any]:
    if isinstance(cfg, (str, os.PathLike)):
        cfg = load_config(cfg)
    data = cfg.get("data")
    if data is None:
        return {}
    if not isinstance(data, Mapping):
        raise ConfigError(f"config key 'data' must be a mapping, got {data!r}")
    args = data.get("init_args", {}) or {}
    if not isinstance(args, Mapping):
        raise ConfigError(f"config key 'data.init_args' must be a mapping, got {args!r}")
    return dict(args)


def source_spec(cfg: Mapping[str, Any] | str | os.PathLike) -> SourceSpec:
    """The :class:`SourceSpec` at ``data.init_args.source`` (absent → the synthetic default)."""
    spec = _data_args(cfg).get("source")
    if spec is None:
        return SourceSpec()
    try:
        return SourceSpec.coerce(spec)
    except ConfigError as exc:
        raise ConfigError(f"config key 'data.init_args.source': {exc}") from exc


def evaluated_gt(cfg: Mapping[str, Any] | str | os.PathLike) -> EvaluatedGroundTruth:
    """The rule of which ground truth counts, at ``data.init_args.evaluated_gt`` (absent → the
    paper's: vehicle, pedestrian and cyclist boxes holding at least one point)."""
    try:
        return EvaluatedGroundTruth.coerce(_data_args(cfg).get("evaluated_gt"))
    except ConfigError as exc:
        raise ConfigError(f"config key 'data.init_args.evaluated_gt': {exc}") from exc


def splits(cfg: Mapping[str, Any] | str | os.PathLike,
           source: Source | None = None) -> dict[str, list[str]]:
    """The named splits at ``data.init_args.splits``, checked against the source's logs.

    Absent → one split ``"all"`` with every log. A log id the source does not have raises
    ``ConfigError`` naming the split and the id. ``source`` defaults to the config's source.
    """
    args = _data_args(cfg)
    if source is None:
        source = build_source(source_spec(cfg))
    known = source.log_ids()
    raw = args.get("splits")
    if raw is None:
        return {"all": known}
    if not isinstance(raw, Mapping):
        raise ConfigError("config key 'data.init_args.splits' must map split names to lists of "
                          f"log ids, got {raw!r}")
    out: dict[str, list[str]] = {}
    known_set = set(known)
    for name, ids in raw.items():
        if isinstance(ids, str) or not isinstance(ids, (list, tuple)):
            raise ConfigError(f"config key 'data.init_args.splits.{name}' must be a list of log "
                              f"ids, got {ids!r}")
        ids = [str(i) for i in ids]
        bad = [i for i in ids if i not in known_set]
        for i in bad:
            reason = source.missing_log_reason(i)  # e.g. the log folder lacks its poses.parquet
            if reason is not None:
                raise ConfigError(f"config key 'data.init_args.splits.{name}': {reason}")
        if bad:
            raise ConfigError(
                f"config key 'data.init_args.splits.{name}': log id(s) {bad} are not in the "
                f"{source.name} source, which has {len(known)} logs: "
                f"{', '.join(known[:10])}{', …' if len(known) > 10 else ''}"
            )
        dup = sorted({i for i in ids if ids.count(i) > 1})
        if dup:
            raise ConfigError(f"config key 'data.init_args.splits.{name}': log id(s) {dup} listed "
                              "twice")
        out[str(name)] = ids
    return out
