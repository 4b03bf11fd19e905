r"""``scafusion eval``: nuScenes-style detection evaluation on nuScenes or custom classes.

Example::

    scafusion eval --results pred.json --gt-json gt.json --classes meteor:50,platform:40 \\
        --yaw-period-pi platform --ignore-tp meteor=attr_err --out eval_out --plots

Or run a model first (a training checkpoint ``.pt`` or a deploy ``.safetensors``)::

    scafusion eval --checkpoint work/latest.pt --dataroot data/lunar --version v1.0-lunar \\
        --split lunar_val --out eval_out

The checkpoint path runs :func:`scafusion_core.inference.run_inference` over the split
(GT from the same dataroot), writes ``OUT/results_nusc.json`` and evaluates it like the JSON
path.

Classes without ``--classes`` (:func:`default_classes`): the checkpoint's (its metadata: the
class names at the model's BEV range, and its half-turn-symmetric classes as
``--yaw-period-pi`` unless given); with ``--results``, the results' ``meta.class_names`` or
the class names of its boxes (the 10 nuScenes classes when they are all nuScenes names). When
the results' class names and ``--classes`` do not overlap, the evaluation fails with both
lists (:func:`check_class_overlap`) instead of scoring 0.
"""
import argparse
import json
import sys
from typing import Dict, List, Optional, Sequence

from scafusion_core.data.gt_filter import DEFAULT_MIN_VISIBLE_PIXELS, GT_FILTER_RULES, GTFilter

from . import loaders
from .metrics import DetectionMetrics, EvalConfig, evaluate, NUSCENES_CLASS_RANGE, TP_METRICS
from .report import markdown_table, print_summary, write_report

__all__ = ['evaluate', 'build_config', 'run', 'main']


def _metric(name: str) -> str:
    name = name.strip()
    if name in TP_METRICS:
        return name
    if f'{name}_err' in TP_METRICS:
        return f'{name}_err'
    raise argparse.ArgumentTypeError(f'unknown TP metric {name!r} (one of {TP_METRICS})')


def parse_classes(text: str) -> Dict[str, float]:
    """Parse ``name:range,name:range`` (a name alone gets the nuScenes range or 50 m)."""
    out = {}
    for item in filter(None, (s.strip() for s in text.split(','))):
        name, _, rng = item.partition(':')
        out[name.strip()] = float(rng) if rng else NUSCENES_CLASS_RANGE.get(name.strip(), 50.0)
    if not out:
        raise argparse.ArgumentTypeError('empty class list')
    return out


def default_classes(args: argparse.Namespace, model_cfg=None, pred=None,
                    meta: Optional[dict] = None) -> Optional[str]:
    """Fill ``args.classes`` (and ``args.yaw_period_pi``) when ``--classes`` is not given.

    From the model config ``model_cfg`` (the checkpoint's) if given, else from the results
    ``pred`` / ``meta``; returns the note printed about the choice (None: nothing changed).
    """
    if args.classes:
        return None
    if model_cfg is not None:
        pcr = model_cfg.data.point_cloud_range
        rng = max(abs(float(v)) for v in (pcr[0], pcr[1], pcr[3], pcr[4]))
        args.classes = ','.join(f'{c}:{rng:g}' for c in model_cfg.class_names)
        yaw = [c for c in model_cfg.data.yaw_period_pi if c in model_cfg.class_names]
        if not args.yaw_period_pi and yaw:
            args.yaw_period_pi = list(yaw)
        return (f'classes from the checkpoint: {args.classes}'
                + (f', yaw modulo pi: {",".join(args.yaw_period_pi)}' if yaw else '')
                + ' (--classes NAME:RANGE,... to change)')
    names = list((meta or {}).get('class_names') or [])
    if not names:
        names = sorted({b['detection_name'] for lst in (pred or {}).values() for b in lst})
    if not names or set(names) <= set(NUSCENES_CLASS_RANGE):
        return None             # the 10 nuScenes classes (build_config's default)
    args.classes = ','.join(names)
    return (f'classes from the results: {",".join(names)} (range '
            f'{",".join(f"{k}:{v:g}" for k, v in parse_classes(args.classes).items())} m; '
            '--classes NAME:RANGE,... to set it)')


