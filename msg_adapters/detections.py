"""The core's :class:`~scafusion_core.structures.Detections`, converted by this package.

The structure lives in the core (:mod:`scafusion_core.structures`, numpy only); this name is
kept so that ``from msg_adapters.detections import Detections`` keeps working.
"""
from scafusion_core.structures import BOX_FIELDS, Detections

__all__ = ['BOX_FIELDS', 'Detections']
