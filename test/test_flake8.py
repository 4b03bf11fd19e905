"""Flake8 in the ROS (ament) style over the whole package."""
import os

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
EXCLUDE = ['.venv', '.venv-devkit', 'build', 'install', 'log', '.git', '.hypothesis']


@pytest.mark.flake8
@pytest.mark.linter
def test_flake8():
    ament_flake8 = pytest.importorskip('ament_flake8.main')
    paths = [os.path.join(ROOT, p) for p in
             ('scafusion_core', 'scafusion_ros', 'msg_adapters', 'test', 'bench', 'setup.py')]
    paths = [p for p in paths if os.path.exists(p)]
    # paths before --exclude: its nargs='*' would swallow them
    rc, errors = ament_flake8.main_with_errors(
        argv=[*paths, '--config', os.path.join(ROOT, 'test', 'flake8.ini'),
              '--exclude', *EXCLUDE])
    assert rc == 0, f'Found {len(errors)} code style errors / warnings:\n' + '\n'.join(errors)
