"""Parameters of ``scafusion_node`` and the loader of ``config/scafusion_node.yaml``.

Definitions (default, description, read-only) are used by the node and by offline replay.

Names are dotted (``hazard.resolution``), as ROS 2 flattens nested YAML keys. Cameras are
listed by name in ``cameras.names``; camera ``c`` reads ``cameras.c.image_topic``,
``cameras.c.camera_info_topic`` and ``cameras.c.T_base_camera`` (16 floats, row-major 4x4).
Extrinsics come from TF when ``tf.enabled`` and the transform exists (the matrices are the
fallback); odometry from ``input.odometry`` or, with ``odometry_source: tf``, from
``tf.odom_frame -> base_frame``.
Per-class score thresholds are ``score_threshold.<class>`` with ``score_threshold.default``
for the other classes. ``use_sim_time`` is rclpy's own parameter (set it in the YAML or on the
command line); it is not declared here.
"""
from dataclasses import dataclass, replace
from importlib import resources
from typing import Any, Dict, List, Optional, Tuple

import numpy as np

IDENTITY16 = [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0]
SYNC_MODES = ('lidar_triggered', 'approximate')
DEVICES = ('cpu', 'cuda')


TYPES = ('bool', 'integer', 'double', 'string', 'string_array', 'double_array')


@dataclass(frozen=True)
class ParamDef:
    """One parameter: name, default, description, read-only, type, range, choices.

    ``type`` (one of :data:`TYPES`) is inferred from the default when empty; ``range``
    ``(lo, hi)`` (inclusive) bounds a number, ``choices`` a string. The node declares each
    parameter statically typed with these (:func:`descriptor`), the offline tools check
    values with :func:`check_types`, the README's parameter reference is :func:`reference`.
    """

    name: str
    default: Any
    description: str
    read_only: bool = False
    type: str = ''
    range: Optional[Tuple[float, float]] = None
    choices: Tuple[str, ...] = ()

    def __post_init__(self):
        if not self.type:
            object.__setattr__(self, 'type', _infer_type(self.default))
        if self.type not in TYPES:
            raise ValueError(f'{self.name}: unknown parameter type {self.type!r}')


def _infer_type(value) -> str:
    if isinstance(value, bool):
        return 'bool'
    if isinstance(value, int):
        return 'integer'
    if isinstance(value, float):
        return 'double'
    if isinstance(value, str):
        return 'string'
    if isinstance(value, (list, tuple)) and value and all(isinstance(v, str) for v in value):
        return 'string_array'
    if isinstance(value, (list, tuple)) and value and all(
            isinstance(v, float) for v in value):
        return 'double_array'
    raise ValueError(f'cannot infer a parameter type from {value!r}')


