"""Scene seeds of the held-out lunar benchmark and of training.

The simulator builds one scene per integer seed. Seeds in :data:`BENCHMARK_SEEDS` are the fixed,
held-out lunar benchmark: training, validation and tuning never use them, and the benchmark
is always generated from exactly these seeds so results stay comparable across runs.
Training and validation scenes come from :data:`TRAIN_SEED_RANGE` (``range`` semantics:
start inclusive, stop exclusive), which does not overlap the benchmark seeds.
"""

#: The held-out lunar benchmark scenes (24 seeds, 9001-9024). Never train or tune on these.
#: 24 scenes of 10 s give 480 key frames; results resample whole scenes (block bootstrap).
BENCHMARK_SEEDS = tuple(range(9001, 9025))

#: The confirmation scenes (20 seeds, 9101-9120; 400 key frames), recorded after every design
#: choice of the point refiner had been made on the benchmark: a model's figures on them are
#: the untouched ones. Never train, tune or choose on these either.
CHECK_SEEDS = tuple(range(9101, 9121))

#: Name of the confirmation split (``scafusion bag2nus`` default for the seeds above).
CHECK_SPLIT = 'lunar_check'

#: The held-out hazard benchmark (12 seeds, 9201-9212): scenes recorded with boulder fields
#: (``scafusion sim --boulder-fields 3``, 10 s each) so that a planner's metric
#: (``scafusion eval --hazards``) counts enough distinct hazard rocks. Never train or tune on
#: these.
HAZARD_SEEDS = tuple(range(9201, 9213))

#: Name of the hazard benchmark split (``scafusion bag2nus`` default for the seeds above).
HAZARD_SPLIT = 'lunar_hazard'

#: The hazard confirmation scenes (8 seeds, 9301-9308), scored once for the shipped model.
HAZARD_CHECK_SEEDS = tuple(range(9301, 9309))

#: Name of the hazard confirmation split.
HAZARD_CHECK_SPLIT = 'lunar_hazard_check'

#: The held-out planner scenes (8 seeds, 9401-9408): boulder-field scenes recorded with a
#: narrow rock-free corridor (``scafusion sim --boulder-fields 3 --path-clear 1``, 12 s each)
#: so that rocks pass within the 3 m stopping distance and the hazard map's
#: ``near_rocks_lethal`` (``bench/hazard_map_planner.py``) can be counted. Never tune on
#: these; the map's rules are chosen on validation seeds 5201-5204 recorded the same way.
PLANNER_SEEDS = tuple(range(9401, 9409))

#: Name of the planner split.
PLANNER_SPLIT = 'lunar_planner'

#: Seeds for training / validation scenes: ``range(*TRAIN_SEED_RANGE)`` = 1 .. 8999.
TRAIN_SEED_RANGE = (1, 9000)

#: Name of the benchmark split written by ``scafusion bag2nus`` into ``splits.json``.
BENCHMARK_SPLIT = 'lunar_benchmark'

#: Splits that training, ablation and ``scafusion refine`` refuse.
HELD_OUT_SPLITS = (BENCHMARK_SPLIT, CHECK_SPLIT, HAZARD_SPLIT, HAZARD_CHECK_SPLIT,
                   PLANNER_SPLIT)


#: Every held-out seed (benchmark, confirmation, hazard benchmark and its confirmation,
#: planner scenes).
HELD_OUT_SEEDS = frozenset(BENCHMARK_SEEDS) | frozenset(CHECK_SEEDS) | frozenset(
    HAZARD_SEEDS) | frozenset(HAZARD_CHECK_SEEDS) | frozenset(PLANNER_SEEDS)

#: Validation split: thresholds and model choices are made on it, so fitting
#: (``train``, ``ablate``, ``refine``) refuses it as well.
VALIDATION_SPLIT = 'lunar_val'

#: Splits the fitting commands refuse: the held-out ones and validation.
NOT_FOR_FITTING = HELD_OUT_SPLITS + (VALIDATION_SPLIT,)


class HeldOutError(ValueError):
    """A fitting command was asked to read held-out or validation scenes."""


def is_held_out_seed(seed) -> bool:
    """Return True if ``seed`` is one of the held-out scenes' seeds."""
    return seed is not None and int(seed) in HELD_OUT_SEEDS


def check_fitting_scenes(scenes, splits=None, what: str = 'training') -> None:
    """Refuse fitting on held-out or validation scenes, by recorded seed and by split.

    ``scenes``: the scene records a fitting command would read (``scene.json`` rows; those
    written by ``scafusion bag2nus`` carry the simulator ``seed``). ``splits``: the dataroot's
    ``{split: [scene names]}`` (``splits.json``), or None. Raises :class:`HeldOutError` naming
    the scenes.
    """
    bad = [f"{s.get('name')} (seed {s['seed']})" for s in scenes
           if is_held_out_seed(s.get('seed'))]
    if bad:
        raise HeldOutError(f'{what} would read held-out scenes {bad[:5]}'
                           f'{" ..." if len(bad) > 5 else ""}: never fit on them')
    names = {s.get('name') for s in scenes}
    for split in NOT_FOR_FITTING:
        inside = sorted(names & set((splits or {}).get(split, ())))
        if inside:
            raise HeldOutError(f'{what} would read scenes of split {split!r} {inside[:5]}: '
                               'choose a fitting split (e.g. --split lunar_train)')


def is_benchmark_seed(seed) -> bool:
    """Return True if ``seed`` belongs to the held-out benchmark."""
    return int(seed) in BENCHMARK_SEEDS


def training_seeds(count, start=None):
    """Return ``count`` consecutive training seeds (never benchmark seeds).

    Starts at ``start`` (default: the start of :data:`TRAIN_SEED_RANGE`); raises ``ValueError``
    if the request leaves the training range.
    """
    lo, hi = TRAIN_SEED_RANGE
    start = lo if start is None else int(start)
    if start < lo or start + count > hi:
        raise ValueError(f'training seeds must lie in range{TRAIN_SEED_RANGE}')
    return list(range(start, start + count))
