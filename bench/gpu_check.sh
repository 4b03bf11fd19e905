#!/usr/bin/env bash
# GPU check: the model tests and bench/model.py on CUDA. Run from the repository root on a
# machine with an NVIDIA GPU and a CUDA build of torch 2.13 (plus spconv-cu12x for the CUDA
# sparse encoder): bash bench/gpu_check.sh [PYTHON]. Prints what it ran and the bench JSON.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${1:-.venv/bin/python}
"$PY" - <<'PYEOF'
import torch
assert torch.cuda.is_available(), 'no CUDA device visible to torch'
print('device:', torch.cuda.get_device_name(0), 'torch', torch.__version__,
      'cuda', torch.version.cuda)
PYEOF
echo "== CUDA tests (CPU parity, AMP, training step) and the model tests"
"$PY" -m pytest -q -p no:cacheprovider test/test_model_cuda.py \
    test/test_model_forward.py test/test_model_deploy_graph.py test/test_lidar_encoder.py \
    test/test_camera_backbone.py test/test_camera_vtransform.py test/test_head_transfusion.py
echo "== bench/model.py --device cuda"
"$PY" bench/model.py --device cuda