PARAMS: List[ParamDef] = [
    ParamDef('input.pointcloud', '/pc_scan', 'PointCloud2 topic (x, y, z, intensity)'),
    ParamDef('input.odometry', '/odom', 'nav_msgs/Odometry topic (odom <- base_link)'),
    ParamDef('intensity_field', 'intensity',
             'PointCloud2 field read as intensity (kitti2bag: i; Ouster: reflectivity); '
             'empty = none (zeros)', True),
    ParamDef('intensity_scale', 1.0,
             'factor applied to the intensity field: the models were trained on 0-255 '
             '(255.0 for a 0-1 reflectance such as KITTI\'s)', True),
    ParamDef('image_resize', 'model',
             'camera input resize: model (the model file\'s input spec: the trained factor on '
             'the trained image size, else fit, with a warning naming both sizes), fit (from '
             'the incoming image size: the smallest scale that covers the model input, then a '
             'bottom-centre crop, as BEVFusion\'s test pipeline), preset (the trained factor '
             'whatever the size) or a number as a string (\'0.45\')', True),
    ParamDef('cameras.names', ['front'], 'camera names, in model order', True),
    ParamDef('use_compressed_images', False,
             'subscribe to <image_topic>/compressed (sensor_msgs/CompressedImage)', True),
    ParamDef('checkpoint', '',
             'deploy checkpoint (.safetensors); empty = the shipped lunar-lite model', True),
    ParamDef('preset', '', 'expected preset of the checkpoint (empty = take the checkpoint\'s)',
             True),
    ParamDef('device', 'cpu', 'torch device: cpu or cuda', True),
    ParamDef('runtime', 'torch', 'torch or onnxruntime (dense parts as ONNX graphs on the CPU; '
             'see scafusion_core/onnx_deploy.py)', True),
    ParamDef('onnx_dir', '', 'runtime onnxruntime: folder of "scafusion export CKPT --onnx '
             'DIR" (empty = exported into a cache folder on first start, about 25 s)', True),
    ParamDef('linear_backend', 'auto', 'runtime torch on the CPU: library of the linear layers: '
             'auto (oneDNN where it times >= 10 % faster than MKL on the model\'s layers at '
             'load; MKL runs its generic path on AMD CPUs), torch (MKL) or onednn '
             '(scafusion_core/models/linear_backend.py)', True),
    ParamDef('threads', 0, 'torch CPU threads for inference: 0 = torch\'s default (one per '
             'physical core; fastest on a quiet 2-core machine), 1 when the cores are shared '
             'with busy processes (2-core lite: 0.30 -> 0.40 s quiet, 0.63 -> 0.40 s beside '
             'a busy process; bench/model.py contended_*)', True),
    ParamDef('score_threshold.default', 0.3, 'score threshold of classes not listed'),
    ParamDef('max_camera_lidar_delay', 0.12,
             'seconds; a camera whose closest frame is this far from the cloud stamp (older '
             'or newer) is masked (camera_mask 0, output flagged degraded)'),
    ParamDef('sweeps', -1, 'past LiDAR sweeps merged into each frame (-1 = the model file\'s '
             'input spec)', True),
    ParamDef('max_sweep_age', -1.0, 'seconds; older past sweeps are not merged (-1 = the '
             'model file\'s input spec, 1.0 in files that do not record it)'),
    ParamDef('remove_close', -1.0, 'metres; past-sweep points this close to the sensor (|x|, '
             '|y|) are dropped, as LoadPointsFromMultiSweeps (-1 = the model file\'s input '
             'spec, 1.0 in files that do not record it)'),
    ParamDef('T_base_lidar', list(IDENTITY16), 'base_link <- lidar, 16 floats row-major', True),
    ParamDef('base_frame', 'base_link', 'odometry child frame (the rig frame)', True),
    ParamDef('tf.enabled', True, 'take LiDAR and camera extrinsics from /tf_static and /tf '
             '(base_frame <- the cloud / image frame) when present; T_base_lidar and '
             'cameras.<c>.T_base_camera are the fallback', True),
    ParamDef('tf.odom_frame', 'odom', 'parent frame of the TF odometry (odometry_source tf)',
             True),
    ParamDef('tf.cache_time', 10.0, 'seconds of /tf history kept', True),
    ParamDef('odometry_source', 'odom', 'odom (the input.odometry topic) or tf (tf.odom_frame '
             '-> base_frame on /tf)', True),
    ParamDef('output_frame', '', 'frame of the outputs: empty = the cloud frame, or the base '
             'frame (boxes moved with T_base_lidar)'),
    ParamDef('marker.lifetime', 0.3, 'seconds; markers vanish if the node stops (2-3 periods)'),
    ParamDef('marker.mode', 'replace', 'replace (re-use ids, delete leftovers) or deleteall'),
    ParamDef('hazard.resolution', 0.2, 'metres per hazard-map cell'),
    ParamDef('hazard.size', 0.0, 'metres; the square hazard map is centred on the output '
             'frame origin (0 = twice the preset\'s point-cloud range: 51.2 for lunar-lite)'),
    ParamDef('hazard.inflation_radius', 0.5, 'metres added around each hazard footprint'),
    ParamDef('hazard.sensor_range', 0.0, 'metres; cells farther away are unknown (-1) '
             '(0 = the preset\'s point-cloud range: 25.6 for lunar-lite)'),
    ParamDef('hazard.min_score', 0.0, 'detections below this score are not hazards'),
    ParamDef('hazard.classes', [''], 'classes that are hazards ([""] = every class)'),
    # remembered hazard map and tracks (issue 26; scafusion_ros.hazard_map, tracker, coverage)
    ParamDef('hazard.memory', True, 'run the remembered hazard map and the tracker '
             '(~/output/hazard_map from it, ~/output/hazard_map_odom in hazard.map_frame, '
             'track ids); false: the one-frame map of the detections, no track ids', True),
    ParamDef('hazard.coverage', 'sensors', 'sensors: a cell is free only where a LiDAR ground '
             'return or a ray at most hazard.height above the ground, or a camera (frustum up '
             'to hazard.camera_range less terrain occlusion) observed it '
             '(docs/planner_interface.md); range: the former rule, every cell within '
             'hazard.sensor_range', True, choices=('sensors', 'range')),
    ParamDef('hazard.map_frame', 'odom', 'frame of the remembered hazard map, a rolling '
             'window around the rover (the LiDAR-frame map is kept)', True),
    ParamDef('hazard.window', 0.0, 'metres; side of the odom-frame window (0 = hazard.size); '
             'hazards and free cells that leave it are forgotten', True, range=(0.0, 1000.0)),
    ParamDef('hazard.height', 0.15, 'metres; the smallest hazard the map must not call free',
             True, range=(0.01, 2.0)),
    ParamDef('hazard.camera_range', 0.0, 'metres; cameras observe cells up to this range, '
             'where the detector\'s recall is measured (0 = hazard.sensor_range)', True,
             range=(0.0, 200.0)),
    ParamDef('hazard.camera_free_min_range', 4.0, 'metres; a camera observes nothing free '
             'nearer to the LiDAR than this (the detector\'s recall is not measured there; '
             '0 = from the camera on)', True, range=(0.0, 200.0)),
    ParamDef('hazard.lidar_free_range', 10.0, 'metres; LiDAR returns farther away observe '
             'nothing free and clear no hazard (between sparse rings a rock top reads as ground)',
             True, range=(0.0, 200.0)),
    ParamDef('hazard.free_memory', 10.0, 'seconds a free observation is kept (0 = while the '
             'cell is in the window)', True, range=(0.0, 3600.0)),
    ParamDef('hazard.clear_rays', 3, 'low LiDAR rays across the core of a hazard\'s footprint '
             'to the ground beyond it (and no obstacle return in it) that clear the hazard',
             True, range=(1, 1_000_000)),
    ParamDef('hazard.lidar_obstacles', False, 'mark as lethal the cells where a LiDAR return '
             'stands hazard.lidar_obstacle_height or more above the ground model, in '
             'hazard.lidar_obstacle_frames frames, beside the detector\'s tracks; kept out of '
             'view like tracks; each low LiDAR ray across the cell takes a frame off '
             '(sensors coverage only)',
             True),
    ParamDef('hazard.ground_max_slope', 15.0, 'degrees; the steepest ground between '
             'neighbouring ground cells of the map\'s ground model (a steeper rise is an '
             'obstacle\'s face)', True, range=(1.0, 60.0)),
    ParamDef('hazard.lidar_obstacle_height', 0.15, 'metres above the local ground a return '
             'must stand to mark its cell', True, range=(0.01, 5.0)),
    ParamDef('hazard.lidar_obstacle_reference', 'ground', 'ground: a return\'s height is '
             'taken above the map\'s ground model; plane: above a plane fitted to the returns '
             'within hazard.lidar_obstacle_plane_radius of it (docs/planner_interface.md)', True,
             choices=('ground', 'plane')),
    ParamDef('hazard.lidar_obstacle_plane_radius', 0.6, 'metres; the half-width of the '
             'window of returns a plane reference is fitted to', True, range=(0.1, 10.0)),
    ParamDef('hazard.lidar_obstacle_min_range', 1.0, 'metres; nearer returns (the rover\'s own '
             'body) mark nothing', True, range=(0.0, 200.0)),
    ParamDef('hazard.lidar_obstacle_range', 10.0, 'metres; farther returns mark nothing '
             '(sparse rings, uncertain ground)', True, range=(0.1, 200.0)),
    ParamDef('hazard.lidar_obstacle_frames', 2, 'frames a cell must be marked in before it '
             'is lethal', True, range=(1, 127)),
    ParamDef('hazard.lidar_obstacle_min_returns', 1, 'returns standing '
             'hazard.lidar_obstacle_height above the ground that a cell and its 8 neighbours '
             'must hold in one frame for the cell to count that frame (1: any one)', True,
             range=(1, 100000)),
    ParamDef('hazard.miss_min_range', 4.0, 'metres; a camera looking at a track nearer to '
             'the LiDAR than this is no miss (the LiDAR\'s blind zone; the detector\'s recall '
             'is not measured there)', True, range=(0.0, 200.0)),
    ParamDef('hazard.max_speed', 2.0, 'm/s; an odometry step longer than max_speed * dt + '
             '0.5 m (or a turn beyond 1 rad/s * dt + 20 deg), or a stamp 0.5 s back, drops the '
             'memory and diagnostics name it', True, range=(0.1, 100.0)),
    ParamDef('tracks.gate', 1.0, 'metres; a detection joins the nearest track of its class '
             'within this distance (odom frame, rocks do not move)', True, range=(0.01, 100.0)),
    ParamDef('tracks.duplicate_gate', 0.7, 'metres; a detection left over after the '
             'association that lies this near a track its class matched (or started) in the '
             'same frame is a duplicate of that rock and takes its track', True,
             range=(0.01, 100.0)),
    ParamDef('tracks.moving_gate', 3.0, 'metres; the gate of tracks.moving_classes', True,
             range=(0.01, 100.0)),
    ParamDef('tracks.moving_classes', ['platform'], 'classes that may move (their track '
             'follows the latest detection; [""] = none)', True),
    ParamDef('tracks.clear_misses', 15, 'frames a camera looks at a track (hazard.miss_min_range '
             'or more away) without a detection before it is cleared (one 2 Hz image goes into '
             'about 3 of the 10 Hz LiDAR frames: 15 = 5 images)', True, range=(1, 10000)),
    ParamDef('tracks.miss_decay', 0.97, 'factor on a track\'s confidence per such frame '
             '(a detection raises it: c <- 1 - (1 - c)(1 - score))', True, range=(0.01, 1.0)),
    ParamDef('tracks.contradiction_decay', 0.5, 'factor on a track\'s confidence per frame in '
             'which LiDAR ground rays contradict it (hazard.clear_rays) without a detection; '
             'below 0.1 it is cleared (0: the first such frame clears it)', True,
             range=(0.0, 0.99)),
    ParamDef('tracks.lethal_confidence', 0.3, 'tracks this confident are lethal in the map',
             True, range=(0.0, 1.0)),
    ParamDef('tracks.max', 256, 'cap on tracks (which go first: tracks.cap_order)', True,
             range=(1, 100000)),
    ParamDef('tracks.cap_order', 'nearest', 'confidence: the cap keeps the most confident '
             'tracks; distance: the lethal tracks nearest the rover, then the others nearest '
             'the rover; nearest: the tracks nearest the rover, lethal or not', True,
             choices=('confidence', 'distance', 'nearest')),
    ParamDef('tracks.start_score', 0.0, 'detections scored below this only join tracks '
             '(and their duplicates), never start one (0: every detection may)', True,
             range=(0.0, 1.0)),
    ParamDef('tracks.footprint_spread', 0.0, 'metres; the most a lethal track\'s footprint '
             'grows by the RMS distance of its detections from its centre (a neighbour\'s '
             'detections that joined it; 0: no growth)', True, range=(0.0, 5.0)),
    ParamDef('tracks.satellite_gate', 0.5, 'metres; a detection joining a static track farther '
             'than this from its centre is kept beside it as a lethal footprint of that track '
             '(a neighbouring rock whose detections joined it; 0: off)', True,
             range=(0.0, 5.0)),
    ParamDef('tracks.satellite_max', 3, 'satellites a track keeps at most (the least recently '
             'refreshed goes)', True, range=(1, 64)),
    ParamDef('sync.mode', 'lidar_triggered',
             'lidar_triggered (closest camera within max_camera_lidar_delay, waiting at most '
             'camera_wait) or approximate (message_filters ApproximateTimeSynchronizer '
             'replica; clouds without a set after slop + camera_wait go LiDAR-only)', True),
    ParamDef('sync.slop', 0.06, 'approximate mode: max stamp spread (s)', True),
    ParamDef('sync.queue_size', 5, 'approximate mode: per-input queue', True),
    ParamDef('sync.safe', True, 'approximate mode: safe (True) or bug-compatible mode '
             '(measured in scafusion_ros/sync.py)', True),
    ParamDef('evaluation_mode', False,
             'always run inference, even with no subscriber (otherwise skipped)'),
    ParamDef('lidar_timeout', 0.5, 'seconds of wall time without a usable cloud before the '
             'outputs are cleared (all-unknown hazard map)'),
    ParamDef('time_jump_tolerance', 0.5,
             'seconds; a stamp this far behind its own input\'s newest resets what that input '
             'owns (bag loop); smaller steps back are out of order (skipped)'),
    ParamDef('odom_buffer_size', 400, 'odometry samples kept for interpolation', True),
    ParamDef('odom_qos_depth', 50, 'odometry subscription depth', True),
    ParamDef('diagnostics.period', 1.0, 'seconds between /diagnostics messages'),
    ParamDef('diagnostics.max_processing_time_ms', 5000.0,
             'total processing time above which diagnostics report WARN'),
    # robustness (issue 12)
    ParamDef('camera_wait', 0.05,
             'seconds (wall time); lidar_triggered mode holds a frame at most this long for '
             'a camera image that may still match it (0 = never wait). Set it from '
             'camera_lag_ms_p90 of /diagnostics (image arrival after its cloud); the sim bag '
             'played over DDS measured up to 11 ms (5 late images of 34 frames without a '
             'wait, none with 0.05)'),
    ParamDef('lidar_min_points', 1, 'finite points inside the model range below which the '
             'LiDAR is blind (all-unknown hazard map, no boxes, diagnostics ERROR)'),
    ParamDef('max_future_stamp', 5.0, 'seconds; a stamp this far ahead of the node clock is '
             'an outlier (counted as malformed, skipped)'),
    ParamDef('max_image_pixels', 4096 * 4096, 'compressed images whose header claims more '
             'pixels (or over twice the camera_info size) are malformed, never decoded'),
    ParamDef('camera_timeout', 1.0, 'seconds (wall time) without an image before '
             'diagnostics report the camera silent'),
    ParamDef('transport.profile', '', 'Fast DDS XML profile file, "shm" (the shipped '
             'large shared-memory profile for full 32/128-beam clouds) or "" (middleware '
             'defaults); read before the node starts (scafusion node)', True),
]
# types other than the default's, ranges (inclusive) and choices of the table above
CONSTRAINTS: Dict[str, Dict[str, Any]] = {
    'image_resize': {'choices': ('model', 'fit', 'preset', '<number>')},
    'runtime': {'choices': ('torch', 'onnxruntime')},
    'linear_backend': {'choices': ('auto', 'torch', 'onednn')},
    'threads': {'range': (0, 1024)},
    'score_threshold.default': {'range': (0.0, 1.0)},
    'max_camera_lidar_delay': {'range': (0.0, 10.0)},
    'sweeps': {'range': (-1, 100)},
    'max_sweep_age': {'range': (-1.0, 60.0)},
    'remove_close': {'range': (-1.0, 100.0)},
    'odometry_source': {'choices': ('odom', 'tf')},
    'marker.mode': {'choices': ('replace', 'deleteall')},
    'hazard.min_score': {'range': (0.0, 1.0)},
    'sync.mode': {'choices': SYNC_MODES},
    'camera_wait': {'range': (0.0, 1.0)},
    'lidar_min_points': {'range': (0, 2 ** 31 - 1)},
    'odom_buffer_size': {'range': (2, 1_000_000)},
}
PARAMS = [replace(d, **CONSTRAINTS.get(d.name, {})) for d in PARAMS]
PARAM_BY_NAME = {p.name: p for p in PARAMS}


