"""``bench/checkpoint_ab.py``: each deploy file reads the scene as the node feeds it."""
import json

import torch

from scafusion_core.testing.bags import model_checkpoint, sim_bag
from scafusion_core.tools import export


def test_each_file_gets_its_own_camera_input_and_distinct_frames(tmp_path, capsys):
    from bench.checkpoint_ab import capture_inputs, main
    src = model_checkpoint(tmp_path)
    sky = str(tmp_path / 'sky.safetensors')
    assert export.main([src, '--out', sky, '--image-size', '96', '256', '--resize', '0.4']) == 0
    bag = sim_bag()
    model, batches = capture_inputs(sky, str(bag), 2)
    assert len(batches) == 2
    imgs = [b[0][0]['img'] for b in batches]
    assert imgs[0].shape[-2:] == (96, 256)
    assert not torch.equal(imgs[0], imgs[1])          # one frame each, not one buffer twice
    assert main([src, sky, '--frames', '1', '--repeats', '1', '--threads', '1']) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    a, b = out['files']['lunar_lite_seed0.safetensors'], out['files']['sky.safetensors']
    assert a['over_first'] == 1.0 and a['image_size'] == [160, 256]
    assert b['image_size'] == [96, 256] and b['voxels'] == a['voxels'] > 0
    assert set(a['stages_ms']) >= {'backbone', 'lidar_encoder', 'head', 'camera'}