def check_class_overlap(cfg: EvalConfig, pred: Dict[str, List[dict]]) -> None:
    """Raise a ValueError naming both lists when no predicted class is an evaluated class."""
    names = sorted({b['detection_name'] for lst in pred.values() for b in lst})
    if names and not set(names) & set(cfg.class_names):
        raise ValueError(f'the results hold classes {names}, none of the evaluated classes '
                         f'{list(cfg.class_names)}: pass --classes with the results\' classes, '
                         f'e.g. --classes {",".join(names)}')


def build_config(args: argparse.Namespace) -> EvalConfig:
    """Build the :class:`EvalConfig` from parsed CLI arguments."""
    ignore: Dict[str, List[str]] = {}
    for item in args.ignore_tp:
        cls, sep, metric = item.partition('=')
        if not sep:
            raise ValueError(f'--ignore-tp expects CLASS=METRIC, got {item!r}')
        ignore.setdefault(cls.strip(), []).append(_metric(metric))
    kw = {}
    if args.nds_tp_metrics:
        kw['nds_tp_metrics'] = tuple(_metric(m) for m in args.nds_tp_metrics.split(','))
    class_range = parse_classes(args.classes) if args.classes else dict(NUSCENES_CLASS_RANGE)
    for name in list(ignore) + list(args.yaw_period_pi):
        if name not in class_range:
            raise ValueError(f'class {name!r} is not evaluated (classes: {list(class_range)})')
    return EvalConfig(class_range=class_range, gt_filter=gt_filter_from_args(args),
                      min_lidar_points=1 if args.min_lidar_points is None
                      else args.min_lidar_points,
                      dist_ths=tuple(float(d) for d in args.dist_ths.split(',')),
                      dist_th_tp=args.dist_th_tp, yaw_period_pi=tuple(args.yaw_period_pi),
                      ignore_tp={k: tuple(v) for k, v in ignore.items()},
                      devkit_exceptions=not args.no_devkit_exceptions, **kw)


def gt_filter_from_args(args: argparse.Namespace, meta: Optional[dict] = None) -> GTFilter:
    """Return the evaluator's GT rule (``--gt-filter``, ``--min-visible-pixels``, sweeps).

    Sweeps: ``--gt-sweeps``, else the results' ``meta.merged_sweeps`` (written by the
    ``--checkpoint`` path), else 1 (the key sweep). ValueError when ``--min-lidar-points``
    is combined with a rule other than ``lidar``.
    """
    rule = getattr(args, 'gt_filter', 'lidar') or 'lidar'
    if rule != 'lidar' and getattr(args, 'min_lidar_points', None) is not None:
        raise ValueError(f'--min-lidar-points applies to --gt-filter lidar only (got '
                         f'--gt-filter {rule})')
    sweeps = getattr(args, 'gt_sweeps', None)
    if sweeps is None:
        sweeps = int((meta or {}).get('merged_sweeps', 1))
    return GTFilter(rule, getattr(args, 'min_visible_pixels', DEFAULT_MIN_VISIBLE_PIXELS),
                    sweeps=sweeps)


def run(pred_results: dict, gt: dict, cfg: EvalConfig, out_dir: str, meta: Optional[dict] = None,
        method_name: str = 'SCAFusion', plots: bool = False, ego_xyz=None,
        verbose: bool = True, figure_kw: Optional[dict] = None) -> DetectionMetrics:
    """Evaluate, write the report (and figures) to ``out_dir``; return the metrics.

    ``figure_kw``: extra arguments of :func:`.figures.write_all` (thresholds, hazards, ...).
    """
    metrics = evaluate(pred_results, gt, cfg)
    write_report(metrics, out_dir, meta, method_name)
    if plots:
        import os
        from . import figures
        kw = dict(ego_xyz=ego_xyz)
        kw.update(figure_kw or {})
        figures.write_all(metrics, os.path.join(out_dir, 'plots'), **kw)
    if verbose:
        print(print_summary(metrics))
        print(markdown_table(metrics, method_name))
    return metrics


