"""Typed presets of SCAFusion: ``nuscenes``, ``lunar`` and ``lunar-lite``.

Each preset is a plain function returning a :class:`SCAFusionConfig`. The four parts of the
paper (Mona, CAM, CATB, SCA) are independent switches, so the paper's Table II rows 01-07 are
configs (:func:`table2_row`) and all-off is the BEVFusion baseline.

Deviations from the paper, with reasons:

- ``nuscenes``: none from the spec (``../shared/research/architecture.md``): full 4-stage Swin-T
  with Mona in all 12 blocks (the paper's "3 stages x 2 blocks" contradicts its own 1.41 M count),
  Mona with GELU (code) not Sigmoid (paper eq. 1), SCA in the paper's parallel form.
- ``lunar``: the authors' lunar setting ([SCA] configs): 1 camera, classes meteor and platform,
  4 sweeps, 32-beam LiDAR, +-54 m at 0.075 m; BEVFusion widths. The CATB uses the two lunar tasks.
- ``lunar-lite``: shrunk so it trains on 2 CPU cores in about an hour: one 160x256 camera,
  +-25.6 m at 0.1 m voxels (512^2 x 41 sparse grid, 64x64 BEV at 0.8 m), half / quarter widths
  everywhere, Swin-T at embed 48 with depths (2, 2, 2, 2), 3 past sweeps, 64 proposals. The
  sparse encoder dominates CPU time and scales with the voxel count, hence the range and one
  SparseBasicBlock per encoder stage instead of two. The past sweeps were 1 until stop 24: 3
  hit the near rocks that the newest sweeps miss, at 1.04x the forward on simulator frames
  (1.2-1.4x on ``bench/model.py``'s denser synthetic batch; ``docs/detection_quality.md``,
  ``docs/performance.md``).
  All four parts are kept (and switchable).
"""
import dataclasses
from dataclasses import dataclass, field
from typing import Callable, Dict, List, Optional, Sequence, Tuple

from scafusion_core.data.categories import LUNAR_CLASSES, NUSCENES_CAMERAS, NUSCENES_CLASSES
from scafusion_core.models.attention import SCAConfig
from scafusion_core.models.backbone import SwinConfig
from scafusion_core.models.bev_backbone import SECONDConfig, SECONDFPNConfig
from scafusion_core.models.fuser import ConvFuserConfig
from scafusion_core.models.heads.point_refine import PointRefineConfig
from scafusion_core.models.heads.transfusion import TransFusionHeadConfig
from scafusion_core.models.lidar_encoder import SparseEncoderConfig
from scafusion_core.models.neck import GeneralizedLSSFPNConfig
from scafusion_core.models.voxelize import VoxelizationConfig
from scafusion_core.models.vtransform import DepthLSSConfig
from scafusion_core.training_only.cam import CAMConfig
from scafusion_core.training_only.catb import CATBConfig, LUNAR_TASKS
from scafusion_core.training_only.depth_supervision import DepthSupervisionConfig
from scafusion_core.training_only.modality_dropout import ModalityDropoutConfig


