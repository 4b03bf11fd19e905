"""The shipped lunar-lite model still detects hazards on fresh scenes no choice ever used.

Two short scenes with boulder fields are simulated from test-only seeds (neither training,
validation nor held-out benchmark seeds, and never used to choose anything), converted with
``scafusion bag2nus`` and scored with ``scafusion eval --checkpoint --hazards``: the planner's
metric at the node's thresholds (``config/scafusion_node.yaml``) and the devkit mAP. The recall
and mAP floors sit about a tenth below what the shipped model measured on exactly these scenes,
so they fail on a real regression, not on noise; the precision floor is issue 24's 0.90 (the
measured values are beside the floors).
"""
import json
import os

import pytest

from scafusion_core.data import benchmark

pytestmark = pytest.mark.slow

#: Test-only scenes, 4 s each with 3 boulder fields (16 key frames, 85 hazard rocks; 512
#: sightings seen with the shipped file's 4 merged sweeps, 475 with the stop-18 file's 2).
SEEDS = (7101, 7102)
#: The shipped file (stop 34: the stop-24 file plus 1,200 iterations on scenes whose rocks come
#: within 1 m of the rover's path) measured on exactly these scenes (the commands of the model
#: card): per-frame hazard recall 0.893, camera-only recall 0.23 (5 of 22 sightings), precision
#: 0.950, devkit mAP 0.734. The stop-33 file (600 of those iterations): 0.867, 0.18, 0.965,
#: 0.729. The stop-24 file: 0.842 (camera images blanked: 0.834), 0.18
#: (blanked: 0.14; ``tools/blank_camera.py``), 0.969 (0.957), 0.697 (0.706). The camera branch
#: adds nothing a floor could hold: with every LiDAR point of the rocks removed
#: (tools/strip_object_points.py) the stop-24 file catches 18 of 632 boulder-field validation
#: sightings with the images and the same 18 with them blanked (docs/detection_quality.md, "The
#: camera path alone"), so no floor here can tell a broken camera path from this one; the
#: floors catch a detector that lost a tenth of its hazard recall (0.80; the stop-18 file,
#: 0.777 / 0.25 / 0.951 / 0.694, fails it) or of its devkit mAP (0.66), or whose precision fell
#: below issue 24's 0.90.
FLOORS = {'recall': 0.80, 'camera_only': 0.10, 'precision': 0.90, 'map': 0.66}
#: The shipped decoding (metadata ``head``): 256 queries, rock peaks without the 3 x 3
#: local-maximum suppression, no point refiner.
SHIPPED_DECODING = {'num_proposals': 256, 'small_kernel_classes': (0,), 'point_refiner': False}


def test_seeds_are_test_only():
    lo, hi = benchmark.TRAIN_SEED_RANGE
    assert not set(SEEDS) & benchmark.HELD_OUT_SEEDS
    # training used seeds 1-56, 101-106, 201-212 and 301-312, validation 5001-5004, 5101-5106
    # and the planner validation bags 5201-5248
    assert all(s not in range(1, 400) and s not in range(5001, 5300) for s in SEEDS)
    assert all(lo <= s < hi for s in SEEDS)


def test_shipped_checkpoint_exists_and_is_deployable():
    from scafusion_ros.runtime import default_checkpoint, load_model
    path = default_checkpoint()
    assert os.path.getsize(path) <= 25 * 1024 * 1024
    model = load_model(path)
    assert model.cfg.name == 'lunar-lite'
    assert model.cfg.data.sweeps == 3           # the chosen sweep count (stop 24)
    assert model.training_branches is None
    assert not any(p.requires_grad for p in model.parameters())
    assert SHIPPED_DECODING == {'num_proposals': model.head.num_proposals,
                                'small_kernel_classes': model.head.cfg.small_kernel_classes,
                                'point_refiner': model.point_refiner is not None}


@pytest.fixture(scope='module')
def scored(tmp_path_factory):
    from scafusion_core.eval import cli
    from scafusion_core.sim.objects import ObjectConfig
    from scafusion_core.sim.record import record
    from scafusion_core.sim.scene import SceneConfig
    from scafusion_ros import bag2nus
    from scafusion_ros.runtime import default_checkpoint
    tmp = tmp_path_factory.mktemp('shipped')
    bags = []
    for seed in SEEDS:
        bag = str(tmp / f'scene_{seed}')
        record(bag, seed, 4.0, 640, 400, 'mcap', False, 2.0, progress=False,
               scene_cfg=SceneConfig(objects=ObjectConfig(boulder_fields=3)))
        bags.append(bag)
    root = str(tmp / 'nusc')
    assert bag2nus.main(bags + ['--out', root, '--version', 'v1.0-lunar',
                                '--split', 'lunar_test']) == 0
    out = str(tmp / 'eval')
    assert cli.main(['--checkpoint', default_checkpoint(), '--dataroot', root,
                     '--version', 'v1.0-lunar', '--split', 'lunar_test', '--out', out,
                     '--hazards', '--hazard-classes', 'meteor',
                     '--hazard-bootstrap', '0']) == 0
    with open(os.path.join(out, 'hazards.json')) as f:
        hz = json.load(f)
    with open(os.path.join(out, 'metrics_summary.json')) as f:
        dk = json.load(f)
    print('hazards', json.dumps(hz['per_frame']), 'mAP', dk['mean_ap'])
    return hz, dk


def test_hazard_floors(scored):
    hz, _ = scored
    pf = hz['per_frame']
    assert hz['counts']['camera_only_sightings'] >= 10
    assert pf['recall']['value'] >= FLOORS['recall'], pf['recall']
    assert pf['recall_camera_only']['value'] >= FLOORS['camera_only'], pf['recall_camera_only']
    assert pf['precision']['value'] >= FLOORS['precision'], pf['precision']


def test_devkit_floor(scored):
    _, dk = scored
    assert dk['mean_ap'] >= FLOORS['map'], dk['mean_ap']
