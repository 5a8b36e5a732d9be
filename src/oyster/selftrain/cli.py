"""``oyster selftrain``: the self-training loop from the command line.

::

    oyster selftrain --config configs/synthetic.yaml --rounds 3 --run_dir runs/NAME
    oyster selftrain                        # the synthetic default, runs/selftrain
    oyster selftrain --config configs/pandaset.yaml --preset pandaset --run_dir runs/panda
    oyster selftrain ... --selftrain.q 4 --selftrain.init scratch --trainer.max_epochs 4

The config is the one ``oyster fit`` reads (model, data, trainer), with an optional typed
``selftrain:`` section (:class:`~oyster.selftrain.settings.SelfTrainSettings`). Every value is set
the way ``oyster fit`` sets it, ``--SECTION.KEY VALUE`` (``--selftrain.rounds 3``,
``--trainer.devices 2``), and one parser checks them all. Later sources win: the config file, then
``--preset``, then ``--rounds`` (a shortcut for ``--selftrain.rounds``), then the dotted options.
Running the same command again resumes the run.
"""

from __future__ import annotations

import copy
import sys
from collections.abc import Mapping, Sequence
from importlib import resources
from pathlib import Path
from typing import Any

DEFAULT_CONFIG = Path("configs") / "synthetic.yaml"


def builtin_default() -> dict[str, Any]:
    """The synthetic default experiment: ``configs/synthetic.yaml`` as the package ships it (one
    file: the repository's ``configs/synthetic.yaml`` links to it)."""
    import yaml

    text = resources.files("oyster.resources").joinpath("synthetic.yaml").read_text("utf-8")
    return yaml.safe_load(text)


def load_experiment_config(path: str | None) -> dict[str, Any]:
    """The config at ``path``; None → ``configs/synthetic.yaml`` of the working directory if there
    is one (a user's edited copy), else the built-in synthetic default."""
    from oyster.config import load_config

    if path is not None:
        return load_config(path)
    if DEFAULT_CONFIG.is_file():
        return load_config(DEFAULT_CONFIG)
    return builtin_default()


def with_preset(config: Mapping[str, Any], name: str | None) -> dict[str, Any]:
    """``config`` with the preset ``name`` laid over its ``selftrain`` section (``labeler_params``
    merged key by key); None returns a copy."""
    from oyster.selftrain.settings import preset

    cfg = copy.deepcopy(dict(config))
    if name is None:
        return cfg
    section = dict(cfg.get("selftrain") or {})
    extra = preset(name)
    own, more = section.get("labeler_params"), extra.get("labeler_params")
    if isinstance(own, Mapping) and isinstance(more, Mapping):
        extra["labeler_params"] = {**own, **more}
    section.update(extra)
    cfg["selftrain"] = section
    return cfg


def selftrain(
    config: str | None = None,
    run_dir: str = "runs/selftrain",
    preset: str | None = None,
    rounds: int | None = None,
    force_new_round: bool = False,
    print_config: bool = False,
    overrides: list[str] | None = None,
) -> Path:
    """Self-train the detector from seed labels, round by round (resumable: run the same command
    again to continue a killed run).

    Any config value is also an option, spelt as ``oyster fit`` spells it:
    ``--selftrain.KEY VALUE`` for the loop's settings (``--selftrain.q 4``,
    ``--selftrain.labeler pp_score``), ``--trainer.KEY VALUE`` etc. for the rest
    (``--trainer.strategy ddp --trainer.devices 2``: under DDP every process runs the driver and
    the Trainer stages are shared, docs/scaling.md). One parser checks them: an unknown key or a
    wrong type is an error before the run directory is created.

    Args:
        config: fit config (YAML) with an optional selftrain: section; default
            configs/synthetic.yaml, or the built-in synthetic world.
        run_dir: run directory (created, or resumed).
        preset: the paper's schedule laid over the config's section: pandaset, av2 or synthetic.
        rounds: self-training rounds after the initial training (3 PandaSet, 2 AV2); the same as
            --selftrain.rounds.
        force_new_round: accept a changed config on resume (applies from the first incomplete
            step).
        print_config: print the resolved config (every default filled in, the selftrain
            section included) and exit without running.
        overrides: the --SECTION.KEY VALUE options (collected from the command line).

    Returns:
        the run directory.
    """
    from oyster.lightning_cli import close_process_group
    from oyster.outputs import check_output_dir
    from oyster.selftrain.loop import SelfTrainingLoop

    check_output_dir(run_dir, "--run_dir", "oyster selftrain")
    cfg = with_preset(load_experiment_config(config), preset)
    tokens = (["--selftrain.rounds", str(rounds)] if rounds is not None else []) + list(
        overrides or [])
    loop = SelfTrainingLoop(cfg, run_dir, overrides=tokens, force_new_round=force_new_round)
    if print_config:
        import yaml

        print(yaml.safe_dump(loop.config, sort_keys=False), end="")
        return Path(run_dir)
    try:
        loop.run()
    finally:
        close_process_group()
    if loop.rank.is_zero:
        print(f"oyster selftrain: done; report {Path(run_dir) / 'report.md'}")
    return Path(run_dir)


def run(argv: Sequence[str]) -> int:
    """``oyster selftrain [options]``; returns 0."""
    from oyster.cli import run_tool_function

    argv = list(argv)
    # --print_config as oyster fit spells it (jsonargparse reserves that name for itself).
    show = "--print_config" in argv
    argv = [a for a in argv if a != "--print_config"]
    run_tool_function(selftrain, "selftrain", argv, given={"print_config": show})
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(run(sys.argv[1:]))