@dataclass(frozen=True)
class BEVGeometry:
    """The one source of the detector's spatial grids (range, voxels, BEV map).

    Every stage's grid follows from it: the data range filter, the voxeliser and the sparse
    encoder (``point_cloud_range`` / ``voxel_size``), the camera LSS grid
    (``xbound`` / ``ybound`` = the range at ``bev_cell / vtransform.downsample``), the
    TransFusion head, its assigner and the CATB targets (range, voxel size and
    ``out_size_factor``). :class:`SCAFusionConfig` fills those fields from here and checks
    once that the camera BEV, the LiDAR BEV and the head / CATB maps have one size.

    Args:
        point_cloud_range: ``(x0, y0, z0, x1, y1, z1)`` metres, LiDAR frame.
        voxel_size: ``(vx, vy, vz)`` metres.
        out_size_factor: voxel grid -> BEV map stride (the SparseEncoder's x/y stride).
    """

    point_cloud_range: Tuple[float, float, float, float, float, float] = (
        -54.0, -54.0, -5.0, 54.0, 54.0, 3.0)
    voxel_size: Tuple[float, float, float] = (0.075, 0.075, 0.2)
    out_size_factor: int = 8

    def __post_init__(self):
        pcr, vs = self.point_cloud_range, self.voxel_size
        if len(pcr) != 6 or len(vs) != 3:
            raise ValueError(f'BEVGeometry: point_cloud_range needs 6 values and voxel_size 3, '
                             f'got {pcr} and {vs}')
        if any(pcr[i + 3] <= pcr[i] for i in range(3)) or min(vs) <= 0:
            raise ValueError(f'BEVGeometry: empty range {pcr} or voxel size {vs}')

    @property
    def grid_size(self) -> Tuple[int, int, int]:
        """Voxel grid ``(nx, ny, nz)`` = round(extent / voxel_size) (1440 x 1440 x 40)."""
        r, v = self.point_cloud_range, self.voxel_size
        return tuple(int(round((r[i + 3] - r[i]) / v[i])) for i in range(3))

    @property
    def bev_size(self) -> Tuple[int, int]:
        """BEV feature map ``(X, Y)`` = voxel grid // ``out_size_factor`` (180 x 180)."""
        nx, ny, _ = self.grid_size
        return nx // self.out_size_factor, ny // self.out_size_factor

    def lss_bounds(self, downsample: int) -> Tuple[Tuple[float, float, float], ...]:
        """Return the LSS ``(xbound, ybound)``, each ``(min, max, step)``.

        The camera grid spans the range at ``voxel_size * out_size_factor / downsample`` and
        the view transform's stride-``downsample`` conv reduces it to the BEV map.
        """
        r, v, osf = self.point_cloud_range, self.voxel_size, self.out_size_factor
        return tuple((r[i], r[i + 3], v[i] * osf / downsample) for i in range(2))


def lss_bev_size(vtransform: DepthLSSConfig) -> Tuple[int, int]:
    """Camera BEV ``(X, Y)`` of a view transform: LSS grid cells // its ``downsample``."""
    return tuple(int((b[1] - b[0]) / b[2]) // vtransform.downsample
                 for b in (vtransform.xbound, vtransform.ybound))


@dataclass
class TrainConfig:
    """Optimisation recipe (spec 3.11)."""

    lr: float = 1e-4
    weight_decay: float = 0.01
    grad_clip: float = 35.0
    warmup_iters: int = 500
    warmup_ratio: float = 1.0 / 3.0
    min_lr_ratio: float = 1e-3
    epochs: int = 6
    batch_size: int = 1


@dataclass
class DataConfig:
    """What the dataset reader gives the model."""

    cameras: Tuple[str, ...] = NUSCENES_CAMERAS
    image_size: Tuple[int, int] = (256, 704)     # (H, W) after resize + crop
    resize_lim_train: Tuple[float, float] = (0.38, 0.55)
    resize_test: float = 0.48
    sweeps: int = 9
    max_sweep_age: float = 1.0      # s: past sweeps older than this are not merged
    remove_close: float = 1.0       # m: past-sweep points this close to the sensor dropped
    point_cloud_range: Tuple[float, ...] = (-54.0, -54.0, -5.0, 54.0, 54.0, 3.0)  # = geometry
    rot_lim: Tuple[float, float] = (-0.785398, 0.785398)
    scale_lim: Tuple[float, float] = (0.9, 1.1)
    trans_std: float = 0.5
    # Classes whose box is symmetric under a half turn (a rock has no front, a platform is a
    # rectangle): their GT yaw is canonicalised to [-pi/2, pi/2) by the reader, so the head
    # never regresses a 180-degree ambiguity (the evaluation counts yaw modulo pi for them).
    yaw_period_pi: Tuple[str, ...] = ()
    # Which GT boxes are training targets and refiner labels (``data/gt_filter.py``): 'lidar'
    # (the devkit rule, key sweep hit), 'seen' (a merged sweep hit it, or at least
    # ``gt_min_visible_pixels`` camera pixels show it) or 'all'.
    gt_filter: str = 'lidar'
    gt_min_visible_pixels: int = 16
    # Training only (per-object modality dropout): the probability that a GT box which a
    # camera shows (>= ``gt_min_visible_pixels`` pixels) loses every LiDAR point inside it
    # (box grown by 0.15 m) in all merged sweeps, so that the head learns camera-only
    # objects; the box stays a target. 0 = off (the test-time reader never drops).
    object_point_dropout: float = 0.0


