"""Detection heads: TransFusion (main head) and its box coder."""
from .bbox_coder import TransFusionBBoxCoder
from .transfusion import TransFusionHead, TransFusionHeadConfig

__all__ = ['TransFusionBBoxCoder', 'TransFusionHead', 'TransFusionHeadConfig']