def score_param_def(class_name: str, default: float) -> ParamDef:
    """``score_threshold.<class>`` (declared once the model's classes are known)."""
    return ParamDef(f'score_threshold.{class_name}', float(default),
                    f'score threshold of {class_name}', range=(0.0, 1.0))


def camera_param_defs(name: str) -> List[ParamDef]:
    """Per-camera parameters of camera ``name``."""
    return [
        ParamDef(f'cameras.{name}.image_topic', '/rgb_data', f'Image topic of {name}', True),
        ParamDef(f'cameras.{name}.camera_info_topic', '/rgb_data/camera_info',
                 f'CameraInfo topic of {name}', True),
        ParamDef(f'cameras.{name}.T_base_camera', list(IDENTITY16),
                 f'base_link <- {name} optical frame, 16 floats row-major', True),
    ]


SHIPPED_PROFILES = {'shm': 'fastdds_large_shm.xml'}
PROFILE_ENV = 'FASTRTPS_DEFAULT_PROFILES_FILE'   # Fast DDS 2.x (Jazzy)


def transport_profile_path(value: str) -> str:
    """File of a ``transport.profile`` value: '' (none), 'shm' (shipped) or a path."""
    value = str(value or '').strip()
    if not value:
        return ''
    if value in SHIPPED_PROFILES:
        return default_config_path(SHIPPED_PROFILES[value])
    import os
    if not os.path.isfile(value):
        raise ValueError(f'transport.profile: no such file {value!r}')
    return os.path.abspath(value)