def write_bootstrap(metrics: DetectionMetrics, cfg: EvalConfig, out_dir: str, method_name: str,
                    rounds: int, seed: int = 0, baseline=None, groups=None) -> dict:
    """Run the paired bootstrap of ``metrics``; write ``OUT/bootstrap.{json,md}``.

    ``baseline``: an optional ``(name, raw predictions)`` scored on the same draws (the
    reference of the deltas). ``groups``: ``{sample: scene}`` for the block bootstrap over
    scenes (default: resample key frames). Returns the
    :func:`~.bootstrap.paired_bootstrap` result.
    """
    import os
    from . import bootstrap
    from .metrics import filter_boxes
    preds = {method_name: metrics.pred_boxes}
    ref = method_name
    if baseline is not None:
        name, raw = baseline
        if name == method_name:
            name += ' (baseline)'
        base = {t: list(v) for t, v in raw.items() if t in metrics.gt_boxes}
        preds = {name: filter_boxes(base, cfg.class_range)[0], method_name: metrics.pred_boxes}
        ref = name
    res = bootstrap.paired_bootstrap(metrics.gt_boxes, preds, cfg, n=rounds, seed=seed,
                                     reference=ref, groups=groups)
    os.makedirs(out_dir, exist_ok=True)
    with open(os.path.join(out_dir, 'bootstrap.json'), 'w') as f:
        json.dump(res, f, indent=1)
    pct = int(round(100 * res['level']))
    unit = (f'{res["units"]} scenes (block bootstrap, {res["samples"]} samples)'
            if res['unit'] == 'scene' else f'{res["samples"]} samples')
    lines = [f'# Paired bootstrap: {rounds} rounds over {unit}, seed {seed}',
             '', f'| Method | metric | value | {pct}% CI |', '|---|---|---|---|']
    for m, vals in res['methods'].items():
        for k, v in vals.items():
            lines.append(f'| {m} | {k} | {100 * res["point"][m][k]:.1f} | '
                         f'[{100 * v["lo"]:.1f}, {100 * v["hi"]:.1f}] |')
    text = '\n'.join(lines) + '\n'
    if res['delta']:
        keys = ['mAP', 'NDS'] + [f'AP {c}' for c in cfg.class_names]
        text += '\n' + bootstrap.markdown(res, keys)
    with open(os.path.join(out_dir, 'bootstrap.md'), 'w') as f:
        f.write(text)
    print(text)
    return res


def write_bands(args: argparse.Namespace, metrics: DetectionMetrics, cfg: EvalConfig,
                gt: Dict[str, List[dict]], pred: Dict[str, List[dict]]) -> Optional[dict]:
    """Write ``OUT/bands.*`` and ``OUT/hazard_recall.*`` as the arguments ask; return them."""
    import dataclasses
    from . import bands
    from .metrics import filter_boxes
    out, text = {}, []
    if args.distance_bands:
        rows = bands.band_metrics(metrics.gt_boxes, metrics.pred_boxes, cfg,
                                  bands.parse_edges(args.distance_bands))
        out['distance'] = rows
        text.append(bands.bands_markdown('BEV distance to the rover', rows))
    for item in args.size_bands:
        cls, sep, edges = item.partition(':')
        if not sep or cls not in cfg.class_range:
            raise ValueError(f'--size-bands expects CLASS:EDGES with an evaluated class, got '
                             f'{item!r}')
        rows = bands.band_metrics(metrics.gt_boxes, metrics.pred_boxes, cfg,
                                  bands.parse_edges(edges), key=bands.box_extent,
                                  classes=[cls])
        out[f'size:{cls}'] = rows
        text.append(bands.bands_markdown(f'{cls} size (largest horizontal side)', rows))
    if text:
        _write_pair(args.out, 'bands', out, f'# Bands (GT filter: {cfg.describe_gt()})\n\n'
                    + '\n'.join(text))
    if args.hazard_recall:
        thr = {c: args.recall_score_threshold for c in cfg.class_names}
        rec, md = {}, ['# Hazard recall at %g m (centre distance)\n' % cfg.dist_th_tp]
        for n_pts, title in ((1, 'Devkit semantics: GT with >= 1 LiDAR point'),
                             (0, 'Every GT box, also those without a LiDAR point')):
            c = dataclasses.replace(cfg, min_lidar_points=n_pts)
            g = filter_boxes(gt, c.class_range, n_pts)[0]
            p = filter_boxes({t: pred.get(t, []) for t in gt}, c.class_range)[0]
            rec[f'min_lidar_points={n_pts}'] = r = bands.hazard_recall(g, p, c, thr)
            md.append(bands.recall_markdown(title, r))
        out['hazard_recall'] = rec
        _write_pair(args.out, 'hazard_recall', rec, '\n'.join(md))
    if out:
        print('\n'.join(text))
    return out or None


