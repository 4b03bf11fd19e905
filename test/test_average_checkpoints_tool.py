"""tools/average_checkpoints.py: weighted averages, integer buffers, refusals naming the fault."""
import os
import sys

import pytest
import torch

sys.path.insert(0, os.path.join(os.path.dirname(__file__), '..', 'tools'))
import average_checkpoints as avg  # noqa: E402


def _ckpt(w, n=3, meta=None, extra=None):
    model = {'a.weight': torch.full((2, 2), float(w)), 'bn.running_var': torch.tensor([w, 2 * w]),
             'bn.num_batches_tracked': torch.tensor(n)}
    model.update(extra or {})
    return {'model': model, 'meta': meta or {'preset': 'lunar-lite', 'class_names': ['meteor']},
            'train_cfg': {'lr': 1e-3}, 'yaw_period_pi': ['meteor'], 'optimizer': {}}


def test_weighted_average_of_floats_and_first_input_integers():
    out = avg.average([_ckpt(1.0, 3), _ckpt(3.0, 7)], [0.25, 0.75], ['a', 'b'])
    assert torch.allclose(out['a.weight'], torch.full((2, 2), 2.5))
    assert torch.allclose(out['bn.running_var'], torch.tensor([2.5, 5.0]))
    assert int(out['bn.num_batches_tracked']) == 3
    assert out['a.weight'].dtype == torch.float32


def test_refuses_different_meta_keys_and_shapes():
    with pytest.raises(SystemExit, match="meta 'preset' differs"):
        avg.average([_ckpt(1.0), _ckpt(1.0, meta={'preset': 'lunar'})], [0.5, 0.5], ['a', 'b'])
    with pytest.raises(SystemExit, match=r"b: missing keys \[\], unexpected keys \['x'\]"):
        avg.average([_ckpt(1.0), _ckpt(1.0, extra={'x': torch.zeros(1)})], [0.5, 0.5], ['a', 'b'])
    other = _ckpt(1.0)
    other['model']['a.weight'] = torch.zeros(3, 2)
    with pytest.raises(SystemExit, match=r"shapes differ for \['a.weight'\]"):
        avg.average([_ckpt(1.0), other], [0.5, 0.5], ['a', 'b'])


def test_weights_must_match_the_inputs_and_sum_to_one():
    assert avg.parse_weights('', 4) == [0.25] * 4
    with pytest.raises(SystemExit, match='needs 2'):
        avg.parse_weights('0.5,0.4', 2)
    with pytest.raises(SystemExit, match='needs 3'):
        avg.parse_weights('0.5,0.5', 3)


def test_cli_writes_a_checkpoint_that_loads_weights_only(tmp_path):
    for i, w in enumerate((0.0, 2.0)):
        torch.save(_ckpt(w), tmp_path / f'{i}.pt')
    out = tmp_path / 'soup.pt'
    assert avg.main([str(tmp_path / '0.pt'), str(tmp_path / '1.pt'), '--out', str(out)]) == 0
    soup = torch.load(out, weights_only=True)
    assert torch.allclose(soup['model']['a.weight'], torch.ones(2, 2))
    assert soup['meta']['preset'] == 'lunar-lite' and 'optimizer' not in soup
    assert soup['averaged_from']['weights'] == [0.5, 0.5]
    (tmp_path / 'bad.pt').write_bytes(b'not a checkpoint')
    with pytest.raises(SystemExit, match='cannot read .*bad.pt'):
        avg.main([str(tmp_path / '0.pt'), str(tmp_path / 'bad.pt'), '--out', str(out)])
