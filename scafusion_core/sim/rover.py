"""Rover path, surface-following pose, and noisy wheel-inertial odometry.

World frame ``map`` (ENU, z up). ``base_link`` sits at the centre of the four wheel contacts,
x forward; its roll/pitch follow a plane through the contacts, low-pass filtered like a
suspension. Odometry integrates noisy speed and yaw rate (drift) from the start pose, which
defines ``odom``.
"""
from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter1d

from scafusion_core.sim.geom import rot_zyx


@dataclass
class RoverConfig:
    speed: float = 1.0            # mean speed (m/s)
    speed_var: float = 0.25       # relative speed variation
    wheelbase: float = 1.2        # m
    track: float = 1.0            # m
    table_hz: float = 200.0       # pose table rate
    suspension_s: float = 0.15    # low-pass time constant of z/roll/pitch (s)
    odom_speed_scale_sigma: float = 0.01     # wheel-radius scale error (relative)
    odom_speed_noise: float = 0.02           # m/s white noise on measured speed
    odom_yaw_bias_sigma: float = 0.002       # rad/s gyro bias
    odom_yaw_noise: float = 0.005            # rad/s white noise on yaw rate
    odom_tilt_noise: float = 0.002           # rad noise of roll/pitch (IMU gravity reference)


def make_path_xy(rng, cfg: RoverConfig, duration):
    """Return ``(s (K,), xy (K, 2), heading (K,))`` of a smooth meandering path."""
    length = cfg.speed * (1 + cfg.speed_var) * duration + 5.0
    ds = 0.05
    s = np.arange(0.0, length + ds, ds)
    heading0 = rng.uniform(-np.pi, np.pi)
    psi = np.full_like(s, heading0)
    for _ in range(4):
        lam = rng.uniform(15.0, 80.0)
        amp = rng.uniform(0.05, 0.35) * lam / 80.0
        psi += amp * np.sin(2 * np.pi * s / lam + rng.uniform(0, 2 * np.pi))
    xy = np.zeros((len(s), 2))
    xy[1:, 0] = np.cumsum(np.cos(psi[:-1]) * ds)
    xy[1:, 1] = np.cumsum(np.sin(psi[:-1]) * ds)
    return s, xy, psi


class Rover:
    """Dense pose table of the true trajectory and its noisy odometry estimate."""

    def __init__(self, rng, cfg: RoverConfig, duration, path, terrain):
        self.cfg = cfg
        s_tab, xy_tab, psi_tab = path
        dt = 1.0 / cfg.table_hz
        t = np.arange(0.0, duration + 0.5, dt)
        ph = rng.uniform(0, 2 * np.pi, 2)
        v = cfg.speed * (1 + cfg.speed_var * (0.6 * np.sin(2 * np.pi * t / 23.0 + ph[0])
                                              + 0.4 * np.sin(2 * np.pi * t / 9.0 + ph[1])))
        s = np.concatenate([[0.0], np.cumsum(v[:-1] * dt)])
        s = np.minimum(s, s_tab[-1])
        x = np.interp(s, s_tab, xy_tab[:, 0])
        y = np.interp(s, s_tab, xy_tab[:, 1])
        yaw = np.interp(s, s_tab, psi_tab)
        cy, sy = np.cos(yaw), np.sin(yaw)
        hl, hw = cfg.wheelbase / 2, cfg.track / 2
        hts = {}
        for name, (fx, fy) in {'fl': (hl, hw), 'fr': (hl, -hw), 'rl': (-hl, hw),
                               'rr': (-hl, -hw)}.items():
            wx = x + fx * cy - fy * sy
            wy = y + fx * sy + fy * cy
            hts[name] = terrain.height(wx, wy)
        z = (hts['fl'] + hts['fr'] + hts['rl'] + hts['rr']) / 4
        pitch = np.arctan2((hts['rl'] + hts['rr']) / 2 - (hts['fl'] + hts['fr']) / 2,
                           cfg.wheelbase)
        roll = np.arctan2((hts['fl'] + hts['rl']) / 2 - (hts['fr'] + hts['rr']) / 2, cfg.track)
        sig = cfg.suspension_s * cfg.table_hz
        z, pitch, roll = (gaussian_filter1d(a, sig, mode='nearest') for a in (z, pitch, roll))
        self.t = t
        self.pos = np.stack([x, y, z], -1)
        self.ypr = np.stack([yaw, pitch, roll], -1)
        self.speed = v
        self._odometry(rng)

    def _interp(self, arr, tq):
        tq = np.asarray(tq, float)
        return np.stack([np.interp(tq, self.t, arr[:, k]) for k in range(arr.shape[1])], -1)

    def pose(self, tq):
        """Return the true ``(R (..., 3, 3), p (..., 3))`` of base_link in the world at ``tq``."""
        ypr = self._interp(self.ypr, tq)
        return rot_zyx(ypr[..., 0], ypr[..., 1], ypr[..., 2]), self._interp(self.pos, tq)

    def velocity_world(self, tq):
        """Return true world velocity ``(..., 3)`` of base_link."""
        vel = np.gradient(self.pos, self.t, axis=0)
        return self._interp(vel, tq)

    def _odometry(self, rng):
        cfg = self.cfg
        dt = np.diff(self.t, prepend=self.t[0])
        n = len(self.t)
        yaw = self.ypr[:, 0]
        yaw_rate = np.gradient(np.unwrap(yaw), self.t)
        scale = 1 + rng.normal(0, cfg.odom_speed_scale_sigma)
        bias = rng.normal(0, cfg.odom_yaw_bias_sigma)
        # white noise at the 20 Hz odometry rate, held over the table steps
        k = max(int(round(cfg.table_hz / 20.0)), 1)
        m = n // k + 1
        v_n = np.repeat(rng.normal(0, cfg.odom_speed_noise, m), k)[:n]
        w_n = np.repeat(rng.normal(0, cfg.odom_yaw_noise, m), k)[:n]
        tilt_n = np.repeat(rng.normal(0, cfg.odom_tilt_noise, (m, 2)), k, axis=0)[:n]
        speed_true = np.linalg.norm(np.gradient(self.pos, self.t, axis=0), axis=1)
        v_meas = speed_true * scale + v_n
        w_meas = yaw_rate + bias + w_n
        yaw_est = np.cumsum(w_meas * dt)
        pitch_est = self.ypr[:, 1] + tilt_n[:, 0]
        roll_est = self.ypr[:, 2] + tilt_n[:, 1]
        fwd = np.stack([np.cos(yaw_est) * np.cos(pitch_est), np.sin(yaw_est) * np.cos(pitch_est),
                        -np.sin(pitch_est)], -1)
        pos = np.cumsum(fwd * (v_meas * dt)[:, None], axis=0)
        # odom frame: the start pose of base_link with roll/pitch removed (gravity aligned)
        self.odom_pos = pos
        self.odom_ypr = np.stack([yaw_est, pitch_est, roll_est], -1)
        self.odom_twist = np.stack([v_meas, w_meas], -1)
        self.odom_origin = (self.pos[0].copy(), float(self.ypr[0, 0]))

    def odom(self, tq):
        """Return ``(pos (3,), ypr (3,), v, w)`` of the odometry estimate at time ``tq``."""
        pos = self._interp(self.odom_pos, tq)
        ypr = self._interp(self.odom_ypr, tq)
        tw = self._interp(self.odom_twist, tq)
        return pos, ypr, float(tw[0]), float(tw[1])
