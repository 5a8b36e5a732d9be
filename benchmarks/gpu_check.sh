#!/usr/bin/env bash
# The one-command GPU check (docs/detector.md, "On a GPU"): on a machine with a CUDA GPU and this
# repository installed (pip install -e .), prints training samples/s of the paper's preset in fp32
# and bf16 with TFLOP/s and the share of the card's peak, peak memory, the data path on the device
# vs in CPU workers, predict frames/s, and a one-round selftrain at the paper's grid with its wall
# time. Installs nothing, downloads nothing; under 8 minutes on one H100.
#
#   bash benchmarks/gpu_check.sh            # on the GPU machine
#   bash benchmarks/gpu_check.sh --cpu      # dry run on a CPU (tiny sizes), to test the script
set -euo pipefail
cd "$(dirname "$0")/.."
python3 -c "import oyster, torch; print('oyster', oyster.__version__, '| torch', torch.__version__,
'| CUDA', torch.cuda.is_available())"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 2>/dev/null || true
exec timeout 470 python3 benchmarks/gpu_check.py "$@"
