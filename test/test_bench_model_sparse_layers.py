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
        # the row's gflop (3 decimals), ms (2) and over_gemm (3) are rounded; over_gemm comes
        # from the unrounded values, so allow exactly what the three roundings can move it by
        expected = r['gflop'] / (r['ms'] * 1e-3) / 100.0
        rounding = 5e-4 + expected * (5e-4 / max(r['gflop'], 5e-4) + 5e-3 / r['ms'])
        assert abs(r['over_gemm'] - expected) <= rounding * 1.01, (r, expected, rounding)
    # submanifold layers keep their sites; the first strided one changes them
    assert rows[0]['sites_in'] == rows[0]['sites_out']
    assert rows[3]['sites_in'] != rows[3]['sites_out']
