"""``oyster selftrain``: the self-training loop from the command line.

::

    oyster selftrain --config configs/synthetic.yaml --rounds 3 --run_dir runs/NAME
    oyster selftrain                        # the synthetic default, runs/selftrain
    oyster selftrain --config configs/pandaset.yaml --preset pandaset --run_dir runs/panda

The config is the one ``oyster fit`` reads (model, data, trainer), with an optional top-level
``selftrain:`` section (:class:`~oyster.selftrain.settings.SelfTrainSettings`). Later sources win:
the config's section, then ``--preset``, then ``--set key=value`` (YAML values), then the
dedicated flags (``--rounds``…). Running the same command again resumes the run.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from oyster.errors import ConfigError

DEFAULT_CONFIG = Path("configs") / "synthetic.yaml"

# The synthetic default when no --config is given and no configs/synthetic.yaml is at hand (in the
# working directory or next to the package's source tree): a copy of that file's settings.
BUILTIN_DEFAULT: dict[str, Any] = {
    "seed_everything": 0,
    "data": {
        "class_path": "oyster.data.OysterDataModule",
        "init_args": {
            "source": {"name": "synthetic", "root": None,
                       "options": {"num_logs": 8, "frames_per_log": 50, "seed": 0,
                                   "cache_dir": "runs/synthetic_cache"}},
            "splits": {"train": [f"synth-{i:03d}" for i in range(6)],
                       "val": ["synth-006", "synth-007"]},
            "grid": {"region": {"x_min": 0.0, "x_max": 80.0, "y_min": -40.0, "y_max": 40.0},
                     "bev_step": 0.3125},
        },
    },
    "model": {
        "class_path": "oyster.models.DetectorModule",
        "init_args": {
            "network": {"stem_channels": 32, "stem_layers": 1, "stage_blocks": [2, 2, 2],
                        "stage_widths": [16, 24, 32], "fpn_channels": 64, "cls_channels": 32,
                        "reg_channels": 64, "head_layers": 2},
            "lr": 0.004, "weight_decay": 0.0001,
        },
    },
    "trainer": {"accelerator": "auto", "devices": 1, "max_epochs": 10, "log_every_n_steps": 10,
                "default_root_dir": "runs/synthetic"},
}


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="oyster selftrain",
        description="Self-train the detector from seed labels, round by round (resumable: run "
                    "the same command again to continue a killed run).",
        epilog="Fit-config values are also accepted as oyster fit spells them, e.g. "
               "--trainer.strategy ddp --trainer.devices 2 (the same as --override "
               "trainer.devices=2): under DDP every process runs the driver and the Trainer "
               "stages are shared (docs/scaling.md).",
    )
    p.add_argument("--config", default=None,
                   help="fit config (YAML) with an optional selftrain: section; default "
                        "configs/synthetic.yaml, or the built-in synthetic world")
    p.add_argument("--run_dir", "--run-dir", default="runs/selftrain",
                   help="run directory (created, or resumed)")
    p.add_argument("--rounds", type=int, default=None,
                   help="self-training rounds after the initial training (3 PandaSet, 2 AV2)")
    p.add_argument("--preset", default=None,
                   help="the paper's schedule: pandaset, av2 or synthetic")
    p.add_argument("--labeler", default=None, help="seed labeler (dbscan, pp_score)")
    p.add_argument("--init", choices=("finetune", "scratch"), default=None,
                   help="each round fine-tunes the previous weights or starts from scratch")
    p.add_argument("--long_refine", "--long-refine", choices=("every", "last", "never"),
                   default=None, help="long-tracklet refinement schedule")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="any selftrain setting, VALUE in YAML (repeatable), e.g. --set q=4")
    p.add_argument("--override", action="append", default=[], metavar="KEY=VALUE",
                   help="a fit-config value by dotted key, VALUE in YAML (repeatable), e.g. "
                        "--override trainer.max_epochs=4")
    p.add_argument("--force-new-round", "--force_new_round", action="store_true",
                   dest="force_new_round",
                   help="accept a changed config on resume (applies from the first incomplete "
                        "step)")
    return p


def load_experiment_config(path: str | None) -> dict[str, Any]:
    """The config at ``path``; None → configs/synthetic.yaml if present, else the built-in one."""
    from oyster.config import load_config

    if path is not None:
        return load_config(path)
    # The working directory's configs/, then the source tree's (an editable install).
    for candidate in (DEFAULT_CONFIG, Path(__file__).resolve().parents[3] / DEFAULT_CONFIG):
        if candidate.is_file():
            return load_config(candidate)
    import copy

    return copy.deepcopy(BUILTIN_DEFAULT)


def apply_overrides(config: dict[str, Any], items: Sequence[str]) -> dict[str, Any]:
    """Set ``KEY=VALUE`` items (dotted keys, YAML values) in the fit config, in place."""
    import yaml

    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"--override expects KEY=VALUE with a dotted KEY, got {item!r}")
        node = config
        parts = key.strip().split(".")
        for part in parts[:-1]:
            if not isinstance(node.get(part), dict):
                node[part] = {}
            node = node[part]
        node[parts[-1]] = yaml.safe_load(value)
    return config


def settings_overrides(args: argparse.Namespace) -> dict[str, Any]:
    import yaml

    from oyster.selftrain.settings import preset

    out: dict[str, Any] = {}
    if args.preset:
        out.update(preset(args.preset))
    for item in args.set:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ConfigError(f"oyster selftrain --set expects KEY=VALUE, got {item!r}")
        out[key.strip()] = yaml.safe_load(value)
    for key in ("rounds", "labeler", "init", "long_refine"):
        v = getattr(args, key)
        if v is not None:
            out[key] = v
    return out


# Fit-config sections that may also be set as `oyster fit` spells them (`--trainer.devices 2`).
FIT_SECTIONS = ("trainer", "model", "data", "prediction", "seed_everything")


def fit_style_overrides(tokens: Sequence[str]) -> list[str]:
    """``["--trainer.strategy", "ddp", "--trainer.devices=2"]`` → ``["trainer.strategy=ddp",
    "trainer.devices=2"]`` (``--override`` items); anything else is an error naming it."""
    out: list[str] = []
    items = list(tokens)
    i = 0
    while i < len(items):
        tok = items[i]
        key, sep, value = tok[2:].partition("=") if tok.startswith("--") else ("", "", "")
        if not key or key.split(".")[0] not in FIT_SECTIONS:
            raise ConfigError(f"unrecognised argument {tok!r} (fit-config values are "
                              f"--{{{','.join(FIT_SECTIONS)}}}.KEY VALUE, or --override KEY=VALUE)")
        if not sep:
            if i + 1 >= len(items) or items[i + 1].startswith("--"):
                raise ConfigError(f"{tok} needs a value")
            value = items[i + 1]
            i += 1
        out.append(f"{key}={value}")
        i += 1
    return out


def run(argv: Sequence[str]) -> int:
    """``oyster selftrain [options]``; returns 0."""
    args, extra = parser().parse_known_args(list(argv))
    from oyster.lightning_cli import close_process_group
    from oyster.selftrain.loop import SelfTrainingLoop

    overrides = [*fit_style_overrides(extra), *args.override]
    config = apply_overrides(load_experiment_config(args.config), overrides)
    section = dict(config.get("selftrain") or {})
    section.update(settings_overrides(args))
    loop = SelfTrainingLoop(config, args.run_dir, settings=section,
                            force_new_round=args.force_new_round)
    try:
        loop.run()
    finally:
        close_process_group()
    if loop.rank.is_zero:
        print(f"oyster selftrain: done; report {Path(args.run_dir) / 'report.md'}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(run(sys.argv[1:]))