def flatten(tree: dict, prefix: str = '') -> Dict[str, Any]:
    """Flatten nested dicts into dotted names."""
    out = {}
    for k, v in tree.items():
        key = f'{prefix}{k}'
        if isinstance(v, dict):
            out.update(flatten(v, key + '.'))
        else:
            out[key] = v
    return out


def default_config_path(name: str = 'scafusion_node.yaml') -> str:
    """Path of a shipped parameter file (package data, found with importlib.resources)."""
    return str(resources.files('scafusion_ros').joinpath('config', name))


def read_yaml(path: str, node_name: str = 'scafusion_node') -> Dict[str, Any]:
    """Read the ``ros__parameters`` of ``node_name`` (or ``/**``) from a ROS 2 params file."""
    import yaml
    with open(path) as f:
        doc = yaml.safe_load(f) or {}
    out = {}
    for key in ('/**', node_name, '/' + node_name):
        section = doc.get(key)
        if isinstance(section, dict):
            out.update(flatten(section.get('ros__parameters', {}) or {}))
    if not out and doc:
        raise ValueError(f'{path}: no "{node_name}:" or "/**:" section with ros__parameters')
    return out


_PY_TYPES = {'bool': 'a boolean', 'integer': 'an integer', 'double': 'a double (write 1.0, '
             'not 1)', 'string': 'a string', 'string_array': 'a list of strings',
             'double_array': 'a list of doubles (write 1.0, not 1)'}