def _write_pair(out_dir: str, stem: str, data: dict, text: str) -> None:
    import os
    os.makedirs(out_dir, exist_ok=True)
    with open(os.path.join(out_dir, stem + '.json'), 'w') as f:
        json.dump(data, f, indent=1)
    with open(os.path.join(out_dir, stem + '.md'), 'w') as f:
        f.write(text)


def on_split(pred: Dict[str, List[dict]], nus: 'loaders.NuScenesGT', what: str = 'prediction'
             ) -> Dict[str, List[dict]]:
    """Attach ego translations and drop bike-rack boxes; ValueError if a sample is unknown."""
    unknown = [t for t in pred if t not in nus.ego_xyz]
    if unknown:
        raise ValueError(f'{len(unknown)} {what} samples are not in the GT split, e.g. '
                         f'{unknown[0]!r}')
    pred = loaders.attach_ego_translation(pred, nus.ego_xyz)
    return loaders.filter_bike_racks(pred, nus.bike_racks)


def bootstrap_results(results: Dict[str, str], dataroot: str, version: str,
                      split: Optional[str], cfg: EvalConfig, rounds: int, seed: int = 0,
                      reference: Optional[str] = None, unit: str = 'scene') -> dict:
    """Run the paired bootstrap of several results JSONs ``{method: path}`` on one split.

    GT, range and ``num_pts`` filters are those of :func:`main`; ``unit`` ``'scene'`` resamples
    whole scenes (block bootstrap), ``'sample'`` key frames.
    """
    from . import bootstrap
    from .metrics import filter_boxes
    nus = loaders.NuScenesGT(dataroot, version, split, cfg.class_names)
    gt = loaders.filter_bike_racks(nus.boxes, nus.bike_racks)
    gt_f = filter_boxes(gt, cfg.class_range, cfg.min_lidar_points, cfg.gt_filter)[0]
    preds = {}
    for name, path in results.items():
        pred = on_split(loaders.load_results(path)[0], nus, path)
        preds[name] = filter_boxes(pred, cfg.class_range)[0]
    return bootstrap.paired_bootstrap(gt_f, preds, cfg, n=rounds, seed=seed,
                                      reference=reference,
                                      groups=nus.scene_of if unit == 'scene' else None)


# ------------------------------------------------------------------------------------------
# The hazard metric (--hazards) and the node's thresholds (also used by --plots).
# ------------------------------------------------------------------------------------------

def node_thresholds(args: argparse.Namespace, class_names: Sequence[str]) -> dict:
    """Resolve the score thresholds and hazard classes of ``--hazards`` / ``--plots``.

    ``--score-threshold CLS:V`` values are used as given; the other classes take the node
    parameter file's (``--thresholds-from``, default ``config/scafusion_node.yaml``)
    ``score_threshold.<class>`` / ``score_threshold.default``, raised to its
    ``hazard.min_score``. Hazard classes: ``--hazard-classes`` (``''``: every class), else the
    file's ``hazard.classes`` (``['']``: every class). Returns ``{'thresholds': {class: v},
    'classes': tuple or None, 'source': str}``; ValueError when a class has no threshold.
    """
    import os
    from . import hazards
    explicit = hazards.parse_thresholds(args.score_threshold)
    path = args.thresholds_from or hazards.default_node_params()
    node = None
    if os.path.exists(path):
        node = hazards.read_node_params(path)
    elif args.thresholds_from:
        raise ValueError(f'--thresholds-from {path}: no such file')
    thr, missing = {}, []
    for c in class_names:
        if c in explicit or 'default' in explicit:
            thr[c] = float(explicit.get(c, explicit.get('default')))
        elif node is not None and (c in node['score_threshold']
                                   or 'default' in node['score_threshold']):
            v = node['score_threshold'].get(c, node['score_threshold'].get('default'))
            thr[c] = max(float(v), node['hazard_min_score'])
        else:
            missing.append(c)
    if missing:
        raise ValueError(f'no score threshold for {", ".join(missing)}: pass --score-threshold '
                         f'CLS:V or a --thresholds-from file that has them ({path} '
                         f'{"has none" if node else "does not exist"})')
    if args.hazard_classes is not None:
        classes = tuple(c.strip() for c in args.hazard_classes.split(',') if c.strip()) or None
    else:
        classes = None if node is None or node['hazard_classes'] is None else \
            tuple(node['hazard_classes'])
    unknown = [c for c in classes or () if c not in class_names]
    if unknown:
        raise ValueError(f'hazard class(es) {unknown} are not evaluated (classes: '
                         f'{list(class_names)})')
    source = ', '.join(f'{c} {v:g}' for c, v in thr.items()) + \
        (f' (explicit {sorted(explicit)})' if explicit else '') + \
        (f' from {path}' if node is not None else '')
    return {'thresholds': thr, 'classes': classes, 'source': source}


