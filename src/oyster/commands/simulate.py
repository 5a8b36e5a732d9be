"""``oyster simulate``: write the synthetic LiDAR world to disk in the folder format."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from oyster.errors import ConfigError


def simulate(
    out: str,
    logs: int = 8,
    frames: int = 50,
    seed: int = 0,
    options: dict[str, Any] | None = None,
    overwrite: bool = False,
) -> Path:
    """Simulate the synthetic LiDAR world and write it in oyster's folder format.

    Writes ``OUT/<log_id>/{poses.parquet, gt.parquet, points/NNNNNN.npz}`` for logs ``synth-000``
    … (see docs/data.md). Read it back with the ``folder`` source (``root: OUT``); the frames are
    identical to the ``synthetic`` source's with the same settings. Each log is replaced whole or
    not at all: it is written into a hidden sibling folder and swapped in when complete, so a
    killed run leaves every log either old or new (run it again to finish).

    Args:
        out: output folder.
        logs: number of logs.
        frames: frames per log (10 Hz).
        seed: world seed.
        options: further synthetic-source options, e.g. ``{"vehicle_density": 3.0}``.
        overwrite: replace logs that already exist in ``out``.

    Returns:
        the output folder.
    """
    from tqdm import tqdm

    from oyster.data.sources.folder import write_log
    from oyster.data.sources.synthetic import SyntheticSource
    from oyster.outputs import check_output_dir
    from oyster.registry import check_arguments

    check_output_dir(out, "--out", "oyster simulate")
    opts = dict(options or {})
    clash = sorted({"num_logs", "frames_per_log", "seed"} & set(opts))
    if clash:
        raise ConfigError(f"oyster simulate: give {clash} as --logs/--frames/--seed, not in "
                          "--options")
    # The registry's check of every component's arguments: an unknown option (with the closest
    # name) or a mistyped value is an error naming it, before anything is written.
    check_arguments(SyntheticSource, opts, "oyster simulate --options")
    source = SyntheticSource(num_logs=logs, frames_per_log=frames, seed=seed, **opts)
    root = Path(out)
    existing = [x for x in source.log_ids() if (root / x / "poses.parquet").exists()]
    if existing and not overwrite:
        raise ConfigError(f"oyster simulate: {root} already holds log(s) {existing[:3]}"
                          f"{'…' if len(existing) > 3 else ''}; pass --overwrite true to replace")
    root.mkdir(parents=True, exist_ok=True)
    with tqdm(total=logs * frames, desc="simulate", unit="frame") as bar:
        for log_id in source.log_ids():
            def frames_of(log_id: str = log_id):
                for f in source.frames(log_id):
                    yield f
                    bar.update(1)

            write_log(root, log_id, frames_of())
    print(f"wrote {logs} logs x {frames} frames to {root}")
    return root