def _has_type(value, kind: str) -> bool:
    if kind == 'bool':
        return isinstance(value, bool)
    if kind == 'integer':
        return isinstance(value, int) and not isinstance(value, bool)
    if kind == 'double':
        return isinstance(value, float)
    if kind == 'string':
        return isinstance(value, str)
    item = {'string_array': 'string', 'double_array': 'double'}[kind]
    return isinstance(value, (list, tuple)) and all(_has_type(v, item) for v in value)


def check_value(d: ParamDef, value) -> None:
    """Raise ValueError unless ``value`` has ``d``'s type and lies in its range.

    The node's declarations are statically typed (:func:`descriptor`), so rclpy refuses the
    same values; the offline tools (replay, bag2nus) check with this function.
    """
    if not _has_type(value, d.type):
        raise ValueError(f'parameter {d.name} must be {_PY_TYPES[d.type]}, got '
                         f'{type(value).__name__} {value!r}')
    if d.range is not None and not d.range[0] <= value <= d.range[1]:
        raise ValueError(f'parameter {d.name} must lie in [{d.range[0]}, {d.range[1]}], got '
                         f'{value!r}')


def definitions(values: Dict[str, Any]) -> Dict[str, ParamDef]:
    """Every definition that applies to ``values`` (global, per camera, per class)."""
    defs = dict(PARAM_BY_NAME)
    for cam in values.get('cameras.names', PARAM_BY_NAME['cameras.names'].default):
        defs.update({d.name: d for d in camera_param_defs(cam)})
    default = values.get('score_threshold.default', 0.3)
    for name in values:
        if name.startswith('score_threshold.') and name not in defs:
            defs[name] = score_param_def(name.split('.', 1)[1], default)
    return defs


