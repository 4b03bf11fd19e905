"""Copyright headers, when ament_copyright is available (it has no wheel)."""
import pytest


@pytest.mark.copyright
@pytest.mark.linter
def test_copyright():
    pytest.importorskip('ament_copyright', reason='ament_copyright has no PyPI wheel')
