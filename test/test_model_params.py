"""Parameter counts of the assembled model (paper / spec section 4), and the presets."""
import pytest

from scafusion_core.config import get_preset, PRESETS, TABLE2_ROWS, table2_row
from scafusion_core.tools.params import parameter_table


def test_nuscenes_parameter_counts_are_exact():
    t = parameter_table('nuscenes')
    assert t['bevfusion_baseline'] == 40_800_087
    assert t['mona'] == 1_408_128
    assert t['sca'] == 6_683
    assert t['scafusion_deploy'] == 42_214_898
    assert t['training_only'] == {'cam': 369_792, 'catb': 13_904_198}
    assert t['vtransform_frozen_parameters'] == 996_873
    assert t['training_total'] == 56_488_888
    assert t['trainable_at_train_time'] == 27_971_509


def test_table2_rows_are_configs_and_all_off_is_baseline():
    assert set(TABLE2_ROWS) == {f'0{i}' for i in range(1, 8)}
    base = table2_row('lunar-lite', '01')
    assert not (base.use_mona or base.use_cam or base.use_catb or base.use_sca)
    full = table2_row('lunar-lite', '07')
    assert full.use_mona and full.use_cam and full.use_catb and full.use_sca
    assert full.backbone.mona and not base.backbone.mona


def test_unknown_preset_is_a_clear_error():
    with pytest.raises(ValueError, match='unknown preset'):
        get_preset('kitti')
    assert set(PRESETS) == {'nuscenes', 'lunar', 'lunar-lite'}


@pytest.mark.parametrize('preset', sorted(PRESETS))
def test_head_and_catb_grids_match_the_bev_of_the_preset(preset):
    cfg = get_preset(preset)
    vt = cfg.vtransform
    bev = tuple(int(round((b[1] - b[0]) / b[2])) // vt.downsample for b in (vt.xbound, vt.ybound))
    assert cfg.head.feature_map_size == bev
    assert cfg.catb.feature_map_size == bev
    assert cfg.head.num_classes == len(cfg.class_names)
