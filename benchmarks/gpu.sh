#!/usr/bin/env bash
# GPU benchmark: on one NVIDIA GPU with JAX's CUDA build, in under 8 minutes,
#   - the 640x1280 batch-1 forward of every network, with and without DCRM, float32 and bfloat16;
#   - the training step of BiSeNet + DCRM at batch 12, crop 640x640, float32 and bfloat16;
# one JSON line per entry, the whole result as one JSON object on the last line.
#
#   bash benchmarks/gpu.sh > gpu.jsonl            # on the GPU machine, from the repository root
#   SFS_GPU_TINY=1 bash benchmarks/gpu.sh         # tiny sizes: checks the script on a CPU
#   SFS_GPU_NETS=bisenet,swiftnet SFS_GPU_BUDGET_S=300 bash benchmarks/gpu.sh
#
# Needs: pip install -e . and jax[cuda12] (or the CUDA build matching the machine).
set -euo pipefail
cd "$(dirname "$0")/.."
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
# Let XLA take GPU memory as it needs it rather than 75 % up front (the train step is large).
export XLA_PYTHON_CLIENT_PREALLOCATE="${XLA_PYTHON_CLIENT_PREALLOCATE:-false}"
python - <<'PY' >&2
import jax
d = jax.devices()[0]
print(f"gpu.sh: jax {jax.__version__} on {d.platform} ({getattr(d, 'device_kind', '?')}), "
      f"{jax.device_count()} device(s)")
if d.platform != "gpu":
    print("gpu.sh: warning: no GPU visible to JAX; timings are the CPU's")
PY
exec timeout 470 python -m sfs_jax.benchmarks.gpu
