"""Dataset construction from a model config and its input spec (training, eval, tools).

:func:`build_dataset` is the one place a :class:`~scafusion_core.data.nuscenes.NuScenesDataset`
is configured from a :class:`~scafusion_core.config.SCAFusionConfig`: cameras, image size,
augmentation, classes, GT rule, and from the model's
:class:`~scafusion_core.data.input_spec.InputSpec` the sweeps (count, ``max_sweep_age``,
``remove_close``) and the range, which the node reads from the same spec
(:class:`scafusion_ros.pipeline_config.PipelineConfig`). At test time the camera resize is
:func:`~scafusion_core.data.input_spec.resize_for` for the dataroot's image size, the rule
of the node's default ``image_resize: model``.
"""
import dataclasses
from typing import Callable, Optional

from scafusion_core.data import augment
from scafusion_core.data.dataroot import check_dataroot
from scafusion_core.data.gt_filter import GTFilter
from scafusion_core.data.input_spec import dataroot_image_sizes, InputSpec, resize_for
from scafusion_core.data.nuscenes import NuScenesDataset

# Image augmentation rotation range (degrees) of BEVFusion's ImageAug3D (train).
IMAGE_ROT_LIM = (-5.4, 5.4)


def build_dataset(cfg, dataroot: str, version: str, split: Optional[str] = None,
                  train: bool = False, seed: int = 0, spec: Optional[InputSpec] = None,
                  log: Optional[Callable[[str], None]] = None) -> NuScenesDataset:
    """Return the dataset reader configured by ``cfg.data`` and the input spec.

    A missing dataroot or version raises :class:`~scafusion_core.data.dataroot.DatarootError`
    (a ValueError) naming which, with the versions that exist. ``spec``: the model file's
    :class:`~scafusion_core.data.input_spec.InputSpec` (default: the one of ``cfg``); at test
    time (``train=False``) the resize follows
    :func:`~scafusion_core.data.input_spec.resize_for` for the dataroot's camera image size,
    and ``log`` receives its warning when that size is not the trained one.
    """
    check_dataroot(dataroot, version)
    spec = spec if spec is not None else InputSpec.from_config(cfg)
    ds = _build_dataset(cfg, spec, dataroot, version, split, train, seed)
    if not train:
        sizes = dataroot_image_sizes(ds)
        plans = [resize_for(spec, w, h, cam) for cam, (w, h) in sizes.items()]
        if plans:
            ds.image_aug = dataclasses.replace(ds.image_aug, test_resize=plans[0].resize)
            if len({p.resize for p in plans}) > 1 and log is not None:
                log(f'cameras of different image sizes {sizes}: all resized by '
                    f'{plans[0].resize:.4g} (the first camera\'s)')
            for p in plans:
                if p.warning and log is not None:
                    log(p.warning)
    return ds


def _build_dataset(cfg, spec: InputSpec, dataroot, version, split, train, seed
                   ) -> NuScenesDataset:
    d = cfg.data
    image_aug = augment.ImageAugConfig(final_dim=tuple(spec.image_size),
                                       resize_lim=tuple(d.resize_lim_train),
                                       rot_lim=IMAGE_ROT_LIM, rand_flip=True,
                                       test_resize=spec.resize)
    lidar_aug = augment.LidarAugConfig(rot_lim=tuple(d.rot_lim), scale_lim=tuple(d.scale_lim),
                                       trans_std=d.trans_std)
    return NuScenesDataset(dataroot, version, split=split, cameras=list(spec.cameras),
                           sweeps=spec.sweeps, train=train, class_names=spec.class_names,
                           image_aug=image_aug, lidar_aug=lidar_aug,
                           point_cloud_range=spec.point_cloud_range, seed=seed,
                           yaw_period_pi=tuple(d.yaw_period_pi), gt_filter=gt_filter_of(cfg),
                           remove_close=spec.remove_close, max_sweep_age=spec.max_sweep_age,
                           object_point_dropout=d.object_point_dropout if train else 0.0)


def gt_filter_of(cfg) -> GTFilter:
    """Return the GT rule of ``cfg.data`` over the merged sweeps (key + ``sweeps`` past)."""
    d = cfg.data
    return GTFilter(d.gt_filter, d.gt_min_visible_pixels, sweeps=d.sweeps + 1)
