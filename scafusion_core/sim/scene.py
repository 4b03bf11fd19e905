"""One procedural lunar scene: terrain, objects, sun, rover and the sensor rig."""
from dataclasses import dataclass, field

import numpy as np

from scafusion_core.sim.geom import make_tf, R_BODY_OPTICAL, rot_zyx
from scafusion_core.sim.objects import caster_field, ObjectConfig, place_objects
from scafusion_core.sim.rover import make_path_xy, Rover, RoverConfig
from scafusion_core.sim.terrain import Terrain, TerrainConfig


@dataclass
class RigConfig:
    lidar_xyz: tuple = (0.0, 0.0, 1.6)        # base_link -> lidar (identity rotation)
    camera_xyz: tuple = (0.45, 0.0, 1.35)     # base_link -> camera optical centre
    camera_tilt_deg: float = 8.0              # camera pitched down (deg)


@dataclass
class SceneConfig:
    terrain: TerrainConfig = field(default_factory=TerrainConfig)
    objects: ObjectConfig = field(default_factory=ObjectConfig)
    rover: RoverConfig = field(default_factory=RoverConfig)
    rig: RigConfig = field(default_factory=RigConfig)
    sun_elevation_deg: tuple = (3.0, 60.0)
    gt_range: float = 54.0                    # boxes with |x|, |y| <= this in the LiDAR frame


def sub_rng(seed, *key):
    """Return an independent, reproducible generator for ``(seed, *key)``."""
    return np.random.default_rng(np.random.SeedSequence([int(seed)] + [int(k) for k in key]))


class Scene:
    """Everything that is fixed for one recorded bag."""

    def __init__(self, seed: int, duration: float, cfg: SceneConfig = None):
        self.cfg = cfg = cfg or SceneConfig()
        self.seed = int(seed)
        self.duration = float(duration)
        path = make_path_xy(sub_rng(seed, 1), cfg.rover, duration)
        xy = path[1]
        bbox = (xy[:, 0].min(), xy[:, 1].min(), xy[:, 0].max(), xy[:, 1].max())
        self.terrain = Terrain(cfg.terrain, sub_rng(seed, 2), bbox, path_xy=xy[::20])
        self.objects = place_objects(sub_rng(seed, 3), self.terrain, xy[::10], cfg.objects)
        self.obj_center = np.array([o.center for o in self.objects]).reshape(-1, 3)
        self.obj_radius = np.array([o.radius for o in self.objects])
        rng = sub_rng(seed, 4)
        self.sun_el = np.deg2rad(rng.uniform(*cfg.sun_elevation_deg))
        self.sun_az = rng.uniform(-np.pi, np.pi)
        self.sun_dir = np.array([np.cos(self.sun_el) * np.cos(self.sun_az),
                                 np.cos(self.sun_el) * np.sin(self.sun_az), np.sin(self.sun_el)])
        self.terrain.build_shadow(self.sun_az, self.sun_el, caster_field(self.terrain,
                                                                         self.objects))
        self.shadow_all = self.terrain.shadow
        self.terrain.build_shadow(self.sun_az, self.sun_el)
        self.shadow_terrain = self.terrain.shadow
        self.rover = Rover(sub_rng(seed, 5), cfg.rover, duration, path, self.terrain)
        rig = cfg.rig
        self.T_base_lidar = make_tf(np.eye(3), rig.lidar_xyz)
        tilt = np.deg2rad(rig.camera_tilt_deg)
        self.T_base_camera = make_tf(rot_zyx(0.0, tilt, 0.0) @ R_BODY_OPTICAL, rig.camera_xyz)

    def sensor_pose(self, t, T_base_sensor):
        """Return world ``(R (..., 3, 3), o (..., 3))`` of a sensor at times ``t``."""
        rb, pb = self.rover.pose(t)
        r = rb @ T_base_sensor[:3, :3]
        o = pb + rb @ T_base_sensor[:3, 3]
        return r, o

    def near_objects(self, o, rng_max):
        """Return indices of objects whose bounding sphere lies within ``rng_max`` of ``o``."""
        if len(self.objects) == 0:
            return np.zeros(0, int)
        d = np.linalg.norm(self.obj_center - o, axis=1)
        return np.nonzero(d < rng_max + self.obj_radius)[0]

    def params(self):
        """Return a JSON-able description of the scene."""
        n_m = sum(o.cls == 'meteor' for o in self.objects)
        t = self.terrain
        return {
            'sun_elevation_deg': float(np.rad2deg(self.sun_el)),
            'sun_azimuth_deg': float(np.rad2deg(self.sun_az)),
            'terrain': {'res_m': t.cfg.res, 'origin_xy': [float(t.x0), float(t.y0)],
                        'shape': [t.nx, t.ny], 'height_range_m': [t.hmin, t.hmax],
                        'n_craters': len(t.craters), 'n_mounds': int(t.n_mounds)},
            'n_meteor': int(n_m), 'n_platform': int(len(self.objects) - n_m),
            'boulder_fields': int(self.cfg.objects.boulder_fields),
            'path_clear_m': float(self.cfg.objects.path_clear),
            'rover_speed_mps': self.cfg.rover.speed, 'duration_s': self.duration,
            'gt_range_m': self.cfg.gt_range,
        }
