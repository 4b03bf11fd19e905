"""Two gloo processes (one sample each) give the gradients of one process on both samples.

BatchNorm choice: ``torch.nn.SyncBatchNorm`` refuses CPU tensors, so with gloo each replica
would normalise with its own batch statistics, which legitimately differ from the statistics
of the global batch. The test therefore runs the model in train mode with BatchNorm on its
running statistics (and dropout / drop-path off, whose random masks differ per process), so
every remaining term is a per-sample quantity. CAM is off: its InfoNCE takes negatives from
the other samples of the (per-replica) batch, so it is not separable by design. Every other
loss is normalised by a count (positives, matched boxes) that is equal per sample here
(2 boxes each), so the global mean equals the mean of the per-replica means, which is what
DDP's gradient averaging computes.
"""
import os
import socket

import torch
import torch.multiprocessing as mp

from scafusion_core.testing.fixtures import synthetic_batch
from scafusion_core.model import SCAFusion
from scafusion_core.training import distributed
from scafusion_core.training.train import loss_terms
from test_training_utils import deterministic_train_mode, tiny_config


def _cfg():
    return tiny_config(use_cam=False)


def _select(batch, i):
    out = {}
    for k, v in batch.items():
        out[k] = v[i:i + 1]
    return out


def _model():
    torch.manual_seed(0)
    return deterministic_train_mode(SCAFusion(_cfg()))


def _batch():
    return synthetic_batch(_cfg(), batch_size=2, n_points=800, n_boxes=2, seed=1)


def _worker(rank, world, port, out):
    os.environ.update(MASTER_ADDR='127.0.0.1', MASTER_PORT=str(port), RANK=str(rank),
                      WORLD_SIZE=str(world), LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    info = distributed.init_from_env('cpu')
    try:
        assert info.distributed and info.rank == rank
        model = _model()
        ddp = distributed.wrap_model(model, info)
        sampler = distributed.ResumableSampler(2, info, shuffle=False)
        (index,) = list(sampler)
        loss = loss_terms(ddp(_select(_batch(), index)))
        loss.backward()
        if info.is_main:
            torch.save({n: p.grad.clone() for n, p in model.named_parameters()
                        if p.grad is not None}, out)
    finally:
        distributed.cleanup(info)


def _free_port():
    with socket.socket() as s:
        s.bind(('127.0.0.1', 0))
        return s.getsockname()[1]


def test_two_process_gradients_match_one_process(tmp_path):
    out = str(tmp_path / 'grads.pt')
    mp.spawn(_worker, args=(2, _free_port(), out), nprocs=2, join=True)
    ddp_grads = torch.load(out, weights_only=True)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        model = _model()
        loss_terms(model(_batch())).backward()
    finally:
        torch.set_num_threads(threads)
    ref = {n: p.grad for n, p in model.named_parameters() if p.grad is not None}
    assert set(ref) == set(ddp_grads) and len(ref) > 50
    for n, g in ref.items():
        torch.testing.assert_close(ddp_grads[n], g, rtol=1e-3, atol=1e-6, msg=n)
    # DDP ignored the frozen (non-Mona Swin) weights
    assert not any(n.startswith('backbone.') and 'mona' not in n for n in ref)