def resolve(values: Optional[Dict[str, Any]] = None) -> Dict[str, Any]:
    """Defaults + ``values`` (dotted names) with the per-camera defaults filled in.

    Known names are type- and range-checked (:func:`check_value`; ValueError).
    """
    values = dict(values or {})
    defs = definitions(values)
    for name, v in values.items():
        if name in defs:
            check_value(defs[name], v)
    out = {p.name: p.default for p in PARAMS}
    out.update(values)
    for cam in out['cameras.names']:
        for p in camera_param_defs(cam):
            out.setdefault(p.name, p.default)
    return out


def descriptor(d: ParamDef):
    """``rcl_interfaces/ParameterDescriptor`` of ``d``: type, range, choices, read-only."""
    from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                    ParameterType)
    kind = {'bool': ParameterType.PARAMETER_BOOL, 'integer': ParameterType.PARAMETER_INTEGER,
            'double': ParameterType.PARAMETER_DOUBLE, 'string': ParameterType.PARAMETER_STRING,
            'string_array': ParameterType.PARAMETER_STRING_ARRAY,
            'double_array': ParameterType.PARAMETER_DOUBLE_ARRAY}[d.type]
    desc = ParameterDescriptor(name=d.name, type=kind, description=d.description,
                               read_only=d.read_only)
    if d.choices:
        desc.additional_constraints = 'one of: ' + ', '.join(d.choices)
    if d.range is not None and d.type == 'double':
        desc.floating_point_range = [FloatingPointRange(
            from_value=float(d.range[0]), to_value=float(d.range[1]), step=0.0)]
    elif d.range is not None and d.type == 'integer':
        desc.integer_range = [IntegerRange(from_value=int(d.range[0]),
                                           to_value=int(d.range[1]), step=1)]
    return desc


