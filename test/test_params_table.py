"""One source of truth for the node parameters: the typed table in scafusion_ros/params.py.

The README's generated reference, the shipped YAML files, PipelineConfig's defaults and the
node's ParameterDescriptors must all agree with it.
"""
from pathlib import Path
import re

import pytest

from scafusion_ros import params as P

ROOT = Path(__file__).resolve().parents[1]
YAMLS = sorted((ROOT / 'config').glob('scafusion_node*.yaml'))
ROS_OWN = {'use_sim_time'}


def test_readme_reference_is_generated_from_the_table():
    text = (ROOT / 'README.md').read_text()
    assert P.README_BEGIN in text and P.README_END in text
    assert P.readme_with_reference(text) == text, \
        'README parameter reference is stale: run python -m scafusion_ros.params'
    for d in P.PARAMS:
        assert f'| `{d.name}` | {d.type} |' in text


@pytest.mark.parametrize('path', YAMLS, ids=lambda p: p.name)
def test_yaml_keys_and_types_agree_with_the_table(path):
    vals = P.read_yaml(str(path))
    defs = P.definitions(vals)
    unknown = [k for k in vals if k not in defs and k not in ROS_OWN]
    assert not unknown, f'{path.name}: keys not in the parameter table: {unknown}'
    for k, v in vals.items():
        if k in defs:
            P.check_value(defs[k], v)


@pytest.mark.parametrize('path', YAMLS, ids=lambda p: p.name)
def test_yaml_comments_quote_the_presets_sweeps(path):
    from scafusion_core.config import get_preset
    for line in path.read_text().splitlines():
        m = re.match(r'\s*sweeps:.*#.*\(([\w-]+): (\d+)\)', line) or re.match(
            r'\s*sweeps:.*#\s*([\w-]+) preset: (\d+)', line)
        if m:
            name = m.group(1) if m.group(1) != 'nuScenes' else 'nuscenes'
            assert get_preset(name.lower()).data.sweeps == int(m.group(2)), line


def test_pipeline_config_defaults_are_the_tables():
    from scafusion_ros.pipeline_config import PipelineConfig
    cfg = PipelineConfig(class_names=('a',))
    checked = 0
    text = (ROOT / 'scafusion_ros' / 'pipeline_config.py').read_text()
    for field_name, pname in re.findall(r"^\s+(\w+): \w+ = _default\('([^']+)'\)", text, re.M):
        assert getattr(cfg, field_name) == P.PARAM_BY_NAME[pname].default, field_name
        checked += 1
    assert checked >= 15


def test_types_ranges_and_descriptors():
    pytest.importorskip('rcl_interfaces')
    from rcl_interfaces.msg import ParameterType
    kinds = {'bool': ParameterType.PARAMETER_BOOL, 'integer': ParameterType.PARAMETER_INTEGER,
             'double': ParameterType.PARAMETER_DOUBLE, 'string': ParameterType.PARAMETER_STRING,
             'string_array': ParameterType.PARAMETER_STRING_ARRAY,
             'double_array': ParameterType.PARAMETER_DOUBLE_ARRAY}
    for d in P.PARAMS + P.camera_param_defs('x') + [P.score_param_def('car', 0.3)]:
        desc = P.descriptor(d)
        assert desc.type == kinds[d.type] and desc.description and not desc.dynamic_typing
        P.check_value(d, d.default)
        if d.range is not None:
            r = desc.floating_point_range or desc.integer_range
            assert r and r[0].from_value == d.range[0] and r[0].to_value == d.range[1]
    with pytest.raises(ValueError, match='must be a double'):
        P.resolve({'intensity_scale': 255})
    with pytest.raises(ValueError, match=r'must lie in \[0.0, 1.0\]'):
        P.resolve({'camera_wait': 2.0})
    with pytest.raises(ValueError, match='must be a string'):
        P.resolve({'image_resize': 0.4})
    assert P.resolve({'image_resize': '0.4'})['image_resize'] == '0.4'
