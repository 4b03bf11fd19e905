"""The ``scafusion`` entry point lists its verbs and rejects unknown ones."""
import subprocess
import sys

from scafusion_core import cli


def test_help_lists_every_verb(capsys):
    assert cli.main(['--help']) == 0
    out = capsys.readouterr().out
    for verb in cli.VERBS:
        assert verb in out


def test_unknown_verb_fails(capsys):
    assert cli.main(['no-such-verb']) == 2
    assert "unknown verb 'no-such-verb'" in capsys.readouterr().err


def test_every_verb_module_is_importable_and_has_main():
    for verb, (module, _) in cli.VERBS.items():
        code = f'import {module} as m; assert callable(m.main)'
        proc = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True)
        assert proc.returncode == 0, f'verb {verb}: {proc.stderr[-2000:]}'


def test_core_and_adapters_import_without_rclpy():
    code = ('import sys, importlib\n'
            'sys.modules["rclpy"] = None\n'
            'import msg_adapters, scafusion_core\n'
            'import scafusion_core.cli\n')
    proc = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
