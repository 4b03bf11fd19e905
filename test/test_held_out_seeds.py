"""Held-out scene seeds: the benchmark and the confirmation scenes stay out of training."""
import pytest

from scafusion_core.data import bag2nus, benchmark


def test_held_out_seed_sets_are_disjoint_from_training():
    lo, hi = benchmark.TRAIN_SEED_RANGE
    sets = [set(benchmark.BENCHMARK_SEEDS), set(benchmark.CHECK_SEEDS),
            set(benchmark.HAZARD_SEEDS), set(benchmark.HAZARD_CHECK_SEEDS),
            set(benchmark.PLANNER_SEEDS)]
    held = set().union(*sets)
    assert [len(s) for s in sets] == [24, 20, 12, 8, 8]
    assert len(held) == sum(len(s) for s in sets)          # pairwise disjoint
    assert all(not lo <= s < hi for s in held)
    assert 9120 in benchmark.CHECK_SEEDS and 9121 not in held and 33 not in held
    with pytest.raises(ValueError):
        benchmark.training_seeds(3, start=8998)


def test_bag2nus_default_split_by_seed():
    assert bag2nus._default_split('scene_a', 9003) == benchmark.BENCHMARK_SPLIT
    assert bag2nus._default_split('scene_a', 9105) == benchmark.CHECK_SPLIT
    assert bag2nus._default_split('scene_a', 9212) == benchmark.HAZARD_SPLIT
    assert bag2nus._default_split('scene_a', 9301) == benchmark.HAZARD_CHECK_SPLIT
    assert bag2nus._default_split('scene_a', 9408) == benchmark.PLANNER_SPLIT
    # a training seed goes by the SHA-1 of the scene name: 1 in 5 names to validation
    assert bag2nus._default_split('scene_a', 12) == 'lunar_train'       # sha1 % 5 == 2
    assert bag2nus._default_split('scene_007', 12) == 'lunar_val'       # sha1 % 5 == 0
    assert bag2nus._default_split('scene_007', None) == 'lunar_val'
    assert set(benchmark.HELD_OUT_SPLITS) == {
        'lunar_benchmark', 'lunar_check', 'lunar_hazard', 'lunar_hazard_check', 'lunar_planner'}


def test_bag2nus_explicit_split_cannot_move_a_held_out_seed():
    assert bag2nus.split_for('scene_a', 9003) == benchmark.BENCHMARK_SPLIT
    assert bag2nus.split_for('scene_a', 9003, split='lunar_benchmark') == 'lunar_benchmark'
    assert bag2nus.split_for('scene_a', 12, split='lunar_train') == 'lunar_train'
    for seed in (9003, 9105, 9205, 9305):
        with pytest.raises(benchmark.HeldOutError, match=f'seed {seed} is held out'):
            bag2nus.split_for('scene_a', seed, split='lunar_train')


def test_fitting_refuses_held_out_seeds_and_validation_scenes():
    train = [{'name': 'scene_000', 'seed': 1}, {'name': 'scene_001'}]
    benchmark.check_fitting_scenes(train, {'lunar_train': ['scene_000', 'scene_001']})
    for seed in (9001, 9120, 9212, 9308):
        with pytest.raises(benchmark.HeldOutError, match=f'seed {seed}'):
            benchmark.check_fitting_scenes(train + [{'name': 'x', 'seed': seed}])
    with pytest.raises(benchmark.HeldOutError, match="split 'lunar_val'"):
        benchmark.check_fitting_scenes(train, {'lunar_val': ['scene_001']})
    assert 'lunar_val' in benchmark.NOT_FOR_FITTING
