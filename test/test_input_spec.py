"""The model file's input spec and the one camera resize rule (issue 28)."""
import dataclasses
import json

import pytest

from scafusion_core import deploy
from scafusion_core.config import get_preset
from scafusion_core.data import frames
from scafusion_core.data.input_spec import (InputSpec, InputSpecError, resize_for,
                                            spec_from_metadata)


def _lite_spec(source=(640, 400)):
    return InputSpec.from_config(get_preset('lunar-lite'), source)


def test_spec_round_trip_and_errors():
    cfg = get_preset('lunar-lite')
    spec = _lite_spec()
    assert spec.cameras == ('CAM_FRONT',) and spec.image_size == (160, 256)
    assert spec.resize == 0.4 and spec.sweeps == 3 and spec.class_names == ('meteor', 'platform')
    assert spec.crop == 'bottom-centre' and spec.point_cloud_range[3] == 25.6
    assert InputSpec.from_metadata(spec.to_metadata()) == spec
    meta = dict(deploy.config_metadata(cfg), input_spec=spec.to_metadata())
    assert spec_from_metadata(meta, cfg) == spec
    # a file without it: the preset's, trained size unknown
    old = {k: v for k, v in meta.items() if k != 'input_spec'}
    assert spec_from_metadata(old, cfg) == dataclasses.replace(spec, source_size=None)
    for bad in ('not json', '[1]', json.dumps({'cameras': ['CAM_FRONT']})):
        with pytest.raises(InputSpecError, match='f.safetensors: malformed "input_spec"'):
            InputSpec.from_metadata(bad, 'f.safetensors')
    other = dataclasses.replace(spec, image_size=(256, 704))
    with pytest.raises(InputSpecError, match=r'image_size: file \(256, 704\), model \(160, 256\)'):
        spec_from_metadata(dict(meta, input_spec=other.to_metadata()), cfg, 'm')
    # the deploy loader reads the spec's resize into the model config, and refuses a mismatch
    r45 = dataclasses.replace(spec, resize=0.45)
    assert deploy.config_from_metadata(dict(meta, input_spec=r45.to_metadata())
                                       ).data.resize_test == 0.45
    with pytest.raises(deploy.CheckpointError, match='does not match the model'):
        deploy.config_from_metadata(dict(meta, input_spec=other.to_metadata()), 'm')


def test_resize_rule_and_the_size_warning():
    spec = _lite_spec()
    same = resize_for(spec, 640, 400, 'CAM_FRONT')
    assert same.resize == 0.4 and same.rule == 'trained' and same.warning is None
    assert same.kept == pytest.approx(1.0) and same.aug.test_resize == 0.4
    # the case: 800x450 images for a model trained on 640x400
    p = resize_for(spec, 800, 450, 'CAM_FRONT')
    assert p.rule == 'fit' and p.resize == pytest.approx(frames.fit_resize(800, 450, (160, 256)))
    assert p.resized == (284, 160) and round(100 * p.kept) == 90
    w = p.warning
    assert w.startswith('camera CAM_FRONT: 800x450 images, the model was trained on 640x400: '
                        'resize 0.3556 (fit')
    assert '90% of the image kept' in w and 'the trained resize 0.4 would keep 71%' in w
    # an override keeps the warning; an old file (trained size unknown) has none
    fixed = resize_for(spec, 800, 450, mode='preset')
    assert fixed.resize == 0.4 and 'resize 0.4 (the trained factor)' in fixed.warning
    old = dataclasses.replace(spec, source_size=None)
    assert resize_for(old, 800, 450).resize == 0.4 and resize_for(old, 800, 450).warning is None
    small = resize_for(old, 320, 200)          # 0.4 would not cover the model input: fit
    assert small.rule == 'fit' and small.resized[0] >= 256 and small.resized[1] >= 160
    with pytest.raises(ValueError, match='resize must be > 0'):
        resize_for(spec, 800, 450, mode=-1.0)


