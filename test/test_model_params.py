"""Parameter counts of the assembled model (paper / spec section 4), and the presets."""
import dataclasses

import pytest

from scafusion_core.config import (BEVGeometry, get_preset, lss_bev_size, PRESETS, TABLE2_ROWS,
                                   table2_row)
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
    bev = lss_bev_size(cfg.vtransform)
    assert cfg.head.feature_map_size == bev
    assert cfg.catb.feature_map_size == bev
    assert cfg.head.num_classes == len(cfg.class_names)
    assert cfg.lidar_encoder.output_grid()[:2] == bev == cfg.geometry.bev_size


# the range / voxel size each preset had as literals before BEVGeometry (issue 11)
PRESET_GRIDS = {'nuscenes': ((-54.0, -54.0, -5.0, 54.0, 54.0, 3.0), (0.075, 0.075, 0.2), 0.3),
                'lunar': ((-54.0, -54.0, -5.0, 54.0, 54.0, 3.0), (0.075, 0.075, 0.2), 0.3),
                'lunar-lite': ((-25.6, -25.6, -5.0, 25.6, 25.6, 3.0), (0.1, 0.1, 0.2), 0.4)}


@pytest.mark.parametrize('preset', sorted(PRESETS))
def test_every_stage_grid_follows_the_one_geometry(preset):
    cfg = get_preset(preset)
    pcr, vs, lss_step = PRESET_GRIDS[preset]
    assert cfg.geometry.point_cloud_range == pcr and cfg.geometry.voxel_size == vs
    for stage in (cfg.data, cfg.voxelize, cfg.lidar_encoder, cfg.head, cfg.catb):
        assert tuple(stage.point_cloud_range) == pcr, stage
    assert tuple(cfg.head.assigner.point_cloud_range) == pcr
    assert cfg.voxelize.voxel_size == cfg.lidar_encoder.voxel_size == vs
    assert cfg.head.voxel_size == cfg.catb.voxel_size == vs[:2]
    assert cfg.vtransform.xbound == (pcr[0], pcr[3], lss_step)
    assert cfg.vtransform.ybound == (pcr[1], pcr[4], lss_step)


def test_changing_the_geometry_moves_every_stage():
    cfg = get_preset('lunar-lite')
    pcr = (-12.8, -12.8, -5.0, 12.8, 12.8, 3.0)
    small = dataclasses.replace(cfg, geometry=dataclasses.replace(cfg.geometry,
                                                                  point_cloud_range=pcr))
    assert small.geometry.bev_size == (32, 32)
    assert small.head.feature_map_size == small.catb.feature_map_size == (32, 32)
    assert small.lidar_encoder.output_grid()[:2] == (32, 32)
    assert small.vtransform.xbound == (-12.8, 12.8, 0.4) and small.data.point_cloud_range == pcr


def test_grid_mismatch_is_a_clear_error():
    cfg = get_preset('lunar-lite')
    # two strided encoder stages instead of three: the LiDAR BEV is twice the head map
    enc = dataclasses.replace(cfg.lidar_encoder, encoder_channels=((8, 16), (16, 32), (32,)),
                              encoder_paddings=((0, 1), (0, 1), (0,)))
    with pytest.raises(ValueError, match=r'geometry .* gives 64x64, but LiDAR BEV '
                                         r'\(lidar_encoder output grid\) is 128x128'):
        dataclasses.replace(cfg, lidar_encoder=enc)
    with pytest.raises(ValueError, match='empty range'):
        BEVGeometry(point_cloud_range=(1.0, 0.0, 0.0, 0.0, 1.0, 1.0))
