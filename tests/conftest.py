"""Suite-wide test settings.

One intra-op thread for torch and BLAS, in this process and in the subprocesses tests start: the
models here are tiny, so threads buy nothing, and on a loaded 2-core machine oversubscribed thread
pools made small convolutions ~20x slower. One thread also keeps float results identical run to run.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import torch  # noqa: E402  (after the environment, so its thread pool reads it)

torch.set_num_threads(1)

from pathlib import Path  # noqa: E402

import pytest  # noqa: E402

#: The project's shared folder beside the checkout (``../shared``), where the real sample logs
#: live; ``OYSTER_SHARED_DIR`` points elsewhere. Absent in a user's clone: those tests skip.
SHARED_DIR = Path(os.environ.get("OYSTER_SHARED_DIR",
                                 Path(__file__).resolve().parents[2] / "shared"))
AV2_SAMPLE_ROOT = SHARED_DIR / "data" / "av2-sample" / "sensor" / "val"
AV2_SAMPLE_LOG = "7fab2350-7eaf-3b7e-a39d-6937a4c1bede"


@pytest.fixture(scope="session")
def av2_sample() -> Path:
    """The real Argoverse 2 sample log's split folder (``.../sensor/val``), or skip.

    One log, ``AV2_SAMPLE_LOG``: two sweeps with points (81 boxes each), annotations and poses for
    156 sweeps, calibration, the map's ground raster and flow labels with per-point ground flags.
    CC BY-NC-SA 4.0: read from ``../shared``, never copied into the repository.
    """
    if not (AV2_SAMPLE_ROOT / AV2_SAMPLE_LOG / "sensors" / "lidar").is_dir():
        pytest.skip(f"real AV2 sample not found at {AV2_SAMPLE_ROOT} (set OYSTER_SHARED_DIR)")
    return AV2_SAMPLE_ROOT