def hazard_frames(args: argparse.Namespace, cfg: EvalConfig, gt: Dict[str, List[dict]],
                  pred: Dict[str, List[dict]], nus) -> tuple:
    """Return ``(HazardConfig, {sample: FrameMatch}, thresholds)`` for ``--hazards``/``--plots``.

    GT: every box of the split (non-hazards decide "other object"); distances from the
    LiDAR's position (``NuScenesGT.lidar_xyz``; with ``--gt-json`` from ``ego_translation``).
    """
    from . import hazards
    node = node_thresholds(args, cfg.class_names)
    base = cfg.gt_filter or GTFilter()
    hcfg = hazards.HazardConfig(
        thresholds=node['thresholds'], classes=node['classes'], min_height=args.hazard_height,
        max_range=args.hazard_range, stopping_distance=args.stopping_distance,
        match_radius=args.hazard_match_radius,
        gt_filter=GTFilter('seen', base.min_visible_pixels, base.sweeps))
    frames = hazards.match_samples(gt, {t: pred.get(t, []) for t in gt}, hcfg,
                                   None if nus is None else nus.lidar_xyz)
    return hcfg, frames, node


def write_hazards(args: argparse.Namespace, hcfg, frames: dict, nus, method_name: str
                  ) -> dict:
    """Score the hazard metric; write ``OUT/hazards.{json,md}``; return the JSON content."""
    from . import hazards
    unit = args.bootstrap_unit
    if unit == 'auto':
        unit = 'sample' if nus is None else 'scene'
    if unit == 'scene' and nus is None:
        raise ValueError('--bootstrap-unit scene needs --dataroot (scenes)')
    groups = nus.scene_of if unit == 'scene' else None
    res = hazards.summarize(frames, hcfg, groups, rounds=args.hazard_bootstrap,
                            seed=args.bootstrap_seed)
    text = hazards.markdown(res, method_name)
    _write_pair(args.out, 'hazards', hazards.finite_or_none(res), text)
    print(text)
    return res


def plot_arguments(args: argparse.Namespace, hz: tuple, gt: Dict[str, List[dict]], nus
                   ) -> dict:
    """Figure arguments of ``--plots``: the node's thresholds, missed hazards, camera views."""
    hcfg, frames, node = hz
    kw = {'thresholds': node['thresholds'], 'hazards': frames, 'gt_raw': gt}
    if args.hazards:
        kw['extent'] = hcfg.max_range + 5.0
    if nus is not None:
        kw['ego_xyz'] = nus.lidar_xyz
        kw['cameras'] = loaders.camera_keyframes(args.dataroot, args.version, list(gt))
    return kw


