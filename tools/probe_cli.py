"""The command line the probe tools share: a checkpoint and a dataset split, every N-th key frame.

Used by ``camera_bev_probe.py``, ``depth_probe.py`` and ``perspective_probe.py`` (each adds its
own options to the parser).
"""
import argparse


def probe_parser(doc: str, every: int) -> argparse.ArgumentParser:
    """Return a parser: ``checkpoint``, ``--dataroot``, ``--version``, ``--split``, ``--every``."""
    p = argparse.ArgumentParser(description=doc,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('checkpoint')
    p.add_argument('--dataroot', required=True)
    p.add_argument('--version', required=True)
    p.add_argument('--split', default=None)
    p.add_argument('--every', type=int, default=every, help='probe every N-th key frame')
    return p
