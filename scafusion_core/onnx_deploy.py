"""ONNX graphs of the dense parts, for accelerators, and an onnxruntime-backed detector.

The split is the one Autoware's BEVFusion uses for TensorRT: the dense, static-shape parts go
to ONNX, the data-dependent parts stay in PyTorch.

- ``camera.onnx``: images ``img (B, N, 3, H, W)`` and the LiDAR depth image
  ``depth_image (B, N, 1, H, W)`` -> ``depth (B, N, D, fH, fW)`` (softmax) and
  ``context (B, N, fH, fW, C)``: Swin-T (+ Mona), GeneralizedLSSFPN, the depth transform and
  depth net.
- ``trunk.onnx``: the pooled camera BEV ``camera_pooled (B, C, X, Y)`` (before the LSS
  downsample) and the LiDAR BEV ``lidar_bev (B, C_l, X', Y')`` -> the raw TransFusion head
  outputs (``center``, ``height``, ``dim``, ``rot``, ``vel``, ``heatmap``,
  ``query_heatmap_score``, ``query_labels``, ``dense_heatmap``): LSS downsample, ConvFuser,
  SCA, SECOND, SECONDFPN and the head (top-k proposals included).
- In PyTorch: voxelisation, the sparse encoder, the depth image, the frustum geometry, BEV
  pooling and box decoding.

``export_onnx`` writes both graphs (from a model prepared for inference, so BatchNorms are
folded) plus ``onnx_meta.json``; :class:`OnnxRuntimeDetector` runs them with onnxruntime
behind the same call as :class:`~scafusion_core.model.SCAFusion` (``detector(batch)`` ->
list of :class:`Detections`).
"""
import json
import os
from typing import Dict, List, Sequence

import torch
from torch import nn

from scafusion_core.model import SCAFusion

HEAD_OUTPUTS = ('center', 'height', 'dim', 'rot', 'vel', 'heatmap', 'query_heatmap_score',
                'query_labels', 'dense_heatmap')
META_FILE = 'onnx_meta.json'


class CameraGraph(nn.Module):
    """``img (B, N, 3, H, W)``, ``depth_image (B, N, 1, H, W)`` -> ``depth``, ``context``."""

    def __init__(self, model: SCAFusion):
        super().__init__()
        self.m = model

    def forward(self, img: torch.Tensor, depth_image: torch.Tensor):
        feat = self.m.compute_camera_features(img)    # a graph holds no cache
        depth, ctx, _ = self.m.vtransform.get_cam_feats(feat, depth_image)
        return depth, ctx


class TrunkGraph(nn.Module):
    """``camera_pooled (B, C, X, Y)``, ``lidar_bev (B, C_l, X', Y')`` -> head outputs."""

    def __init__(self, model: SCAFusion):
        super().__init__()
        self.m = model

    def forward(self, camera_pooled: torch.Tensor, lidar_bev: torch.Tensor):
        m = self.m
        x = m.fuser([m.vtransform.downsample(camera_pooled), lidar_bev])
        if m.attention is not None:
            x = m.attention(x)
        out = m.head(m.bev_neck(m.bev_backbone(x)))
        return tuple(out[k] for k in HEAD_OUTPUTS)


def camera_inputs(model: SCAFusion, batch: Dict):
    """Torch-side camera preprocessing: ``(img, depth_image, geometry)``."""
    vt = model.vtransform
    dimg = vt.depth_image(batch['points'], batch['lidar2image'], batch['img_aug_matrix'],
                          batch.get('lidar_aug_matrix'))
    geom = vt.get_geometry(batch['camera2lidar'], batch['camera_intrinsics'],
                           batch['img_aug_matrix'], batch.get('lidar_aug_matrix'))
    return batch['img'], dimg, geom


def pooled_camera_bev(model: SCAFusion, geom, depth, ctx, camera_mask=None):
    """BEV pooling of the lifted features (PyTorch), camera mask applied as in the model."""
    if camera_mask is not None:
        b, n = ctx.shape[:2]
        ctx = ctx * camera_mask.to(ctx.dtype).view(b, n, 1, 1, 1)
    return model.vtransform.bev_pool(geom, depth, ctx)


