"""Docstring conventions (pep257) in the ROS (ament) style."""
import os

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# ament's convention, relaxed to allow Google-style sections and summaries on the first line.
IGNORE = ['D100', 'D101', 'D102', 'D103', 'D104', 'D105', 'D106', 'D107', 'D203', 'D212',
          'D213', 'D404', 'D406', 'D407', 'D413']


@pytest.mark.linter
@pytest.mark.pep257
def test_pep257():
    ament_pep257 = pytest.importorskip('ament_pep257.main')
    paths = [os.path.join(ROOT, p) for p in ('scafusion_core', 'scafusion_ros', 'msg_adapters')]
    rc = ament_pep257.main(argv=['--ignore', *IGNORE, '--', *paths])
    assert rc == 0, 'Found docstring style errors (see output above)'
