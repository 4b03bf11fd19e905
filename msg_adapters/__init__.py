"""Conversions between ROS 2 messages and numpy; no rclpy or torch import needed.

The one decoding of each sensor input (node, replay and bag2nus alike): clouds
(:func:`decode_cloud`), camera images (:func:`decode_camera_image`), stamps
(:func:`header_stamp_ns`), odometry (:func:`odometry_to_tq`). The output structure
:class:`Detections` lives in :mod:`scafusion_core.structures` (numpy only); this package
converts it into messages.

Every function accepts rclpy message objects and ``rosbags``-deserialised messages alike (they
share field names), never mutates its input, and raises ``ValueError`` on malformed input.
Builders take ``backend=None`` (rclpy message classes) or a rosbags typestore.
"""
from msg_adapters.backend import (get_backend, header_stamp_ns, RclpyBackend, RosbagsBackend,
                                  stamp_to_ns)
from msg_adapters.camera_info import (camera_info_to_intrinsics, CameraIntrinsics,
                                      intrinsics_to_camera_info, undistort_maps,
                                      UndistortCache)
from msg_adapters.detections import Detections
from msg_adapters.hazards import (detection_table, detection_table_msg, hazard_grid_msg,
                                  HazardGridConfig, rasterize_hazards, read_detection_table)
from msg_adapters.image import (compressed_to_numpy, decode_camera_image, image_to_numpy,
                                numpy_to_compressed, numpy_to_image, to_rgb8)
from msg_adapters.lidar import decode_cloud
from msg_adapters.markers import MarkerConfig, MarkerPublisherState
from msg_adapters.odometry import odometry_to_pose, odometry_to_tq, OdomSample
from msg_adapters.pointcloud2 import (cloud_dtype, CloudLayout, encode_cloud, read_points,
                                      read_structured, read_xyz, to_pointcloud2)

__all__ = [
    'Detections', 'get_backend', 'RclpyBackend', 'RosbagsBackend', 'stamp_to_ns',
    'cloud_dtype', 'CloudLayout', 'encode_cloud', 'read_points', 'read_structured', 'read_xyz',
    'to_pointcloud2', 'image_to_numpy', 'compressed_to_numpy', 'numpy_to_image',
    'numpy_to_compressed', 'camera_info_to_intrinsics', 'CameraIntrinsics',
    'intrinsics_to_camera_info', 'undistort_maps', 'UndistortCache', 'odometry_to_pose',
    'OdomSample', 'MarkerConfig', 'MarkerPublisherState',
    'HazardGridConfig', 'rasterize_hazards', 'hazard_grid_msg', 'detection_table',
    'detection_table_msg', 'read_detection_table', 'header_stamp_ns', 'decode_camera_image',
    'to_rgb8', 'decode_cloud', 'odometry_to_tq',
]