def reference_outputs(model: SCAFusion, batch: Dict) -> Dict[str, torch.Tensor]:
    """Return the head outputs PyTorch computes for ``batch`` along the graphs' split."""
    with torch.inference_mode():
        img, dimg, geom = camera_inputs(model, batch)
        depth, ctx = CameraGraph(model)(img, dimg)
        pooled = pooled_camera_bev(model, geom, depth, ctx, batch.get('camera_mask'))
        lidar_bev = model.extract_lidar_features(batch['points'])
        return dict(zip(HEAD_OUTPUTS, TrunkGraph(model)(pooled, lidar_bev)))


def export_onnx(model: SCAFusion, out_dir: str, batch: Dict, opset: int = 18) -> Dict:
    """Write ``camera.onnx``, ``trunk.onnx`` and ``onnx_meta.json`` into ``out_dir``.

    ``batch`` (batch size 1) fixes the graphs' static input shapes. Returns the metadata.
    The linear layers go back to ``nn.Linear`` first (a oneDNN linear has no ONNX form:
    :mod:`scafusion_core.models.linear_backend`).
    """
    from scafusion_core.models.linear_backend import apply_linear_backend
    model.prepare_for_inference()
    model.linear_backend = apply_linear_backend(model, 'torch')
    os.makedirs(out_dir, exist_ok=True)
    with torch.inference_mode():
        img, dimg, geom = camera_inputs(model, batch)
        depth, ctx = CameraGraph(model)(img, dimg)
        pooled = pooled_camera_bev(model, geom, depth, ctx, batch.get('camera_mask'))
        lidar_bev = model.extract_lidar_features(batch['points'])
    paths = {'camera': os.path.join(out_dir, 'camera.onnx'),
             'trunk': os.path.join(out_dir, 'trunk.onnx')}
    _export(CameraGraph(model), (img.clone(), dimg.clone()), paths['camera'],
            ['img', 'depth_image'], ['depth', 'context'], opset)
    _export(TrunkGraph(model), (pooled.clone(), lidar_bev.clone()), paths['trunk'],
            ['camera_pooled', 'lidar_bev'], list(HEAD_OUTPUTS), opset)
    meta = {'preset': model.cfg.name, 'class_names': list(model.cfg.class_names),
            'opset': opset, 'graphs': {k: os.path.basename(v) for k, v in paths.items()},
            'inputs': {'camera': {'img': list(img.shape), 'depth_image': list(dimg.shape)},
                       'trunk': {'camera_pooled': list(pooled.shape),
                                 'lidar_bev': list(lidar_bev.shape)}},
            'head_outputs': list(HEAD_OUTPUTS)}
    with open(os.path.join(out_dir, META_FILE), 'w') as f:
        json.dump(meta, f, indent=2)
    return meta


def _export(module: nn.Module, args, path: str, inputs: Sequence[str],
            outputs: Sequence[str], opset: int) -> None:
    module.eval()
    with torch.no_grad():
        torch.onnx.export(module, args, path, input_names=list(inputs),
                          output_names=list(outputs), opset_version=opset, dynamo=True,
                          external_data=False, verbose=False)