def test_sweep_rules_are_in_the_spec_and_old_files_get_the_former_values():
    """Sweeps, ``max_sweep_age``, ``remove_close`` and the range: one spec for the dataset
    reader and the node; a file without the two new keys takes 1.0 s / 1.0 m."""
    from scafusion_core.data.dataset import build_dataset   # noqa: F401 (importable)
    from scafusion_ros.pipeline_config import PipelineConfig
    from scafusion_ros import params as P
    cfg = get_preset('lunar-lite')
    cfg.data = dataclasses.replace(cfg.data, max_sweep_age=0.5, remove_close=2.0)
    spec = InputSpec.from_config(cfg, (640, 400))
    assert (spec.max_sweep_age, spec.remove_close) == (0.5, 2.0)
    assert InputSpec.from_metadata(spec.to_metadata()) == spec
    raw = json.loads(spec.to_metadata())
    del raw['max_sweep_age'], raw['remove_close']
    old = InputSpec.from_metadata(json.dumps(raw))
    assert (old.max_sweep_age, old.remove_close) == (1.0, 1.0)
    for key, bad in (('max_sweep_age', 0.0), ('remove_close', -1.0)):
        with pytest.raises(InputSpecError, match='max_sweep_age must be > 0'):
            InputSpec.from_metadata(json.dumps(dict(raw, **{key: bad})), 'f')
    # the deploy loader puts the file's values into the model config
    meta = dict(deploy.config_metadata(get_preset('lunar-lite')), input_spec=spec.to_metadata())
    d = deploy.config_from_metadata(meta).data
    assert (d.max_sweep_age, d.remove_close) == (0.5, 2.0)
    # the node follows the spec; its parameters override it only when >= 0
    p = P.resolve({})
    assert p['max_sweep_age'] == -1.0 and p['remove_close'] == -1.0 and p['sweeps'] == -1
    pc = PipelineConfig.from_params(p, cfg, spec)
    assert (pc.max_sweep_age_s, pc.remove_close, pc.sweeps) == (0.5, 2.0, 3)
    assert pc.input_spec == spec and pc.image_resize == 'model'
    pc = PipelineConfig.from_params(P.resolve({'remove_close': 0.0, 'max_sweep_age': 3.0,
                                               'sweeps': 0}), cfg, spec)
    assert (pc.max_sweep_age_s, pc.remove_close, pc.sweeps) == (3.0, 0.0, 0)
    assert pc.input_spec.remove_close == 0.0


def test_one_sweep_age_rule():
    ns = frames.NS
    assert frames.sweep_admitted(10 * ns, 9 * ns, 1.0)
    assert not frames.sweep_admitted(10 * ns, 9 * ns - 1, 1.0)
    assert not frames.sweep_admitted(10 * ns, 10 * ns, 1.0)
    assert frames.sweep_admitted(10 * ns, 0, None)


def test_the_dataset_reader_follows_the_spec_sweep_rules(tmp_path):
    """build_dataset takes sweeps, max_sweep_age and remove_close from the input spec."""
    from scafusion_core.data.dataset import build_dataset
    from test_training_utils import make_dataroot, tiny_config
    root = make_dataroot(tmp_path, n_scans=11)
    cfg = tiny_config()
    base = InputSpec.from_config(cfg)
    assert base.sweeps >= 1

    def lags(spec):
        ds = build_dataset(cfg, root, 'v1.0-lunar', 'train', spec=spec)
        assert (ds.max_sweep_age, ds.remove_close) == (spec.max_sweep_age, spec.remove_close)
        return ds[1]['points'][:, 4]
    assert (lags(base) > 0).any()                                 # 0.1 s old sweeps merged
    assert not (lags(dataclasses.replace(base, max_sweep_age=0.01)) > 0).any()
    assert not (lags(dataclasses.replace(base, sweeps=0)) > 0).any()


def test_the_warning_says_when_the_trained_factor_would_not_cover():
    p = resize_for(_lite_spec(), 320, 200, 'front')
    assert p.rule == 'fit' and p.resize == 0.8
    assert '(the trained resize 0.4 would not cover the 256x160 model input)' in p.warning


def test_a_camera_input_other_than_the_presets_is_carried_by_the_file():
    from scafusion_core.config import with_camera_input
    cfg = with_camera_input(get_preset('lunar-lite'), (160, 384), 0.6)
    assert cfg.data.image_size == (160, 384) and cfg.data.resize_test == 0.6
    assert cfg.data.resize_lim_train == pytest.approx((0.54, 0.66))     # the preset's spread
    assert cfg.vtransform.image_size == (160, 384) and cfg.vtransform.feature_size == (20, 48)
    meta = deploy.config_metadata(cfg)
    assert json.loads(meta['data']) == {'sweeps': 3, 'image_size': [160, 384], 'resize': 0.6}
    back = deploy.config_from_metadata(meta, 'f.safetensors')
    assert back.data.image_size == (160, 384) and back.data.resize_test == 0.6
    assert back.vtransform.feature_size == (20, 48)
    # the resize rule crops the sky: 640x400 at 0.6 is 384x240, the bottom 160 rows are kept
    plan = resize_for(InputSpec.from_config(back, (640, 400)), 640, 400)
    assert plan.rule == 'trained' and plan.resized == (384, 240)
    assert plan.crop == (0, 80, 384, 240) and plan.kept == pytest.approx(160 / 240)
    # the preset's own input keeps the entry it always had
    assert json.loads(deploy.config_metadata(get_preset('lunar-lite'))['data']) == {'sweeps': 3}
    for bad in ({'sweeps': 3, 'image_size': [160], 'resize': 0.6},
                {'sweeps': 3, 'image_size': [160, 384]},
                {'sweeps': 3, 'image_size': [150, 384], 'resize': 0.6}):
        with pytest.raises(deploy.CheckpointError, match='f.safetensors: metadata "data"'):
            deploy.config_from_metadata(dict(meta, data=json.dumps(bad)), 'f.safetensors')
    with pytest.raises(ValueError, match='multiples of 32'):
        with_camera_input(get_preset('lunar-lite'), (100, 384), 0.6)
