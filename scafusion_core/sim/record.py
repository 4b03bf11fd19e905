"""Drive the sensors over one scene and record everything into a rosbag2 + ground truth."""
import json
import os

import numpy as np

from scafusion_core.progress import Progress
from scafusion_core.sim import bag_writer as bw
from scafusion_core.sim.camera import Camera, CameraConfig
from scafusion_core.sim.geom import inv_tf, make_tf, quat_from_matrix, rot_zyx, wrap_angle
from scafusion_core.sim.lidar import Lidar, LidarConfig
from scafusion_core.sim.scene import Scene, SceneConfig

T0_NS = 1_700_000_000 * 1_000_000_000       # sim time 0 as a ROS stamp
ODOM_HZ = 20.0
KEYFRAME_EVERY = 5                          # 2 Hz ground truth on a 10 Hz LiDAR
LAT_NS = {'/odom': 2_000_000, '/pc_scan': 100_000_000, '/rgb_data': 30_000_000}


def points_in_box(xyz, center, size, yaw):
    """Return a bool mask of points ``(N, 3)`` inside a yawed box (gravity centre)."""
    d = xyz - np.asarray(center)
    c, s = np.cos(yaw), np.sin(yaw)
    lx = c * d[:, 0] + s * d[:, 1]
    ly = -s * d[:, 0] + c * d[:, 1]
    return ((np.abs(lx) <= size[0] / 2) & (np.abs(ly) <= size[1] / 2)
            & (np.abs(d[:, 2]) <= size[2] / 2))


def gt_boxes(scene, t, xyz):
    """Ground-truth boxes in the LiDAR frame at time ``t`` with their LiDAR point counts."""
    r_wl, o_wl = scene.sensor_pose(t, scene.T_base_lidar)
    out = []
    rng_ = scene.cfg.gt_range
    for i, ob in enumerate(scene.objects):
        cw, size, yaw = ob.gt_box()
        cl = r_wl.T @ (cw - o_wl)
        if abs(cl[0]) > rng_ or abs(cl[1]) > rng_:
            continue
        hl = r_wl.T @ np.array([np.cos(yaw), np.sin(yaw), 0.0])
        yl = float(wrap_angle(np.arctan2(hl[1], hl[0])))
        n = int(points_in_box(xyz, cl, size, yl).sum())
        out.append({'instance_id': f's{scene.seed}_{ob.cls}_{i:04d}', 'class': ob.cls,
                    'center': [float(v) for v in cl], 'size': [float(v) for v in size],
                    'yaw': yl, 'velocity': [0.0, 0.0], 'num_lidar_pts': n})
    return out


def _tf_json(m):
    return {'translation': [float(v) for v in m[:3, 3]],
            'rotation_xyzw': [float(v) for v in quat_from_matrix(m[:3, :3])],
            'matrix': [[float(v) for v in row] for row in m]}


