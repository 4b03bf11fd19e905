"""The CUDA path: same detections as the CPU path (skips without a CUDA device).

Run on a GPU machine by ``bench/gpu_check.sh``; on CPU-only machines (CI) every test here
skips with the reason.
"""
import pytest
import torch

from scafusion_core.config import get_preset
from scafusion_core.model import SCAFusion
from scafusion_core.testing.fixtures import synthetic_batch

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason='no CUDA device')


def _to(batch, dev):
    return {k: (v.to(dev) if torch.is_tensor(v) else
                [x.to(dev) if torch.is_tensor(x) else x for x in v] if isinstance(v, list)
                else v) for k, v in batch.items()}


def test_cuda_forward_matches_cpu_forward():
    torch.manual_seed(0)
    cfg = get_preset('lunar-lite')
    model = SCAFusion(cfg, build_training_branches=False).prepare_for_inference()
    batch = synthetic_batch(cfg, batch_size=1, n_points=6000)
    seen = {}

    def keep(name):
        def hook(_m, _a, out):
            seen.setdefault(name, []).append(out.detach().float().cpu())
        return hook
    for name in ('vtransform', 'lidar_encoder', 'bev_neck'):
        getattr(model, name).register_forward_hook(keep(name))
    with torch.inference_mode():
        model(batch)
        model.cuda()(_to(batch, 'cuda'))
        torch.cuda.synchronize()
    for name, (cpu, gpu) in seen.items():
        err = float((cpu - gpu).abs().max() / cpu.abs().max())
        assert err < 1e-3, (name, err)     # TF32 / kernel order differences only


def test_cuda_amp_forward_runs_and_is_finite():
    torch.manual_seed(0)
    cfg = get_preset('lunar-lite')
    model = SCAFusion(cfg, build_training_branches=False).prepare_for_inference().cuda()
    batch = _to(synthetic_batch(cfg, batch_size=1, n_points=6000), 'cuda')
    with torch.inference_mode(), torch.autocast('cuda', dtype=torch.float16):
        det = model(batch)[0]
    assert len(det.boxes) and torch.isfinite(torch.as_tensor(det.boxes)).all()


def test_cuda_training_step():
    torch.manual_seed(0)
    cfg = get_preset('lunar-lite')
    model = SCAFusion(cfg).cuda().train()
    losses = model(_to(synthetic_batch(cfg, batch_size=2, n_points=6000), 'cuda'))
    total = losses.total()
    total.backward()
    assert torch.isfinite(total)