def make_parser() -> argparse.ArgumentParser:
    """Return the argument parser of ``scafusion eval``."""
    p = argparse.ArgumentParser(prog='scafusion eval', description=__doc__.split('\n')[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument('--results', help='predictions in the nuScenes results JSON format')
    src.add_argument('--checkpoint', help='run this model on --dataroot first (.pt training '
                     'checkpoint or .safetensors deploy file)')
    gt = p.add_mutually_exclusive_group(required=True)
    gt.add_argument('--gt-json', help='GT in the results format (scores ignored)')
    gt.add_argument('--dataroot', help='nuScenes-format dataroot (needs --version)')
    p.add_argument('--version', help='table folder under the dataroot, e.g. v1.0-mini')
    p.add_argument('--split', help='split name from <dataroot>/<version>/splits.json '
                   '(default: every sample)')
    p.add_argument('--classes', help='name:range_m,... (default: the checkpoint\'s classes at '
                   'its range, else the results\' classes; the 10 nuScenes classes for '
                   'nuScenes results)')
    p.add_argument('--yaw-period-pi', action='append', default=[], metavar='CLASS',
                   help='orientation error modulo pi for CLASS (like barrier); repeatable')
    p.add_argument('--ignore-tp', action='append', default=[], metavar='CLASS=METRIC',
                   help='report METRIC (trans/scale/orient/vel/attr[_err]) of CLASS as NaN; '
                   'repeatable')
    p.add_argument('--nds-tp-metrics', help='comma list of TP metrics in NDS (default all 5)')
    p.add_argument('--dist-ths', default='0.5,1,2,4', help='matching thresholds in metres')
    p.add_argument('--dist-th-tp', type=float, default=2.0, help='threshold of the TP errors')
    p.add_argument('--no-devkit-exceptions', action='store_true',
                   help="do not apply the devkit's hard-coded barrier/traffic_cone rules")
    p.add_argument('--out', required=True, help='output folder')
    p.add_argument('--plots', action='store_true', help='write PNG figures to OUT/plots')
    p.add_argument('--method-name', default='SCAFusion', help='row name in the table')
    p.add_argument('--device', default='cpu', help='device of --checkpoint inference')
    p.add_argument('--runtime', default='torch', choices=('torch', 'onnxruntime'),
                   help='--checkpoint inference: dense parts on torch or onnxruntime (CPU, '
                   'batch size 1; graphs from --onnx-dir or exported to a cache on first use)')
    p.add_argument('--onnx-dir', default='', help='ONNX graphs of --checkpoint (--runtime '
                   'onnxruntime; written by "scafusion export CKPT --onnx DIR")')
    p.add_argument('--amp', action='store_true',
                   help='--checkpoint inference in float16 autocast (CUDA only)')
    p.add_argument('--batch-size', type=int, default=1, help='batch of --checkpoint inference')
    p.add_argument('--bootstrap', type=int, default=0, metavar='N',
                   help='N paired bootstrap rounds over the samples: 95%% intervals of mAP, '
                   'NDS and per-class AP in OUT/bootstrap.{json,md}')
    p.add_argument('--baseline', default=None, metavar='[NAME=]RESULTS',
                   help='with --bootstrap: also score this results JSON on the same draws '
                   'and report (this method - baseline) with its interval')
    p.add_argument('--bootstrap-seed', type=int, default=0)
    p.add_argument('--bootstrap-unit', choices=('auto', 'scene', 'sample'), default='auto',
                   help='resampling unit: whole scenes (block bootstrap; needs --dataroot) or '
                   'single key frames; auto (default): scenes with --dataroot, key frames with '
                   '--gt-json (no scene table)')
    p.add_argument('--min-lidar-points', type=int, default=None, metavar='N',
                   help='with --gt-filter lidar: drop GT boxes with fewer than N LiDAR points '
                   '(default 1: the devkit rule); 0 keeps every GT box; the report is then '
                   'marked as not devkit semantics')
    add_gt_filter_arguments(p)
    p.add_argument('--distance-bands', default='', metavar='EDGES',
                   help='also report AP / recall per BEV distance band, e.g. 0,10,20,25.6 '
                   '(OUT/bands.{json,md})')
    p.add_argument('--size-bands', action='append', default=[], metavar='CLASS:EDGES',
                   help='also report AP / recall of CLASS per size band (largest horizontal '
                   'side, m), e.g. meteor:0,0.4,0.8,2; repeatable')
    p.add_argument('--hazard-recall', action='store_true',
                   help='write OUT/hazard_recall.{json,md}: recall at --dist-th-tp with the '
                   'LiDAR-point filter and without it (two separate tables)')
    p.add_argument('--recall-score-threshold', type=float, default=0.3,
                   help='score threshold of the hazard recall (default 0.3, the parameter '
                   'table\'s score_threshold.default; the per-class thresholds of the shipped '
                   'lunar parameter file are in config/scafusion_node.yaml)')
    add_hazard_arguments(p)
    return p


def add_gt_filter_arguments(p: argparse.ArgumentParser) -> None:
    """Add ``--gt-filter``, ``--min-visible-pixels`` and ``--gt-sweeps``."""
    p.add_argument('--gt-filter', choices=GT_FILTER_RULES, default='lidar',
                   help='GT rule of the AP tables (data/gt_filter.py): lidar (default, the '
                   'devkit: a key-sweep LiDAR point), seen (a LiDAR point in the merged sweeps '
                   'or >= --min-visible-pixels camera pixels) or all; not lidar marks the '
                   'report as not devkit semantics')
    p.add_argument('--min-visible-pixels', type=int, default=DEFAULT_MIN_VISIBLE_PIXELS,
                   metavar='N', help='seen: visible pixels (native camera resolution) that '
                   f'make a camera see a box (default {DEFAULT_MIN_VISIBLE_PIXELS})')
    p.add_argument('--gt-sweeps', type=int, default=None, metavar='N',
                   help='seen / LiDAR-hit: LiDAR sweeps counted, key sweep included (default: '
                   'the model\'s merged sweeps with --checkpoint or the results\' '
                   'meta.merged_sweeps, else 1); give the same N to compare models')


def add_hazard_arguments(p: argparse.ArgumentParser) -> None:
    """Add the flags of the hazard metric (``--hazards``; docs/hazard_metric.md)."""
    p.add_argument('--hazards', action='store_true',
                   help='write OUT/hazards.{json,md}: per-frame recall / precision of the '
                   'hazards at the node\'s thresholds (LiDAR-hit / camera-only, 5 m bands) '
                   'and the share of rocks caught before the stopping distance')
    p.add_argument('--hazard-classes', default=None, metavar='A,B',
                   help='hazard classes ("" = every class; default: hazard.classes of '
                   '--thresholds-from, where [""] is every class)')
    p.add_argument('--hazard-height', type=float, default=0.15, metavar='M',
                   help='hazards stand at least M above the ground (box height; default 0.15)')
    p.add_argument('--hazard-range', type=float, default=15.0, metavar='M',
                   help='hazards lie within M of the LiDAR (BEV; default 15)')
    p.add_argument('--stopping-distance', type=float, default=3.0, metavar='M',
                   help='per rock: detected at least once between --hazard-range and M '
                   '(default 3)')
    p.add_argument('--hazard-match-radius', type=float, default=1.0, metavar='M',
                   help='a published prediction matches a hazard whose centre is within M '
                   '(BEV, <=; default 1.0)')
    p.add_argument('--thresholds-from', default=None, metavar='YAML',
                   help='node parameter file giving score_threshold.* and hazard.* (default '
                   'config/scafusion_node.yaml)')
    p.add_argument('--score-threshold', action='append', default=[], metavar='CLS:V',
                   help='score threshold of CLS (or default:V), instead of the file\'s; '
                   'repeatable or comma-separated')
    p.add_argument('--hazard-bootstrap', type=int, default=1000, metavar='N',
                   help='bootstrap rounds of the hazard intervals (unit: --bootstrap-unit; '
                   'seed: --bootstrap-seed; default 1000; 0: no intervals)')


def _baseline_arg(text: str):
    name, sep, path = text.partition('=')
    return (name, path) if sep and name and path else ('baseline', text)


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Run ``scafusion eval``; return the exit code."""
    p = make_parser()
    args = p.parse_args(list(sys.argv[1:] if argv is None else argv))
    if args.dataroot and not args.version:
        p.error('--dataroot needs --version')
    if args.baseline and not args.bootstrap:
        p.error('--baseline needs --bootstrap N')
    try:
        return _main(p, args)
    except OSError as e:             # a missing / unreadable results, GT or dataroot file
        if e.filename:
            print(f'scafusion eval: cannot read {e.filename}: {e.strerror or e}',
                  file=sys.stderr)
        else:
            print(f'scafusion eval: {e}', file=sys.stderr)
    except ValueError as e:          # malformed JSON or tables (json errors are ValueErrors)
        print(f'scafusion eval: {e}', file=sys.stderr)
    return 1


def _main(p: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    model = None
    if args.dataroot:
        from scafusion_core.data.dataroot import check_dataroot
        check_dataroot(args.dataroot, args.version)     # DatarootError: a ValueError
    if args.checkpoint:
        if not args.dataroot:
            p.error('--checkpoint needs --dataroot and --version (the images and point clouds)')
        from scafusion_core.checkpoint import CheckpointError
        from scafusion_core.allocator import retain_freed_memory
        from scafusion_core.deploy import load_deploy
        retain_freed_memory()
        try:
            if args.runtime == 'onnxruntime':
                if args.device != 'cpu' or args.batch_size != 1:
                    p.error('--runtime onnxruntime runs on --device cpu with --batch-size 1')
                from scafusion_core.onnx_deploy import load_onnx_detector
                model = load_onnx_detector(args.checkpoint, args.onnx_dir,
                                           log=lambda m: print(m, file=sys.stderr))
            else:
                model = load_deploy(args.checkpoint, device=args.device)
        except CheckpointError as e:
            print(f'scafusion eval: {e}', file=sys.stderr)
            return 1
        note = default_classes(args, model.cfg)
    else:
        pred, meta = loaders.load_results(args.results)
        note = default_classes(args, None, pred, meta)
    if note:
        print(f'scafusion eval: {note}', file=sys.stderr)
    try:
        cfg = build_config(args)
    except (ValueError, argparse.ArgumentTypeError) as e:
        p.error(str(e))
    if model is not None:
        import os
        from scafusion_core.data.dataset import build_dataset, gt_filter_of
        from scafusion_core.deploy import read_input_spec
        from scafusion_core.inference import run_inference
        input_warnings = []         # the checkpoint's input spec vs the dataroot's images

        def warn(text):
            input_warnings.append(text)
            print(f'scafusion eval: warning: {text}', file=sys.stderr)
        dataset = build_dataset(model.cfg, args.dataroot, args.version, args.split,
                                spec=read_input_spec(args.checkpoint), log=warn)
        results = run_inference(model, dataset, batch_size=args.batch_size,
                                device=args.device, amp=args.amp,
                                meta={'checkpoint': os.path.abspath(args.checkpoint),
                                      'merged_sweeps': gt_filter_of(model.cfg).sweeps,
                                      'input_warnings': input_warnings})
        os.makedirs(args.out, exist_ok=True)
        with open(os.path.join(args.out, 'results_nusc.json'), 'w') as f:
            json.dump(results, f)
        pred, meta = loaders.parse_results(results)
    if args.gt_sweeps is None and 'merged_sweeps' in meta:
        import dataclasses
        cfg = dataclasses.replace(cfg, gt_filter=gt_filter_from_args(args, meta))
    check_class_overlap(cfg, pred)
    ego_xyz = None
    if args.dataroot:
        nus = loaders.NuScenesGT(args.dataroot, args.version, args.split, cfg.class_names)
        gt, ego_xyz = nus.boxes, nus.ego_xyz
        gt = loaders.filter_bike_racks(gt, nus.bike_racks)
    else:
        nus = None
        gt = loaders.load_gt_json(args.gt_json)
    base = None
    try:
        if nus is not None:
            pred = on_split(pred, nus)
        if args.baseline:
            base_name, base_path = _baseline_arg(args.baseline)
            base, _ = loaders.load_results(base_path)
            if nus is not None:
                base = on_split(base, nus, 'baseline')
        hz = None
        figure_kw = {}
        if args.hazards or args.plots:
            hz = hazard_frames(args, cfg, gt, pred, nus)
            figure_kw = plot_arguments(args, hz, gt, nus)
        metrics = run(pred, gt, cfg, args.out, meta, args.method_name, args.plots, ego_xyz,
                      figure_kw=figure_kw)
        if args.hazards:
            write_hazards(args, hz[0], hz[1], nus, args.method_name)
        if args.bootstrap:
            groups = None
            unit = args.bootstrap_unit
            if unit == 'auto':
                unit = 'sample' if nus is None else 'scene'
            if unit == 'scene':
                if nus is None:
                    raise ValueError('--bootstrap-unit scene needs --dataroot (scenes); use '
                                     '--bootstrap-unit sample with --gt-json')
                groups = nus.scene_of
            write_bootstrap(metrics, cfg, args.out, args.method_name, args.bootstrap,
                            args.bootstrap_seed,
                            None if base is None else (base_name, base), groups)
        write_bands(args, metrics, cfg, gt, pred)
    except ValueError as e:
        print(f'scafusion eval: {e}', file=sys.stderr)
        return 1
    print(json.dumps({'out': args.out}))
    return 0


if __name__ == '__main__':
    sys.exit(main())