def record(out, seed, duration, width=1900, height=1200, storage='mcap', compressed=False,
           camera_hz=10.0, progress=True, scene_cfg=None, lidar_cfg=None, label=''):
    """Simulate one scene and write the bag directory ``out`` (must not exist).

    Returns the ground-truth dict written to ``out/ground_truth.json``.
    """
    if os.path.exists(out):
        raise FileExistsError(f'output exists, refusing to overwrite: {out}')
    scene = Scene(seed, duration, scene_cfg or SceneConfig())
    lidar = Lidar(lidar_cfg or LidarConfig())
    cam = Camera(CameraConfig(width=width, height=height))
    scan_dt = 1.0 / lidar.cfg.hz
    n_scan = int(np.floor((duration - scan_dt) / scan_dt + 1e-9)) + 1 if duration >= scan_dt \
        else 0
    n_odom = int(np.floor(duration * ODOM_HZ + 1e-9)) + 1
    n_cam = int(np.floor(duration * camera_hz + 1e-9)) + 1 if camera_hz > 0 else 0
    ev = [(T0_NS + round(k / ODOM_HZ * 1e9), 0, k) for k in range(n_odom)]
    ev += [(T0_NS + round(i * scan_dt * 1e9), 1, i) for i in range(n_scan)]
    ev += [(T0_NS + round(j / camera_hz * 1e9), 2, j) for j in range(n_cam)]
    lat = {0: LAT_NS['/odom'], 1: LAT_NS['/pc_scan'], 2: LAT_NS['/rgb_data']}
    ev.sort(key=lambda e: (e[0] + lat[e[1]], e[1], e[2]))
    bar = Progress(n_scan + n_cam, label or f'sim seed {seed}', progress)
    keyframes = []
    rv = scene.rover
    with bw.BagWriter(out, storage=storage, compressed=compressed) as bag:
        bag.write('/tf_static', T0_NS, bw.tf_static(T0_NS, [
            ('base_link', 'lidar', scene.T_base_lidar),
            ('base_link', 'camera', scene.T_base_camera)]))
        for stamp, kind, idx in ev:
            t = (stamp - T0_NS) * 1e-9
            bag_t = stamp + lat[kind]
            if kind == 0:
                pos, ypr, v, w = rv.odom(t)
                dist = max(float(np.linalg.norm(pos)), 0.0)
                sxy = (0.02 + 0.02 * dist) ** 2
                syaw = (0.002 + 0.002 * t) ** 2
                pc = np.diag([sxy, sxy, sxy * 4, 1e-5, 1e-5, syaw]).ravel()
                tc = np.diag([rv.cfg.odom_speed_noise ** 2, 1e-4, 1e-4, 1e-6, 1e-6,
                              rv.cfg.odom_yaw_noise ** 2]).ravel()
                bag.write('/odom', bag_t, bw.odometry(stamp, rot_zyx(*ypr), pos, v, w, pc, tc))
            elif kind == 1:
                scan = lidar.scan(scene, t, idx)
                bag.write('/pc_scan', bag_t, bw.pointcloud2(stamp, 'lidar', scan))
                if idx % KEYFRAME_EVERY == 0:
                    boxes = gt_boxes(scene, t, scan['xyz'])
                    rb, pb = rv.pose(t)
                    t_wb = make_tf(rb, pb)
                    keyframes.append({'stamp_ns': int(stamp), 'scan_index': int(idx),
                                      'ego_pose_world': _tf_json(t_wb)['matrix'],
                                      'boxes': boxes})
                    bag.write('/ground_truth/markers', bag_t, bw.markers(stamp, 'lidar', boxes))
                bar.update()
            else:
                rgb, _, _ = cam.render(scene, t, idx)
                msg = (bw.compressed_image(stamp, 'camera', rgb) if compressed
                       else bw.image(stamp, 'camera', rgb))
                bag.write('/rgb_data', bag_t, msg)
                bag.write('/rgb_data/camera_info', bag_t, bw.camera_info(stamp, 'camera', cam))
                bar.update()
    bar.close()
    k, d, r, p = cam.camera_info_arrays()
    gt = {
        'version': 1, 'classes': ['meteor', 'platform'], 'seed': int(seed),
        'scene': scene.params(),
        'frames': {'lidar': 'lidar', 'camera': 'camera', 'base': 'base_link', 'odom': 'odom'},
        'extrinsics': {'base_link->lidar': _tf_json(scene.T_base_lidar),
                       'base_link->camera': _tf_json(scene.T_base_camera),
                       'lidar->camera': _tf_json(inv_tf(scene.T_base_lidar)
                                                 @ scene.T_base_camera)},
        'camera': {'width': width, 'height': height, 'distortion_model': 'plumb_bob',
                   'K': [float(v) for v in k], 'D': [float(v) for v in d],
                   'P': [float(v) for v in p], 'hz': float(camera_hz)},
        'lidar': {'hz': lidar.cfg.hz, 'n_azimuth': lidar.cfg.n_azimuth,
                  'elevation_deg': [float(v) for v in np.rad2deg(lidar.elev)],
                  'max_range_m': lidar.cfg.max_range,
                  'stamp': 'scan start; time field = offset from stamp (s)'},
        'conventions': {'box_center': 'gravity centre, LiDAR frame at the scan stamp',
                        'size': 'l, w, h', 'yaw': 'REP-103, LiDAR frame',
                        'velocity': 'world velocity expressed in the LiDAR frame (static: 0)'},
        'keyframes': keyframes,
    }
    with open(os.path.join(out, 'ground_truth.json'), 'w') as f:
        json.dump(gt, f)
    return gt