README_BEGIN = '<!-- parameter reference: generated by python -m scafusion_ros.params -->'
README_END = '<!-- end of the parameter reference -->'


def _fmt(v) -> str:
    if isinstance(v, (list, tuple)):
        if len(v) == 16 and all(isinstance(x, float) for x in v):
            return 'identity' if list(v) == IDENTITY16 else '16 floats'
        return '[' + ', '.join(repr(x) for x in v) + ']'
    return repr(v) if isinstance(v, str) else str(v).lower() if isinstance(v, bool) else str(v)


def reference() -> str:
    """Generate the README's markdown table of every parameter from the definitions."""
    rows = ['| parameter | type | default | range / choices | description |',
            '|---|---|---|---|---|']
    defs = list(PARAMS) + [score_param_def('<class>', 0.3)] + camera_param_defs('<c>')
    for d in defs:
        lim = (f'[{d.range[0]}, {d.range[1]}]' if d.range is not None else
               ', '.join(d.choices))
        text = d.description.replace('|', '/') + (' (read-only)' if d.read_only else '')
        rows.append(f'| `{d.name}` | {d.type} | `{_fmt(d.default)}` | {lim} | {text} |')
    return '\n'.join([README_BEGIN, ''] + rows + ['', README_END])


def readme_with_reference(text: str) -> str:
    """``text`` (the README) with its generated parameter reference replaced."""
    a, b = text.index(README_BEGIN), text.index(README_END) + len(README_END)
    return text[:a] + reference() + text[b:]


def load(path: Optional[str] = None, overrides: Optional[Dict[str, Any]] = None
         ) -> Dict[str, Any]:
    """Resolve the parameters of ``path`` (default: the shipped lunar file) + overrides."""
    vals = read_yaml(path or default_config_path())
    vals.update(overrides or {})
    return resolve(vals)


