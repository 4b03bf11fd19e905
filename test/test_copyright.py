"""License declaration, and ament_copyright's header check where it is installed."""
import ast
from pathlib import Path
import re

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.copyright
@pytest.mark.linter
def test_license_is_declared_once_and_consistently():
    """package.xml and setup.py name the same SPDX license (what colcon and pip report)."""
    xml = re.findall(r'<license>\s*([^<]+?)\s*</license>', (ROOT / 'package.xml').read_text())
    assert xml == ['Apache-2.0'], xml
    setup = ast.parse((ROOT / 'setup.py').read_text())
    kw = [k.value.value for node in ast.walk(setup) if isinstance(node, ast.Call)
          for k in node.keywords if k.arg == 'license' and isinstance(k.value, ast.Constant)]
    assert kw == xml, f'setup.py license {kw} != package.xml {xml}'


@pytest.mark.copyright
@pytest.mark.linter
def test_ament_copyright():
    """The ROS template's check: every source file carries a copyright / license header."""
    main = pytest.importorskip(
        'ament_copyright.main',
        reason='ament_copyright is not installed (it has no PyPI wheel; it comes with a ROS '
               'apt install)').main
    rc = main(argv=[str(ROOT / p) for p in ('scafusion_core', 'scafusion_ros',
                                            'msg_adapters', 'test')])
    assert rc == 0, 'Found errors'