@dataclass
class SCAFusionConfig:
    """Everything that defines one SCAFusion model.

    ``geometry`` is the only place the range, voxel size and BEV stride are set: the
    corresponding fields of ``data``, ``voxelize``, ``lidar_encoder``, ``vtransform``
    (``xbound`` / ``ybound``), ``head`` (and its assigner) and ``catb`` are filled from it on
    construction (values passed there are replaced), and the grids are checked to agree
    (:meth:`check_grids`). Change the geometry with ``dataclasses.replace(cfg, geometry=...)``.
    """

    name: str
    class_names: Tuple[str, ...]
    geometry: BEVGeometry = field(default_factory=BEVGeometry)
    use_mona: bool = True
    use_cam: bool = True
    use_catb: bool = True
    use_sca: bool = True
    data: DataConfig = field(default_factory=DataConfig)
    backbone: SwinConfig = field(default_factory=SwinConfig)
    neck: GeneralizedLSSFPNConfig = field(default_factory=GeneralizedLSSFPNConfig)
    vtransform: DepthLSSConfig = field(default_factory=DepthLSSConfig)
    voxelize: VoxelizationConfig = field(default_factory=VoxelizationConfig)
    lidar_encoder: SparseEncoderConfig = field(default_factory=SparseEncoderConfig)
    fuser: ConvFuserConfig = field(default_factory=ConvFuserConfig)
    sca: SCAConfig = field(default_factory=SCAConfig)
    second: SECONDConfig = field(default_factory=SECONDConfig)
    second_fpn: SECONDFPNConfig = field(default_factory=SECONDFPNConfig)
    head: TransFusionHeadConfig = field(default_factory=TransFusionHeadConfig)
    cam: CAMConfig = field(default_factory=CAMConfig)
    catb: CATBConfig = field(default_factory=CATBConfig)
    # training only, off in every preset (the spec's recipe): training_only/depth_supervision.py
    depth_supervision: DepthSupervisionConfig = field(default_factory=DepthSupervisionConfig)
    # training only, off in every preset: training_only/modality_dropout.py
    modality_dropout: ModalityDropoutConfig = field(default_factory=ModalityDropoutConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    # Second-stage point score refinement (models/heads/point_refine.py). No preset sets it:
    # it is fitted after training (``scafusion refine``) and comes with the deploy file.
    point_refine: Optional[PointRefineConfig] = None

    def __post_init__(self):
        self.backbone = dataclasses.replace(self.backbone, mona=self.use_mona)
        g = self.geometry
        pcr, vs, osf = tuple(g.point_cloud_range), tuple(g.voxel_size), g.out_size_factor
        rep = dataclasses.replace
        self.data = rep(self.data, point_cloud_range=pcr)
        self.voxelize = rep(self.voxelize, point_cloud_range=pcr, voxel_size=vs)
        self.lidar_encoder = rep(self.lidar_encoder, point_cloud_range=pcr, voxel_size=vs,
                                 sparse_shape=None)
        xb, yb = g.lss_bounds(self.vtransform.downsample)
        self.vtransform = rep(self.vtransform, xbound=xb, ybound=yb)
        self.head = rep(self.head, point_cloud_range=pcr, voxel_size=vs[:2],
                        out_size_factor=osf,
                        assigner=rep(self.head.assigner, point_cloud_range=list(pcr)))
        self.catb = rep(self.catb, point_cloud_range=pcr, voxel_size=vs[:2],
                        out_size_factor=osf)
        self.check_grids()

    def grid_mismatches(self) -> List[str]:
        """Return how the stage grids disagree with ``geometry.bev_size`` (empty: they agree)."""
        want = tuple(self.geometry.bev_size)
        sizes = {'camera BEV (vtransform xbound / ybound / downsample)':
                 lss_bev_size(self.vtransform),
                 'LiDAR BEV (lidar_encoder output grid)':
                 tuple(self.lidar_encoder.output_grid()[:2]),
                 'head map (head.feature_map_size)': tuple(self.head.feature_map_size),
                 'CATB map (catb.feature_map_size)': tuple(self.catb.feature_map_size)}
        return [f'{name} is {size[0]}x{size[1]}' for name, size in sizes.items()
                if tuple(size) != want]

    def check_grids(self) -> None:
        """Raise ``ValueError`` naming every stage grid that differs from the geometry's BEV."""
        bad = self.grid_mismatches()
        if bad:
            x, y = self.geometry.bev_size
            raise ValueError(f'{self.name}: BEV grids disagree: geometry {self.geometry} gives '
                             f'{x}x{y}, but ' + '; '.join(bad))

    def to_dict(self) -> dict:
        """Plain-JSON form (stored in checkpoints)."""
        return dataclasses.asdict(self)


# ---------------------------------------------------------------------------- presets
def nuscenes(**switches) -> SCAFusionConfig:
    """Return the spec's nuScenes config exactly (6 cameras 256x704, 10 classes)."""
    return SCAFusionConfig(
        name='nuscenes', class_names=NUSCENES_CLASSES,
        head=TransFusionHeadConfig(num_classes=10),
        catb=CATBConfig(class_names=NUSCENES_CLASSES),
        train=TrainConfig(lr=1e-4, epochs=6, batch_size=1),
        **switches)


def lunar(**switches) -> SCAFusionConfig:
    """Return the authors' lunar setting (1 camera, meteor / platform, 4 sweeps, +-54 m)."""
    return SCAFusionConfig(
        name='lunar', class_names=LUNAR_CLASSES,
        data=DataConfig(cameras=('CAM_FRONT',), image_size=(256, 704), resize_test=0.48,
                        resize_lim_train=(0.38, 0.55), sweeps=4,
                        yaw_period_pi=LUNAR_CLASSES, gt_filter='seen'),
        head=TransFusionHeadConfig(num_classes=2, small_kernel_classes=()),
        catb=CATBConfig(tasks=LUNAR_TASKS, class_names=LUNAR_CLASSES),
        train=TrainConfig(lr=1e-4, epochs=20, batch_size=6),
        **switches)


def lunar_lite(**switches) -> SCAFusionConfig:
    """Small lunar model for 2 CPU cores (see the module docstring for every deviation)."""
    geometry = BEVGeometry(point_cloud_range=(-25.6, -25.6, -5.0, 25.6, 25.6, 3.0),
                           voxel_size=(0.1, 0.1, 0.2), out_size_factor=8)
    image_size = (160, 256)
    cam_c, depth_c, neck_c = 32, 32, 64
    lidar_out = 64            # encoder output channels; x 2 z-slices -> 128 BEV channels
    fused_c = 128
    return SCAFusionConfig(
        name='lunar-lite', class_names=LUNAR_CLASSES, geometry=geometry,
        data=DataConfig(cameras=('CAM_FRONT',), image_size=image_size, resize_test=0.4,
                        resize_lim_train=(0.36, 0.44), sweeps=3,
                        rot_lim=(-0.3927, 0.3927), scale_lim=(0.95, 1.05), trans_std=0.2,
                        yaw_period_pi=LUNAR_CLASSES, gt_filter='seen'),
        backbone=SwinConfig(embed_dim=48, depths=(2, 2, 2, 2), num_heads=(3, 6, 12, 24),
                            drop_path_rate=0.1),
        neck=GeneralizedLSSFPNConfig(in_channels=(96, 192, 384), out_channels=neck_c),
        vtransform=DepthLSSConfig(in_channels=neck_c, out_channels=cam_c,
                                  image_size=image_size,
                                  feature_size=(image_size[0] // 8, image_size[1] // 8),
                                  zbound=(-10.0, 10.0, 20.0), dbound=(1.0, 37.0, 1.0),
                                  downsample=2, depth_channels=depth_c),
        voxelize=VoxelizationConfig(max_num_points=10, max_voxels=(60000, 80000)),
        lidar_encoder=SparseEncoderConfig(
            in_channels=5, base_channels=8,
            output_channels=lidar_out,
            encoder_channels=((8, 16), (16, 32), (32, 64), (64,)),
            encoder_paddings=((0, 1), (0, 1), (0, (1, 1, 0)), (0,))),
        fuser=ConvFuserConfig(in_channels=(cam_c, 2 * lidar_out), out_channels=fused_c),
        sca=SCAConfig(channels=fused_c),
        second=SECONDConfig(in_channels=fused_c, out_channels=(64, 128), layer_nums=(3, 3),
                            layer_strides=(1, 2)),
        second_fpn=SECONDFPNConfig(in_channels=(64, 128), out_channels=(64, 64),
                                   upsample_strides=(1, 2)),
        head=TransFusionHeadConfig(in_channels=128, hidden_channel=64, num_classes=2,
                                   num_proposals=64, num_heads=4,
                                   ffn_channel=128, head_conv=32, small_kernel_classes=(),
                                   post_center_range=(-28.0, -28.0, -10.0, 28.0, 28.0, 10.0),
                                   min_radius=1),
        cam=CAMConfig(depth_channels=depth_c, mid_channels=64, img_channels=neck_c),
        catb=CATBConfig(in_channels=cam_c, resnet_blocks=((1, 32, 2), (1, 64, 2), (1, 128, 1)),
                        fpn_in_channels=(128, 32), fpn_out_channels=64,
                        share_conv_channel=32, head_conv=32, tasks=LUNAR_TASKS,
                        class_names=LUNAR_CLASSES, max_objs=200, min_radius=1),
        train=TrainConfig(lr=1e-3, weight_decay=0.01, warmup_iters=50, epochs=8, batch_size=2),
        **switches)


PRESETS: Dict[str, Callable[..., SCAFusionConfig]] = {
    'nuscenes': nuscenes,
    'lunar': lunar,
    'lunar-lite': lunar_lite,
}

# The paper's Table II rows (its column order: CAM, CamAux = CATB, SCA, Mona) as
# (use_mona, use_cam, use_catb, use_sca).
TABLE2_ROWS = {
    '01': (False, False, False, False),   # BEVFusion baseline
    '02': (False, True, False, False),    # + CAM
    '03': (False, False, True, False),    # + CATB
    '04': (False, False, False, True),    # + SCA
    '05': (False, True, True, False),     # CAM + CATB
    '06': (False, True, True, True),      # CAM + CATB + SCA
    '07': (True, True, True, True),       # SCAFusion (all four)
}


def get_preset(name: str, **switches) -> SCAFusionConfig:
    """Return preset ``name`` with optional ``use_mona/use_cam/use_catb/use_sca`` overrides."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset '{name}'; choose one of {sorted(PRESETS)}")
    return PRESETS[name](**switches)


def with_camera_input(cfg: SCAFusionConfig, image_size: Sequence[int],
                      resize: float) -> SCAFusionConfig:
    """Return ``cfg`` reading a camera input of ``image_size`` (H, W) at test resize ``resize``.

    The model input is the bottom-centre crop of the image resized by ``resize`` (BEVFusion's
    crop), so an input lower than the resized image drops its top rows (the sky above a
    rover's horizon) and keeps the near ground at the higher resolution. The training resize
    range keeps the preset's relative spread around the new factor; the view transform's
    frustum follows (feature size = image size / 8). No learned weight depends on the size.
    ``cfg`` itself is not changed.
    """
    h, w = (int(v) for v in image_size)
    if h <= 0 or w <= 0 or h % 32 or w % 32:
        raise ValueError(f'camera input {h}x{w} (H x W): both must be positive multiples of 32 '
                         '(the Swin backbone downsamples by 32)')
    if not resize > 0:
        raise ValueError(f'camera resize must be > 0, got {resize}')
    d = cfg.data
    lo, hi = d.resize_lim_train
    scale = float(resize) / float(d.resize_test)
    data = dataclasses.replace(d, image_size=(h, w), resize_test=float(resize),
                               resize_lim_train=(round(lo * scale, 6), round(hi * scale, 6)))
    vtransform = dataclasses.replace(cfg.vtransform, image_size=(h, w),
                                     feature_size=(h // 8, w // 8))
    return dataclasses.replace(cfg, data=data, vtransform=vtransform)


def table2_row(preset: str, row: str) -> SCAFusionConfig:
    """Config of Table II row ``'01'`` .. ``'07'`` on ``preset``."""
    if row not in TABLE2_ROWS:
        raise ValueError(f"unknown Table II row '{row}'; choose one of {sorted(TABLE2_ROWS)}")
    mona, cam, catb, sca = TABLE2_ROWS[row]
    return get_preset(preset, use_mona=mona, use_cam=cam, use_catb=catb, use_sca=sca)


def baseline(preset: str) -> SCAFusionConfig:
    """BEVFusion: all four parts off."""
    return table2_row(preset, '01')
