"""``bench/model.py``'s per-layer sparse breakdown of the shipped file (``sparse_layers``)."""
from pathlib import Path
import sys

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / 'bench'))

import model as bench_model  # noqa: E402


def test_sparse_layers_time_every_convolution_and_count_its_flops():
    from scafusion_ros.runtime import default_checkpoint, load_model
    torch.manual_seed(0)
    m = load_model(default_checkpoint(), 'cpu', log=lambda _t: None)
    batch = bench_model.preset_batch(m.cfg)
    rows = bench_model.sparse_layers(m, batch, 'cpu', 100.0)
    with bench_model.SparsePairCounter() as counter, torch.inference_mode():
        bench_model._new_image(m)
        m(batch)
    assert len(rows) == 13                    # the lite SparseEncoder's convolutions
    assert sum(r['gflop'] for r in rows) == pytest.approx(counter.flop / 1e9, rel=1e-2)
    for r in rows:
        co, ci = r['weight'][0], r['weight'][-1]
        assert r['pairs'] > 0 and r['ms'] > 0
        assert r['gflop'] == pytest.approx(2 * r['pairs'] * ci * co / 1e9, abs=1e-3)
        assert r['over_gemm'] == pytest.approx(r['gflop'] / (r['ms'] * 1e-3) / 100.0, rel=0.02)
    # submanifold layers keep their sites; the first strided one changes them
    assert rows[0]['sites_in'] == rows[0]['sites_out']
    assert rows[3]['sites_in'] != rows[3]['sites_out']