class OnnxRuntimeDetector:
    """SCAFusion with its dense parts on onnxruntime (see the module docstring).

    Args:
        model: the deploy model (prepared for inference); its voxeliser, sparse encoder,
            BEV pooling and box decoding run in PyTorch.
        onnx_dir: folder written by :func:`export_onnx` for this model.
        threads: onnxruntime intra-op threads (0 = its default).
    """

    def __init__(self, model: SCAFusion, onnx_dir: str, threads: int = 0):
        import onnxruntime as ort
        meta_path = os.path.join(onnx_dir, META_FILE)
        if not os.path.exists(meta_path):
            raise FileNotFoundError(f'{onnx_dir}: no {META_FILE}; write the graphs with '
                                    '"scafusion export CKPT --onnx DIR"')
        with open(meta_path) as f:
            self.meta = json.load(f)
        if self.meta['preset'] != model.cfg.name or \
                list(self.meta['class_names']) != list(model.cfg.class_names):
            raise ValueError(f'{onnx_dir} holds graphs of preset {self.meta["preset"]!r} '
                             f'{self.meta["class_names"]}, the model is {model.cfg.name!r} '
                             f'{list(model.cfg.class_names)}')
        self.model = model.prepare_for_inference()
        self.cfg = model.cfg
        # the model file's input spec (deploy.load_deploy), read by the node and replay
        self.input_spec = getattr(model, 'input_spec', None)
        opts = ort.SessionOptions()
        if threads:
            opts.intra_op_num_threads = int(threads)
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        self.sessions = {k: ort.InferenceSession(os.path.join(onnx_dir, v), opts,
                                                 providers=['CPUExecutionProvider'])
                         for k, v in self.meta['graphs'].items()}

    def _check(self, graph: str, name: str, t: torch.Tensor) -> None:
        want = self.meta['inputs'][graph][name]
        if list(t.shape) != want:
            raise ValueError(f'onnxruntime {graph} graph takes {name} of shape {want}, got '
                             f'{list(t.shape)} (export the graphs for this input size)')

    def raw_outputs(self, batch: Dict) -> Dict[str, torch.Tensor]:
        """Head outputs (as :meth:`TransFusionHead.forward`) for ``batch``."""
        m = self.model
        with torch.inference_mode():
            img, dimg, geom = camera_inputs(m, batch)
            self._check('camera', 'img', img)
            depth, ctx = self.sessions['camera'].run(
                None, {'img': img.float().numpy(), 'depth_image': dimg.float().numpy()})
            pooled = pooled_camera_bev(m, geom, torch.from_numpy(depth), torch.from_numpy(ctx),
                                       batch.get('camera_mask'))
            lidar_bev = m.extract_lidar_features(batch['points'])
            self._check('trunk', 'lidar_bev', lidar_bev)
            outs = self.sessions['trunk'].run(None, {'camera_pooled': pooled.numpy(),
                                                     'lidar_bev': lidar_bev.numpy()})
        return {k: torch.from_numpy(v) for k, v in zip(self.meta['head_outputs'], outs)}

    def __call__(self, batch: Dict) -> List:
        preds = self.raw_outputs(batch)
        with torch.inference_mode():
            return self.model.decode(preds, batch)

    def eval(self) -> 'OnnxRuntimeDetector':
        """Return self: the detector is always in inference mode."""
        return self

    @property
    def training(self) -> bool:
        return False

    def train(self, mode: bool = True) -> 'OnnxRuntimeDetector':
        if mode:
            raise RuntimeError('the onnxruntime detector is inference only')
        return self


def example_batch(cfg, seed: int = 0) -> Dict:
    """Return a batch of size 1 with the preset's input shapes (the graphs' static shapes)."""
    from scafusion_core.testing.fixtures import synthetic_batch
    return synthetic_batch(cfg, batch_size=1, n_points=20000, n_boxes=1, seed=seed)


def cached_onnx_dir(checkpoint: str) -> str:
    """Per-checkpoint cache folder of exported graphs (keyed by path, size and mtime)."""
    import hashlib
    from scafusion_core.models.sparse_native import cache_dir
    st = os.stat(checkpoint)
    key = f'{os.path.abspath(checkpoint)}:{st.st_size}:{st.st_mtime_ns}:{torch.__version__}'
    return os.path.join(cache_dir(), 'onnx', hashlib.sha256(key.encode()).hexdigest()[:16])


def ensure_onnx(model: SCAFusion, checkpoint: str, onnx_dir: str = '', log=print) -> str:
    """Return the graph folder of ``checkpoint``, exporting the graphs if needed.

    ``onnx_dir`` if it holds graphs, else they are exported there (or into
    :func:`cached_onnx_dir` when ``onnx_dir`` is empty; about 25 s on 2 cores).
    """
    out = onnx_dir or cached_onnx_dir(checkpoint)
    if not os.path.exists(os.path.join(out, META_FILE)):
        log(f'exporting the ONNX graphs of {checkpoint} to {out} (once)')
        export_onnx(model, out, example_batch(model.cfg))
    return out


def load_onnx_detector(checkpoint: str, onnx_dir: str = '', threads: int = 0,
                       log=print) -> OnnxRuntimeDetector:
    """Deploy checkpoint + its ONNX graphs (exported on first use, see :func:`ensure_onnx`)."""
    from scafusion_core.deploy import load_deploy
    model = load_deploy(checkpoint)
    return OnnxRuntimeDetector(model, ensure_onnx(model, checkpoint, onnx_dir, log), threads)


__all__ = ['CameraGraph', 'TrunkGraph', 'export_onnx', 'OnnxRuntimeDetector',
           'load_onnx_detector', 'ensure_onnx', 'example_batch', 'reference_outputs',
           'HEAD_OUTPUTS']