def validate(p: Dict[str, Any]) -> None:
    """Raise ValueError on inconsistent parameter values."""
    if p['sync.mode'] not in SYNC_MODES:
        raise ValueError(f'sync.mode must be one of {SYNC_MODES}, got {p["sync.mode"]!r}')
    if p['runtime'] not in ('torch', 'onnxruntime'):
        raise ValueError(f'runtime must be torch or onnxruntime, got {p["runtime"]!r}')
    if p['linear_backend'] not in ('auto', 'torch', 'onednn'):
        raise ValueError('linear_backend must be auto, torch or onednn, got '
                         f'{p["linear_backend"]!r}')
    if not isinstance(p['threads'], int) or isinstance(p['threads'], bool) or p['threads'] < 0:
        raise ValueError(f'threads must be an integer >= 0, got {p["threads"]!r}')
    if str(p['device']).split(':')[0] not in DEVICES:
        raise ValueError(f'device must be cpu or cuda, got {p["device"]!r}')
    if p['marker.mode'] not in ('replace', 'deleteall'):
        raise ValueError('marker.mode must be replace or deleteall')
    for key in ['T_base_lidar'] + [f'cameras.{c}.T_base_camera' for c in p['cameras.names']]:
        matrix(p[key], key)
    if p['odometry_source'] not in ('odom', 'tf'):
        raise ValueError(f'odometry_source must be odom or tf, got {p["odometry_source"]!r}')
    if p['odometry_source'] == 'tf' and not p['tf.enabled']:
        raise ValueError('odometry_source tf needs tf.enabled true')
    if float(p['max_camera_lidar_delay']) <= 0:
        raise ValueError('max_camera_lidar_delay must be > 0')
    try:
        scale = float(p['intensity_scale'])
    except (TypeError, ValueError):
        scale = float('nan')
    if not np.isfinite(scale) or scale <= 0:
        raise ValueError(f'intensity_scale must be a number > 0, got {p["intensity_scale"]!r}')
    resize_mode(p['image_resize'])
    if float(p['camera_wait']) < 0 or float(p['camera_wait']) > 1.0:
        raise ValueError('camera_wait must be in [0, 1] s')
    if float(p['lidar_timeout']) <= 0:
        raise ValueError('lidar_timeout must be > 0')


def resize_mode(value):
    """``image_resize`` -> ``'model'``, ``'fit'``, ``'preset'`` or a float > 0 (else ValueError).

    ``model`` is :func:`scafusion_core.data.input_spec.resize_for`'s ``'spec'`` rule.
    """
    if isinstance(value, str) and value.strip().lower() in ('model', 'fit', 'preset'):
        return value.strip().lower()
    try:
        f = float(value)
    except (TypeError, ValueError):
        f = float('nan')
    if not np.isfinite(f) or f <= 0 or isinstance(value, bool):
        raise ValueError(f'image_resize must be model, fit, preset or a number > 0, got '
                         f'{value!r}')
    return f


def matrix(values, name: str = 'matrix') -> np.ndarray:
    """16 floats (row-major) -> (4, 4); ValueError unless a finite rigid transform."""
    m = np.asarray(values, np.float64).reshape(-1)
    if m.size != 16 or not np.isfinite(m).all():
        raise ValueError(f'{name}: expected 16 finite floats, got {m.size}')
    m = m.reshape(4, 4)
    r = m[:3, :3]
    if not np.allclose(r @ r.T, np.eye(3), atol=1e-4) or not np.allclose(m[3], [0, 0, 0, 1]):
        raise ValueError(f'{name}: not a rigid transform')
    return m


def score_thresholds(p: Dict[str, Any], class_names) -> Dict[str, float]:
    """Per-class thresholds ``{class: score}`` from ``score_threshold.*``."""
    default = float(p.get('score_threshold.default', 0.3))
    return {c: float(p.get(f'score_threshold.{c}', default)) for c in class_names}


def main(argv=None) -> int:
    """Rewrite the README's parameter reference (``--check``: exit 1 when it is stale)."""
    import argparse
    from pathlib import Path
    ap = argparse.ArgumentParser(description='the README parameter reference of the node')
    ap.add_argument('--readme', default=str(Path(__file__).resolve().parents[1] / 'README.md'))
    ap.add_argument('--check', action='store_true', help='only check, write nothing')
    args = ap.parse_args(argv)
    path = Path(args.readme)
    old = path.read_text()
    new = readme_with_reference(old)
    if args.check:
        return int(new != old)
    path.write_text(new)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
