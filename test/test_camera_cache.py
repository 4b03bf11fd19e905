"""Camera-stream reuse in the deploy graph gives the detections that recomputing gives."""
from dataclasses import replace

import numpy as np
import torch

from scafusion_core.config import get_preset
from scafusion_core.model import SCAFusion
from scafusion_core.models.camera_cache import CameraFeatureCache
from scafusion_core.testing.fixtures import synthetic_batch


def test_cache_hits_only_on_an_equal_image():
    cache = CameraFeatureCache()
    calls = []

    def compute(x):
        calls.append(1)
        return x * 2
    img = torch.randn(1, 1, 3, 8, 8)
    a = cache.get(img, compute)
    b = cache.get(img.clone(), compute)            # equal values, another tensor: a hit
    assert len(calls) == 1 and torch.equal(a, b)
    changed = img.clone()
    changed[0, 0, 1, 4, 4] += 1e-6                 # one value differs: a miss
    c = cache.get(changed, compute)
    assert len(calls) == 2 and torch.equal(c, changed * 2)
    cache.get(changed.double(), compute)           # another dtype: a miss
    cache.get(changed[:, :, :, :4], compute)       # another shape: a miss
    assert cache.counts() == (1, 4)
    cache.clear()
    cache.get(changed[:, :, :, :4], compute)
    assert cache.counts() == (1, 5)


def test_cache_keeps_a_copy_of_the_image():
    """The caller may overwrite its input buffer: the cache must not see that as a hit."""
    cache = CameraFeatureCache()
    img = torch.zeros(1, 1, 3, 4, 4)
    cache.get(img, lambda x: x + 1)
    img += 5                                       # in place, as a reused buffer would
    out = cache.get(img, lambda x: x + 1)
    assert cache.counts() == (0, 2) and float(out.max()) == 6.0


def _model_and_batch():
    torch.manual_seed(0)
    cfg = get_preset('lunar-lite')
    model = SCAFusion(cfg, build_training_branches=False).prepare_for_inference()
    batch = synthetic_batch(cfg, batch_size=1, n_points=6000)
    return model, batch


def _same(a, b):
    assert len(a.boxes) == len(b.boxes)
    np.testing.assert_array_equal(a.boxes, b.boxes)
    np.testing.assert_array_equal(a.scores, b.scores)
    np.testing.assert_array_equal(a.labels, b.labels)


def _count_backbone_calls(model):
    calls = []
    model.backbone.register_forward_hook(lambda *_: calls.append(1))
    return calls


def test_same_image_new_cloud_reuses_the_camera_stream_and_matches_recompute():
    model, batch = _model_and_batch()
    calls = _count_backbone_calls(model)
    with torch.inference_mode():
        model(batch)
        batch2 = dict(batch, points=[p.flip(0)[:4000].clone() for p in batch['points']])
        hit = model(batch2)[0]
        assert model.camera_cache.counts() == (1, 1) and len(calls) == 1
        model.camera_cache.clear()
        fresh = model(batch2)[0]
    assert len(calls) == 2
    _same(hit, fresh)


def test_new_image_recomputes():
    model, batch = _model_and_batch()
    calls = _count_backbone_calls(model)
    with torch.inference_mode():
        model(batch)
        batch2 = dict(batch, img=batch['img'] * 0.5)
        got = model(batch2)[0]
        model.camera_cache.clear()
        ref = model(batch2)[0]
    assert len(calls) == 3 and model.camera_cache.hits == 0
    _same(got, ref)


def test_all_masked_cameras_skip_the_camera_stream_with_the_same_detections():
    model, batch = _model_and_batch()
    batch = dict(batch, camera_mask=torch.zeros(1, batch['img'].shape[1]))
    calls = _count_backbone_calls(model)
    with torch.inference_mode():
        skipped = model(batch)[0]
        assert len(calls) == 0
        model.cameras_all_masked = lambda _batch: False    # force the full camera path
        full = model(batch)[0]
    assert len(calls) == 1
    assert skipped.degraded and full.degraded
    _same(skipped, full)


def test_a_partly_masked_batch_runs_the_camera_stream():
    cfg = get_preset('lunar-lite')
    cfg = replace(cfg, data=replace(cfg.data, cameras=('CAM_FRONT', 'CAM_FRONT_LEFT')))
    model = SCAFusion(cfg, build_training_branches=False).prepare_for_inference()
    batch = synthetic_batch(cfg, batch_size=1, n_points=3000)
    calls = _count_backbone_calls(model)
    with torch.inference_mode():
        model(dict(batch, camera_mask=torch.tensor([[0.0, 1.0]])))
        model(dict(batch, camera_mask=torch.tensor([[0.0, 0.0]])))
    assert len(calls) == 1                         # the second batch: every camera masked


def test_training_and_unprepared_models_never_cache():
    cfg = get_preset('lunar-lite')
    model = SCAFusion(cfg, build_training_branches=False).eval()
    assert model.camera_cache is None
    batch = synthetic_batch(cfg, batch_size=1, n_points=3000)
    calls = _count_backbone_calls(model)
    with torch.inference_mode():
        model(batch)
        model(batch)
    assert len(calls) == 2
    # a masked batch in training still runs the camera stream (its gradients, its losses)
    model.train()
    assert not model.cameras_all_masked(dict(batch, camera_mask=torch.zeros(1, 1)))
