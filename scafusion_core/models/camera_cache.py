"""Inference-only reuse of the camera stream's work across LiDAR frames.

A rover's camera often runs slower than its LiDAR (the lunar rig: 2 Hz against 10 Hz). The
node pairs every cloud with the nearest image within ``max_camera_lidar_delay``, so several
clouds in a row carry the same image, and clouds with no image near enough carry a masked,
all-zero one. The Swin and the neck are a function of the image alone: :class:`CameraFeatureCache`
keeps the last image and its neck features and returns them while the next batch's images are
equal to it element for element (``torch.equal``: an exact test, no stamp or hash that could
collide), so the result is the one recomputing would give. The depth net and the pooling still
run every frame: they read the cloud (its depth image, the camera-to-LiDAR motion).

A deploy model (:meth:`~scafusion_core.model.SCAFusion.prepare_for_inference`) holds one; a
training model never does.
"""
from typing import Callable, Optional, Tuple

import torch


class CameraFeatureCache:
    """The last batch of images ``(B, N, 3, H, W)`` and its neck features ``(B, N, C, fH, fW)``.

    ``hits`` / ``misses`` count the lookups (the bench and diagnostics read them).
    """

    def __init__(self):
        self._key: Optional[torch.Tensor] = None
        self._value: Optional[torch.Tensor] = None
        self.hits = 0
        self.misses = 0

    def get(self, img: torch.Tensor,
            compute: Callable[[torch.Tensor], torch.Tensor]) -> torch.Tensor:
        """``compute(img)``, or the stored result when ``img`` equals the last image exactly."""
        key = self._key
        if (key is not None and key.shape == img.shape and key.dtype == img.dtype
                and key.device == img.device and torch.equal(key, img)):
            self.hits += 1
            return self._value
        self.misses += 1
        value = compute(img)
        self._key, self._value = img.detach().clone(), value.detach()
        return value

    def clear(self) -> None:
        """Forget the stored image (the next lookup recomputes)."""
        self._key = self._value = None

    def counts(self) -> Tuple[int, int]:
        """``(hits, misses)`` so far."""
        return self.hits, self.misses
